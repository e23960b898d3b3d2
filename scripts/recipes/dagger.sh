#!/usr/bin/env bash
# The shipped policy's recipe (the detached-stop-head and DAgger recipe of 2026-12-18 at the
# sizes of 2026-12-21; BENCHMARKS.md, "Three times the scenes and the steps"), end to end on
# a fresh lake: pursuit-expert data on 48 generated scenes, 5,000 pretraining steps of
# independent samples with hindsight goals, two rounds of policy rollouts labelled by the
# expert on 24 scenes, 1,500 fine-tuning steps on them (`dag-b`, shipped 2026-12-21 to
# 2026-12-23), then a third round (2026-12-23, shipped since): `dag-b`'s own rollouts from
# starts within 8 m on 24 more scenes, in a lake of their own beside the expert data, and
# 2,000 steps from `dag-b` on them (`dag-g`); the near-start evaluation on S1-S5 with the
# blind baselines after each. About 56 + 45 min on 2 cores here. Not part of the tests. Each
# step is an ordinary CLI call, so any of them can be rerun alone.
#
#   bash scripts/recipes/dagger.sh [LAKE] [OUT]     (round 3's lake is LAKE-r3)
#
# QUICK=1 runs the same steps at toy sizes (a minute or two), to check the script itself.
# SCENES (48), ROLL_SCENES (24), PRE (5000), MID (1500) and FT (1500) change the sizes: the
# generated scenes of the expert data and of each rollout round, the pretraining steps, the
# step of the first round's policy and the fine-tuning steps. The checkpoint shipped before
# 2026-12-21 had SCENES=16 ROLL_SCENES=16 PRE=1500 MID=500 FT=500.
set -euo pipefail
cd "$(dirname "$0")/../.."
LAKE=${1:-out/dagger/lake}
OUT=${2:-out/dagger}
mkdir -p "$OUT"
if [ "${QUICK:-0}" = 1 ]; then
  SIZE='"scenes": 1, "episodes_per_scene": 4'; ROLL='"scenes": 1, "episodes_per_scene": 2, "max_steps": 20'
  ROLL3=$ROLL
  PRE=4; MID=2; FT=2; FT3=2; EVAL_EPISODES=1
else
  # The shipped checkpoint's sizes.
  SCENES=${SCENES:-48}; ROLL_SCENES=${ROLL_SCENES:-24}
  SIZE="\"scenes\": $SCENES, \"episodes_per_scene\": 40"
  ROLL="\"scenes\": $ROLL_SCENES, \"episodes_per_scene\": 10, \"max_steps\": 100"
  ROLL3="\"scenes\": $ROLL_SCENES, \"episodes_per_scene\": 8, \"max_steps\": 150"
  PRE=${PRE:-5000}; MID=${MID:-1500}; FT=${FT:-1500}; FT3=${FT3:-2000}; EVAL_EPISODES=20
fi
ckpt() { printf '%s-s%06d' "$1" "$2"; }
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/alldaynav/target}
# `--workspace`, as scripts/run-main.sh builds: `-p` can rebuild the dependencies under other
# features on a target the tests built.
cargo build --profile tuned --workspace --bins
BIN=$CARGO_TARGET_DIR/tuned/alldaynav
run() { "$BIN" --lake "$LAKE" "$@"; }

# The policy as the rollouts and the evaluation run it: no history (it trained on none).
POLICY='{"early_fusion": true, "history_window": 0, "stop_head": "detached"}'
policy_dir() { # checkpoint id [lake] -> folder
  mkdir -p "$OUT/pol-$1"
  cp "${2:-$LAKE}/checkpoints/$1.safetensors" "$OUT/pol-$1/model.safetensors"
  echo "$POLICY" > "$OUT/pol-$1/config.json"
}
# Independent samples over the whole snapshot (one group holds every episode), no history,
# hindsight goals 3-12 steps ahead, no augmentation.
COMMON='"episodes_per_group": 100000, "steps_per_group": 100000, "segments": 64,
 "segment_len": 1, "train_history": 0, "warmup_steps": 50, "hindsight_share": 1.0,
 "hindsight_min_steps": 3, "hindsight_max_steps": 12, "approach_share": 0.0,
 "augment": {"probability": 0.0}, "policy": {"early_fusion": true, "stop_head": "detached"}'

echo "{\"expert_lookahead_m\": 0.8, $SIZE}" > "$OUT/data.json"
run pretrain-data --config "$OUT/data.json"

echo "{\"run_id\": \"stop-det\", \"steps\": $PRE, \"walk_share\": 0.0, \"checkpoint_every\": $MID, $COMMON}" \
  > "$OUT/stop-det.json"
run pretrain --config "$OUT/stop-det.json" --threads 2

# Two rounds of rollouts, by the policy after 500 and after 1,500 steps.
for round in "dagger $(ckpt stop-det $MID) 11" "dagger2 $(ckpt stop-det $PRE) 12"; do
  read -r prefix from seed <<< "$round"
  policy_dir "$from"
  cat > "$OUT/$prefix.json" <<EOF
{"expert_lookahead_m": 0.8, "prefix": "$prefix", "seed": $seed, $ROLL, "rollout_share": 1.0,
 "rollout_policy": "$OUT/pol-$from", "rollout_max_start_m": 3.0}
EOF
  run pretrain-data --config "$OUT/$prefix.json"
done

echo "{\"run_id\": \"dag-b\", \"from\": \"dagger2\", \"init_from\": \"$(ckpt stop-det $PRE)\",
 \"steps\": $FT, \"lr\": 5e-4, \"walk_share\": 0.6, \"checkpoint_every\": $FT, $COMMON}" \
  > "$OUT/dag-b.json"
run pretrain --config "$OUT/dag-b.json" --threads 2
policy_dir "$(ckpt dag-b $FT)"

run eval policy --checkpoint "$OUT/pol-$(ckpt dag-b $FT)" --episodes $EVAL_EPISODES --workers 2 --no-lake \
  --max-start-distance 3 --baselines true --out "$OUT/eval-dag-b"

# Round 3: rollouts by `dag-b` itself, from starts within 8 m (most goals out of view, as in
# issue 7's protocol), up to 150 steps, on the 24 scenes after the expert data's, in a lake
# holding the expert data and these rollouts only; then 2,000 steps from `dag-b` at lr 3e-4.
LAKE3=$LAKE-r3
run3() { "$BIN" --lake "$LAKE3" "$@"; }
run3 pretrain-data --config "$OUT/data.json"
cat > "$OUT/dagger3.json" <<EOF
{"expert_lookahead_m": 0.8, "prefix": "dagger3", "seed": 13, "first_scene_seed": 2048, $ROLL3,
 "rollout_share": 1.0, "rollout_policy": "$OUT/pol-$(ckpt dag-b $FT)", "rollout_max_start_m": 8.0}
EOF
run3 pretrain-data --config "$OUT/dagger3.json"
echo "{\"run_id\": \"dag-g\", \"from\": \"dagger3\",
 \"init_from\": \"$OUT/pol-$(ckpt dag-b $FT)/model.safetensors\", \"steps\": $FT3, \"lr\": 3e-4,
 \"walk_share\": 0.6, \"checkpoint_every\": $FT3, $COMMON}" > "$OUT/dag-g.json"
run3 pretrain --config "$OUT/dag-g.json" --threads 2
policy_dir "$(ckpt dag-g $FT3)" "$LAKE3"
run3 eval policy --checkpoint "$OUT/pol-$(ckpt dag-g $FT3)" --episodes $EVAL_EPISODES \
  --workers 2 --no-lake --max-start-distance 3 --baselines true --out "$OUT/eval-dag-g"
