#!/usr/bin/env python3
"""JAX/XLA peer of `alldaynav bench nav-train-step`: NavNet's train step (the feature policy's
trainable part, pipeline/models/src/nav/net.rs) with the same shapes, losses and optimiser.

Per sample: goal and current frames as 48 cells of 64 numbers (cached features), each through
the projector (LayerNorm, Linear, GELU, Linear, + position); every current cell attends over
the goal's cells (correlation, softmax, matched goal), fused per cell; a readout by 4 learned
queries; the goal-cell head's probabilities as weights (mass, mean column and row, the cells'
features there); 64 history tokens (a frame's GAP with its pose and age) attended by 2
queries with the exp(-lambda age) bias; the residual trunk; heads for 74 primitives, stop,
distance, goal in view, goal pose and the per-cell goal mask. Losses: masked cross-entropy,
masked stop BCE (positives weighted 2), distance MSE, in-view BCE, masked pose MSE, per-cell
BCE; global-norm clipping and AdamW, as jobs/nav/src/train.rs.

The batch: `--segments` runs of `--segment-len` steps sharing a goal and their history
window, plus `--pairs` one-step samples without history, as the trainer's batches.

Protocol (as jax_train_step.py): prints {"ready": ...}, then for each `run N` line on stdin
runs N timed steps and prints {"ms_per_step": ..., "loss": ...}; `quit` ends it.
"""
import argparse
import json
import os
import sys
import time

parser = argparse.ArgumentParser()
parser.add_argument("--threads", type=int, default=2)
parser.add_argument("--segments", type=int, default=16)
parser.add_argument("--segment-len", type=int, default=8)
parser.add_argument("--pairs", type=int, default=128)
parser.add_argument("--config", default="{}", help="NavNetConfig fields as JSON")
args = parser.parse_args()
if args.threads == 1:
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

jax.config.update("jax_platform_name", "cpu")

cfg = {"cells": 48, "cell_dim": 64, "d_model": 32, "pool_queries": 4, "history_window": 64,
       "decay_lambda": 0.05, "history_queries": 2, "trunk_hidden": 256, "trunk_blocks": 3,
       "actions": 74}
cfg.update(json.loads(args.config))
N, F, d, P = cfg["cells"], cfg["cell_dim"], cfg["d_model"], cfg["pool_queries"]
H, Q, Z, V = cfg["history_window"], cfg["history_queries"], cfg["trunk_hidden"], cfg["actions"]
POSE, CTX, GEO = 5, 8, 3
S, L, PAIRS = args.segments, args.segment_len, args.pairs
B = S * L + PAIRS
G = S + PAIRS

key = jax.random.PRNGKey(0)


def linear(i, o):
    global key
    key, kw, kb = jax.random.split(key, 3)
    bound = 1.0 / (i ** 0.5)
    return {"w": jax.random.normal(kw, (o, i)) * (2.0 / i) ** 0.5,
            "b": jax.random.uniform(kb, (o,), minval=-bound, maxval=bound)}


def ln(n):
    return {"g": jnp.ones((n,)), "b": jnp.zeros((n,))}


trunk_in = P * d + 2 * d + Q * d + N + GEO + d + CTX
p = {
    "cell": {"norm": ln(F), "fc1": linear(F, d), "fc2": linear(d, d),
             "position": 0.02 * jax.random.normal(jax.random.PRNGKey(1), (N, d))},
    "query": linear(d, d), "key": linear(d, d), "fuse": linear(3 * d, d), "pool": linear(d, P),
    "hframe": linear(F, d), "hpose": linear(POSE, d), "hquery": linear(2 * d, Q * d),
    "trunk_in": linear(trunk_in, Z),
    "blocks": [{"norm": ln(Z), "fc1": linear(Z, Z), "fc2": linear(Z, Z)} for _ in range(cfg["trunk_blocks"])],
    "trunk_norm": ln(Z),
    "action": linear(Z, V), "stop": linear(Z, 1), "distance": linear(Z, 1), "visible": linear(Z, 1),
    "goal_pose": linear(Z, 4), "goal_cell": linear(d, 1),
}
cols, rows = 8, N // 8
cell_xy = jnp.array([[(c % cols + 0.5) / cols * 2 - 1, (c // cols + 0.5) / rows * 2 - 1] for c in range(N)])


def lin(l, x):
    return x @ l["w"].T + l["b"]


def layer_norm(l, x):
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / jnp.sqrt(v + 1e-5) * l["g"] + l["b"]


gelu = lambda x: jax.nn.gelu(x, approximate=True)  # noqa: E731  (candle's gelu)


def forward(p, goals, goal_index, current, hframes, hindex, hpose, hbias, context):
    def cells(x):
        return lin(p["cell"]["fc2"], gelu(lin(p["cell"]["fc1"], layer_norm(p["cell"]["norm"], x)))) + p["cell"]["position"]

    cur = cells(current)
    goal = cells(goals)[goal_index]
    q, k = lin(p["query"], cur), lin(p["key"], goal)
    corr = q @ k.transpose(0, 2, 1) / d ** 0.5
    matched = jax.nn.softmax(corr, -1) @ goal
    fused = gelu(lin(p["fuse"], jnp.concatenate([cur, matched, cur * matched], -1)))
    lse = jax.scipy.special.logsumexp(corr, -1)
    scores = lin(p["pool"], fused).transpose(0, 2, 1)
    pooled = (jax.nn.softmax(scores, -1) @ fused).reshape(B, -1)
    goal_mean, cur_mean = goal.mean(1), cur.mean(1)
    cell_logits = lin(p["goal_cell"], fused)[..., 0]
    pr = jax.nn.sigmoid(cell_logits)
    mass = pr.sum(1, keepdims=True)
    w = pr / (mass + 1e-3)
    geometry = jnp.concatenate([mass / N, w @ cell_xy], 1)
    there = (w[:, None, :] @ cur)[:, 0]
    tokens = lin(p["hframe"], hframes)[hindex].reshape(B, H, d)
    tokens = gelu(tokens + lin(p["hpose"], hpose))
    hq = lin(p["hquery"], jnp.concatenate([goal_mean, cur_mean], 1)).reshape(B, Q, d)
    logits = hq @ tokens.transpose(0, 2, 1) / d ** 0.5 + hbias[:, None, :]
    hist = (jax.nn.softmax(logits, -1) @ tokens).reshape(B, -1)
    z = jnp.concatenate([pooled, goal_mean, cur_mean, hist, lse, geometry, there, context], 1)
    z = gelu(lin(p["trunk_in"], z))
    for blk in p["blocks"]:
        z = z + lin(blk["fc2"], gelu(lin(blk["fc1"], layer_norm(blk["norm"], z))))
    z = layer_norm(p["trunk_norm"], z)
    return (lin(p["action"], z), lin(p["stop"], z)[:, 0], lin(p["distance"], z)[:, 0],
            lin(p["visible"], z)[:, 0], lin(p["goal_pose"], z), cell_logits)


def bce(logit, y, pos_weight=1.0):
    return (1 - y) * logit + (1 + (pos_weight - 1) * y) * jax.nn.softplus(-logit)


def loss_fn(p, inputs, t):
    a, st, dist, vis, pose, cl = forward(p, *inputs)
    logp = jax.nn.log_softmax(a, -1)
    picked = jnp.take_along_axis(logp, t["action"][:, None], 1)[:, 0]
    ce = -(picked * t["action_mask"]).sum() / jnp.maximum(t["action_mask"].sum(), 1.0)
    stop = (bce(st, t["stop"], 2.0) * t["stop_mask"]).sum() / jnp.maximum(t["stop_mask"].sum(), 1.0)
    dmse = ((dist - t["distance"]) ** 2).mean()
    v = bce(vis, t["visible"]).mean()
    xy = (((pose - t["goal_pose"]) ** 2).sum(1) * t["pose_mask"]).sum() / jnp.maximum(t["pose_mask"].sum(), 1.0)
    c = bce(cl, t["cells"]).mean()
    return ce + c + stop + 0.25 * dmse + 0.25 * v + 0.25 * xy


opt = optax.chain(optax.clip_by_global_norm(1.0),
                  optax.adamw(1e-3, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.01))
opt_state = opt.init(p)


def step(p, opt_state, inputs, t):
    loss, grads = jax.value_and_grad(loss_fn)(p, inputs, t)
    updates, opt_state = opt.update(grads, opt_state, p)
    return optax.apply_updates(p, updates), opt_state, loss


step = jax.jit(step, donate_argnums=(0, 1))

# Inputs with the trainer's layout: a segment's samples share its goal and its window's frames.
ks = jax.random.split(jax.random.PRNGKey(2), 8)
U = 1 + S * (H + L) + PAIRS
goal_index = jnp.array([s for s in range(S) for _ in range(L)] + [S + i for i in range(PAIRS)], dtype=jnp.int32)
hindex, hbias = [], []
for s in range(S):
    base = 1 + s * (H + L)
    for j in range(L):
        for h in range(H):
            hindex.append(base + j + h)
            hbias.append(float(jnp.exp(-cfg["decay_lambda"] * (H - h))))
for _ in range(PAIRS):
    hindex.extend([0] * H)
    hbias.extend([-1e9] * H)
inputs = (
    jax.random.normal(ks[0], (G, N, F)),
    goal_index,
    jax.random.normal(ks[1], (B, N, F)),
    jax.random.normal(ks[2], (U, F)),
    jnp.array(hindex, dtype=jnp.int32),
    jax.random.normal(ks[3], (B, H, POSE)),
    jnp.array(hbias, dtype=jnp.float32).reshape(B, H),
    jax.random.normal(ks[4], (B, CTX)),
)
targets = {
    "action": jax.random.randint(ks[5], (B,), 0, V),
    "action_mask": jnp.array([1.0] * (S * L) + [0.0] * PAIRS),
    "stop": (jax.random.uniform(ks[6], (B,)) < 0.1).astype(jnp.float32),
    "stop_mask": jnp.ones((B,)),
    "distance": jax.random.uniform(ks[7], (B,)),
    "visible": (jax.random.uniform(ks[6], (B,)) < 0.3).astype(jnp.float32),
    "goal_pose": jax.random.normal(ks[7], (B, 4)),
    "pose_mask": jnp.ones((B,)),
    "cells": jax.random.uniform(ks[5], (B, N)),
}

state = step(p, opt_state, inputs, targets)
state[2].block_until_ready()
state = state[:2]
print(json.dumps({"ready": True, "jax": jax.__version__, "devices": str(jax.devices()), "batch": B}), flush=True)

for line in sys.stdin:
    cmd = line.split()
    if not cmd or cmd[0] == "quit":
        break
    n = int(cmd[1])
    t0 = time.perf_counter()
    for _ in range(n):
        *state, loss = step(*state, inputs, targets)
    loss.block_until_ready()
    dt = time.perf_counter() - t0
    print(json.dumps({"ms_per_step": dt * 1e3 / n, "loss": float(loss)}), flush=True)
