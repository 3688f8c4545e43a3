#!/usr/bin/env bash
# The Python client's tests: a virtual environment in clients/python/.venv, the package
# installed from clients/python (non-editable, so the gRPC stubs are generated from proto/ by
# the build), and pytest against a real server binary.
#
#   bash clients/python/ci.sh            # from anywhere; needs python3 with venv on PATH
#
# The binary is $APPRENTICE_BIN, by default the repository's target/debug/apprentice (what
# `cargo test` builds). $PYTHON picks another interpreter than python3. Arguments, if any, are
# passed to pytest instead of the default `tests` (e.g. `tests/test_guitar.py -x`).
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
PYTHON="${PYTHON:-python3}"
VENV="$HERE/.venv"
export APPRENTICE_BIN="${APPRENTICE_BIN:-$REPO/target/debug/apprentice}"

fail() {
    echo "clients/python/ci.sh: $*" >&2
    exit 1
}

# Pinned versions: all of them ship wheels for CPython 3.11 on x86_64 Linux.
PINS=(
    "grpcio==1.86.0"
    "grpcio-tools==1.86.0"
    "protobuf==7.37.0"
    "numpy==2.4.6"
    "gymnasium==1.4.0"
    "cloudpickle==3.1.3"
    "farama-notifications==0.0.6"
    "typing-extensions==4.16.0"
    "setuptools==80.9.0"
    "pytest==9.2.0"
    "iniconfig==2.3.1"
    "packaging==26.4"
    "pluggy==1.7.0"
    "pygments==2.21.0"
)

command -v "$PYTHON" >/dev/null 2>&1 ||
    fail "$PYTHON is not on PATH; install Python 3.10 or newer (Debian: apt-get install python3 python3-venv)"
"$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)' ||
    fail "$("$PYTHON" --version 2>&1) is too old; the client needs Python 3.10 or newer"
"$PYTHON" -c 'import venv, ensurepip' >/dev/null 2>&1 ||
    fail "$PYTHON has no working venv module (Debian: apt-get install python3-venv)"
[ -x "$APPRENTICE_BIN" ] ||
    fail "no apprentice binary at $APPRENTICE_BIN; run 'cargo build' (or 'cargo test') first, or set APPRENTICE_BIN"

if [ ! -x "$VENV/bin/python" ]; then
    echo "== creating $VENV"
    "$PYTHON" -m venv "$VENV" || fail "could not create a virtual environment in $VENV"
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check --no-input)

CONSTRAINTS="$VENV/constraints.txt"
printf '%s\n' "${PINS[@]}" >"$CONSTRAINTS"

echo "== installing the pinned dependencies (wheels only)"
"${PIP[@]}" install --quiet --only-binary=:all: -r "$CONSTRAINTS" ||
    fail "pip could not install the pinned dependencies"

echo "== installing apprentice-client from $HERE (non-editable; stubs generated from proto/)"
# PIP_CONSTRAINT holds the build's isolated environment (setuptools, grpcio-tools) to the pins.
PIP_CONSTRAINT="$CONSTRAINTS" "${PIP[@]}" install --quiet --force-reinstall --no-deps \
    --only-binary=:all: "$HERE" ||
    fail "pip could not build and install the package"
"$VENV/bin/python" -c 'import apprentice_client._proto.rewards_pb2_grpc' ||
    fail "the installed package has no generated stubs"

echo "== pytest against $APPRENTICE_BIN"
cd "$HERE"
if [ "$#" -eq 0 ]; then
    set -- tests
fi
exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider "$@"
