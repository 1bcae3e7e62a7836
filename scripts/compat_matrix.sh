#!/usr/bin/env bash
# The extension on other Blenders and Pythons than the development venv's (run by .ci/run
# after the README's test command):
#
#   1. bpy 4.2.23 (the oldest supported API) and 4.5.18 wheels, Python 3.11 venvs on the
#      host: the Blender API tests (API_TESTS below);
#   2. bpy 5.1.2 and 5.2.4, Python 3.13 and numpy 2 in a Debian 13 root: the Blender API
#      tests; bpy 5.3.1 (the newest) there: the whole Blender part of the suite and the
#      readers;
#   3. real Blender windows under Xvfb: Debian 13's Blender 4.3.2 and Debian unstable's
#      5.2.2 (tests/gui);
#   4. the support table (out/ci-artifacts/support-matrix.md, and README.md's table) and
#      the sidebar picture (docs/images/sidebar-panel.png) from what ran.
#
# Every stage runs even when an earlier one failed; the exit status is non-zero when any
# failed.  Stage times go to out/ci-artifacts/ci-times.json.  Downloads and roots are
# cached under ~/.cache/tetraquads.
#
#   bash scripts/compat_matrix.sh [STAGE...]     (stages: bpy-4.2 bpy-4.5 bpy-5.1 bpy-5.2 bpy-5.3 window-trixie window-sid table)
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
mkdir -p out/ci-artifacts
times=out/ci-artifacts/ci-times.json
[ -f "$times" ] || echo "{}" > "$times"
failed=()

stage() {
  local name=$1; shift
  local start=$SECONDS status=0
  echo "::: $name" >&2
  "$@" || status=$?
  local seconds=$((SECONDS - start))
  echo "::: $name: exit $status in ${seconds} s" >&2
  .venv/bin/python - "$times" "$name" "$status" "$seconds" <<'PY'
import json, sys
path, name, status, seconds = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
data = json.load(open(path))
data[name] = {"exit": status, "seconds": seconds}
json.dump(data, open(path, "w"), indent=1)
PY
  [ "$status" -eq 0 ] || failed+=("$name")
}

# What the older APIs run: registration, the shaders and offscreen renders against the
# CPU reference, the screenshot and viewport paths, properties and panel, storage,
# import/export, convert, the build operator, the zip installed.  The newest bpy runs the
# whole Blender part and the readers (numpy 2).
API_TESTS=(tests/blender/test_register.py tests/blender/test_exit.py tests/blender/test_render.py tests/blender/test_render_viewport.py
           tests/blender/test_screenshot.py tests/blender/test_install.py tests/blender/test_properties_ui.py
           tests/blender/test_storage.py tests/blender/test_import_export.py tests/blender/test_convert.py
           tests/blender/test_build_operator.py tests/blender/test_workflow.py tests/shaders)
NEWEST_TESTS=(tests/blender tests/shaders tests/core/test_io.py)

all=(bpy-4.2 bpy-4.5 bpy-5.1 bpy-5.2 bpy-5.3 window-trixie window-sid table)
[ $# -gt 0 ] && all=("$@")
for s in "${all[@]}"; do
  case "$s" in
    bpy-4.2) stage "$s" bash scripts/bpy_suite.sh 4.2.23 -- "${API_TESTS[@]}" ;;
    bpy-4.5) stage "$s" bash scripts/bpy_suite.sh 4.5.18 -- "${API_TESTS[@]}" ;;
    bpy-5.1) stage "$s" bash scripts/bpy_suite.sh 5.1.2 --root trixie -- "${API_TESTS[@]}" ;;
    bpy-5.2) stage "$s" bash scripts/bpy_suite.sh 5.2.4 --root trixie -- "${API_TESTS[@]}" ;;
    bpy-5.3) stage "$s" bash scripts/bpy_suite.sh 5.3.1 --root trixie -- "${NEWEST_TESTS[@]}" ;;
    window-trixie) stage "$s" bash scripts/window_test.sh trixie --panel-image docs/images/sidebar-panel.png ;;
    window-sid) stage "$s" bash scripts/window_test.sh sid ;;
    table) stage "$s" .venv/bin/python scripts/support_table.py --readme README.md ;;
    *) echo "compat_matrix: unknown stage '$s'" >&2; failed+=("$s") ;;
  esac
done
# Nothing of the roots' runs may be left behind: no mount below the roots, no process in them.
left=$(awk -v r="${TETRAQUADS_CACHE:-$HOME/.cache/tetraquads}/roots/" 'index($2, r) == 1 {print $2}' /proc/self/mounts)
if [ -n "$left" ]; then
  echo "compat_matrix: mounts left behind: $left" >&2
  failed+=(mounts)
fi
if [ ${#failed[@]} -gt 0 ]; then
  echo "compat_matrix: failed: ${failed[*]}" >&2
  exit 1
fi
