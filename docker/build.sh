#!/usr/bin/env bash
# Build den3d's images, from Debian packages when no base image is available.
#
#   docker/build.sh                 # both: den3d:latest and den3d-postgres:15
#   docker/build.sh den3d           # den3d:latest only (docker/Dockerfile)
#   docker/build.sh postgres        # den3d-postgres:15 only (docker/postgres/Dockerfile)
#
# 1. A Docker engine: the running one, else `dockerd --bridge=none` started here (containers use
#    the host network: `docker run --network host`; no bridge, no private-range addresses).
# 2. The base: DEN3D_BASE_IMAGE if the engine has it (pulled if a registry answers), else
#    den3d-base:bookworm, made here with `debootstrap --variant=minbase bookworm` (python3 and
#    python3-venv included) and `docker import`.
# 3. The fleet's PostgreSQL (docker/compose.yaml): Debian's postgresql package installed with
#    apt-get on the same base, `docker build --network host` of docker/postgres/.
# 4. den3d's build context, assembled under docker/.context: the runtime's sources only (no tests,
#    no tooling), the CPU torch wheel from pip's find-links (never a CUDA build from an index)
#    and the CA bundle the host's pip trusts, so pip inside the build reaches the same index.
# 5. `docker build --network host` of docker/Dockerfile. Layers are cached: after a code change
#    only the last layers are rebuilt.
#
# Settings (environment): DEN3D_IMAGE (den3d:latest), DEN3D_POSTGRES_IMAGE (den3d-postgres:15),
# DEN3D_BASE_IMAGE (python:3.11-slim), DEBIAN_MIRROR and DEBIAN_SECURITY_MIRROR (the first
# deb.debian.org-style .../debian and .../debian-security URIs of the host's apt sources).
set -euo pipefail
cd "$(dirname "$0")/.."

TARGET=${1:-all}
case "$TARGET" in
  all|den3d|postgres) ;;
  *) echo "usage: docker/build.sh [all|den3d|postgres]" >&2; exit 2 ;;
esac
IMAGE=${DEN3D_IMAGE:-den3d:latest}
PG_IMAGE=${DEN3D_POSTGRES_IMAGE:-den3d-postgres:15}
BASE=${DEN3D_BASE_IMAGE:-python:3.11-slim}
DEBOOTSTRAP_BASE=den3d-base:bookworm
TORCH_VERSION=$(sed -n 's/.*install --quiet torch==\([0-9.]*\).*/\1/p' Makefile | head -n1)
[ -n "$TORCH_VERSION" ] || { echo "docker/build.sh: no torch pin found in the Makefile" >&2; exit 1; }
CTX=docker/.context
say() { echo "docker/build.sh: $*" >&2; }

# ---- 1. the engine
if ! docker info >/dev/null 2>&1; then
  command -v dockerd >/dev/null || { say "no Docker engine (Debian: apt-get install docker.io)"; exit 1; }
  say "starting dockerd --bridge=none (log: /var/log/den3d-dockerd.log)"
  nohup dockerd --bridge=none --iptables=false --ip6tables=false >/var/log/den3d-dockerd.log 2>&1 &
  for _ in $(seq 1 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
  docker info >/dev/null 2>&1 || { say "dockerd did not start"; tail -n 20 /var/log/den3d-dockerd.log; exit 1; }
fi

# ---- 2. the base image
if ! docker image inspect "$BASE" >/dev/null 2>&1 && ! timeout 60 docker pull -q "$BASE" >/dev/null 2>&1; then
  if ! docker image inspect "$DEBOOTSTRAP_BASE" >/dev/null 2>&1; then
    command -v debootstrap >/dev/null || { say "no base image and no debootstrap (apt-get install debootstrap)"; exit 1; }
    MIRROR=${DEBIAN_MIRROR:-$(grep -rhoE '^(URIs:|deb) +https?://[^ ]+/debian/?( |$)' /etc/apt/sources.list /etc/apt/sources.list.d/ 2>/dev/null \
      | grep -oE 'https?://[^ ]+' | head -n1 || true)}
    MIRROR=${MIRROR:-http://deb.debian.org/debian}
    ROOTFS=$(mktemp -d /var/tmp/den3d-rootfs.XXXXXX)
    trap 'rm -rf "$ROOTFS"' EXIT
    say "no $BASE: building $DEBOOTSTRAP_BASE with debootstrap from $MIRROR"
    debootstrap --variant=minbase --include=python3,python3-venv bookworm "$ROOTFS" "$MIRROR" >/dev/null
    chroot "$ROOTFS" apt-get clean
    rm -rf "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/var/cache/apt/*.bin "$ROOTFS"/var/log/*.log
    tar -C "$ROOTFS" -c . | docker import -c 'CMD ["/bin/bash"]' - "$DEBOOTSTRAP_BASE" >/dev/null
    rm -rf "$ROOTFS"; trap - EXIT
  fi
  BASE=$DEBOOTSTRAP_BASE
fi
say "base image: $BASE"

size() { docker image inspect -f '{{.Size}}' "$1" | awk '{printf "%.0f MB", $1/1e6}'; }

# ---- 3. the fleet's PostgreSQL (first: it is small, and den3d's build below is long)
if [ "$TARGET" != den3d ]; then
  SECURITY_MIRROR=${DEBIAN_SECURITY_MIRROR:-$(grep -rhoE '^(URIs:|deb) +https?://[^ ]+/debian-security/?( |$)' \
    /etc/apt/sources.list /etc/apt/sources.list.d/ 2>/dev/null | grep -oE 'https?://[^ ]+' | head -n1 || true)}
  SECURITY_MIRROR=${SECURITY_MIRROR:-http://deb.debian.org/debian-security}
  say "building $PG_IMAGE"
  start=$(date +%s)
  DOCKER_BUILDKIT=0 docker build --network host -f docker/postgres/Dockerfile \
    --build-arg BASE_IMAGE="$BASE" --build-arg DEBIAN_SECURITY_MIRROR="$SECURITY_MIRROR" \
    -t "$PG_IMAGE" docker/postgres
  say "built $PG_IMAGE in $(( $(date +%s) - start )) s: $(size "$PG_IMAGE")"
fi
[ "$TARGET" != postgres ] || exit 0

# ---- 4. den3d's build context
rm -rf "$CTX"; mkdir -p "$CTX/build/wheels"
tar -c --exclude=__pycache__ --exclude='*.pyc' --exclude='*.egg-info' \
  pyproject.toml README.md models storage service clients/python | tar -x -C "$CTX"
WHEEL=""
for dir in $(pip config list 2>/dev/null | sed -n "s/.*find-links='\(.*\)'/\1/p" | tr ' ' '\n') /opt/wheels; do
  for w in "$dir"/torch-"$TORCH_VERSION"+cpu-*.whl; do
    [ -f "$w" ] && { WHEEL=$w; break 2; }
  done
done
if [ -n "$WHEEL" ]; then
  ln "$WHEEL" "$CTX/build/wheels/" 2>/dev/null || cp "$WHEEL" "$CTX/build/wheels/"
  say "torch wheel: $(basename "$WHEEL")"
else
  say "no torch-$TORCH_VERSION+cpu wheel in pip's find-links or /opt/wheels: put one there"; exit 1
fi
CERT=$(pip config list 2>/dev/null | sed -n "s/^global\.cert='\(.*\)'/\1/p" | head -n1)
cp "${CERT:-/etc/ssl/certs/ca-certificates.crt}" "$CTX/build/ca.crt"

# ---- 5. den3d's image
say "building $IMAGE"
start=$(date +%s)
DOCKER_BUILDKIT=0 docker build --network host -f docker/Dockerfile \
  --build-arg BASE_IMAGE="$BASE" --build-arg TORCH_VERSION="$TORCH_VERSION" -t "$IMAGE" "$CTX"
say "built $IMAGE in $(( $(date +%s) - start )) s: $(size "$IMAGE")"
