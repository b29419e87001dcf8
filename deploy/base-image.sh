#!/usr/bin/env bash
# Builds the local base image once per machine and keeps it in the Docker engine:
# a Debian bookworm root filesystem made by `debootstrap --variant=minbase` with python3 (3.11),
# python3-venv and ca-certificates, `docker import`ed and tagged. For machines that cannot pull
# python:3.11-slim (no container registry); on the internet the Dockerfile's default base is used.
#
#   deploy/base-image.sh [TAG]     TAG defaults to bayesian-rendezvous/base:bookworm-py311
#
# Idempotent: when the engine already has TAG it does nothing. The root filesystem is made under
# ${XDG_CACHE_HOME:-$HOME/.cache}/bayesian-rendezvous/ (outside the clone) and removed after the
# import, also on failure. Needs root (debootstrap); installs debootstrap with apt when missing.
# Mirror: the one of the host's own Debian sources (/etc/apt/sources.list*), else deb.debian.org;
# DEBIAN_MIRROR overrides it.
set -euo pipefail

TAG=${1:-${BASE_IMAGE:-bayesian-rendezvous/base:bookworm-py311}}
SUITE=bookworm
PACKAGES=python3,python3-venv,ca-certificates
CACHE=${XDG_CACHE_HOME:-$HOME/.cache}/bayesian-rendezvous
start=$SECONDS

say() { printf 'base-image: %s\n' "$*"; }
die() { printf 'base-image: %s\n' "$*" >&2; exit 1; }

command -v docker >/dev/null || die "no docker client on PATH"
docker info >/dev/null 2>&1 || die "the Docker engine does not answer (docker info failed)"

if docker image inspect "$TAG" >/dev/null 2>&1; then
    say "$TAG already in the engine, nothing to do ($((SECONDS - start)) s)"
    exit 0
fi

mkdir -p "$CACHE"
# one build at a time on this machine (two clones, or make and a test, may ask at once)
exec 9>"$CACHE/base-image.lock"
flock 9
if docker image inspect "$TAG" >/dev/null 2>&1; then
    say "$TAG was built meanwhile by another run, nothing to do ($((SECONDS - start)) s)"
    exit 0
fi

[ "$(id -u)" -eq 0 ] || die "debootstrap needs root: run it once as root (sudo deploy/base-image.sh), or build on the official base: make image BASE_IMAGE=python:3.11-slim"

if ! command -v debootstrap >/dev/null && [ ! -x /usr/sbin/debootstrap ]; then
    say "installing debootstrap with apt"
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends debootstrap
fi
DEBOOTSTRAP=$(command -v debootstrap || echo /usr/sbin/debootstrap)

# the host's Debian mirror: a `deb http...debian` line or a deb822 `URIs:` line (not -security)
host_mirror() {
    local f
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources; do
        [ -r "$f" ] || continue
        grep -hoE '^(deb[[:space:]]+(\[[^]]*\][[:space:]]+)?|URIs:[[:space:]]*)https?://[^[:space:]]+/debian/?([[:space:]]|$)' "$f" \
            | grep -oE 'https?://[^[:space:]]+' | sed 's:/*$::' | head -n1
    done | head -n1
}
MIRROR=${DEBIAN_MIRROR:-$(host_mirror)}
MIRROR=${MIRROR:-http://deb.debian.org/debian}

work=$(mktemp -d "$CACHE/base-rootfs.XXXXXX")
cleanup() {
    # a failed debootstrap or chroot step may leave /proc or /sys mounted inside: unmount before removing
    local m
    for m in $(awk -v r="$work/" 'index($2, r) == 1 {print $2}' /proc/self/mounts | sort -r); do
        umount -l "$m" 2>/dev/null || true
    done
    rm -rf --one-file-system "$work"
}
trap cleanup EXIT
rootfs=$work/rootfs

say "debootstrap --variant=minbase $SUITE from $MIRROR into $rootfs (with $PACKAGES)"
"$DEBOOTSTRAP" --variant=minbase --include="$PACKAGES" "$SUITE" "$rootfs" "$MIRROR" \
    >"$work/debootstrap.log" 2>&1 || { tail -n 30 "$work/debootstrap.log" >&2; die "debootstrap failed"; }

# the image's own apt sources (for anyone who apt-gets in a derived image), the host's mirror
cat >"$rootfs/etc/apt/sources.list" <<EOF
deb $MIRROR $SUITE main
deb $MIRROR $SUITE-updates main
deb ${MIRROR%/debian}/debian-security $SUITE-security main
EOF
# the suite's security and point-release updates (debootstrap takes only the release itself)
cp -L /etc/resolv.conf "$rootfs/etc/resolv.conf" 2>/dev/null || true
mount -t proc proc "$rootfs/proc"
say "apt-get upgrade from $SUITE-updates and $SUITE-security"
if ! chroot "$rootfs" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin DEBIAN_FRONTEND=noninteractive \
        sh -c 'apt-get update -q && apt-get -y -q -o Dpkg::Options::=--force-confold upgrade && apt-get clean' \
        >"$work/upgrade.log" 2>&1; then
    umount "$rootfs/proc"; tail -n 30 "$work/upgrade.log" >&2; die "apt-get upgrade in the root filesystem failed"
fi
umount "$rootfs/proc"

# what an image does not need: package caches and lists, docs, man pages, other locales' messages
rm -rf "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/cache/apt/archives/*.deb \
       "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/log/*.log "$rootfs"/var/cache/debconf/*-old \
       "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* "$rootfs"/tmp/*
find "$rootfs/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete 2>/dev/null || true
find "$rootfs/usr/share/locale" -mindepth 1 -maxdepth 1 -type d -not -name 'C.UTF-8' -exec rm -rf {} + 2>/dev/null || true
: >"$rootfs/etc/machine-id"
# the image is not a booted system: no hostname, hosts or resolv.conf of the host (the engine writes them)
rm -f "$rootfs/etc/hostname" "$rootfs/etc/resolv.conf"

python=$(chroot "$rootfs" /usr/bin/python3 -c 'import sys, venv, ssl; print(sys.version.split()[0])') \
    || die "python3 in the root filesystem does not run"
say "root filesystem: $(du -sh --one-file-system "$rootfs" | cut -f1), python $python"

tar --numeric-owner --xattrs -C "$rootfs" -c . | docker import \
    --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["/bin/bash"]' \
    --message "debootstrap --variant=minbase $SUITE --include=$PACKAGES ($MIRROR)" \
    - "$TAG" >/dev/null
say "imported $TAG ($(docker image inspect -f '{{.Size}}' "$TAG" | awk '{printf "%.0f MB", $1/1e6}'), python $python) in $((SECONDS - start)) s"
