"""bpy in background mode: the add-on registered once per session, a fresh empty scene
before every test, and a session fixture that initialises the GPU (shaders/gpu_init.py).

When the environment variable ``CI`` is set, a GPU initialisation failure fails the
run instead of skipping the GPU tests."""

from __future__ import annotations

import os

import bpy  # noqa: F401  (bpy must be imported before gpu)
import pytest

import tetraquads


@pytest.fixture(scope="session", autouse=True)
def addon():
    tetraquads.register()
    yield tetraquads
    tetraquads.unregister()


@pytest.fixture(autouse=True)
def reset_scene():
    bpy.ops.wm.read_homefile(use_empty=True)
    yield


@pytest.fixture(scope="session")
def gpu_ready():
    from tetraquads.shaders.gpu_init import ensure_gpu

    try:
        ensure_gpu()
    except Exception as exc:  # pragma: no cover - depends on the machine
        if os.environ.get("CI"):
            pytest.fail(f"GPU initialisation failed in CI: {exc}")
        pytest.skip(f"no GPU backend: {exc}")
    return True


@pytest.fixture(scope="session")
def batch_many():
    """``batch_many(cases, cwd) -> [result]``: run many ``batch.py`` command lines in one
    subprocess (tests/blender/batch_driver.py); each result has argv, status, stdout
    and stderr, as the separate processes would have had them."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    driver = Path(__file__).resolve().parent / "batch_driver.py"

    def run(cases, cwd, timeout=600.0):
        cases = [[str(a) for a in argv] for argv in cases]
        proc = subprocess.run(
            [sys.executable, str(driver), str(root)], input=json.dumps(cases), capture_output=True, text=True,
            cwd=str(cwd), timeout=timeout,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        results = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
        assert len(results) == len(cases), proc.stderr[-3000:]
        return results

    return run
