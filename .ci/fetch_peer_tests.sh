#!/usr/bin/env bash
# Fetch python-can's own back-to-back test suite, for the python-can version INSTALLED in the venv, from
# python-can's source distribution (tests/peer/ runs it against the HIL's edge_sim interface). The suite is
# python-can's code, not ours: it lives in a git-ignored cache, never in this repository.
#
#   .ci/fetch_peer_tests.sh [PYTHON]     # PYTHON: the venv's interpreter (default: python3); the Makefile calls it
#
# It puts test/__init__.py, test/config.py and test/back2back_test.py (the suite and what it imports from
# python-can's test directory) in $EDGE_PEER_TESTS_DIR/python-can-<version>/test/ (default: .cache/peer-tests
# at the repository's root). A no-op when they are already there. Nothing here fails the caller: when the
# download fails (offline, no sdist) it says why and the peer tests skip, saying so.
set -uo pipefail

py=${1:-python3}
root=$(cd "$(dirname "$0")/.." && pwd)
dest=${EDGE_PEER_TESTS_DIR:-$root/.cache/peer-tests}
say() { echo "fetch_peer_tests.sh: $*" >&2; }

if ! version=$("$py" -c 'import can; print(can.__version__)' 2>/dev/null); then
    say "python-can is not importable with $py; the peer tests will skip"
    exit 0
fi
target=$dest/python-can-$version/test
[[ -f $target/back2back_test.py && -f $target/config.py && -f $target/__init__.py ]] && exit 0

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
if ! "$py" -m pip download -q --no-binary :all: --no-deps "python-can==$version" -d "$work" >"$work/pip.log" 2>&1; then
    say "pip download of python-can==$version's sdist failed; the peer tests will skip. pip said:"
    tail -n 5 "$work/pip.log" >&2
    exit 0
fi
sdist=$(ls "$work"/*.tar.gz 2>/dev/null | head -n 1)
top=$(tar -tzf "$sdist" 2>/dev/null | head -n 1 | cut -d/ -f1)  # python_can-<version>/
members=(test/__init__.py test/config.py test/back2back_test.py)
if [[ -z $top ]] || ! tar -xzf "$sdist" -C "$work" --strip-components=1 "${members[@]/#/$top/}"; then
    say "the sdist ${sdist:-of python-can $version} lacks ${members[*]}; the peer tests will skip"
    exit 0
fi
mkdir -p "$target"
for m in "${members[@]}"; do cp "$work/$m" "$target/"; done
say "python-can $version's back-to-back suite is in $target"
