#!/usr/bin/env bash
# The Python client's checks: a virtual environment in clients/python/.venv with pinned wheels;
# the gRPC stubs generated from proto/ (scripts/generate_stubs.py); ruff (lint and format) and
# mypy; an sdist built (python -m build, hatchling) and a wheel built from that sdist alone
# (pip wheel, isolated), both checked for py.typed and the stubs (scripts/check_dist.py); the
# wheel installed (non-editable); and pytest against a real server binary.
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
DIST="$HERE/dist"
export APPRENTICE_BIN="${APPRENTICE_BIN:-$REPO/target/debug/apprentice}"

fail() {
    echo "clients/python/ci.sh: $*" >&2
    exit 1
}

# Pinned versions: all of them ship wheels for CPython 3.11 on x86_64 Linux.
PINS=(
    # The package's dependencies.
    "grpcio==1.86.0"
    "protobuf==7.37.0"
    "numpy==2.4.6"
    # Its optional gymnasium extra, which the tests and the examples use.
    "gymnasium==1.4.0"
    "cloudpickle==3.1.3"
    "farama-notifications==0.0.6"
    "typing-extensions==4.16.0"
    # The stubs: protoc and the gRPC plugin, and mypy-protobuf's typed .pyi.
    "grpcio-tools==1.86.0"
    "mypy-protobuf==5.1.0"
    "types-protobuf==7.35.1.20261122"
    # The build: hatchling (the backend) and build (the frontend).
    "hatchling==1.33.0"
    "packaging==26.4"
    "pathspec==1.1.1"
    "pluggy==1.7.0"
    "tomlkit==0.15.3"
    "trove-classifiers==2026.9.21.13"
    "build==1.6.1"
    "pyproject-hooks==1.3.3"
    # Lint and types.
    "ruff==0.17.7"
    "mypy==2.4.1"
    "mypy-extensions==1.2.0"
    "librt==0.17.0"
    "ast-serialize==0.13.1"
    "types-grpcio==1.85.0.20261028"
    # Tests. pyarrow reads the LeRobotDataset that `apprentice export dataset` writes
    # (tests/test_datasets.py) and writes one for `import dataset`: a ~45 MB wheel, no other
    # dependency (lerobot itself would bring torch, over 800 MB).
    "pyarrow==26.0.1"
    # Tests. onnxruntime runs the exported ONNX policies (tests/test_onnx.py); flatbuffers is
    # its one dependency the pins above do not hold.
    "onnxruntime==1.31.1"
    "flatbuffers==26.12.11"
    "pytest==9.2.0"
    "iniconfig==2.3.1"
    "pygments==2.21.0"
)

command -v "$PYTHON" >/dev/null 2>&1 ||
    fail "$PYTHON is not on PATH; install Python 3.11 or newer (Debian: apt-get install python3 python3-venv)"
"$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' ||
    fail "$("$PYTHON" --version 2>&1) is too old; the pinned wheels need Python 3.11 or newer (the package itself 3.10)"
"$PYTHON" -c 'import venv, ensurepip' >/dev/null 2>&1 ||
    fail "$PYTHON has no working venv module (Debian: apt-get install python3-venv)"
[ -x "$APPRENTICE_BIN" ] ||
    fail "no apprentice binary at $APPRENTICE_BIN; run 'cargo build' (or 'cargo test') first, or set APPRENTICE_BIN"

if [ ! -x "$VENV/bin/python" ]; then
    echo "== creating $VENV"
    "$PYTHON" -m venv "$VENV" || fail "could not create a virtual environment in $VENV"
fi
PY="$VENV/bin/python"
PIP=("$PY" -m pip --disable-pip-version-check --no-input)

CONSTRAINTS="$VENV/constraints.txt"
printf '%s\n' "${PINS[@]}" >"$CONSTRAINTS"

echo "== installing the pinned dependencies (wheels only)"
"${PIP[@]}" install --quiet --only-binary=:all: -r "$CONSTRAINTS" ||
    fail "pip could not install the pinned dependencies"

cd "$HERE"

echo "== generating the gRPC stubs from $REPO/proto"
"$PY" scripts/generate_stubs.py --proto-dir "$REPO/proto" ||
    fail "scripts/generate_stubs.py failed"

echo "== ruff check, ruff format --check"
"$PY" -m ruff check . || fail "ruff found problems (ruff check --fix fixes some)"
"$PY" -m ruff format --check . || fail "ruff would reformat files (run ruff format)"

echo "== mypy"
"$PY" -m mypy || fail "mypy found type errors"

echo "== building the sdist, then a wheel from the sdist alone"
rm -rf "$DIST"
# The sdist with the venv's pinned hatchling.
"$PY" -m build --sdist --no-isolation --outdir "$DIST" . || fail "python -m build could not build the sdist"
# The wheel as `pip install apprentice_client-*.tar.gz` builds it: in a fresh environment with the
# sdist's [build-system] requirements (hatchling, held to the pins), from an unpacked copy of the
# sdist, where neither proto/ nor src/ are in reach. No cache: a wheel of an earlier sdist of the
# same name must not come back.
PIP_CONSTRAINT="$CONSTRAINTS" "${PIP[@]}" wheel --quiet --no-cache-dir --no-deps --only-binary=:all: \
    --wheel-dir "$DIST" "$DIST"/apprentice_client-*.tar.gz ||
    fail "pip could not build a wheel from the sdist"
"$PY" scripts/check_dist.py "$DIST" || fail "the sdist or the wheel lacks files"

echo "== installing the wheel (non-editable)"
"${PIP[@]}" install --quiet --force-reinstall --no-deps "$DIST"/apprentice_client-*.whl ||
    fail "pip could not install the wheel"
# From / so that the installed package is imported, not src/.
(cd / && "$PY" -c 'import apprentice_client._proto.rewards_pb2_grpc, apprentice_client') ||
    fail "the installed package does not import (its generated stubs?)"

echo "== pytest against $APPRENTICE_BIN"
if [ "$#" -eq 0 ]; then
    set -- tests
fi
exec "$PY" -m pytest -q -p no:cacheprovider "$@"
