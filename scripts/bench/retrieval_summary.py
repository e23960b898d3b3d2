#!/usr/bin/env python3
"""Summary of `alldaynav eval retrieval` reports (results.json per scene folder): accuracy by
category, fallback against memory size, and the reliability table pooled over the scenes."""
import json
import sys
from pathlib import Path

out = Path(sys.argv[1])
scenes = ["S1", "S2", "S3", "S4", "S5", "large", "dynamic"]
cats = ["object", "functional", "spatial", "compositional", "temporal"]
results = {s: json.loads((out / s / "results.json").read_text()) for s in scenes if (out / s / "results.json").exists()}

print("## Memory selection accuracy on the held-out sets (goal inside a ground-truth region)\n")
print("| scene | memory entries | " + " | ".join(cats) + " | all | hybrid (with gallery) |")
print("|---|---|" + "---|" * len(cats) + "---|---|")
for s, r in results.items():
    row = [f"{r['by_category'][c][1]:.2f}" for c in cats]
    print(f"| {s} | {r['memory_size']} | " + " | ".join(row) + f" | {r['memory_accuracy']:.2f} | {r['hybrid_accuracy']:.2f} |")
n = sum(len(r["outcomes"]) for r in results.values())
pooled = [sum(o["memory_correct"] for r in results.values() for o in r["outcomes"] if o["category"] == c) /
          max(1, sum(1 for r in results.values() for o in r["outcomes"] if o["category"] == c)) for c in cats]
allacc = sum(o["memory_correct"] for r in results.values() for o in r["outcomes"]) / max(1, n)
hyb = sum(o["hybrid_correct"] for r in results.values() for o in r["outcomes"]) / max(1, n)
print("| all scenes | | " + " | ".join(f"{p:.2f}" for p in pooled) + f" | {allacc:.2f} | {hyb:.2f} |\n")
wrong = [o for r in results.values() for o in r["outcomes"] if not o["memory_correct"]]
replaced = [o for o in wrong if o.get("memory_revision", 0) > 0]
print(f"Of {len(wrong)} wrong selections, {len(replaced)} chose an entry whose image had been replaced")
print("(the paper keeps the caption d_j when it replaces the image, so the caption can name what the")
print("new image no longer shows).\n")

print("## Gallery fallback against memory size (share of held-out instructions)\n")
sizes = sorted({p["memory_size"] for r in results.values() for p in r["fallback"]})
print("| scene | " + " | ".join(f"fallback at {k}" for k in ["0", "5", "10", "15", "20", "30", "50", "100", "150"]) + " |")
print("|---|" + "---|" * 9)
for s, r in results.items():
    cells = [f"{p['fallback_rate']:.2f} ({p['memory_size']})" for p in r["fallback"]]
    cells += ["-"] * (9 - len(cells))  # sizes the memory never reached
    print(f"| {s} | " + " | ".join(cells) + " |")
print("\nCells: fallback rate (memory entries at that version). Sparse fallbacks follow max(0, 1 - |M|/20);")
print("the rest are low-confidence (< 0.6) selections.\n")

print("## Reliability of the selection confidence, pooled over the scenes\n")
pairs = [(o["confidence"], o["memory_correct"]) for r in results.values() for o in r["outcomes"]]
print("| stated confidence | instructions | mean confidence | accuracy |\n|---|---|---|---|")
ece = 0.0
for k in range(5):
    lo, hi = k / 5, (k + 1) / 5
    b = [p for p in pairs if lo <= p[0] < hi or (k == 4 and p[0] == 1.0)]
    if b:
        mc = sum(p[0] for p in b) / len(b)
        acc = sum(p[1] for p in b) / len(b)
        ece += len(b) / len(pairs) * abs(mc - acc)
        print(f"| {lo:.1f}-{hi:.1f} | {len(b)} | {mc:.2f} | {acc:.2f} |")
    else:
        print(f"| {lo:.1f}-{hi:.1f} | 0 | - | - |")
print(f"\nExpected calibration error: {ece:.3f} over {len(pairs)} instructions.")
