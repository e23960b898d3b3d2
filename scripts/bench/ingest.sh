#!/usr/bin/env bash
# MCAP ingest throughput (issue 10's figures): a simulator run of EPISODES expert episodes in
# S1 exported as ROS 2 MCAP (JPEG frames, odometry, laser, /cmd_vel) in two layouts, then
# ingested whole and with --follow (one poll on the finished file), each into a fresh lake.
# Prints MB/s and frames/s per case; wall times include opening the lake and the commits.
#   scripts/bench/ingest.sh [OUT_DIR] [EPISODES]
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:-out/ingest-bench}
episodes=${2:-300}
source scripts/setup.sh
cargo build --profile tuned -p alldaynav
bin="$CARGO_TARGET_DIR/tuned/alldaynav"
rm -rf "$out" && mkdir -p "$out"
"$bin" --lake "$out/src" sim episodes --scene S1 --episodes "$episodes" --seed 1 > /dev/null
for layout in zstd unchunked; do
  "$bin" --lake "$out/src" export mcap --run sim-expert --ros2 --layout "$layout" \
    --out "$out/$layout.mcap" > /dev/null
done
printf '| case | file MB | frames | transitions | wall s | MB/s | frames/s |\n|---|---|---|---|---|---|---|\n'
for layout in zstd unchunked; do
  for mode in whole follow; do
    f="$out/$layout.mcap"
    extra=()
    [ "$mode" = follow ] && extra=(--follow --poll-ms 50 --idle-exit 1)
    start=$(date +%s.%N)
    said=$("$bin" --lake "$out/lake-$layout-$mode" ingest "$f" --run robot "${extra[@]}" 2>/dev/null)
    end=$(date +%s.%N)
    python3 - "$f" "$start" "$end" "$layout, $mode" "$said" <<'PY'
import os, re, sys
f, start, end, case, said = sys.argv[1:]
mb = os.path.getsize(f) / 1e6
frames = int(re.search(r"(\d+) frames", said).group(1))
trans = int(re.search(r"(\d+) transitions", said).group(1))
wall = float(end) - float(start)
print(f"| {case} | {mb:.1f} | {frames} | {trans} | {wall:.2f} | {mb / wall:.1f} | {frames / wall:.0f} |")
PY
  done
done
