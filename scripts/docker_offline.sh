#!/usr/bin/env bash
# The inputs of an air-gapped image build, made once and cached under .cache/docker/:
#   - a Debian bookworm base image (debootstrap + docker import) for hosts that cannot pull python:3.11-slim;
#   - a wheelhouse of every Python dependency (the CPU torch included) for builds where pip has no index.
# Prints the base image's name. Fast when both exist. Environment: GSM_BASE_IMAGE, GSM_WHEELHOUSE (a
# folder inside the build context), GSM_WHEELHOUSE_STORE (optional: a folder outside the tree where the
# wheelhouse is built once for several checkouts and hard-linked into GSM_WHEELHOUSE; the same bytes
# keep docker's cached dependency layer valid from every checkout), PYTHON.
set -euo pipefail
cd "$(dirname "$0")/.."
BASE_IMAGE=${GSM_BASE_IMAGE:-gsm-base:bookworm}
WHEELHOUSE=${GSM_WHEELHOUSE:-.cache/docker/wheelhouse}
STORE=${GSM_WHEELHOUSE_STORE:-}
PY=${PYTHON:-.venv/bin/python}
TORCH_PIN=$(grep -o 'torch==[0-9.]*' scripts/bootstrap.sh | head -1)
log() { echo "[docker-offline] $*" >&2; }

if ! docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
  command -v debootstrap >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap; }
  mkdir -p .cache/docker
  rootfs=$(mktemp -d .cache/docker/rootfs.XXXXXX)
  trap 'umount "$rootfs/proc" "$rootfs/sys" 2>/dev/null || true; rm -rf --one-file-system "$rootfs"' EXIT
  log "making $BASE_IMAGE with debootstrap (minbase bookworm)"
  debootstrap --variant=minbase bookworm "$rootfs" http://deb.debian.org/debian >&2
  # What debian:bookworm has besides main: the point-release updates and the security archive.
  printf '%s\n' "deb http://deb.debian.org/debian bookworm-updates main" \
    "deb http://deb.debian.org/debian-security bookworm-security main" >> "$rootfs/etc/apt/sources.list"
  chroot "$rootfs" sh -c 'apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get -y -qq upgrade && apt-get clean' >&2
  rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/log/*.log
  tar -C "$rootfs" -c . | docker import -c 'CMD ["/bin/bash"]' - "$BASE_IMAGE" >&2
fi

# The wheelhouse is keyed by the dependency list: a change of pyproject.toml rebuilds it.
key=$(cat pyproject.toml scripts/bootstrap.sh | sha256sum | cut -c1-16)
build_wheelhouse() {  # $1: the folder
  log "building the wheelhouse $1 ($TORCH_PIN, the project's dependencies and build backend)"
  rm -rf "$1" && mkdir -p "$1"
  # pip wheel takes released wheels as they are and builds the sdists (scikit-fmm) here, where a
  # compiler is; the project's own wheel is left out (the image builds it from its source).
  "$PY" -m pip wheel -q --wheel-dir "$1" "$TORCH_PIN" '.[hf]' 'setuptools>=68' wheel >&2
  rm -f "$1"/gauscoremap-*.whl
  echo "$key" > "$1/.key"
}
if [ "$(cat "$WHEELHOUSE/.key" 2>/dev/null)" != "$key" ]; then
  if [ -n "$STORE" ]; then
    [ "$(cat "$STORE/.key" 2>/dev/null)" = "$key" ] || build_wheelhouse "$STORE"
    log "linking the wheelhouse $STORE into $WHEELHOUSE"
    rm -rf "$WHEELHOUSE" && mkdir -p "$(dirname "$WHEELHOUSE")"
    cp -al "$STORE" "$WHEELHOUSE" 2>/dev/null || cp -a "$STORE" "$WHEELHOUSE"
  else
    build_wheelhouse "$WHEELHOUSE"
  fi
fi
echo "$BASE_IMAGE"
