#!/usr/bin/env bash
# The test command of the README: set-up, then every test of the workspace in the `tuned`
# profile (the same build the main job uses).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
# The S3 test starts moto_server itself; with ALLDAYNAV_REQUIRE_ALL set, a missing tool
# fails instead of skipping.
export ALLDAYNAV_REQUIRE_ALL=1
# Thread pools that wait less between ops, as the commands set them (reexec_with_threads).
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
export CANDLE_BARRIER_POOL_SPIN_LIMIT=${CANDLE_BARRIER_POOL_SPIN_LIMIT:-1000}
exec cargo test --profile tuned --workspace "$@"
