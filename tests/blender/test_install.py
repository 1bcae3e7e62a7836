"""Install the built zip as a user would and check the installed copy works.

Builds the extension with Blender's own tool (``scripts/build_extension.py``: validate,
build, validate the zip), then, in a fresh interpreter that sees bpy and numpy but not
the development site-packages, installs it with
``bpy.ops.extensions.package_install_files`` into a temporary user resource folder,
and checks the installed module registered its operators and imports its bundled wheels.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: What the bpy wheel itself needs to import (not the extension's dependencies).
BPY_RUNTIME = ("bpy", "numpy", "numpy.libs", "requests", "urllib3", "idna", "certifi",
               "charset_normalizer", "zstandard")


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    result = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "build_extension.py"), "--output-dir", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    zip_path = Path(result.stdout.strip().splitlines()[-1])
    assert zip_path.is_file() and zip_path.stat().st_size > 1_000_000
    return zip_path


def test_zip_excludes_development_files(extension_zip):
    import zipfile

    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    for bad in ("tests/", "bench/", ".venv/", ".ci/", "scripts/", ".git/"):
        assert not any(n.startswith(bad) for n in names), bad
    assert not any("numpy" in n for n in names)
    assert any(n.startswith("wheels/pytetwild-0.2.3") for n in names)


def test_install_as_user(extension_zip, tmp_path):
    site = Path(sysconfig.get_paths()["purelib"])
    shim = tmp_path / "site"
    shim.mkdir()
    for name in BPY_RUNTIME:
        if (site / name).exists():
            (shim / name).symlink_to(site / name)
    user = tmp_path / "user"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user), PYTHONPATH=str(shim), PYTHONNOUSERSITE="1")
    result = subprocess.run(
        [sys.executable, "-S", str(Path(__file__).with_name("install_probe.py")), str(extension_zip)],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path,
    )
    lines = [ln for ln in result.stdout.splitlines() if ln.startswith("PROBE ")]
    assert result.returncode == 0 and lines, (result.stdout[-2000:], result.stderr[-3000:])
    probe = json.loads(lines[-1][len("PROBE "):])
    installed = user / "extensions" / "user_default" / "tetraquads"
    assert probe["module_file"] and Path(probe["module_file"]).resolve() == (installed / "__init__.py").resolve()
    assert probe["addon_enabled"] is True
    assert all(probe["operators"].values()), probe["operators"]
    local = (user / "extensions" / ".local").resolve()
    for mod, path in probe["wheels"].items():
        assert not path.startswith("ERROR"), (mod, path)
        assert Path(path).resolve().is_relative_to(local), (mod, path)
    assert probe["locate"] == 1
    assert probe["build"] == ["FINISHED"] and probe["built_tets"] > 100
    assert probe["after_disable"] is False
