"""Install the built zip as a user would and check the installed copy works.

Builds the per-platform zips with Blender's own tool (``scripts/build_extension.py``:
validate, build --split-platforms, validate and check each zip), checks every zip's
wheels against Blender's own install filter on every platform and Python, then, in a
fresh interpreter that sees bpy and numpy but not
the development site-packages, installs it with
``bpy.ops.extensions.package_install_files`` into a temporary user resource folder,
and checks the installed module registered its operators and imports its bundled wheels.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: What the bpy wheel itself needs to import (not the extension's dependencies).
BPY_RUNTIME = ("bpy", "numpy", "numpy.libs", "requests", "urllib3", "idna", "certifi",
               "charset_normalizer", "zstandard")


def _load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


build_extension = _load_script("build_extension")
support_matrix = _load_script("support_matrix")

#: sysconfig.get_platform() of a Blender on each platform (what Blender's wheel filter reads).
SYSCONFIG_PLATFORM = {
    "linux-x64": "linux-x86_64",
    "windows-x64": "win-amd64",
    "macos-arm64": "macosx-15.0-arm64",
    "macos-x64": "macosx-15.0-x86_64",
}


@pytest.fixture(scope="module")
def extension_zips(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("dist")
    result = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "build_extension.py"), "--output-dir", str(out)],
        capture_output=True, text=True, timeout=900,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    zips = {}
    for line in result.stdout.split():
        path = Path(line)
        built = tomllib.loads(zipfile.ZipFile(path).read("blender_manifest.toml").decode())
        (platform,) = built["build"]["generated"]["platforms"]
        zips[platform] = path
    assert set(zips) == set(support_matrix.PLATFORMS)
    return zips


@pytest.fixture(scope="module")
def extension_zip(extension_zips) -> Path:
    """The zip of the platform the tests run on."""
    return extension_zips["linux-x64"]


def test_zips_exclude_development_files(extension_zips):
    for platform, path in extension_zips.items():
        names = zipfile.ZipFile(path).namelist()
        assert "blender_manifest.toml" in names and "__init__.py" in names
        for bad in ("tests/", "bench/", ".venv/", ".ci/", "scripts/", ".git/"):
            assert not any(n.startswith(bad) for n in names), (platform, bad)
        assert not any("numpy" in n for n in names), platform
        assert path.stat().st_size > 1_000_000


def _wheels_blender_installs(wheels: list[str], platform: str, python: tuple[int, int]) -> list[str]:
    """The wheels Blender's own install filter picks on ``platform`` under ``python``."""
    import sysconfig

    import bl_pkg.bl_extension_ops as ops  # Blender's extensions add-on (ships with bpy)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sysconfig, "get_platform", lambda: SYSCONFIG_PLATFORM[platform])
        mp.setattr(sys, "version_info", (*python, 0, "final", 0))
        return [Path(w).name for w in ops._extensions_wheel_filter_for_this_system(wheels)]


def test_each_zip_installs_one_wheel_of_each_dependency_on_every_python(extension_zips):
    for platform, path in extension_zips.items():
        zf = zipfile.ZipFile(path)
        generated = tomllib.loads(zf.read("blender_manifest.toml").decode())["build"]["generated"]
        assert generated["platforms"] == [platform]
        names = set(zf.namelist())
        assert all(w.removeprefix("./") in names for w in generated["wheels"])
        for python in support_matrix.PYTHONS:
            major, minor = map(int, python.split("."))
            picked = _wheels_blender_installs(generated["wheels"], platform, (major, minor))
            by_name = {w.split("-")[0]: w for w in picked}
            assert sorted(by_name) == ["scipy", "trimesh"] and len(picked) == 2, (platform, python, picked)
            assert f"-cp{major}{minor}-cp{major}{minor}-" in by_name["scipy"], (platform, python, picked)


def _zip_with_wheels(path: Path, wheels: list[str], platform: str = "linux-x64") -> Path:
    manifest = (ROOT / "blender_manifest.toml").read_text()
    generated = f"\n[build.generated]\nplatforms = [{platform!r}]\nwheels = {wheels!r}\n".replace("'", '"')
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("blender_manifest.toml", manifest + generated)
        for w in wheels:
            zf.writestr(w.removeprefix("./"), b"")
    return path


def test_zip_check_catches_what_blender_would_refuse(tmp_path):
    """cp311 wheels beside trimesh's py3-none-any: Blender derives only Python 3.11 (a
    version-free wheel reports "3", dropped beside "3.11"), so 5.1+ would refuse the zip."""
    ext = build_extension.load_blender_ext()
    manifest = build_extension.read_manifest()
    linux = [w for w in manifest["wheels"] if ext.blender_platform_compatible_with_wheel_platform_from_filepath("linux-x64", w)]
    good = _zip_with_wheels(tmp_path / "good.zip", linux)
    assert build_extension.check_zip(ext, good, "linux-x64", manifest) == []
    quirk = [w for w in linux if "cp313" not in w and "cp314" not in w]
    problems = build_extension.check_zip(ext, _zip_with_wheels(tmp_path / "abi3.zip", quirk), "linux-x64", manifest)
    refused = [p for p in problems if "refuses" in p]
    assert any("5.1.0 (Python 3.13" in p for p in refused) and any("5.2.2 (Python 3.14" in p for p in refused)
    assert not any("4.2.0" in p for p in refused)
    # a wrong platform list and a missing wheel are caught too
    wrong = build_extension.check_zip(ext, _zip_with_wheels(tmp_path / "w.zip", linux, "windows-x64"), "linux-x64", manifest)
    assert any("platforms" in p for p in wrong)


def test_manifest_admits_every_supported_series():
    manifest = build_extension.read_manifest()
    ext = build_extension.load_blender_ext()
    for blender in support_matrix.BLENDERS + support_matrix.DISTRIBUTION_BLENDERS:
        for release in blender.releases:
            refusals = []
            skipped = ext.repository_filter_skip(
                item={"blender_version_min": manifest["blender_version_min"], "blender_version_max": manifest["blender_version_max"]},
                filter_blender_version=release, filter_python_version=(3, 11, 0), filter_platform="linux-x64",
                skip_message_fn=refusals.append, error_fn=lambda exc: refusals.append(str(exc)),
            )
            assert not skipped, (release, refusals)
    assert ext.repository_filter_skip(
        item={"blender_version_min": manifest["blender_version_min"], "blender_version_max": manifest["blender_version_max"]},
        filter_blender_version=(5, 4, 0), filter_python_version=(3, 13, 0), filter_platform="linux-x64",
        skip_message_fn=lambda m: None, error_fn=lambda exc: None,
    ), "5.4 is beyond the tested range"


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
