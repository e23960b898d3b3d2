#!/usr/bin/env bash
# The tools the tests open our files with, in the project virtual environment that
# scripts/setup.sh made (sourced after it by test.sh): moto's S3 server, DuckDB, pyarrow and
# pandas (Parquet, LeRobot's tasks index), lancedb and pylance (the lake itself), rosbags (a
# ROS 2 export folder), numpy (the MiniLM reference). The main job needs none of them.
set -euo pipefail
if ! "$ALLDAYNAV_VENV/bin/python" -c 'import moto.server, duckdb, pyarrow, numpy, pandas, lance, lancedb, rosbags' >/dev/null 2>&1; then
    log "installing the Python test tools into $ALLDAYNAV_VENV: moto[server] duckdb pyarrow numpy pandas pylance lancedb rosbags"
    "$ALLDAYNAV_VENV/bin/python" -m pip install --quiet --disable-pip-version-check \
        'moto[server]>=5' duckdb pyarrow numpy pandas pylance lancedb rosbags
fi
# The tests call `python3` and `moto_server` by name: the environment's come first.
export PATH="$ALLDAYNAV_VENV/bin:$PATH"
