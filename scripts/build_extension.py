"""Build and validate the extension zip with Blender's own extension tool.

    .venv/bin/python scripts/build_extension.py [--output-dir dist] [--skip-download]

1. Fetches the wheels named in ``blender_manifest.toml`` (pinned in requirements.txt)
   into ``wheels/`` with pip (linux-x64, CPython 3.11; numpy is never bundled).
2. Runs ``blender_ext.py validate`` on the source and ``build`` into the output folder,
   then ``validate`` on the zip.  ``blender_ext.py`` ships inside the bpy wheel, so no
   Blender binary is needed.

Prints the path of the zip on stdout; exits non-zero with one line on failure.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLATFORM_TAGS = ("manylinux2014_x86_64", "manylinux_2_17_x86_64", "manylinux_2_28_x86_64")


def blender_ext_tool() -> Path:
    """Path of blender_ext.py inside the installed bpy wheel."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("build_extension: the bpy module is not installed (run scripts/setup.sh)")
    base = Path(list(spec.submodule_search_locations)[0])
    found = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise SystemExit(f"build_extension: blender_ext.py not found under {base}")
    return found[-1]


def manifest_wheels() -> list[Path]:
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    return [ROOT / w for w in manifest.get("wheels", [])]


def fetch_wheels(wheels: list[Path]) -> None:
    missing = [w for w in wheels if not w.exists()]
    if not missing:
        return
    dest = ROOT / "wheels"
    dest.mkdir(exist_ok=True)
    requirements = [
        line.split("#")[0].strip()
        for line in (ROOT / "requirements.txt").read_text().splitlines()
        if line.split("#")[0].strip()
    ]
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--disable-pip-version-check",
           "--no-deps", "--only-binary=:all:", "--python-version", "3.11",
           "--implementation", "cp", "-d", str(dest)]
    for tag in PLATFORM_TAGS:
        cmd += ["--platform", tag]
    subprocess.run(cmd + requirements, check=True)
    still = [w.name for w in wheels if not w.exists()]
    if still:
        raise SystemExit(
            "build_extension: requirements.txt and blender_manifest.toml disagree; missing wheels: "
            + ", ".join(still)
        )


def run_tool(*args: str) -> None:
    cmd = [sys.executable, str(blender_ext_tool()), *args]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        msg = (result.stderr or result.stdout).strip().splitlines()
        raise SystemExit(f"build_extension: {' '.join(args[:1])} failed: {msg[-1] if msg else result.returncode}")


def build(output_dir: Path, download: bool = True) -> Path:
    wheels = manifest_wheels()
    if download:
        fetch_wheels(wheels)
    output_dir.mkdir(parents=True, exist_ok=True)
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    zip_path = output_dir / f"{manifest['id']}-{manifest['version']}.zip"
    if zip_path.exists():
        zip_path.unlink()
    run_tool("validate", str(ROOT))
    run_tool("build", "--source-dir", str(ROOT), "--output-filepath", str(zip_path))
    run_tool("validate", str(zip_path))
    return zip_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    ap.add_argument("--skip-download", action="store_true", help="use wheels/ as it is")
    args = ap.parse_args(argv)
    print(build(args.output_dir.resolve(), download=not args.skip_download))
    return 0


if __name__ == "__main__":
    sys.exit(main())
