#!/usr/bin/env bash
# The main command of the README: set-up, build, then the main job on the embedded default
# (a local lake folder ./lake). Extra arguments go to `alldaynav demo`.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --profile tuned -p alldaynav
exec "$CARGO_TARGET_DIR/tuned/alldaynav" --lake "${ALLDAYNAV_LAKE:-./lake}" demo "$@"
