#!/usr/bin/env bash
# Set-up of the JAX peer for `alldaynav bench train-step`: jax and optax from PyPI (CPU).
set -euo pipefail
PY=${PYTHON:-python3}
if ! "$PY" -c 'import jax, optax' >/dev/null 2>&1; then
    echo "[bench setup] installing jax optax" >&2
    "$PY" -m pip install --quiet --disable-pip-version-check jax optax
fi
