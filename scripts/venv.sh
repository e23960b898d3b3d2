#!/usr/bin/env bash
# The project virtual environment, one rule for every set-up script (sourced from the repository
# root): $ALLDAYNAV_VENV, default ./.venv, created with ${PYTHON:-python3} -m venv where missing.
# Its pip works where the system Python refuses installs (PEP 668), and what is installed into
# it stays out of the system.
ALLDAYNAV_VENV="${ALLDAYNAV_VENV:-$(pwd)/.venv}"
if [ ! -x "$ALLDAYNAV_VENV/bin/python" ]; then
    printf '[setup] %s\n' "creating the Python virtual environment $ALLDAYNAV_VENV" >&2
    "${PYTHON:-python3}" -m venv "$ALLDAYNAV_VENV" >/dev/null 2>&1 || {
        rm -rf "$ALLDAYNAV_VENV"
        printf '[setup] %s\n' "cannot create a Python virtual environment with ${PYTHON:-python3} -m venv: install python3-venv (Debian, Ubuntu) or python3 3.9 or newer, or set PYTHON to one that has venv, then run again" >&2
        exit 1
    }
fi
export ALLDAYNAV_VENV
