#!/usr/bin/env bash
# End-to-end test in a real Blender window under Xvfb, in a Debian root.
#
#   bash scripts/window_test.sh NAME [--builds N] [--panel-image PNG]
#
# NAME: trixie (Debian's Blender 4.3.2, Python 3.13) or sid (Debian's Blender 5.2.2,
# Python 3.14).  Builds the per-platform zips (scripts/build_extension.py, into
# out/dist), the demo TetraQuad (batch.py demo), makes the root (scripts/debian_root.sh),
# runs tests/gui/window_run.py inside it (install the linux-x64 zip with Blender's
# extension command, the command line inside that Blender, the window driver), then
# judges the screenshots against the CPU reference on the host (tests/gui/evaluate.py).
# Everything lands in out/ci-artifacts/window-NAME/.  Exits non-zero when any check fails.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
name=${1:?usage: window_test.sh NAME [--builds N] [--panel-image PNG]}; shift
builds=3
panel=()
while [ $# -gt 0 ]; do
  case "$1" in
    --builds) builds=$2; shift 2 ;;
    --panel-image) panel=(--panel-image "$2"); shift 2 ;;
    *) echo "window_test: unexpected argument '$1'" >&2; exit 2 ;;
  esac
done
log() { echo "[window_test $name] $*" >&2; }

out=out/ci-artifacts/window-$name
rm -rf "$out"
mkdir -p "$out" out/dist
zip=$(.venv/bin/python scripts/build_extension.py --output-dir out/dist | grep linux_x64)
zip=${zip#"$PWD"/}
if [ ! -f out/demo/demo.npz ]; then
  .venv/bin/python batch.py demo out/demo >/dev/null
fi
bash scripts/debian_root.sh make "$name"
log "running the window test (zip $(basename "$zip"))"
status=0
bash scripts/debian_root.sh run "$name" -b "$PWD:/mnt/host/repo" -- \
  python3 /mnt/host/repo/tests/gui/window_run.py --zip "/mnt/host/repo/$zip" \
    --npz /mnt/host/repo/out/demo/demo.npz --repo /mnt/host/repo --out "/mnt/host/repo/$out" \
    --builds "$builds" || status=$?
if [ -f "$out/driver.json" ]; then
  .venv/bin/python tests/gui/evaluate.py "$out" "${panel[@]}" || status=$?
else
  log "no driver.json: the window did not get to its screenshots"
  status=1
fi
log "exit $status; artifacts in $out"
exit "$status"
