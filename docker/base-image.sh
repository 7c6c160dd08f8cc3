#!/usr/bin/env bash
# Build a local stand-in for python:3.11-slim when no image registry is reachable: Debian
# bookworm (minbase) with python3 and venv from Debian's packages, imported as a docker image.
#   bash docker/base-image.sh [IMAGE]        (default acch-servo-base:bookworm)
# The root filesystem's tarball is cached (ACCH_CACHE, default /var/cache/acch-servo), so later
# runs only `docker import` it. The host's extra CA certificates (a TLS-inspecting proxy's, say)
# are copied in, and pip is told to use the system store, so pip in the image trusts what the
# host trusts.
set -euo pipefail
IMAGE=${1:-acch-servo-base:bookworm}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
CACHE=${ACCH_CACHE:-/var/cache/acch-servo}
TARBALL=$CACHE/base-bookworm.tar

if docker image inspect "$IMAGE" >/dev/null 2>&1; then
  echo "base-image: $IMAGE exists"; exit 0
fi
command -v debootstrap >/dev/null || { echo "base-image: debootstrap is missing (apt-get install debootstrap)" >&2; exit 1; }
mkdir -p "$CACHE" 2>/dev/null || { CACHE=${XDG_CACHE_HOME:-$HOME/.cache}/acch-servo; TARBALL=$CACHE/base-bookworm.tar; mkdir -p "$CACHE"; }
if [ ! -s "$TARBALL" ]; then
  root=$(mktemp -d)
  trap 'rm -rf "$root"' EXIT
  echo "base-image: debootstrap bookworm from $MIRROR (about a minute)"
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    bookworm "$root" "$MIRROR" >"$CACHE/debootstrap.log" 2>&1 || {
      echo "base-image: debootstrap failed; see $CACHE/debootstrap.log" >&2; exit 1; }
  if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
    cp /usr/local/share/ca-certificates/*.crt "$root/usr/local/share/ca-certificates/"
    chroot "$root" update-ca-certificates >/dev/null
  fi
  printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' >"$root/etc/pip.conf"
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
  tar -C "$root" -cf "$TARBALL.part" . && mv "$TARBALL.part" "$TARBALL"
fi
docker import "$TARBALL" "$IMAGE" >/dev/null
echo "base-image: $IMAGE imported from $TARBALL"
