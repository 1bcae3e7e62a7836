"""Command line for TetraQuads (being written).

    python batch.py build|render|info|demo ...
    blender -b -P batch.py -- build|render|info|demo ...
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
PACKAGE = "tetraquads"


def load_package():
    """Import this folder as the package ``tetraquads`` (whatever the folder is called)."""
    if PACKAGE in sys.modules:
        return sys.modules[PACKAGE]
    spec = importlib.util.spec_from_file_location(
        PACKAGE, ROOT / "__init__.py", submodule_search_locations=[str(ROOT)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[PACKAGE] = module
    spec.loader.exec_module(module)
    return module
