#!/usr/bin/env bash
# Installs everything AllDayNav-rs needs on a fresh Debian machine with a Rust toolchain:
# protoc (lance's build), OpenBLAS (the fast train step), and the Python tools the tests use (moto's S3 server, DuckDB and
# pyarrow to read the Parquet export). Idempotent; sourced by run-main.sh and test.sh.
set -euo pipefail

log() { printf '[setup] %s\n' "$*" >&2; }

# protoc for lance's build; OpenBLAS for the fast MLP train step (jobs crate, feature
# `openblas`, on by default).
APT=()
command -v protoc >/dev/null 2>&1 || APT+=(protobuf-compiler)
ldconfig -p 2>/dev/null | grep -q 'libopenblas\.so ' || [ -e /usr/lib/x86_64-linux-gnu/libopenblas.so ] || APT+=(libopenblas-dev)
if [ ${#APT[@]} -gt 0 ]; then
    log "installing Debian packages: ${APT[*]}"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    $SUDO DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${APT[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
if ! "$PY" -c 'import moto.server, duckdb, pyarrow' >/dev/null 2>&1; then
    log "installing Python test tools: moto[server] duckdb pyarrow"
    "$PY" -m pip install --quiet --disable-pip-version-check 'moto[server]>=5' duckdb pyarrow
fi

# One target cache outside the clone, shared by the main job and the tests (same profile).
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/alldaynav/target}"
mkdir -p "$CARGO_TARGET_DIR"
# Builds on 2 cores: keep both busy.
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"
