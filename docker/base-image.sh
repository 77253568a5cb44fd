#!/usr/bin/env bash
# The offline base image: Debian bookworm (python3, venv, CA certificates) from Debian's packages via
# debootstrap, turned into an image with `docker import`. For machines that can pull no image at all.
# Usage: docker/base-image.sh [TAG]   (default twinloop/base:bookworm; needs root for debootstrap)
set -euo pipefail
TAG=${1:-twinloop/base:bookworm}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
cd "$(dirname "$0")/.."
if ! command -v debootstrap >/dev/null; then
    echo "base-image: installing debootstrap (Debian package)" >&2
    apt-get update -qq && apt-get install -y -qq debootstrap >/dev/null
fi
mkdir -p build && ROOTFS=$(mktemp -d "$PWD/build/rootfs.XXXXXX")
trap 'rm -rf "$ROOTFS"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$ROOTFS" "$MIRROR" >"$ROOTFS.log" 2>&1 \
    || { tail -20 "$ROOTFS.log" >&2; exit 1; }
rm -f "$ROOTFS.log"
rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/usr/share/doc/* "$ROOTFS"/usr/share/man/*
tar -C "$ROOTFS" --numeric-owner -c . | docker import \
    --change 'ENV LANG=C.UTF-8' --change 'CMD ["/bin/bash"]' \
    --message "debootstrap bookworm minbase + python3 (TwinLoop offline base)" - "$TAG" >/dev/null
echo "base image $TAG: $(docker image inspect -f '{{.Size}}' "$TAG" | awk '{printf "%.0f MB", $1/1e6}')"
