#!/usr/bin/env bash
# Goal retrieval on the held-out instructions of every evaluation scene after a 200-episode
# exploration (issue 6's figures): per scene, expert episodes into a fresh lake, the memory
# build, then `alldaynav eval retrieval`; finally one summary (retrieval-summary.md) with the
# accuracy by category, the fallback rate against memory size and the pooled reliability
# table.
#   scripts/bench/retrieval.sh [OUT_DIR] [EPISODES]
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:-out/retrieval}
episodes=${2:-200}
source scripts/setup.sh
cargo build --profile tuned -p alldaynav
bin="$CARGO_TARGET_DIR/tuned/alldaynav"
mkdir -p "$out"
for s in S1 S2 S3 S4 S5 large dynamic; do
  lake="$out/lake-$s"
  # A finished exploration is kept (the marker is written after its memory build).
  if [ ! -f "$out/explored-$s" ]; then
    rm -rf "$lake"
    start=$(date +%s)
    "$bin" --lake "$lake" sim episodes --scene "$s" --episodes "$episodes" --seed 1 --run "explore-$s"
    "$bin" --lake "$lake" memory build --run "explore-$s"
    echo "$s: exploration and memory build $(( $(date +%s) - start )) s" | tee "$out/explored-$s"
  fi
  "$bin" --lake "$lake" eval retrieval --scene "$s" --run "explore-$s" --out "$out/$s"
done
python3 scripts/bench/retrieval_summary.py "$out" > "$out/retrieval-summary.md"
cat "$out/retrieval-summary.md"
