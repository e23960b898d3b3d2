#!/usr/bin/env python3
"""Summary of `scripts/bench/ambiguous_retrieval.sh`: memory selection accuracy (goal inside a
ground-truth region) on the standard held-out set and on the complex ambiguous set, by
ambiguity kind, per scene and pooled."""
import json
import sys
from pathlib import Path

out, method, scenes = Path(sys.argv[1]), sys.argv[2], sys.argv[3].split(",")
kinds = ["underspecified", "either_or", "exclusion", "distractor", "constrained"]


def load(scene, which):
    p = out / f"{scene}-{which}" / "results.json"
    return json.loads(p.read_text()) if p.exists() else None


def acc(outcomes, key="memory_correct"):
    return sum(o[key] for o in outcomes) / max(1, len(outcomes))


print(f"Memories built by the `{method}` runs; selection by the built-in VLM over the whole memory.\n")
print("| scene | memory entries | standard (100) | ambiguous (n) | " + " | ".join(kinds) + " | ambiguous, hybrid |")
print("|---|---|---|---|" + "---|" * len(kinds) + "---|")
pooled_std, pooled_amb = [], []
for s in scenes:
    std, amb = load(s, "standard"), load(s, "ambiguous")
    if std is None or amb is None:
        continue
    pooled_std += std["outcomes"]
    pooled_amb += amb["outcomes"]
    by = [acc([o for o in amb["outcomes"] if o["category"] == k]) for k in kinds]
    counts = [sum(1 for o in amb["outcomes"] if o["category"] == k) for k in kinds]
    cells = [f"{a:.2f} ({n})" for a, n in zip(by, counts)]
    print(f"| {s} | {std['memory_size']} | {acc(std['outcomes']):.2f} | {acc(amb['outcomes']):.2f} ({len(amb['outcomes'])}) | "
          + " | ".join(cells) + f" | {acc(amb['outcomes'], 'hybrid_correct'):.2f} |")
by = [acc([o for o in pooled_amb if o["category"] == k]) for k in kinds]
counts = [sum(1 for o in pooled_amb if o["category"] == k) for k in kinds]
print(f"| all | | {acc(pooled_std):.2f} | {acc(pooled_amb):.2f} ({len(pooled_amb)}) | "
      + " | ".join(f"{a:.2f} ({n})" for a, n in zip(by, counts)) + f" | {acc(pooled_amb, 'hybrid_correct'):.2f} |")
