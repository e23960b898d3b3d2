#!/usr/bin/env bash
# Goal retrieval on the complex ambiguous instructions against the standard held-out set, on
# the memories a bench-paper suite's runs built (no new exploration): per scene, `alldaynav
# eval retrieval` on ROOT/lakes/paper-METHOD-SCENE with `--set standard` and `--set
# ambiguous`, then one summary table (ambiguous-summary.md) by kind.
#   scripts/bench/ambiguous_retrieval.sh ROOT [METHOD] [SCENES] [OUT_DIR]
#   e.g. scripts/bench/ambiguous_retrieval.sh out/paper alldaynav S1,S2,S3,S4,S5
set -euo pipefail
cd "$(dirname "$0")/../.."
root=${1:?the bench-paper root (its lakes/ folder)}
method=${2:-alldaynav}
scenes=${3:-S1,S2,S3,S4,S5}
out=${4:-$root/ambiguous-retrieval}
source scripts/setup.sh
cargo build --profile tuned -p alldaynav
bin="$CARGO_TARGET_DIR/tuned/alldaynav"
mkdir -p "$out"
for s in ${scenes//,/ }; do
  run="paper-$method-$s"
  for set in standard ambiguous; do
    "$bin" --lake "$root/lakes/$run" eval retrieval --scene "$s" --run "$run" --set "$set" \
      --out "$out/$s-$set"
  done
done
python3 scripts/bench/ambiguous_summary.py "$out" "$method" "$scenes" > "$out/ambiguous-summary.md"
cat "$out/ambiguous-summary.md"
