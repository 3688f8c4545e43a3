#!/usr/bin/env bash
# Usage: setup_torch.sh DIR
# Creates a Python venv in DIR (if missing) with the pinned PyTorch and numpy that
# fit_torch.py times (`apprentice bench fit --torch`), from the package index pip is set up
# for. The plain `torch` wheel there comes with its CUDA libraries (several GiB; the benchmark
# runs it on the CPU all the same); set TORCH_CPU_INDEX to PyTorch's CPU wheel index, where it
# can be reached, and its smaller CPU-only wheel is preferred.
# Idempotent: a second run checks the installed versions and prints one line.
set -euo pipefail
if [ $# -ne 1 ]; then
    echo "usage: $0 DIR" >&2
    exit 2
fi
DIR=$1
PY=${PYTHON:-python3}
TORCH=2.16.0
NUMPY=2.4.6
extra=()
if [ -n "${TORCH_CPU_INDEX:-}" ]; then
    extra=(--extra-index-url "$TORCH_CPU_INDEX")
fi

have_versions() {
    "$DIR/bin/python" - <<'PY' 2>/dev/null
import numpy, torch
print(f"torch={torch.__version__.split('+')[0]} numpy={numpy.__version__}")
PY
}
want="torch=$TORCH numpy=$NUMPY"
if [ -x "$DIR/bin/python" ] && [ "$(have_versions || true)" = "$want" ]; then
    echo "venv $DIR ready ($want)"
    exit 0
fi
if [ ! -x "$DIR/bin/python" ]; then
    if ! "$PY" -m venv "$DIR"; then
        echo "error: '$PY -m venv $DIR' failed (on Debian/Ubuntu: apt-get install python3-venv)" >&2
        exit 1
    fi
fi
pip=("$DIR/bin/python" -m pip install --quiet --disable-pip-version-check --only-binary=:all:)
log=$(mktemp)
trap 'rm -f "$log"' EXIT
echo "installing torch==$TORCH into $DIR (a large download)"
if ! "${pip[@]}" ${extra[@]+"${extra[@]}"} "torch==$TORCH" "numpy==$NUMPY" >"$log" 2>&1; then
    cat "$log" >&2
    echo "error: pip could not install torch==$TORCH (no network to the package index, or no wheel for this platform)" >&2
    exit 1
fi
got=$(have_versions || true)
if [ "$got" != "$want" ]; then
    echo "error: after install, found '$got', wanted '$want'" >&2
    exit 1
fi
echo "venv $DIR ready ($want)"
