#!/usr/bin/env bash
# Fills an image build context OUT with the wheels the image installs from (pip install --no-index):
#   OUT/wheels/   the wheels of all the project's runtime dependencies, built once per machine on
#                 the host with PyPI and kept under
#                 ${XDG_CACHE_HOME:-$HOME/.cache}/bayesian-rendezvous/wheelhouse/<key>/ (outside the
#                 clone; the key changes with the dependencies pyproject.toml declares, the Python
#                 version and the platform);
#   OUT/project/  the project's own wheel, built fresh from the work tree every time, reproducibly
#                 (the same tree gives the same bytes, so Docker's layer cache holds). Apart from the
#                 dependencies, so that a change of the project reinstalls only its own wheel.
#   OUT/extra/    with EXTRA_PACKAGES (paths of plugin packages, e.g. examples/swarm-example-plugins,
#                 separated by spaces): their wheels, and their own dependencies' beyond the project's;
#                 the Dockerfile's EXTRA_PACKAGES build argument names the ones to install (empty: none).
# The image build then needs no registry.
#
#   deploy/wheelhouse.sh OUT
#
# PYTHON (default python3) is the interpreter whose pip builds: CPython 3.11 on glibc, as both
# bases are (python:3.11-slim, and the debootstrap base: Debian bookworm's 3.11 on glibc 2.36).
# The dependency versions are those pip resolved on the day of the first build (the newest that
# pyproject.toml allows), reused until the key changes; delete the cache folder to take newer ones.
set -euo pipefail

OUT=${1:?usage: deploy/wheelhouse.sh OUT}
PYTHON=${PYTHON:-python3}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
CACHE=${XDG_CACHE_HOME:-$HOME/.cache}/bayesian-rendezvous
start=$SECONDS

say() { printf 'wheelhouse: %s\n' "$*"; }
die() { printf 'wheelhouse: %s\n' "$*" >&2; exit 1; }
[ "$OUT" != / ] || die "OUT must not be /"

# the wheels are for the image's CPython 3.11 on glibc: say so here rather than at `pip install`;
# the cache key: the platform tag and what pyproject.toml says the wheels depend on
info=$("$PYTHON" - "$ROOT/pyproject.toml" <<'PY'
import hashlib, json, platform, sys, sysconfig, tomllib
if sys.version_info[:2] != (3, 11) or platform.libc_ver()[0] != "glibc":
    sys.exit(f"the image runs CPython 3.11 on glibc; {sys.executable} is "
             f"{platform.python_version()} on {platform.libc_ver()[0] or 'no glibc'}")
with open(sys.argv[1], "rb") as f:
    meta = tomllib.load(f)
tag = f"cp311-{sysconfig.get_platform().replace('-', '_')}-glibc{platform.libc_ver()[1]}"
backend = meta["build-system"]["requires"]
declared = [meta["project"].get("requires-python"), meta["project"].get("dependencies", []), backend, tag]
print(tag, hashlib.sha256(json.dumps(declared).encode()).hexdigest()[:16], *backend)
PY
) || die "PYTHON=$PYTHON cannot build the image's wheels"
read -r tag key backend <<<"$info"
read -ra backend <<<"$backend"
pip=("$PYTHON" -m pip --disable-pip-version-check --no-input)

deps=$CACHE/wheelhouse/$key
mkdir -p "$CACHE/wheelhouse"
exec 9>"$CACHE/wheelhouse/.lock"   # one run at a time on this machine
flock 9

# build from a copy of the sources: nothing (build/, *.egg-info) is written into the clone
src=$(mktemp -d "$CACHE/wheelhouse/src.XXXXXX")
trap 'rm -rf "$src" "$deps.tmp"' EXIT
if git -C "$ROOT" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
    # the tracked files as they are in the work tree (uncommitted edits included), and untracked unignored ones
    (cd "$ROOT" && git ls-files -z --cached --others --exclude-standard \
        | while IFS= read -r -d '' f; do if [ -e "$f" ]; then printf '%s\0' "$f"; fi; done \
        | xargs -0 -r cp --parents -t "$src")
else
    (cd "$ROOT" && tar --exclude=./.venv --exclude=./.git --exclude=./out -c .) | tar -C "$src" -x
fi

if [ -f "$deps/.complete" ]; then
    say "dependency wheels cached in $deps"
else
    say "building the dependency wheels once into $deps ($tag)"
    rm -rf "$deps.tmp"
    mkdir -p "$deps.tmp/run" "$deps.tmp/build"
    # the project and all its runtime dependencies, resolved together as `pip install .` would
    # (wheels from PyPI where there are, built here from sdists where not); then the project's own
    # wheel goes: it is rebuilt from the tree on every call
    "${pip[@]}" wheel --quiet --wheel-dir "$deps.tmp/run" "$src"
    rm -f "$deps.tmp"/run/bayesian_rendezvous_swarm-*.whl
    # the project's build backend, so that building the project's own wheel needs no index either
    "${pip[@]}" wheel --quiet --wheel-dir "$deps.tmp/build" "${backend[@]}"
    touch "$deps.tmp/.complete"
    mv "$deps.tmp" "$deps"
    say "dependency wheels built in $((SECONDS - start)) s: $(ls "$deps/run" | wc -l) wheels, $(du -sh "$deps/run" | cut -f1)"
fi

# the cache keeps what was used in the last 14 days: other dependency sets (older pyproject.tomls),
# and the source copies of runs that were killed, go after that
touch "$deps/.complete"
for d in "$CACHE"/wheelhouse/*/; do
    d=${d%/}
    if [ "$d" != "$deps" ] && [ "$d" != "$src" ] && [ -n "$(find "$d" -maxdepth 0 -mtime +14 2>/dev/null)" ] \
        && { [ ! -e "$d/.complete" ] || [ -n "$(find "$d/.complete" -mtime +14)" ]; }; then
        rm -rf "$d"
    fi
done

# OUT: the cached dependency wheels (hard links where the file system allows) and a fresh project wheel
rm -rf "$OUT/wheels" "$OUT/project"
mkdir -p "$OUT/wheels" "$OUT/project"
cp -l "$deps"/run/*.whl "$OUT/wheels"/ 2>/dev/null || cp "$deps"/run/*.whl "$OUT/wheels"/
# zip entries dated by the last commit, not by the clock
export SOURCE_DATE_EPOCH=${SOURCE_DATE_EPOCH:-$(git -C "$ROOT" log -1 --format=%ct 2>/dev/null || echo 315532800)}
# the compiled kernel's cargo build directory (the project's wheel holds agents.core._kernel, built with cargo where
# there is one): kept in the cache, so that an image build recompiles only what changed
CARGO_TARGET_DIR=$CACHE/kernel-target-wheel "${pip[@]}" wheel --quiet --no-deps --no-index --find-links "$deps/build" --wheel-dir "$OUT/project" "$src"
# plugin packages (a lab's own controllers): wheels for the image to install beside the project
rm -rf "$OUT/extra"
mkdir -p "$OUT/extra"
for pkg in ${EXTRA_PACKAGES:-}; do
    [ -d "$pkg" ] || die "EXTRA_PACKAGES: $pkg is not a package folder"
    "${pip[@]}" wheel --quiet --find-links "$deps/run" --find-links "$deps/build" --wheel-dir "$OUT/extra" "$pkg"
done
for w in "$OUT"/extra/*.whl; do   # what the project's wheels already hold is not installed twice
    [ -e "$w" ] || continue
    if [ -e "$OUT/wheels/$(basename "$w")" ]; then rm -f "$w"; fi
done
say "$OUT: project/$(cd "$OUT/project" && ls *.whl), wheels/ $(ls "$OUT"/wheels/*.whl | wc -l) dependency wheels, extra/ $(ls "$OUT"/extra | wc -l) plugin wheels, $(du -shL "$OUT" | cut -f1) ($((SECONDS - start)) s)"
