#!/usr/bin/env bash
# Build the flexhil images without network access in the build:
#   deploy/build-image.sh [--no-onboard] [--base IMAGE] [--rebuild-base]
#
#  1. wheelhouse, on this host: pip downloads the wheels pinned, with hashes, in
#     deploy/requirements-ground.lock and deploy/requirements-onboard.lock (CPython 3.11,
#     manylinux x86_64; kept in build/image/wheelhouse, so a second run downloads nothing), and
#     builds the flexhil wheel from this checkout (build/image/dist);
#  2. base image (flexhil-base:bookworm): python:3.11-slim when a registry serves it, else a
#     Debian bookworm root with Python 3.11 made by mmdebstrap and docker import; kept once made
#     (--rebuild-base makes it again; --base IMAGE uses another one);
#  3. docker build --network none of the ground image, flexhil:latest, and of the slim onboard
#     image, flexhil-onboard:latest (base dependencies only), from deploy/Dockerfile; pip
#     installs from the wheelhouse with --no-index.
#
# Environment: DEPLOY_PYTHON (the host's Python 3.11 with pip; default .venv/bin/python, else
# python3), FLEXHIL_IMAGE_DIR (default build/image), DEBIAN_MIRROR (for mmdebstrap).
# Regenerate the locks after changing pyproject.toml's dependencies:
#   uv pip compile pyproject.toml --extra ground --extra slam --generate-hashes \
#     --python-version 3.11 --python-platform x86_64-manylinux_2_28 -o deploy/requirements-ground.lock
#   uv pip compile pyproject.toml --generate-hashes \
#     --python-version 3.11 --python-platform x86_64-manylinux_2_28 -o deploy/requirements-onboard.lock
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$here/.." && pwd)
onboard=1
base=""
rebuild_base=0
while [[ $# -gt 0 ]]; do
  case $1 in
    --no-onboard) onboard=0 ;;
    --base) base=$2; shift ;;
    --rebuild-base) rebuild_base=1 ;;
    -h|--help) sed -n '2,24p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "build-image: unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done

if [[ -n ${DEPLOY_PYTHON:-} ]]; then
  py=$DEPLOY_PYTHON
elif [[ -x $repo/.venv/bin/python ]]; then
  py=$repo/.venv/bin/python
else
  py=$(command -v python3)
fi
command -v docker >/dev/null || { echo "build-image: no docker client" >&2; exit 1; }
timeout 30 docker info >/dev/null 2>&1 || {
  echo "build-image: no Docker engine answers (start dockerd; .ci/install-system-deps.sh does)" >&2
  exit 1
}

ctx=${FLEXHIL_IMAGE_DIR:-$repo/build/image}
wheels=$ctx/wheelhouse
mkdir -p "$wheels"
t0=$(date +%s)
step() { echo "build-image: [$(( $(date +%s) - t0 )) s] $*"; }

# ------------------------------------------------------------------ 1. wheelhouse
step "wheelhouse in $wheels"
# The platforms of bookworm (glibc 2.36) and older, each named: pip does not widen one tag.
platforms=(--platform manylinux2014_x86_64 --platform manylinux2010_x86_64
           --platform manylinux1_x86_64)
for v in $(seq 5 36); do platforms+=(--platform "manylinux_2_${v}_x86_64"); done
for lock in requirements-ground.lock requirements-onboard.lock; do
  cp "$here/$lock" "$ctx/$lock"
  # Exactly the locked files: binary wheels for the image's interpreter and platform, each
  # checked against the lock's hashes (pip skips files already in the wheelhouse).
  timeout 1200 "$py" -m pip download -q --disable-pip-version-check --no-deps --require-hashes \
    --only-binary=:all: --implementation cp --python-version 3.11 --abi cp311 \
    "${platforms[@]}" -d "$wheels" -r "$ctx/$lock"
done
# The flexhil wheel, from a clean copy of what it packages (no build/ or egg-info here).
src=$(mktemp -d)
trap 'rm -rf "$src"' EXIT
cp "$repo/pyproject.toml" "$repo/README.md" "$src/"
tar -C "$repo" --exclude=__pycache__ --exclude='*.pyc' -cf - common services | tar -C "$src" -xf -
dist=$ctx/dist
rm -rf "$dist"
build_flags=(--no-deps -q -w "$dist")
if "$py" -c "import setuptools, wheel" 2>/dev/null; then
  build_flags+=(--no-index --no-build-isolation)   # offline, with the host's setuptools
fi
# Fixed time stamps in the wheel: unchanged sources give the same file, so docker's layer cache
# holds and a second build with no change takes seconds.
SOURCE_DATE_EPOCH=315532800 timeout 600 "$py" -m pip wheel "${build_flags[@]}" "$src"
ls "$dist"/flexhil-*.whl >/dev/null

# ------------------------------------------------------------------ 2. base image
if [[ -z $base ]]; then
  base=flexhil-base:bookworm
  if [[ $rebuild_base == 1 ]] || ! docker image inspect "$base" >/dev/null 2>&1; then
    if timeout 120 docker pull -q python:3.11-slim >/dev/null 2>&1; then
      step "base: python:3.11-slim from a registry"
      docker tag python:3.11-slim "$base"
    else
      command -v mmdebstrap >/dev/null || {
        echo "build-image: no registry serves python:3.11-slim and mmdebstrap is missing" \
             "(apt-get install mmdebstrap, or .ci/install-system-deps.sh)" >&2
        exit 1
      }
      step "base: no registry; Debian bookworm with python3.11 by mmdebstrap"
      mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
      tarball=$ctx/base-bookworm.tar
      # minbase + Python 3.11 and venv; no docs, manuals or locales (the image's users read
      # none of them); the archive's Valid-Until is not checked (snapshot mirrors).
      timeout 900 mmdebstrap --quiet --variant=minbase --include=python3,python3-venv \
        --aptopt='Acquire::Check-Valid-Until "false"' \
        --dpkgopt='path-exclude=/usr/share/doc/*' --dpkgopt='path-include=/usr/share/doc/*/copyright' \
        --dpkgopt='path-exclude=/usr/share/man/*' --dpkgopt='path-exclude=/usr/share/locale/*' \
        --dpkgopt='path-exclude=/usr/share/info/*' \
        bookworm "$tarball" \
        "deb $mirror bookworm main" "deb $mirror bookworm-updates main" \
        "deb ${mirror%/debian}/debian-security bookworm-security main"
      timeout 300 docker import \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' \
        "$tarball" "$base" >/dev/null
      rm -f "$tarball"
    fi
  else
    step "base: $base (kept from an earlier build; --rebuild-base to make it again)"
  fi
fi
docker run --rm --network none "$base" python3 -c \
  'import sys, venv; assert sys.version_info[:2] == (3, 11), sys.version' || {
  echo "build-image: $base has no Python 3.11 with venv (the wheels are cp311)" >&2
  exit 1
}

# ------------------------------------------------------------------ 3. images
# The classic builder: the same on Debian's docker.io and newer engines, with no buildx plugin;
# its layer cache makes a rebuild with unchanged inputs take seconds.
export DOCKER_BUILDKIT=0
build() {  # target tag
  local log=$ctx/build-$1.log
  step "$2 (target $1; log $log)"
  if ! timeout 1800 docker build --network none --build-arg "BASE=$base" --target "$1" \
      -f "$here/Dockerfile" -t "$2" "$ctx" >"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "build-image: docker build of $2 failed (full log: $log)" >&2
    exit 1
  fi
}
old_ids=$(docker image inspect -f '{{.Id}}' flexhil:latest flexhil-onboard:latest 2>/dev/null || true)
build ground flexhil:latest
if [[ $onboard == 1 ]]; then
  build onboard flexhil-onboard:latest
fi
# The images these replace (their 1 GB venv layer each) go; the stages' layer cache stays.
new_ids=$(docker image inspect -f '{{.Id}}' flexhil:latest flexhil-onboard:latest 2>/dev/null || true)
for id in $old_ids; do
  grep -qx "$id" <<<"$new_ids" || docker rmi "$id" >/dev/null 2>&1 || true
done
for img in flexhil:latest $([[ $onboard == 1 ]] && echo flexhil-onboard:latest); do
  size=$(docker image inspect -f '{{.Size}}' "$img")
  step "$img: $(( size / 1000000 )) MB"
done
