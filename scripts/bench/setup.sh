#!/usr/bin/env bash
# Set-up of the JAX peers: `alldaynav bench train-step` (jax, optax) and
# scripts/bench/steering_reference.py (also pillow and pyarrow), from PyPI (CPU), into the
# project virtual environment (.venv, or $ALLDAYNAV_VENV; created here if set-up has not).
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV="${ALLDAYNAV_VENV:-$(pwd)/.venv}"
if [ ! -x "$VENV/bin/python" ]; then
    "${PYTHON:-python3}" -m venv "$VENV" || {
        echo "[bench setup] cannot create $VENV: install python3-venv, or set ALLDAYNAV_VENV" >&2
        exit 1
    }
fi
if ! "$VENV/bin/python" -c 'import jax, optax, PIL, pyarrow' >/dev/null 2>&1; then
    echo "[bench setup] installing jax optax pillow pyarrow into $VENV" >&2
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check jax optax pillow pyarrow
fi
