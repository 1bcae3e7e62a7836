"""The package under test is ``tetraquads``, imported by name exactly as Blender imports
an extension (``bl_ext.<repo>.tetraquads`` uses the same relative imports);
``scripts/setup.sh`` makes this checkout importable under that name."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

try:
    import tetraquads
except ModuleNotFoundError:  # pragma: no cover - depends on the environment
    raise pytest.UsageError("the package 'tetraquads' is not importable: run bash scripts/setup.sh") from None
if Path(tetraquads.__file__).resolve().parent != ROOT:  # pragma: no cover
    raise pytest.UsageError(
        f"'tetraquads' is {Path(tetraquads.__file__).resolve().parent}, not this checkout {ROOT}: run bash scripts/setup.sh here"
    )


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)
