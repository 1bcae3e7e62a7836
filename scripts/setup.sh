#!/usr/bin/env bash
# Idempotent developer setup: Debian libraries for headless EGL/Mesa (where missing) and
# a .venv/ in the repository root with bpy 5.0.1 (Python 3.11, numpy 1.26.4), trimesh,
# scipy and pytest, in which this checkout is importable as the package
# ``tetraquads`` (a link in the venv's site-packages, pointed at the checkout that runs
# this script).  Re-running it reuses what is already there.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

log() { echo "[setup] $*" >&2; }

# --- system libraries (EGL + Mesa llvmpipe for background GPU; libGL.so.1 and the X libs
# bpy links to) ---
deb_packages=(libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libx11-6 libxrender1 libxxf86vm1
              libxfixes3 libxi6 libxkbcommon0 libsm6 libice6 libgomp1)
missing=()
if command -v dpkg-query >/dev/null 2>&1; then
  for p in "${deb_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
fi
if [ ${#missing[@]} -gt 0 ]; then
  log "installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# --- Python 3.11 virtual environment ---
PY=""
for c in python3.11 python3; do
  if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
    PY="$c"; break
  fi
done
if [ -z "$PY" ]; then
  echo "setup: Python 3.11 is required (bpy 5.0.1 is built for it)" >&2
  exit 1
fi
if [ ! -x .venv/bin/python ]; then
  log "creating .venv with $PY"
  "$PY" -m venv .venv
fi
stamp=.venv/.tetraquads-requirements
want=$(cat requirements.txt requirements-dev.txt | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  log "installing Python packages into .venv"
  .venv/bin/python -m pip install -q --disable-pip-version-check -r requirements-dev.txt
  echo "$want" > "$stamp"
else
  log ".venv is up to date"
fi

# --- this checkout as the package ``tetraquads`` (tests, benchmarks, the build child) ---
site=$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
link="$site/tetraquads"
here=$(pwd -P)
if [ -e "$link" ] && [ ! -L "$link" ]; then
  echo "setup: $link exists and is not a link; remove it so this checkout can be linked there" >&2
  exit 1
fi
if [ "$(readlink "$link" 2>/dev/null || true)" != "$here" ]; then
  log "linking $link -> $here"
  ln -sfn "$here" "$link"
fi
