#!/usr/bin/env bash
# The main command of the README: set-up, build, then the main job on the embedded default (a
# local lake folder ./lake, the built-in simulator): a short lifelong run on S1 with its
# report in out/run/lifelong-S1. It walks with the feature policy (data_samples/models/
# nav-policy), which has no online learner yet, so the run's gains are the memory's: held-out
# SR with the run's own retrieved goals beside SR with ground-truth goal images (the policy
# alone). Arguments replace the defaults and go to `alldaynav run` (e.g. the paper's loop with
# the VLA policy and CQL + BC online: `scripts/run-main.sh --scene S1 --episodes 30`); a run
# already in the lake resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
# `--workspace`, not `-p alldaynav`: the same features as the test build, so after the tests
# nothing is rebuilt (with `-p`, 11 minutes of lance, datafusion and polars again here).
cargo build --profile tuned --workspace --bins
link_alldaynav
if [ $# -eq 0 ]; then
    set -- --scene S1 --episodes 30 --eval-instructions 20 --policy nav --no-learn --eval-policy-alone
fi
exec "$CARGO_TARGET_DIR/tuned/alldaynav" --lake "${ALLDAYNAV_LAKE:-./lake}" run "$@"
