#!/usr/bin/env bash
# Debian roots for running the extension in other Blenders and Pythons than the host's.
#
#   bash scripts/debian_root.sh make NAME
#   bash scripts/debian_root.sh run NAME [-b HOST_DIR:ROOT_DIR]... [-e VAR=VALUE]... -- COMMAND...
#
# NAME is one of
#   trixie  Debian 13: Python 3.13 (for the bpy 5.1 - 5.3 wheels) and Debian's Blender 4.3.2;
#   sid     Debian unstable: Debian's Blender 5.2.2 on Python 3.14.
# Both have Xvfb, xdotool and imagemagick for tests in a real Blender window.
#
# make  creates the root under ~/.cache/tetraquads/roots/NAME with mmdebstrap (installed on
#       the host when missing).  Downloaded .deb files are kept in
#       ~/.cache/tetraquads/apt/NAME and reused; a stamp holds the suite and package list,
#       so running it again does nothing, and a changed list rebuilds the root.
# run   mounts proc, sys, /dev (recursive bind, as a slave so nothing propagates back) and
#       the -b bind mounts, runs COMMAND in the root with chroot and a clean environment
#       (HOME=/root, LANG=C.UTF-8, CI and the -e variables), and on every way out
#       (success, failure, Ctrl-C, TERM) ends the processes still running inside the
#       root and unmounts everything it mounted.  One run per root at a time (flock).
#
# TETRAQUADS_CACHE (default ~/.cache/tetraquads) and TETRAQUADS_DEBIAN_MIRROR (default
# http://deb.debian.org/debian) override the locations.
set -euo pipefail

CACHE=${TETRAQUADS_CACHE:-$HOME/.cache/tetraquads}
MIRROR=${TETRAQUADS_DEBIAN_MIRROR:-http://deb.debian.org/debian}
ROOTS=$CACHE/roots

log() { echo "[debian_root] $*" >&2; }
die() { echo "debian_root: $*" >&2; exit 1; }

# Packages of every root: a real Blender window under Xvfb, Mesa llvmpipe (GL and EGL),
# Python with venv/pip, and numpy for Debian's Blender (only recommended by its package;
# official Blender builds ship it).
COMMON=(blender python3-numpy xvfb xdotool imagemagick x11-utils libgl1 libegl1 libegl-mesa0
        libgl1-mesa-dri libgbm1 procps ca-certificates python3 python3-venv python3-pip)
# Libraries the bpy wheel links to (Blender's own package pulls most of them in).
BPY_LIBS=(libx11-6 libxrender1 libxxf86vm1 libxfixes3 libxi6 libxkbcommon0 libsm6 libice6 libgomp1)

root_suite() {
  case "$1" in
    trixie) echo trixie ;;
    sid) echo sid ;;
    *) die "unknown root '$1' (trixie or sid)" ;;
  esac
}

root_packages() {
  case "$1" in
    # mount: the full-disk tests of the suite mount a tmpfs.
    trixie) echo "${COMMON[*]} ${BPY_LIBS[*]} mount" ;;
    # Blender 5.2's own extensions add-on needs cattrs and requests to register.
    sid) echo "${COMMON[*]} python3-cattr python3-requests" ;;
  esac
}

stamp_of() {
  local name=$1
  printf 'suite=%s\npackages=%s\nmirror=%s\n' "$(root_suite "$name")" "$(root_packages "$name")" "$MIRROR"
}

# Unmount everything mounted at or below $1 (deepest first).
unmount_below() {
  local top=$1 m
  [ -d "$top" ] || return 0
  top=$(realpath "$top")
  while read -r m; do
    umount -l "$m" 2>/dev/null || true
  done < <(awk -v t="$top" '$2 == t || index($2, t "/") == 1 {print $2}' /proc/self/mounts | sort -r)
}

cmd_make() {
  local name=$1 root suite packages stamp apt_cache tmp
  suite=$(root_suite "$name")
  packages=$(root_packages "$name")
  root=$ROOTS/$name
  stamp=$(stamp_of "$name")
  if [ -f "$root/.tetraquads-root" ] && [ "$(cat "$root/.tetraquads-root")" = "$stamp" ]; then
    log "$name: up to date ($root)"
    return 0
  fi
  if ! command -v mmdebstrap >/dev/null 2>&1; then
    log "installing mmdebstrap on the host"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends mmdebstrap >/dev/null \
      || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends mmdebstrap >/dev/null; }
  fi
  apt_cache=$CACHE/apt/$name
  mkdir -p "$apt_cache" "$ROOTS"
  tmp=$ROOTS/.$name.new
  unmount_below "$tmp"
  rm -rf "$tmp"
  log "$name: making a Debian $suite root (cached .debs: $(find "$apt_cache" -name '*.deb' | wc -l))"
  local start=$SECONDS
  # sid's Release file on some mirrors is past its Valid-Until date.
  mmdebstrap --variant=apt --mode=root --skip=essential/unlink \
    --aptopt='Acquire::Check-Valid-Until "false"' \
    --aptopt='Acquire::Languages "none"' \
    --include="${packages// /,}" \
    --setup-hook='mkdir -p "$1"/var/cache/apt/archives/' \
    --setup-hook="sync-in $apt_cache /var/cache/apt/archives/" \
    --customize-hook="sync-out /var/cache/apt/archives $apt_cache" \
    --customize-hook='ln -sf /proc/self/mounts "$1"/etc/mtab' \
    "$suite" "$tmp" "$MIRROR" >&2
  unmount_below "$root"
  rm -rf "$root"
  mv "$tmp" "$root"
  echo "$stamp" > "$root/.tetraquads-root"
  log "$name: ready in $((SECONDS - start)) s ($(du -sh "$root" | cut -f1))"
}

# Processes whose root directory is inside $1 (started by a run of this script).
processes_in() {
  local top=$1 p link
  for p in /proc/[0-9]*; do
    link=$(readlink "$p/root" 2>/dev/null) || continue
    if [ "$link" = "$top" ]; then echo "${p#/proc/}"; fi
  done
}

RUN_ROOT=""
run_cleanup() {
  local status=$? pids
  trap - EXIT INT TERM HUP
  if [ -n "$RUN_ROOT" ]; then
    pids=$(processes_in "$RUN_ROOT" | tr '\n' ' ')
    if [ -n "${pids// /}" ]; then
      log "ending processes left in the root: $pids"
      # shellcheck disable=SC2086
      kill -TERM $pids 2>/dev/null || true
      sleep 2
      pids=$(processes_in "$RUN_ROOT" | tr '\n' ' ')
      # shellcheck disable=SC2086
      [ -n "${pids// /}" ] && kill -KILL $pids 2>/dev/null || true
    fi
    unmount_below "$RUN_ROOT/proc"
    unmount_below "$RUN_ROOT/sys"
    unmount_below "$RUN_ROOT/dev"
    unmount_below "$RUN_ROOT/mnt/host"
  fi
  exit "$status"
}

cmd_run() {
  local name=$1; shift
  local root binds=() envs=()
  root=$(realpath "$ROOTS/$name")
  [ -f "$root/.tetraquads-root" ] || die "root '$name' is not made (bash scripts/debian_root.sh make $name)"
  while [ $# -gt 0 ]; do
    case "$1" in
      -b) binds+=("$2"); shift 2 ;;
      -e) envs+=("$2"); shift 2 ;;
      --) shift; break ;;
      *) die "unexpected argument '$1' (missing --?)" ;;
    esac
  done
  [ $# -gt 0 ] || die "no command given"
  exec 9>"$ROOTS/.$name.lock"
  flock 9
  RUN_ROOT=$root
  trap run_cleanup EXIT
  trap 'exit 130' INT
  trap 'exit 143' TERM
  trap 'exit 129' HUP
  mount -t proc proc "$root/proc"
  mount -t sysfs sys "$root/sys"
  mount --rbind /dev "$root/dev"
  mount --make-rslave "$root/dev"
  local b host inside
  for b in "${binds[@]}"; do
    host=${b%%:*}; inside=${b#*:}
    case "$inside" in /mnt/host/*) ;; *) die "bind targets live under /mnt/host/ (got $inside)" ;; esac
    mkdir -p "$root$inside"
    mount --bind "$host" "$root$inside"
  done
  chroot "$root" /usr/bin/env -i HOME=/root LANG=C.UTF-8 PATH=/usr/local/bin:/usr/bin:/bin:/usr/sbin:/sbin \
    CI="${CI:-}" "${envs[@]}" "$@"
}

case "${1:-}" in
  make) [ $# -eq 2 ] || die "usage: debian_root.sh make NAME"; cmd_make "$2" ;;
  run) [ $# -ge 3 ] || die "usage: debian_root.sh run NAME [-b HOST:ROOT]... [-e VAR=VALUE]... -- COMMAND..."; shift; cmd_run "$@" ;;
  *) die "usage: debian_root.sh make NAME | run NAME [-b HOST:ROOT]... [-e VAR=VALUE]... -- COMMAND..." ;;
esac
