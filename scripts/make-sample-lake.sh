#!/usr/bin/env bash
# Regenerates data_samples/lake (seed 7) after a deliberate change to the sample generator.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
# `--workspace`, not `-p alldaynav`: the same features as the test build, so after the tests
# nothing is rebuilt (with `-p`, 11 minutes of lance, datafusion and polars again here).
cargo build --profile tuned --workspace --bins
rm -rf data_samples/lake
"$CARGO_TARGET_DIR/tuned/alldaynav" --lake data_samples/lake sample-lake --seed 7
