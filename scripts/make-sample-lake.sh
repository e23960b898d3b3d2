#!/usr/bin/env bash
# Regenerates data_samples/lake (seed 7) after a deliberate change to the sample generator.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --profile tuned -p alldaynav
rm -rf data_samples/lake
"$CARGO_TARGET_DIR/tuned/alldaynav" --lake data_samples/lake sample-lake --seed 7
