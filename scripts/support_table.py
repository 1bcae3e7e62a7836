"""Write the support table from what a CI run measured.

    .venv/bin/python scripts/support_table.py [--artifacts out/ci-artifacts] [--readme README.md]

Reads the JUnit files ``bpy-VERSION.xml`` of the suites run on bpy wheels and the
real-window runs ``window-NAME/{window-run,coverage}.json`` under the artifacts folder,
and writes ``support-matrix.md`` there: one row per Blender series of
scripts/support_matrix.py, one column per platform, each cell saying what it was tested
with (cells no run reached say what the packaging tests checked for them: Blender's own
compatibility and wheel filters, tests/blender/test_install.py), and a table of the
window runs' build times and redraw intervals.  With ``--readme`` the tables between the
``<!-- support-matrix -->`` and ``<!-- window-timings -->`` markers of that file are
replaced.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from support_matrix import BLENDERS, DISTRIBUTION_BLENDERS, PLATFORMS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- support-matrix -->", "<!-- /support-matrix -->"
TIMES_BEGIN, TIMES_END = "<!-- window-timings -->", "<!-- /window-timings -->"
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
    return text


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
    gui = [b["seconds"] for b in driver.get("builds", []) if not b["forced_redraws"]]
    batch = [b["seconds"] for b in driver.get("batch_builds", []) if b.get("exit") == 0]
    times = ""
    if gui and batch:
        times = f"; panel Build {sorted(gui)[len(gui) // 2]:.1f} s vs batch {sorted(batch)[len(batch) // 2]:.1f} s (medians)"
    failed = [k for k, v in report.get("checks", {}).items() if not v["ok"]]
    mark = "✅" if ok else "❌"
    text = f"{mark} real window (Python {driver.get('python', '?')}): coverage vs CPU {agreement}{times}"
    if failed:
        text += f" — failed: {', '.join(failed)}"
    return text


PACKAGE_ONLY = "📦 zip checked"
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


def _spread(values: list[float], unit: str = "s", scale: float = 1.0) -> str:
    if not values:
        return "—"
    v = sorted(x * scale for x in values)
    return f"{statistics.median(v):.{1 if unit == 's' else 0}f} ({v[0]:.{1 if unit == 's' else 0}f}–{v[-1]:.{1 if unit == 's' else 0}f}) {unit}"


def timings(artifacts: Path) -> str:
    """Panel build vs ``batch.py build`` and the viewport's redraw intervals, per window run."""
    rows = ["| Blender (window) | panel Build, viewport idle | panel Build, viewport redrawn at 30 Hz | `blender -b -P batch.py -- build` | idle ÷ batch (medians) | redraw interval, no build | redraw interval during the build |",
            "|" + " --- |" * 7]
    for name in WINDOW_ROOTS:
        run = artifacts / f"window-{name}" / "window-run.json"
        if not run.is_file():
            continue
        d = json.loads(run.read_text()).get("driver", {})
        idle = [b["seconds"] for b in d.get("builds", []) if not b["forced_redraws"]]
        forced = [b["seconds"] for b in d.get("builds", []) if b["forced_redraws"]]
        batch = [b["seconds"] for b in d.get("batch_builds", []) if b.get("exit") == 0]
        during = [i for b in d.get("builds", []) if b["forced_redraws"] for i in b["redraw_intervals"]]
        ratio = f"{statistics.median(idle) / statistics.median(batch):.2f}×" if idle and batch else "—"
        rows.append(f"| {d.get('blender', name)} | {_spread(idle)} | {_spread(forced)} | {_spread(batch)} | {ratio} | "
                    f"{_spread(d.get('idle_redraw_intervals', []), 'ms', 1000.0)} | {_spread(during, 'ms', 1000.0)} |")
    return "\n".join(rows) + "\n"


def replace_section(text: str, begin: str, end: str, body: str) -> str:
    if begin not in text or end not in text:
        raise SystemExit(f"support_table: no {begin} ... {end} section")
    head, rest = text.split(begin, 1)
    _old, tail = rest.split(end, 1)
    return head + begin + "\n" + body + end + tail


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--artifacts", type=Path, default=ROOT / "out" / "ci-artifacts")
    ap.add_argument("--readme", type=Path)
    args = ap.parse_args(argv)
    text, times = table(args.artifacts), timings(args.artifacts)
    args.artifacts.mkdir(parents=True, exist_ok=True)
    (args.artifacts / "support-matrix.md").write_text(text + "\n" + times)
    if args.readme:
        readme = args.readme.read_text(encoding="utf-8")
        readme = replace_section(readme, BEGIN, END, text)
        readme = replace_section(readme, TIMES_BEGIN, TIMES_END, times)
        args.readme.write_text(readme, encoding="utf-8")
    print(text + "\n" + times)
    return 0


if __name__ == "__main__":
    sys.exit(main())
