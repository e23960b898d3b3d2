#!/usr/bin/env python3
"""The numpy peer of `alldaynav bench memory-lookup`: top-1 cosine over the same vectors.

Reads the raw little-endian f32 files that `alldaynav bench memory-lookup --export-vectors DIR`
writes (vectors-N.f32, queries-N.f32; unit rows of DIM floats) and times a brute force in
memory, one query at a time, as the memory update asks: p50 / p99 / mean in ms.

Usage: memory_lookup_numpy.py DIR [--dim 256]
"""
import argparse
import glob
import json
import os
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--dim", type=int, default=256)
    args = ap.parse_args()
    out = []
    for path in sorted(glob.glob(os.path.join(args.dir, "vectors-*.f32")), key=lambda p: int(p.split("-")[-1][:-4])):
        n = int(path.split("-")[-1][:-4])
        vectors = np.fromfile(path, dtype="<f4").reshape(n, args.dim)
        queries = np.fromfile(os.path.join(args.dir, f"queries-{n}.f32"), dtype="<f4").reshape(-1, args.dim)
        times = []
        for q in queries:
            t = time.perf_counter()
            int(np.argmax(vectors @ q))
            times.append((time.perf_counter() - t) * 1e3)
        times.sort()
        pick = lambda p: times[min(len(times) - 1, round((len(times) - 1) * p))]
        out.append({"entries": n, "mode": "numpy", "p50_ms": pick(0.5), "p99_ms": pick(0.99),
                    "mean_ms": sum(times) / len(times)})
        print(f"{n:>9}  numpy    {pick(0.5):9.3f} {pick(0.99):9.3f} {sum(times) / len(times):9.3f}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
