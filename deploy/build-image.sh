#!/usr/bin/env bash
# Builds the fetalfarm image from the host's release binaries.
#
#   deploy/build-image.sh [TAG]            # base: scratch + the binaries' shared libraries
#   BASE=debian:bookworm-slim deploy/build-image.sh [TAG]   # with a registry
#
# Why scratch by default here: no registry is reachable, so no base image can be pulled. The
# binaries link only glibc, libm, libgcc_s and the loader (SQLite is compiled in, TLS is
# rustls), so copying those few libraries next to them gives a complete, small root. Name
# resolution works without NSS modules: glibc 2.34+ has the DNS resolver built in, and Docker
# provides /etc/hosts and /etc/resolv.conf.
set -euo pipefail
cd "$(dirname "$0")/.."
TAG="${1:-fetalfarm:local}"
BASE="${BASE:-scratch}"
BIN="${CARGO_TARGET_DIR:-target}/release"
for b in fetalfarm fetalfarm-worker; do
    [ -x "$BIN/$b" ] || { echo "build-image.sh: $BIN/$b missing: run cargo build --release first" >&2; exit 1; }
done
ctx="$(mktemp -d)"
trap 'rm -rf "$ctx"' EXIT
mkdir -p "$ctx/rootfs/usr/local/bin" "$ctx/rootfs/data" "$ctx/rootfs/tmp" "$ctx/rootfs/etc"
cp "$BIN/fetalfarm" "$BIN/fetalfarm-worker" "$ctx/rootfs/usr/local/bin/"
# Line tables are for profiling on the host; the image does without them.
strip --strip-debug "$ctx/rootfs/usr/local/bin/"* 2>/dev/null || true
chmod 1777 "$ctx/rootfs/data" "$ctx/rootfs/tmp"
if [ "$BASE" = scratch ]; then
    # The shared libraries the binaries load, at their own paths.
    for lib in $(ldd "$BIN/fetalfarm" "$BIN/fetalfarm-worker" | awk '$2 == "=>" && $3 ~ /^\// {print $3} $1 ~ /^\// && $1 !~ /:$/ {print $1}' | sort -u); do
        mkdir -p "$ctx/rootfs$(dirname "$lib")"
        cp -L "$lib" "$ctx/rootfs$lib"
    done
    echo 'nobody:x:65534:65534:nobody:/data:/sbin/nologin' > "$ctx/rootfs/etc/passwd"
    echo 'nogroup:x:65534:' > "$ctx/rootfs/etc/group"
    echo 'hosts: files dns' > "$ctx/rootfs/etc/nsswitch.conf"
fi
cp deploy/Dockerfile "$ctx/Dockerfile"
DOCKER_BUILDKIT=0 docker build -q --build-arg "BASE=$BASE" -t "$TAG" "$ctx" >/dev/null
echo "$TAG"
