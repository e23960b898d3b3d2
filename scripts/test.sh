#!/usr/bin/env bash
# The test command of the README: set-up, then every test of the workspace in the `tuned`
# profile (the same build the main job uses).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
source scripts/setup-test-tools.sh
# The S3 test starts moto_server itself; with ALLDAYNAV_REQUIRE_ALL set, a missing tool
# fails instead of skipping.
export ALLDAYNAV_REQUIRE_ALL=1
# Thread pools that wait less between ops, as the commands set them (reexec_with_threads).
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
export CANDLE_BARRIER_POOL_SPIN_LIMIT=${CANDLE_BARRIER_POOL_SPIN_LIMIT:-1000}
# BLIS 0.9 runs its reference kernels on CPUs it does not know (a Zen 5 among them); the
# binary picks the AVX-512 ones where the CPU has them (blas::blis_arch_override), and so do
# the tests.
if [ -z "${BLIS_ARCH_TYPE:-}" ] && grep -qw avx512f /proc/cpuinfo && grep -qw avx512dq /proc/cpuinfo \
    && grep -qw avx512bw /proc/cpuinfo && grep -qw avx512vl /proc/cpuinfo; then
    export BLIS_ARCH_TYPE=0
fi
cargo test --profile tuned --workspace "$@"
link_alldaynav
