#!/usr/bin/env bash
# Lifelong learning of the feature policy in rounds (issue 44), every step a lake job:
#   1. the explorer walks EPISODES more episodes of the run with the current checkpoint
#      (`run --policy nav --nav-policy CURRENT --no-learn`, which resumes the run);
#   2. `relabel` writes the hindsight samples of the new episodes (GCSL: every frame a walk
#      reached is a goal for the steps before it);
#   3. `features` computes the new frames' frozen features into the lake;
#   4. `nav train --init CURRENT --hindsight-run RUN` fine-tunes on every hindsight sample so
#      far, beside a replay of searching-expert data from generated scenes (never S1-S5);
#   5. `eval heldout` scores the new checkpoint and the shipped one on the 100 held-out
#      instructions, both with the run's memory as it stands, so the two curves differ only
#      in the policy.
# Not part of the tests; about 13 min a round on 2 cores.
#
#   bash scripts/recipes/hindsight-rounds.sh [OUT] [ROUNDS]     (default out/hindsight, 3)
#
# EPISODES (30 a round), SCENE (S1), STEPS (1500 a round), EVAL (100 instructions) change it.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-out/hindsight}
ROUNDS=${2:-3}
EPISODES=${EPISODES:-30}
SCENE=${SCENE:-S1}
STEPS=${STEPS:-1500}
EVAL=${EVAL:-100}
RUN=lifelong-$SCENE
if [ -n "${ALLDAYNAV_BIN:-}" ]; then
  BIN=$ALLDAYNAV_BIN
else
  export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/alldaynav/target}
  cargo build --profile tuned --workspace --bins
  BIN=$CARGO_TARGET_DIR/tuned/alldaynav
fi
mkdir -p "$OUT"
LAKE="$OUT/lake"
t0=$(date +%s)
step() { echo "== $(( ($(date +%s) - t0) / 60 )) min: $*"; }

# The replay: searching-expert episodes and perception pairs on generated scenes, once.
if [ ! -f "$OUT/replay/expert.bin" ]; then
  step "replay data (generated scenes)"
  mkdir -p "$OUT/replay"
  echo '{"first_scene_seed": 5000, "scenes": 40, "episodes_per_scene": 20}' > "$OUT/replay/expert.json"
  echo '{"first_scene_seed": 20000, "scenes": 30}' > "$OUT/replay/pairs.json"
  echo '{"first_scene_seed": 21000, "scenes": 30, "facing_share": 0.3, "near_share": 0.55, "near_radius_m": 2.5, "near_max_turn_deg": 100.0}' > "$OUT/replay/pairs-near.json"
  "$BIN" nav data --out "$OUT/replay/expert.bin" --config "$OUT/replay/expert.json"
  "$BIN" nav pairs --out "$OUT/replay/pairs.bin" --config "$OUT/replay/pairs.json"
  "$BIN" nav pairs --out "$OUT/replay/pairs-near.bin" --config "$OUT/replay/pairs-near.json"
fi
cat > "$OUT/train.json" <<EOF
{"train": {"segments": 16, "segment_len": 8, "pair_samples": 128, "hindsight_segments": 16,
           "hindsight_segment_len": 8, "lr": 2e-4, "warmup_steps": 50, "steps": $STEPS,
           "log_every": 250}}
EOF

SHIPPED=data_samples/models/nav-policy
CURRENT=$SHIPPED
CURVE="$OUT/curve.csv"
echo "round,episodes,checkpoint,sr_gt,spl,length,shipped_sr_gt,shipped_spl,shipped_length" > "$CURVE"
score() { # DIR -> "sr_gt spl length" from score.json
  python3 -c "import json,sys; s=json.load(open(sys.argv[1]+'/score.json')); print(s['sr_gt'], s['spl'], s['mean_length'])" "$1"
}
for r in $(seq 1 "$ROUNDS"); do
  n=$((r * EPISODES))
  step "round $r: explore to $n episodes with $CURRENT"
  "$BIN" --lake "$LAKE" run --scene "$SCENE" --episodes "$n" --policy nav --nav-policy "$CURRENT" \
    --no-learn --eval-instructions 5 --out "$OUT/run-r$r"
  step "round $r: relabel and features"
  "$BIN" --lake "$LAKE" relabel --run "$RUN"
  "$BIN" --lake "$LAKE" features --run "$RUN"
  step "round $r: fine-tune from $CURRENT"
  "$BIN" --lake "$LAKE" nav train --init "$CURRENT" --hindsight-run "$RUN" \
    --data "$OUT/replay/expert.bin" --pairs "$OUT/replay/pairs.bin,$OUT/replay/pairs-near.bin" \
    --config "$OUT/train.json" --out "$OUT/round$r" > "$OUT/round$r.log"
  tail -1 "$OUT/round$r.log"
  CURRENT=$OUT/round$r
  step "round $r: held-out evaluation ($EVAL instructions), round $r's checkpoint and the shipped one"
  "$BIN" --lake "$LAKE" eval heldout --scene "$SCENE" --run "$RUN" --checkpoint "$CURRENT" \
    --instructions "$EVAL" --out "$OUT/eval-r$r"
  "$BIN" --lake "$LAKE" eval heldout --scene "$SCENE" --run "$RUN" --checkpoint "$SHIPPED" \
    --instructions "$EVAL" --out "$OUT/eval-r$r-shipped"
  read -r a b c <<< "$(score "$OUT/eval-r$r")"
  read -r d e f <<< "$(score "$OUT/eval-r$r-shipped")"
  echo "$r,$n,$CURRENT,$a,$b,$c,$d,$e,$f" >> "$CURVE"
done
step "done"
cat "$CURVE"
