#!/usr/bin/env bash
# `make images`: every image compose.yaml runs, tagged twinloop/{core,agent,router}:<version>.
#   online  (a public base image can be pulled): python:3.11-slim-bookworm + PyPI + torch's CPU build;
#           the router is the public eclipse/zenoh image
#   offline (nothing can be pulled, as on an air-gapped machine): a Debian base from debootstrap, a
#           wheelhouse fetched on the host and served on loopback, and the project's Python router
# TWINLOOP_IMAGES=online|offline forces a path (default auto). Prints each image's build time and size.
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=$(python3 -c 'import tomllib; print(tomllib.load(open("pyproject.toml", "rb"))["project"]["version"])')
PY_BASE=${PY_BASE:-python:3.11-slim-bookworm}
ZENOH_IMAGE=${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
OFFLINE_BASE=twinloop/base:bookworm
WHEEL_PORT=${TWINLOOP_WHEEL_PORT:-38947}   # fixed: it is part of the pip layer's cache key
MODE=${TWINLOOP_IMAGES:-auto}

have() { docker image inspect "$1" >/dev/null 2>&1; }
pullable() { have "$1" || timeout 120 docker pull -q "$1" >/dev/null 2>&1; }

if [ "$MODE" = auto ]; then
    if pullable "$PY_BASE" && pullable "$ZENOH_IMAGE"; then MODE=online; else MODE=offline; fi
fi
echo "images: $MODE path, version $VERSION"

build() {  # build TAG ARGS...
    local tag=$1 start=$SECONDS
    shift
    docker build --quiet "$@" -t "$tag" . >/dev/null
    echo "  $tag: $((SECONDS - start)) s, $(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.2f GB", $1/1e9}')"
}

case "$MODE" in
online)
    build "twinloop/core:$VERSION" -f docker/Dockerfile --target core --build-arg BASE_IMAGE="$PY_BASE"
    build "twinloop/agent:$VERSION" -f docker/Dockerfile --target agent --build-arg BASE_IMAGE="$PY_BASE"
    build "twinloop/router:$VERSION" -f docker/router.Dockerfile --build-arg ZENOH_IMAGE="$ZENOH_IMAGE"
    ;;
offline)
    have "$OFFLINE_BASE" || docker/base-image.sh "$OFFLINE_BASE"
    stamp=$(cat docker/requirements-*.txt | cksum | cut -d' ' -f1)
    if [ "$(cat build/wheelhouse/.fetched 2>/dev/null)" != "$stamp" ]; then
        python3 docker/wheelhouse.py fetch build/wheelhouse && echo "$stamp" > build/wheelhouse/.fetched
    fi
    python3 docker/wheelhouse.py serve "$WHEEL_PORT" build/wheelhouse >/dev/null 2>&1 &
    SERVER=$!
    trap 'kill $SERVER 2>/dev/null || true' EXIT
    for _ in $(seq 50); do
        python3 -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:$WHEEL_PORT/', timeout=1)" 2>/dev/null && break
        sleep 0.1
    done
    args=(-f docker/Dockerfile --network host --build-arg BASE_IMAGE="$OFFLINE_BASE" --build-arg PIP_NO_INDEX=1
          --build-arg PIP_FIND_LINKS="http://127.0.0.1:$WHEEL_PORT/core/ http://127.0.0.1:$WHEEL_PORT/torch/")
    build "twinloop/core:$VERSION" "${args[@]}" --target core
    build "twinloop/router:$VERSION" "${args[@]}" --target router-python
    build "twinloop/agent:$VERSION" "${args[@]}" --target agent
    ;;
*)
    echo "TWINLOOP_IMAGES must be auto, online or offline (got $MODE)" >&2
    exit 2
    ;;
esac
