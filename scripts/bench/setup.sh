#!/usr/bin/env bash
# Set-up of the JAX peers: `alldaynav bench train-step` (jax, optax) and
# scripts/bench/steering_reference.py (also pillow and pyarrow), from PyPI (CPU), into the
# project virtual environment (.venv, or $ALLDAYNAV_VENV; created here if set-up has not).
set -euo pipefail
cd "$(dirname "$0")/../.."
source scripts/venv.sh
if ! "$ALLDAYNAV_VENV/bin/python" -c 'import jax, optax, PIL, pyarrow' >/dev/null 2>&1; then
    echo "[bench setup] installing jax optax pillow pyarrow into $ALLDAYNAV_VENV" >&2
    "$ALLDAYNAV_VENV/bin/python" -m pip install --quiet --disable-pip-version-check jax optax pillow pyarrow
fi
