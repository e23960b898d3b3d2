#!/usr/bin/env bash
# Regenerates data_samples/mcap/sim-s1-ros2.mcap: three expert episodes in S1 (seed 3),
# recorded by the project's own ROS 2 writer (CompressedImage JPEG frames, Odometry, a
# LaserScan marking collisions). A test keeps the committed file equal to a fresh export.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
# `--workspace`, not `-p alldaynav`: the same features as the test build, so after the tests
# nothing is rebuilt (with `-p`, 11 minutes of lance, datafusion and polars again here).
cargo build --profile tuned --workspace --bins
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$CARGO_TARGET_DIR/tuned/alldaynav" --lake "$tmp/lake" sim episodes --scene S1 --episodes 3 --seed 3
"$CARGO_TARGET_DIR/tuned/alldaynav" --lake "$tmp/lake" export mcap --run sim-expert --ros2 \
    --out data_samples/mcap/sim-s1-ros2.mcap
