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


def _load_package():
    """Use batch.py's loader: one place that knows how the folder becomes the package."""
    spec = importlib.util.spec_from_file_location("tetraquads_batch", ROOT / "batch.py")
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)
    return batch.load_package()


_load_package()


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)
