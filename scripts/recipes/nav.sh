#!/usr/bin/env bash
# The feature policy's recipe (issue 43), end to end: the frozen encoder (SceneClip's grid
# projected by principal components, and StructNet trained on generated scenes to predict
# ranges), searching-expert episodes with DART-style noise, perception pairs, a first
# policy, its own rollouts labelled by the expert (one DAgger round), and the final policy
# trained from scratch on all of it. Only generated scenes (training_scene seeds 5000-5579,
# 7000-7059, 8000-8399, 9000-9039, 20000-20199, 21000-21299): never S1-S5, the large or the dynamic
# scene. About 70 min on 2 cores here for 2.1 M labelled steps; not part of the tests.
# Each step is an ordinary CLI call, so any of them can be rerun alone.
#
#   bash scripts/recipes/nav.sh [OUT]            (default out/nav)
#
# The result is OUT/nav-encoder and OUT/nav-policy; to ship them, copy both folders to
# data_samples/models/ (the policy refers to its encoder by hash, so they go together).
# QUICK=1 runs the same steps at toy sizes (a few minutes), to check the script itself.
# EXPERT_SCENES (580), ROLL_SCENES (400), STEPS1 (5000) and STEPS2 (10000) change the sizes.
# FIT_ENCODER=0 reuses data_samples/models/nav-encoder instead of fitting one.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-out/nav}
mkdir -p "$OUT"
if [ "${QUICK:-0}" = 1 ]; then
  EXPERT_SCENES=2; ROLL_SCENES=1; EPISODES=2; PAIR_SCENES=1; NEAR_SCENES=1
  STEPS1=20; STEPS2=20
  ENC_CFG='{"scenes": 2, "frames_per_scene": 40}'
  STRUCT_CFG='{"scenes": 3, "frames_per_scene": 20, "steps": 20, "held_out_scenes": 1}'
else
  EXPERT_SCENES=${EXPERT_SCENES:-580}; ROLL_SCENES=${ROLL_SCENES:-400}; EPISODES=20
  PAIR_SCENES=200; NEAR_SCENES=300
  STEPS1=${STEPS1:-5000}; STEPS2=${STEPS2:-10000}
  ENC_CFG='{}'; STRUCT_CFG='{}'
fi
# ALLDAYNAV_BIN: a built binary to use as it is (no build), e.g. a copy that a rebuild of the
# tree during the run cannot change.
if [ -n "${ALLDAYNAV_BIN:-}" ]; then
  BIN=$ALLDAYNAV_BIN
else
  export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/alldaynav/target}
  cargo build --profile tuned --workspace --bins
  BIN=$CARGO_TARGET_DIR/tuned/alldaynav
fi
t0=$(date +%s)
step() { echo "== $(( ($(date +%s) - t0) / 60 )) min: $*"; }

# 1. The frozen encoder.
if [ "${FIT_ENCODER:-1}" = 1 ]; then
  step "fit the encoder"
  echo "$ENC_CFG" > "$OUT/encoder-fit.json"
  echo "$STRUCT_CFG" > "$OUT/structural.json"
  "$BIN" nav fit-encoder --out "$OUT/nav-encoder" --scene-clip "$PWD/data_samples/models/scene-clip" \
    --config "$OUT/encoder-fit.json" --structural-config "$OUT/structural.json"
  ENC="$OUT/nav-encoder"
else
  ENC=data_samples/models/nav-encoder
fi

# 2. Searching-expert episodes (5% of steps start a run of random primitives; a quarter of
#    the starts within 3 m of the goal).
step "expert episodes on $EXPERT_SCENES scenes"
echo "{\"first_scene_seed\": 5000, \"scenes\": $EXPERT_SCENES, \"episodes_per_scene\": $EPISODES}" > "$OUT/expert.json"
"$BIN" nav data --out "$OUT/expert.bin" --config "$OUT/expert.json" --encoder "$ENC"

# 3. Perception pairs: views facing the goal object from 0.3-6 m, and views at the success
#    region's border from both sides (the stop head's data).
step "perception pairs"
echo "{\"first_scene_seed\": 20000, \"scenes\": $PAIR_SCENES}" > "$OUT/pairs.json"
"$BIN" nav pairs --out "$OUT/pairs.bin" --config "$OUT/pairs.json" --encoder "$ENC"
echo "{\"first_scene_seed\": 21000, \"scenes\": $NEAR_SCENES, \"facing_share\": 0.3, \"near_share\": 0.55, \"near_radius_m\": 2.5, \"near_max_turn_deg\": 100.0}" > "$OUT/pairs-near.json"
"$BIN" nav pairs --out "$OUT/pairs-near.bin" --config "$OUT/pairs-near.json" --encoder "$ENC"

# 4. The first policy.
TRAIN='"segments": 16, "segment_len": 8, "pair_samples": 128, "lr": 1e-3'
echo "{\"train\": {$TRAIN, \"steps\": $STEPS1}}" > "$OUT/train1.json"
step "train the first policy ($STEPS1 steps)"
"$BIN" nav train --data "$OUT/expert.bin" --pairs "$OUT/pairs.bin,$OUT/pairs-near.bin" \
  --out "$OUT/round1" --config "$OUT/train1.json" --encoder "$ENC"

# 5. DAgger: the first policy drives (no expert steps, no noise), the expert labels.
step "rollouts of the first policy on $ROLL_SCENES scenes"
echo "{\"first_scene_seed\": 8000, \"scenes\": $ROLL_SCENES, \"episodes_per_scene\": $EPISODES, \"expert_mix\": 0.0, \"noise\": 0.0, \"near_share\": 0.4}" > "$OUT/rollouts.json"
"$BIN" nav data --out "$OUT/rollouts.bin" --config "$OUT/rollouts.json" --policy "$OUT/round1" --encoder "$ENC"

# 6. The final policy, from scratch on everything.
echo "{\"train\": {$TRAIN, \"steps\": $STEPS2}}" > "$OUT/train2.json"
step "train the final policy ($STEPS2 steps)"
"$BIN" nav train --data "$OUT/expert.bin,$OUT/rollouts.bin" \
  --pairs "$OUT/pairs.bin,$OUT/pairs-near.bin" --out "$OUT/nav-policy" --config "$OUT/train2.json" \
  --encoder "$ENC"
step "done: $OUT/nav-encoder, $OUT/nav-policy"
