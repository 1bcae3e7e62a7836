"""The package under test is ``tetraquads``, imported by name exactly as Blender imports
an extension (``bl_ext.<repo>.tetraquads`` uses the same relative imports);
``scripts/setup.sh`` makes this checkout importable under that name.  Helpers only the
tests use live beside this file (mesh_checks.py, fit_reference.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: the tests' own helper modules (mesh_checks, fit_reference) import by name
sys.path.insert(0, str(Path(__file__).resolve().parent))

try:
    import tetraquads
except ModuleNotFoundError:  # pragma: no cover - depends on the environment
    raise pytest.UsageError("the package 'tetraquads' is not importable: run bash scripts/setup.sh") from None
if Path(tetraquads.__file__).resolve().parent != ROOT:  # pragma: no cover
    raise pytest.UsageError(
        f"'tetraquads' is {Path(tetraquads.__file__).resolve().parent}, not this checkout {ROOT}: run bash scripts/setup.sh here"
    )


_exit_status = 0


def pytest_sessionfinish(session, exitstatus):
    global _exit_status
    _exit_status = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """With bpy imported, end the run as batch.py ends (``exit_program``): some bpy
    wheels crash or hang in their static destructors at process exit."""
    if "bpy" in sys.modules:
        from tetraquads import batch

        batch.exit_program(_exit_status)


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)
