"""Load the repository root as the package ``tetraquads``, whatever the checkout folder
is called, so tests import it exactly as Blender does (``bl_ext.<repo>.tetraquads``
uses the same relative imports)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def _load_batch():
    spec = importlib.util.spec_from_file_location("tetraquads_batch", ROOT / "batch.py")
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)
    return batch


#: batch.py: one place that knows how the folder becomes the package, and how a
#: process that imported bpy ends.
BATCH = _load_batch()
BATCH.load_package()
_exit_status = 0


def pytest_sessionfinish(session, exitstatus):
    global _exit_status
    _exit_status = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """With bpy imported, end the run as batch.py ends (``exit_program``): some bpy
    wheels crash or hang in their static destructors at process exit."""
    if "bpy" in sys.modules:
        BATCH.exit_program(_exit_status)


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)
