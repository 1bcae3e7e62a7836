"""Write the support table from what a CI run measured.

    .venv/bin/python scripts/support_table.py [--artifacts out/ci-artifacts] [--readme README.md]

Reads the JUnit files ``bpy-VERSION.xml`` of the suites run on bpy wheels and the
real-window runs ``window-NAME/{window-run,coverage}.json`` under the artifacts folder,
and writes ``support-matrix.md`` there: one row per Blender series of
scripts/support_matrix.py, one column per platform, each cell saying what it was tested
with.  Cells no run reached say what the packaging tests checked for them (Blender's own
compatibility and wheel filters, tests/blender/test_install.py).  With ``--readme`` the
table between the ``<!-- support-matrix -->`` markers of that file is replaced.
"""

from __future__ import annotations

import argparse
import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from support_matrix import BLENDERS, DISTRIBUTION_BLENDERS, PLATFORMS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- support-matrix -->", "<!-- /support-matrix -->"
#: Debian root of each real-window run -> the distribution series it ran.
WINDOW_ROOTS = {"trixie": "4.3 (Debian 13)", "sid": "5.2 (Debian unstable)"}
#: Where each bpy wheel suite ran.
WHERE = {"3.11": "host venv", "3.13": "Debian 13 root"}


def junit_counts(path: Path) -> dict:
    root = ET.parse(path).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    total = {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors", "skipped")}
    total["seconds"] = sum(float(s.get("time", 0.0)) for s in suites)
    total["passed"] = total["tests"] - total["failures"] - total["errors"] - total["skipped"]
    return total


def series_of(version: str) -> str | None:
    major_minor = ".".join(version.split(".")[:2])
    for b in BLENDERS:
        if b.series.split()[0] == major_minor:
            return b.series
    return None


def suite_cell(version: str, c: dict, python: str) -> str:
    bad = c["failures"] + c["errors"]
    mark = "❌" if bad else "✅"
    text = f"{mark} bpy {version} wheel (Python {python}, {WHERE.get(python, 'host')}): {c['passed']} passed"
    if bad:
        text += f", {bad} failed"
    if c["skipped"]:
        text += f", {c['skipped']} skipped"
    return text + " — registration, operators, offscreen GPU renders vs CPU reference, zip install"


def window_cell(folder: Path) -> str | None:
    run = folder / "window-run.json"
    if not run.is_file():
        return None
    report = json.loads(run.read_text())
    coverage = json.loads((folder / "coverage.json").read_text()) if (folder / "coverage.json").is_file() else {}
    ok = report.get("ok") and coverage.get("ok")
    shots = coverage.get("shots", {})
    agreement = ", ".join(f"{k} {v['agreement']:.3f}" for k, v in shots.items()) or "no screenshot judged"
    driver = report.get("driver", {})
    gui = [b["seconds"] for b in driver.get("builds", [])]
    batch = [b["seconds"] for b in driver.get("batch_builds", []) if b.get("exit") == 0]
    times = ""
    if gui and batch:
        times = f"; panel Build {sorted(gui)[len(gui) // 2]:.1f} s vs batch {sorted(batch)[len(batch) // 2]:.1f} s (medians)"
    failed = [k for k, v in report.get("checks", {}).items() if not v["ok"]]
    mark = "✅" if ok else "❌"
    text = (f"{mark} real window (Xvfb, Python {driver.get('python', '?')}): zip installed with "
            f"`extension install-file`, import drawn (coverage vs CPU: {agreement}), panel Build clicked{times}; "
            f"`-b -P batch.py` exit codes")
    if failed:
        text += f" — failed: {', '.join(failed)}"
    return text


PACKAGE_ONLY = "📦 zip checked only: Blender's compatibility and wheel filters admit it (not run here)"
NO_BUILD = "— no Blender build"


def table(artifacts: Path) -> str:
    cells: dict[tuple[str, str], list[str]] = {}
    pythons = {b.series: b.python for b in BLENDERS}
    for xml in sorted(artifacts.glob("bpy-*.xml")):
        version = xml.stem.removeprefix("bpy-")
        series = series_of(version)
        if series:
            cells.setdefault((series, "linux-x64"), []).append(suite_cell(version, junit_counts(xml), pythons[series]))
    for name, series in WINDOW_ROOTS.items():
        text = window_cell(artifacts / f"window-{name}")
        if text:
            cells.setdefault((series, "linux-x64"), []).append(text)
    head = "| Blender | Python | " + " | ".join(PLATFORMS) + " |"
    rows = [head, "|" + " --- |" * (len(PLATFORMS) + 2)]
    for b in BLENDERS + DISTRIBUTION_BLENDERS:
        row = []
        for platform in PLATFORMS:
            if platform not in b.platforms:
                row.append(NO_BUILD)
            else:
                row.append("<br>".join(cells.get((b.series, platform), [PACKAGE_ONLY])))
        rows.append(f"| {b.series} | {b.python} | " + " | ".join(row) + " |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--artifacts", type=Path, default=ROOT / "out" / "ci-artifacts")
    ap.add_argument("--readme", type=Path)
    args = ap.parse_args(argv)
    text = table(args.artifacts)
    args.artifacts.mkdir(parents=True, exist_ok=True)
    (args.artifacts / "support-matrix.md").write_text(text)
    if args.readme:
        readme = args.readme.read_text(encoding="utf-8")
        if BEGIN not in readme or END not in readme:
            print(f"support_table: {args.readme} has no {BEGIN} ... {END} section", file=sys.stderr)
            return 1
        head, rest = readme.split(BEGIN, 1)
        _old, tail = rest.split(END, 1)
        args.readme.write_text(head + BEGIN + "\n" + text + END + tail, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
