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
