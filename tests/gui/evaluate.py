"""Judge the screenshots of a real-window run against the CPU reference ray caster.

    .venv/bin/python tests/gui/evaluate.py DIR [--min-agreement 0.98] [--panel-image PNG]

DIR holds a window run's ``driver.json`` and ``shot-*.png`` (tests/gui/window_run.py).
For each shot with a TetraQuad file, the 3D view's region is cut out of the window
screenshot, its covered pixels (anything brighter than the black background) are
compared with the pixels the CPU reference (core.raycast, same view and projection
matrices, same region size, the object's matrix) says the surface covers:

    agreement = |drawn ∩ reference| / |drawn ∪ reference|   (intersection over union)

Writes DIR/coverage.json (agreement, pixel counts, mismatch images as PNG) and, with
``--panel-image``, the 3D view area of the ``panel-build`` shot (viewport and sidebar)
to that file.  Exits 1 when a shot's agreement is below ``--min-agreement``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
#: A pixel is covered when its brightest channel exceeds this (background: pure black).
COVERED = 0.02
#: Width of the band along the 3D view region's edge left out of the comparison.
EDGE = 24


def load_package():
    spec = importlib.util.spec_from_file_location("tetraquads_batch", ROOT / "batch.py")
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)
    batch.load_package()
    return batch


def read_png(path: Path) -> np.ndarray:
    """(H, W, 4) float RGBA, row 0 at the top."""
    import bpy

    img = bpy.data.images.load(str(path))
    try:
        w, h = img.size
        px = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(img)
    return px.reshape(h, w, 4)[::-1]


def write_png(path: Path, rgba: np.ndarray) -> None:
    import bpy

    h, w = rgba.shape[:2]
    img = bpy.data.images.new(path.stem, w, h, alpha=True)
    try:
        img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], dtype=np.float32).ravel())
        img.filepath_raw = str(path)
        img.file_format = "PNG"
        img.save()
    finally:
        bpy.data.images.remove(img)


def crop(image: np.ndarray, window: list[int], rect: dict) -> np.ndarray:
    """The part of a window screenshot (row 0 at the top) inside ``rect`` (Blender
    window coordinates: origin at the bottom left)."""
    height = window[1]
    top = height - (rect["y"] + rect["height"])
    return image[top : top + rect["height"], rect["x"] : rect["x"] + rect["width"]]


#: Where the repository is seen inside the Debian roots (scripts/window_test.sh).
ROOT_MOUNT = "/mnt/host/repo"


def host_path(path: str) -> Path:
    """A path the run recorded inside a root, as this host sees it."""
    p = Path(path)
    if not p.exists() and path.startswith(ROOT_MOUNT + "/"):
        p = ROOT / path[len(ROOT_MOUNT) + 1 :]
    return p


def evaluate_shot(folder: Path, name: str, shot: dict) -> dict:
    from tetraquads.core.io import load_npz
    from tetraquads.core.raycast import raycast

    image = read_png(folder / shot["png"])
    win = shot["window"]
    if image.shape[1] != win[0] or image.shape[0] != win[1]:
        raise SystemExit(f"{shot['png']}: {image.shape[1]}x{image.shape[0]}, expected the window's {win[0]}x{win[1]}")
    region = crop(image, win, shot["region"])
    drawn = region[..., :3].max(axis=2) > COVERED
    tq = load_npz(host_path(shot["npz"])).tetraquad
    ref = raycast(tq, np.array(shot["view_matrix"]), np.array(shot["projection_matrix"]),
                  shot["region"]["width"], shot["region"]["height"], model_matrix=np.array(shot["model_matrix"]))
    # The region's edge holds the area border and the hidden regions' toggle arrows,
    # not the scene; the object is framed well inside it.
    inside = np.zeros(drawn.shape, dtype=bool)
    inside[EDGE:-EDGE, EDGE:-EDGE] = True
    if (ref.hit & ~inside).any():
        raise SystemExit(f"{shot['png']}: the reference surface reaches the region's {EDGE}-pixel edge band")
    drawn &= inside
    both = int((drawn & ref.hit).sum())
    union = int((drawn | ref.hit).sum())
    mismatch = np.zeros(drawn.shape + (4,), dtype=np.float32)
    mismatch[..., 3] = 1.0
    mismatch[drawn & ref.hit] = (0.3, 0.3, 0.3, 1.0)
    mismatch[drawn & ~ref.hit] = (1.0, 0.0, 0.0, 1.0)  # drawn where the reference has no surface
    mismatch[~drawn & ref.hit] = (0.0, 0.6, 1.0, 1.0)  # surface the window did not draw
    write_png(folder / f"mismatch-{name}.png", mismatch)
    return {
        "agreement": both / union if union else 0.0,
        "drawn_pixels": int(drawn.sum()),
        "reference_pixels": int(ref.hit.sum()),
        "drawn_not_reference": int((drawn & ~ref.hit).sum()),
        "reference_not_drawn": int((~drawn & ref.hit).sum()),
        "region": [shot["region"]["width"], shot["region"]["height"]],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--min-agreement", type=float, default=0.98)
    ap.add_argument("--panel-image", type=Path)
    args = ap.parse_args(argv)
    load_package()
    driver = json.loads((args.folder / "driver.json").read_text())
    result, ok = {}, True
    for name, shot in driver.get("shots", {}).items():
        if not shot.get("npz"):
            continue
        r = evaluate_shot(args.folder, name, shot)
        r["ok"] = r["agreement"] >= args.min_agreement and r["reference_pixels"] > 1000
        ok &= r["ok"]
        result[name] = r
        print(f"{name}: agreement {r['agreement']:.4f} ({r['drawn_pixels']} drawn, {r['reference_pixels']} in the "
              f"reference, {r['drawn_not_reference']} + {r['reference_not_drawn']} disagree)")
    if not result:
        ok = False
        print("no screenshot with a TetraQuad to compare", file=sys.stderr)
    panel = driver.get("shots", {}).get("panel-build")
    if args.panel_image and panel and panel.get("sidebar"):
        image = read_png(args.folder / panel["png"])
        reg, side = panel["region"], panel["sidebar"]
        x0, y0 = min(reg["x"], side["x"]), min(reg["y"], side["y"])
        x1 = max(reg["x"] + reg["width"], side["x"] + side["width"])
        y1 = max(reg["y"] + reg["height"], side["y"] + side["height"])
        args.panel_image.parent.mkdir(parents=True, exist_ok=True)
        write_png(args.panel_image, crop(image, panel["window"], {"x": x0, "y": y0, "width": x1 - x0, "height": y1 - y0}))
        print(f"wrote {args.panel_image}")
    (args.folder / "coverage.json").write_text(json.dumps({"ok": ok, "min_agreement": args.min_agreement, "shots": result}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    status = main()
    load_package().exit_program(status)
