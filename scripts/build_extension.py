"""Build and validate the extension's per-platform zips with Blender's own extension tool.

    .venv/bin/python scripts/build_extension.py [--output-dir dist] [--skip-download]

1. Fetches with pip the wheels of the runtime pins in requirements.txt (never numpy:
   Blender ships it) for every platform and Python of scripts/support_matrix.py into
   ``wheels/``, and checks they are exactly the wheels ``blender_manifest.toml`` names.
2. Runs ``blender_ext.py validate`` on the source, ``build --split-platforms`` into the
   output folder (one zip per platform, each with only its platform's wheels) and
   ``validate`` on every zip.  ``blender_ext.py`` ships inside the bpy wheel, so no
   Blender binary is needed.
3. Checks every zip's generated manifest: its one platform, exactly that platform's
   wheels (present in the zip), and that Blender's own compatibility filter
   (``repository_filter_skip`` with the Python versions Blender derives from those
   wheels, abi3 included) admits it on every supported Blender and Python of that
   platform.

Prints the path of each zip on stdout, one per line; exits non-zero with one line on
failure.
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from support_matrix import BLENDERS, DISTRIBUTION_BLENDERS, PLATFORMS, PYTHONS  # noqa: E402


class BuildError(Exception):
    """One line saying why the build failed."""


def blender_ext_tool() -> Path:
    """Path of blender_ext.py inside the installed bpy wheel."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("the bpy module is not installed (run scripts/setup.sh)")
    base = Path(list(spec.submodule_search_locations)[0])
    found = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise BuildError(f"blender_ext.py not found under {base}")
    return found[-1]


def load_blender_ext() -> ModuleType:
    """Blender's extension tool as a module (it imports nothing of Blender's)."""
    spec = importlib.util.spec_from_file_location("blender_ext", blender_ext_tool())
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def read_manifest(path: Path = ROOT / "blender_manifest.toml") -> dict:
    return tomllib.loads(path.read_text(encoding="utf-8"))


def runtime_requirements() -> list[str]:
    lines = (ROOT / "requirements.txt").read_text().splitlines()
    return [ln.split("#")[0].strip() for ln in lines if ln.split("#")[0].strip()]


def fetch_wheels(manifest: dict) -> None:
    """Download every (platform, Python) combination into a scratch folder, then check the
    set of files is the manifest's list and move them into wheels/."""
    want = {Path(w).name for w in manifest.get("wheels", [])}
    dest = ROOT / "wheels"
    if all((dest / name).exists() for name in want):
        return
    dest.mkdir(exist_ok=True)
    requirements = runtime_requirements()
    with tempfile.TemporaryDirectory() as scratch:
        for platform, tags in PLATFORMS.items():
            for python in PYTHONS:
                cmd = [sys.executable, "-m", "pip", "download", "-q", "--disable-pip-version-check",
                       "--no-deps", "--only-binary=:all:", "--python-version", python,
                       "--implementation", "cp", "-d", scratch]
                for tag in tags:
                    cmd += ["--platform", tag]
                result = subprocess.run(cmd + requirements, capture_output=True, text=True)
                if result.returncode != 0:
                    tail = (result.stderr or result.stdout).strip().splitlines()
                    raise BuildError(f"pip download for {platform} / Python {python} failed: {tail[-1] if tail else result.returncode}")
        got = {p.name for p in Path(scratch).glob("*.whl")}
        if any(name.lower().startswith("numpy-") for name in got):
            raise BuildError("a numpy wheel was fetched; numpy must never be bundled")
        if got != want:
            missing, extra = sorted(want - got), sorted(got - want)
            raise BuildError(
                "requirements.txt and blender_manifest.toml disagree: "
                + (f"manifest wheels not fetched: {', '.join(missing)}; " if missing else "")
                + (f"fetched wheels the manifest lacks: {', '.join(extra)}" if extra else "")
            )
        for name in got:
            shutil.move(str(Path(scratch) / name), dest / name)


def run_tool(*args: str) -> str:
    cmd = [sys.executable, str(blender_ext_tool()), *args]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        msg = (result.stderr or result.stdout).strip().splitlines()
        raise BuildError(f"blender_ext.py {args[0]} failed: {msg[-1] if msg else result.returncode}")
    return result.stdout


def blenders_for(platform: str):
    return [b for b in BLENDERS + DISTRIBUTION_BLENDERS if platform in b.platforms]


def check_zip(ext: ModuleType, zip_path: Path, platform: str, manifest: dict) -> list[str]:
    """Problems of one built zip (empty when it is right): its generated manifest names
    ``platform`` alone and exactly that platform's wheels, the zip holds them, no numpy,
    and Blender's filter admits it on every supported Blender × Python of the platform."""
    problems = []
    with zipfile.ZipFile(zip_path) as zf:
        names = set(zf.namelist())
        built = tomllib.loads(zf.read("blender_manifest.toml").decode("utf-8"))
    # What Blender reads at install: [build.generated] replaces platforms and wheels.
    ext.pkg_manifest_dict_apply_build_generated_table(built)
    if built.get("platforms") != [platform]:
        problems.append(f"platforms is {built.get('platforms')}, expected [{platform!r}]")
    expected = sorted(
        w for w in manifest["wheels"] if ext.blender_platform_compatible_with_wheel_platform_from_filepath(platform, w)
    )
    if sorted(built.get("wheels", [])) != expected:
        problems.append(f"wheels {sorted(built.get('wheels', []))} != {expected}")
    for wheel in built.get("wheels", []):
        if wheel.removeprefix("./") not in names:
            problems.append(f"{wheel} is listed but not in the zip")
    if any(Path(n).name.lower().startswith("numpy") for n in names):
        problems.append("the zip holds numpy")
    versions = ext.python_versions_from_wheels(built.get("wheels", []))
    if isinstance(versions, str):
        return problems + [f"Python versions: {versions}"]
    python_versions = [".".join(map(str, v)) for v in sorted(versions)]
    for blender in blenders_for(platform):
        for release in blender.releases:
            python = tuple(int(x) for x in blender.python.split(".")) + (0,)
            refusals = []
            skipped = ext.repository_filter_skip(
                item=dict(
                    blender_version_min=built["blender_version_min"],
                    blender_version_max=built.get("blender_version_max", ""),
                    platforms=built["platforms"],
                    python_versions=python_versions,
                ),
                filter_blender_version=release,
                filter_python_version=python,
                filter_platform=platform,
                skip_message_fn=refusals.append,
                error_fn=lambda exc: refusals.append(str(exc)),
            )
            if skipped:
                problems.append(
                    f"Blender {'.'.join(map(str, release))} (Python {blender.python}, {platform}) refuses it: "
                    + "; ".join(refusals)
                )
    return problems


def build(output_dir: Path, download: bool = True) -> list[Path]:
    manifest = read_manifest()
    if download:
        fetch_wheels(manifest)
    output_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{manifest['id']}-{manifest['version']}"
    for old in output_dir.glob(f"{stem}*.zip"):
        old.unlink()
    run_tool("validate", str(ROOT))
    run_tool("build", "--source-dir", str(ROOT), "--output-dir", str(output_dir), "--split-platforms")
    ext = load_blender_ext()
    zips = []
    for platform in manifest["platforms"]:
        zip_path = output_dir / f"{stem}-{platform.replace('-', '_')}.zip"
        if not zip_path.is_file():
            raise BuildError(f"Blender's tool made no zip for {platform} ({zip_path.name})")
        run_tool("validate", str(zip_path))
        problems = check_zip(ext, zip_path, platform, manifest)
        if problems:
            raise BuildError(f"{zip_path.name}: " + " | ".join(problems))
        zips.append(zip_path)
    return zips


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    ap.add_argument("--skip-download", action="store_true", help="use wheels/ as it is")
    args = ap.parse_args(argv)
    try:
        zips = build(args.output_dir.resolve(), download=not args.skip_download)
    except BuildError as exc:
        print(f"build_extension: {exc}", file=sys.stderr)
        return 1
    for z in zips:
        print(z)
    return 0


if __name__ == "__main__":
    sys.exit(main())
