#!/usr/bin/env bash
# Run the test suite (or part of it) on another bpy wheel than the development one.
#
#   bash scripts/bpy_suite.sh VERSION [--root NAME] [-- PYTEST_ARGS...]
#
# Without --root: a Python 3.11 venv on the host, ~/.cache/tetraquads/venvs/bpy-VERSION
# (bpy 4.2 - 5.0; numpy 1.26.4 as Blender ships it).  With --root trixie: a Python 3.13
# venv inside that Debian root (scripts/debian_root.sh; bpy 5.1 - 5.3, numpy as bpy asks),
# its wheels downloaded on the host into ~/.cache/tetraquads/wheels/cp313 and installed
# offline.  Both venvs are reused while their pins stay the same.  The runtime pins come
# from requirements.txt, the test tools' from requirements-dev.txt.
#
# The checkout is linked into the venv as the package ``tetraquads`` (as scripts/setup.sh
# does for .venv).  pytest runs with CI=1 (a GPU that cannot start fails the run) and writes
# out/ci-artifacts/bpy-VERSION.xml (JUnit).  Default PYTEST_ARGS: tests (the whole suite).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
REPO=$PWD
CACHE=${TETRAQUADS_CACHE:-$HOME/.cache/tetraquads}

version=${1:?usage: bpy_suite.sh VERSION [--root NAME] [-- PYTEST_ARGS...]}; shift
root=""
while [ $# -gt 0 ]; do
  case "$1" in
    --root) root=$2; shift 2 ;;
    --) shift; break ;;
    *) echo "bpy_suite: unexpected argument '$1'" >&2; exit 2 ;;
  esac
done
pytest_args=("$@")
[ ${#pytest_args[@]} -gt 0 ] || pytest_args=(tests)

log() { echo "[bpy_suite $version] $*" >&2; }
pins() { grep -hv '^\s*#' requirements.txt | sed 's/#.*//' | grep -v '^\s*-r' | tr -s ' \n' ' '; }
# the test tools of requirements-dev.txt (pytest, ...), without its bpy pin
dev_pins=$(grep -hv '^\s*#' requirements-dev.txt | sed 's/#.*//' | grep -v '^\s*-r' | grep -v '^bpy==' | tr -s ' \n' ' ')
mkdir -p out/ci-artifacts
junit=out/ci-artifacts/bpy-$version.xml

if [ -z "$root" ]; then
  venv=$CACHE/venvs/bpy-$version
  want="bpy==$version numpy==1.26.4 $(pins) $dev_pins"
  if [ ! -f "$venv/.tetraquads-pins" ] || [ "$(cat "$venv/.tetraquads-pins")" != "$want" ]; then
    log "making $venv"
    rm -rf "$venv"
    python3.11 -m venv "$venv"
    # shellcheck disable=SC2086
    "$venv/bin/python" -m pip install -q --disable-pip-version-check $want
    echo "$want" > "$venv/.tetraquads-pins"
  fi
  # this checkout as the package ``tetraquads``, as scripts/setup.sh links it into .venv
  ln -sfn "$REPO" "$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/tetraquads"
  log "pytest ${pytest_args[*]}"
  CI=1 "$venv/bin/python" -m pytest -p no:cacheprovider --junitxml="$junit" "${pytest_args[@]}"
else
  bash scripts/debian_root.sh make "$root"
  wheels=$CACHE/wheels/cp313
  mkdir -p "$wheels"
  want="bpy==$version $(pins) $dev_pins"
  venv=/opt/venvs/bpy-$version
  stamp=$CACHE/roots/$root$venv/.tetraquads-pins
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    log "downloading wheels for Python 3.13 into $wheels"
    # shellcheck disable=SC2086
    .venv/bin/python -m pip download -q --disable-pip-version-check --only-binary=:all: \
      --python-version 3.13 --implementation cp --platform manylinux_2_28_x86_64 \
      --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
      -d "$wheels" $want
    log "making $venv in the $root root"
    bash scripts/debian_root.sh run "$root" -b "$wheels:/mnt/host/wheels" -- sh -c \
      "rm -rf $venv && python3 -m venv $venv && $venv/bin/python -m pip install -q --disable-pip-version-check --no-index --find-links /mnt/host/wheels $want && echo '$want' > $venv/.tetraquads-pins"
  fi
  log "pytest ${pytest_args[*]} (Debian $root root)"
  bash scripts/debian_root.sh run "$root" -b "$REPO:/mnt/host/repo" -e CI=1 -- sh -c \
    "ln -sfn /mnt/host/repo \$($venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()[\"purelib\"])')/tetraquads && cd /mnt/host/repo && $venv/bin/python -m pytest -p no:cacheprovider --junitxml=$junit ${pytest_args[*]}"
fi
