#!/usr/bin/env python3
"""JAX/XLA peer of `alldaynav bench train-step`: the same MLP, loss and AdamW step.

Started once by the Rust bench, it reads commands on stdin so the two can alternate in one run
without paying JAX's start-up and compilation again:
    run N     -> {"ms_per_step": ..., "loss": ...}   (N timed steps after the first compile)
    quit
Threads: `--threads 1` turns off XLA's multi-threaded Eigen kernels; the bench also pins the
process to as many cores with taskset.
Set-up: `pip install jax optax` (scripts/bench/setup.sh).
"""
import argparse
import json
import os
import sys
import time

parser = argparse.ArgumentParser()
parser.add_argument("--sizes", default="280,256,256,256,1")
parser.add_argument("--batch", type=int, default=256)
parser.add_argument("--threads", type=int, default=1)
args = parser.parse_args()
if args.threads == 1:
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

jax.config.update("jax_platform_name", "cpu")
sizes = [int(s) for s in args.sizes.split(",")]
key = jax.random.PRNGKey(0)
params = []
for i, o in zip(sizes[:-1], sizes[1:]):
    key, kw, kb = jax.random.split(key, 3)
    bound = 1.0 / (i ** 0.5)
    # [out, in] as candle's Linear, so the matmul shapes are the same as ours.
    params.append((jax.random.uniform(kw, (o, i), minval=-bound, maxval=bound),
                   jax.random.uniform(kb, (o,), minval=-bound, maxval=bound)))


def forward(params, x):
    h = x
    for n, (w, b) in enumerate(params):
        h = h @ w.T + b
        if n + 1 < len(params):
            h = jax.nn.relu(h)
    return h


def loss_fn(params, x, y):
    return jnp.mean((forward(params, x) - y) ** 2)


opt = optax.adamw(1e-3, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.01)
opt_state = opt.init(params)


def step(params, opt_state, x, y):
    loss, grads = jax.value_and_grad(loss_fn)(params, x, y)
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


step = jax.jit(step, donate_argnums=(0, 1))
key, kx, ky = jax.random.split(key, 3)
x = jax.random.uniform(kx, (args.batch, sizes[0]), minval=-1.0, maxval=1.0)
y = jax.random.uniform(ky, (args.batch, sizes[-1]), minval=-1.0, maxval=1.0)
params, opt_state, loss = step(params, opt_state, x, y)
loss.block_until_ready()
print(json.dumps({"ready": True, "jax": jax.__version__, "devices": str(jax.devices())}), flush=True)

for line in sys.stdin:
    cmd = line.split()
    if not cmd or cmd[0] == "quit":
        break
    n = int(cmd[1])
    t0 = time.perf_counter()
    for _ in range(n):
        params, opt_state, loss = step(params, opt_state, x, y)
    loss.block_until_ready()
    dt = time.perf_counter() - t0
    print(json.dumps({"ms_per_step": dt * 1e3 / n, "loss": float(loss)}), flush=True)
