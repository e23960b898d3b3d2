#!/usr/bin/env python3
"""BLIS 0.9's small-matrix ("sup") path against its packed path, by product shape and storage.

For each `MxNxK` shape and each storage of A and B (r: row-stored, c: column-stored, as the
fast MLP's strides give them), one thread, the best of 3 rounds of 30 products, both paths
through the same `bli_sgemm_ex` call our `alldaynav_models::blas` makes, with the runtime
object's `l3_sup` flag set or cleared. Prints `sup/packed` milliseconds. The rule in
`blas::blis::small_matrix_path` (packed for a column-stored A with every size 128 or more)
came from this table (BENCHMARKS.md, "The small-matrix path off for column-stored A").

Usage: OMP_WAIT_POLICY=PASSIVE python3 scripts/bench/blis_sup_grid.py 256x256x256,128x256x256
Needs numpy and Debian's libblis4-openmp (scripts/setup.sh installs it); BLIS 0.9 only (its
`rntm_t` layout, checked by size).
"""

import ctypes
import sys
import time

import numpy as np

LIB = "/usr/lib/x86_64-linux-gnu/blis-openmp/libblis.so.4"
Dim = ctypes.c_int64


class Runtime(ctypes.Structure):
    """BLIS 0.9's rntm_t (88 bytes), as `blas.rs` mirrors it."""

    _fields_ = [
        ("auto_factor", ctypes.c_bool),
        ("num_threads", Dim),
        ("thrloop", Dim * 6),
        ("pack_a", ctypes.c_bool),
        ("pack_b", ctypes.c_bool),
        ("l3_sup", ctypes.c_bool),
        ("sba_pool", ctypes.c_void_p),
        ("pba", ctypes.c_void_p),
    ]


def main() -> None:
    blis = ctypes.CDLL(LIB)
    blis.bli_info_get_version_str.restype = ctypes.c_char_p
    version = blis.bli_info_get_version_str().decode()
    if not version.startswith("0.9") or ctypes.sizeof(Runtime) != 88:
        sys.exit(f"{LIB} is BLIS {version}; this script knows 0.9's runtime object only")
    gemm = blis.bli_sgemm_ex
    gemm.argtypes = [ctypes.c_uint, ctypes.c_uint, Dim, Dim, Dim, ctypes.c_void_p]
    gemm.argtypes += [ctypes.c_void_p, Dim, Dim, ctypes.c_void_p, Dim, Dim, ctypes.c_void_p]
    gemm.argtypes += [ctypes.c_void_p, Dim, Dim, ctypes.c_void_p, ctypes.c_void_p]
    one, zero = ctypes.c_float(1.0), ctypes.c_float(0.0)
    rng = np.random.default_rng(0)

    def time_product(m, n, k, a_col, b_col, sup):
        a = rng.random(m * k + 8, dtype=np.float32)
        b = rng.random(k * n + 8, dtype=np.float32)
        c = np.zeros(m * n, np.float32)
        a_rs, a_cs = (1, m) if a_col else (k, 1)
        b_rs, b_cs = (1, k) if b_col else (n, 1)
        rt = Runtime(True, 1, (Dim * 6)(*[-1] * 6), False, False, sup, None, None)
        args = (0, 0, m, n, k, ctypes.byref(one), a.ctypes.data, a_rs, a_cs, b.ctypes.data)
        args += (b_rs, b_cs, ctypes.byref(zero), c.ctypes.data, n, 1, None, ctypes.byref(rt))
        for _ in range(5):
            gemm(*args)
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            for _ in range(30):
                gemm(*args)
            best = min(best, (time.perf_counter() - t) / 30)
        return best * 1e3

    shapes = [tuple(int(x) for x in s.split("x")) for s in sys.argv[1].split(",")]
    print(f"BLIS {version}; ms per product, sup/packed; storage of A then B")
    for m, n, k in shapes:
        cells = []
        for a_col, b_col in [(0, 0), (0, 1), (1, 0), (1, 1)]:
            on = time_product(m, n, k, a_col, b_col, True)
            off = time_product(m, n, k, a_col, b_col, False)
            cells.append(f"{'rc'[a_col]}{'rc'[b_col]} {on:.3f}/{off:.3f}")
        print(f"{m}x{n}x{k}: " + "  ".join(cells), flush=True)


if __name__ == "__main__":
    main()
