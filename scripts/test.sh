#!/usr/bin/env bash
# The test command of the README: set-up, then every test of the workspace in the `tuned`
# profile (the same build the main job uses).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
# The S3 test starts moto_server itself; with ALLDAYNAV_REQUIRE_ALL set, a missing tool
# fails instead of skipping.
export ALLDAYNAV_REQUIRE_ALL=1
# BLIS's OpenMP threads wait passively between products (see reexec_with_threads).
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
exec cargo test --profile tuned --workspace "$@"
