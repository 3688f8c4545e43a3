#!/usr/bin/env bash
# Usage: setup_venv.sh DIR
# Creates a Python venv in DIR (if missing) and installs the pinned numpy / scikit-learn
# (plus their scipy / joblib / threadpoolctl deps, pinned too) used by fit_sklearn.py.
# Idempotent: a second run checks the installed versions and prints one line.
# Wheels exist for all pins on CPython 3.11 x86_64 manylinux (verified 2026: pip installs
# binary wheels only, --only-binary=:all:, so nothing is compiled).
set -euo pipefail
if [ $# -ne 1 ]; then
    echo "usage: $0 DIR" >&2
    exit 2
fi
DIR=$1
PY=${PYTHON:-python3}
PINS=(
    "numpy==2.4.6"
    "scipy==1.17.1"
    "scikit-learn==1.9.1"
    "joblib==1.6.0"
    "threadpoolctl==3.8.0"
)
want="numpy=2.4.6 scikit-learn=1.9.1"

have_versions() {
    "$DIR/bin/python" - <<'PY' 2>/dev/null
import numpy, sklearn
print(f"numpy={numpy.__version__} scikit-learn={sklearn.__version__}")
PY
}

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

log=$(mktemp)
trap 'rm -f "$log"' EXIT
if ! "$DIR/bin/python" -m pip install --quiet --disable-pip-version-check \
        --only-binary=:all: "${PINS[@]}" >"$log" 2>&1; then
    cat "$log" >&2
    if grep -qiE "connection|network|resolve|timed out|Max retries|No matching distribution" "$log"; then
        echo "error: pip could not reach the package index (or no wheel for this platform)." >&2
        echo "       Check network / PIP_INDEX_URL, or pre-populate a wheel cache and set PIP_FIND_LINKS." >&2
    else
        echo "error: pip install failed (see above)" >&2
    fi
    exit 1
fi
got=$(have_versions || true)
if [ "$got" != "$want" ]; then
    echo "error: after install, found '$got', wanted '$want'" >&2
    exit 1
fi
echo "venv $DIR ready ($want)"
