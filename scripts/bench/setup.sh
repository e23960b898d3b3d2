#!/usr/bin/env bash
# Set-up of the JAX peers: `alldaynav bench train-step` (jax, optax) and
# scripts/bench/steering_reference.py (also pillow and pyarrow), from PyPI (CPU).
set -euo pipefail
PY=${PYTHON:-python3}
if ! "$PY" -c 'import jax, optax, PIL, pyarrow' >/dev/null 2>&1; then
    echo "[bench setup] installing jax optax pillow pyarrow" >&2
    "$PY" -m pip install --quiet --disable-pip-version-check jax optax pillow pyarrow
fi
