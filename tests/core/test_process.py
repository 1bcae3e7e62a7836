"""The environment of a build process (core.process): set where the user has not set
it, and in effect in batch.py's process, whose numpy is imported after it is set."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tetraquads.core.process import BUILD_ENVIRONMENT, with_build_environment

ROOT = Path(__file__).resolve().parents[2]


def test_the_build_environment_fills_what_is_unset_and_keeps_what_is_set():
    env = {"PATH": "/bin"}
    assert with_build_environment(env) is env
    assert env == {"PATH": "/bin", **BUILD_ENVIRONMENT}
    assert env["NUMPY_MADVISE_HUGEPAGE"] == "0"
    mine = {"NUMPY_MADVISE_HUGEPAGE": "1"}
    assert with_build_environment(mine)["NUMPY_MADVISE_HUGEPAGE"] == "1"


@pytest.mark.parametrize("user", [None, "1"])
def test_batch_py_imports_numpy_with_the_build_environment(tmp_path, user):
    """batch.py's numpy gives no huge-page advice (numpy reads the variable at its import
    and _set_madvise_hugepage returns the setting it replaces), unless the user asked
    for it."""
    code = (
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "import batch\n"
        "assert 'numpy' not in sys.modules\n"
        "status = batch.main(['info', 'missing.npz'])\n"
        "import numpy\n"
        "multiarray = getattr(getattr(numpy, '_core', None), 'multiarray', None) or numpy.core.multiarray\n"
        "print(status, multiarray._set_madvise_hugepage(True))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    if user is not None:
        env["NUMPY_MADVISE_HUGEPAGE"] = user
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=str(tmp_path), timeout=120)
    assert proc.returncode == 0, proc.stderr
    status, advice = proc.stdout.split()[-2:]
    assert status == "2"  # the missing file: one error line, the process still ran main
    assert advice == ("True" if user == "1" else "False")
