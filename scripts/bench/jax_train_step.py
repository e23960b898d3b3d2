#!/usr/bin/env python3
"""JAX/XLA peer of `alldaynav bench train-step`: the same net, loss and optimiser step.

`--net critic`: the ReLU MLP with MSE and AdamW. `--net policy`: the tiny policy's
pretraining step (jobs/src/pretrain.rs `batch_loss`, pipeline/models/src/policy.rs): dual
patch encoders on centred pixels and their gradients, projector, 64 goal + 64 current + 4
pooled tokens per history frame + a readout token with the exp(-lambda age) key bias, pre-norm
blocks (the last for the readout token alone), the residual head, waypoint MSE + weighted stop
BCE, global-norm clipping and AdamW; the segment layout's frames each encoded once, those
only ever seen as history under stop_gradient.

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
parser.add_argument("--net", default="critic", choices=["critic", "policy"])
parser.add_argument("--segments", type=int, default=8)
parser.add_argument("--segment-len", type=int, default=8)
parser.add_argument("--history", type=int, default=64)
parser.add_argument("--policy-config", default="{}")
parser.add_argument("--stop-weight", type=float, default=1.0)
parser.add_argument("--stop-pos-weight", type=float, default=4.0)
args = parser.parse_args()
if args.threads == 1:
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

jax.config.update("jax_platform_name", "cpu")


def critic_step():
    """The critic MLP: returns (step, state, batch)."""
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
    return step, (params, opt_state), (x, y)


def policy_step():
    """The tiny policy's pretraining step: returns (step, state, batch)."""
    cfg = {"image_width": 128, "image_height": 96, "grid": 8, "semantic_dim": 96,
           "structural_dim": 32, "d_model": 64, "layers": 2, "heads": 4, "mlp_ratio": 2,
           "decay_lambda": 0.05, "head_hidden": 128, "head_layers": 4, "waypoints": 8,
           "early_fusion": False, "stop_head": "shared"}
    cfg.update(json.loads(args.policy_config))
    if cfg.get("goal_correlation") or cfg.get("head_reads_current"):
        sys.exit("the JAX peer has no goal_correlation or head_reads_current")
    fusion, stop_head = cfg["early_fusion"], cfg["stop_head"]
    g, d, heads = cfg["grid"], cfg["d_model"], cfg["heads"]
    ph, pw = cfg["image_height"] // g, cfg["image_width"] // g
    patch = 3 * ph * pw
    sd, st, k = cfg["semantic_dim"], cfg["structural_dim"], cfg["waypoints"]
    key = jax.random.PRNGKey(0)

    def linear(i, o):
        nonlocal key
        key, kw = jax.random.split(key)
        bound = 1.0 / (i ** 0.5)
        return {"w": jax.random.uniform(kw, (o, i), minval=-bound, maxval=bound),
                "b": jnp.zeros((o,))}

    def ln():
        return {"g": jnp.ones((d,)), "b": jnp.zeros((d,))}

    def emb(n):
        nonlocal key
        key, ke = jax.random.split(key)
        return 0.02 * jax.random.normal(ke, (n, d))

    def conv(i, o):  # stored as ours: [out, in * 9], uniform in 1/sqrt(fan-in) like `linear`
        return linear(9 * i, o)

    hh = cfg["head_hidden"]
    channels = [6, 32, 64, 128, 128]
    p = {
        "sem": [linear(patch, sd), linear(sd, sd)],
        "st": [linear(2 * patch, st), linear(st, st)],
        "proj": [linear(sd + st, d), linear(d, d)], "proj_ln": ln(),
        "position": emb(g * g), "token_type": emb(4), "quadrant": emb(4), "readout": emb(1),
        "blocks": [{"ln1": ln(), "qkv": linear(d, 3 * d), "out": linear(d, d), "ln2": ln(),
                    "fc1": linear(d, cfg["mlp_ratio"] * d), "fc2": linear(cfg["mlp_ratio"] * d, d)}
                   for _ in range(cfg["layers"])],
        "final_ln": ln(),
        "head": [linear(d, hh)] + [linear(hh, hh) for _ in range(max(cfg["head_layers"], 2) - 2)]
                + [linear(hh, 3 * k + (1 if stop_head == "shared" else 0))],
    }
    if fusion:
        p["fusion"] = {"conv": [conv(channels[i], channels[i + 1]) for i in range(4)],
                       "out": linear(128, d)}
        p["head_fused"] = linear(d, hh)
    if stop_head != "shared":
        stop_in = 2 * d if fusion else d
        p["stop"] = [linear(stop_in, hh), linear(hh, hh), linear(hh, 1)]

    def lin(l, x):
        return x @ l["w"].T + l["b"]

    def layer_norm(l, x):
        m = x.mean(-1, keepdims=True)
        v = ((x - m) ** 2).mean(-1, keepdims=True)
        return (x - m) / jnp.sqrt(v + 1e-5) * l["g"] + l["b"]

    gelu = lambda x: jax.nn.gelu(x, approximate=True)  # noqa: E731  (candle's gelu)

    def patchify(x):  # [B, C, H, W] -> [B, g*g, C*ph*pw]
        b, c = x.shape[:2]
        x = x.reshape(b, c, g, ph, g, pw).transpose(0, 2, 4, 1, 3, 5)
        return x.reshape(b, g * g, c * ph * pw)

    def encode(p, x):
        x = (x - 0.5) * 4.0
        sem = lin(p["sem"][1], gelu(lin(p["sem"][0], patchify(x))))
        gx = jnp.pad(x[:, :, :, 1:] - x[:, :, :, :-1], ((0, 0), (0, 0), (0, 0), (0, 1)))
        gy = jnp.pad(x[:, :, 1:, :] - x[:, :, :-1, :], ((0, 0), (0, 0), (0, 1), (0, 0)))
        stc = lin(p["st"][1], gelu(lin(p["st"][0], patchify(jnp.concatenate([gx, gy], 1)))))
        z = jnp.concatenate([sem, stc], -1)
        return layer_norm(p["proj_ln"], lin(p["proj"][1], gelu(lin(p["proj"][0], z))))

    def fuse(p, goal, current):  # ours' FusionEncoder: [B, 3, H, W] x 2 -> [B, d]
        x = jnp.concatenate([current, goal], 1)
        b, c, h, w = x.shape
        x = x.reshape(b, c, h // 2, 2, w // 2, 2).mean((3, 5)) - 0.5
        for l in p["fusion"]["conv"]:
            o = l["w"].shape[0]
            kern = l["w"].reshape(o, -1, 3, 3)
            x = jax.lax.conv_general_dilated(x, kern, (2, 2), ((1, 1), (1, 1)),
                                             dimension_numbers=("NCHW", "OIHW", "NCHW"))
            x = gelu(x + l["b"][None, :, None, None])
        return lin(p["fusion"]["out"], x.mean((2, 3)))

    def pool(t):  # [B, 64, d] -> [B, 4, d]
        b = t.shape[0]
        return t.reshape(b, 2, g // 2, 2, g // 2, d).mean(4).mean(2).reshape(b, 4, d)

    def block(l, x, bias, last_only):
        b, n, _ = x.shape
        hd = d // heads
        h = layer_norm(l["ln1"], x)
        qkv = lin(l["qkv"], h).reshape(b, n, 3, heads, hd).transpose(2, 0, 3, 1, 4)
        q, kk, v = qkv[0], qkv[1], qkv[2]
        if last_only:
            q, x = q[:, :, -1:], x[:, -1:]
        logits = q @ kk.transpose(0, 1, 3, 2) / (hd ** 0.5) + bias[:, None, None, :]
        y = jax.nn.softmax(logits, -1) @ v
        y = y.transpose(0, 2, 1, 3).reshape(b, q.shape[2], d)
        x = x + lin(l["out"], y)
        return x + lin(l["fc2"], gelu(lin(l["fc1"], layer_norm(l["ln2"], x))))

    S, L, T = args.segments, args.segment_len, args.history
    B = S * L
    # Segment s's frame f: f < T before the segment (history only), then its current frames.
    hidx, hbias = [], []
    for s_ in range(S):
        for j in range(L):
            for f in range(j, T + j):
                fi = (S * L + s_ * T + f) if f < T else (s_ * L + f - T)
                hidx.extend(fi * 4 + q for q in range(4))
                hbias.extend([float(jnp.exp(-cfg["decay_lambda"] * (T + j - f)))] * 4)
    hidx = jnp.array(hidx, dtype=jnp.int32)
    bias = jnp.concatenate([jnp.ones((B, 2 * g * g)),
                            jnp.array(hbias, dtype=jnp.float32).reshape(B, 4 * T),
                            jnp.ones((B, 1))], 1)
    cur_idx = jnp.arange(B)
    goal_idx = jnp.repeat(jnp.arange(S), L)

    def loss_fn(p, current, history_only, goals, target, stop):
        cur = encode(p, current)
        parts = [encode(p, goals)[goal_idx] + p["token_type"][0] + p["position"],
                 cur[cur_idx] + p["token_type"][1] + p["position"]]
        if T > 0:
            hist = jax.lax.stop_gradient(encode(p, history_only))
            pooled = jnp.concatenate([pool(cur), pool(hist)], 0).reshape(-1, d)
            parts.append(pooled[hidx].reshape(B, 4 * T, d) + p["token_type"][2]
                         + jnp.tile(p["quadrant"], (T, 1)))
        r = jnp.broadcast_to(p["readout"] + p["token_type"][3], (B, 1, d))
        if fusion:
            f = fuse(p, goals[goal_idx], current[cur_idx])
            r = r + f[:, None, :]
        x = jnp.concatenate(parts + [r], 1)
        for i, l in enumerate(p["blocks"]):
            x = block(l, x, bias, i + 1 == len(p["blocks"]))
        z = layer_norm(p["final_ln"], x[:, -1])
        pre = lin(p["head"][0], z)
        if fusion:
            pre = pre + lin(p["head_fused"], f)
        hd_ = gelu(pre)
        for l in p["head"][1:-1]:
            hd_ = hd_ + gelu(lin(l, hd_))
        out = lin(p["head"][-1], hd_)
        mse = jnp.mean((jnp.tanh(out[:, :3 * k]).reshape(B, k, 3) - target) ** 2)
        if stop_head == "shared":
            zl = out[:, 3 * k]
        else:
            sx = jnp.concatenate([z, f], -1) if fusion else z
            if stop_head == "detached":  # the stop loss trains the stop MLP alone
                sx = jax.lax.stop_gradient(sx)
            sh = gelu(lin(p["stop"][1], gelu(lin(p["stop"][0], sx))))
            zl = lin(p["stop"][2], sh)[:, 0]
        bce = jnp.mean(args.stop_pos_weight * stop * jax.nn.softplus(-zl)
                       + (1.0 - stop) * jax.nn.softplus(zl))
        return mse + args.stop_weight * bce

    opt = optax.chain(optax.clip_by_global_norm(1.0),
                      optax.adamw(1e-3, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.01))
    opt_state = opt.init(p)

    def step(p, opt_state, current, history_only, goals, target, stop):
        loss, grads = jax.value_and_grad(loss_fn)(p, current, history_only, goals, target, stop)
        updates, opt_state = opt.update(grads, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, loss

    step = jax.jit(step, donate_argnums=(0, 1))
    ks = jax.random.split(key, 4)
    shape = (cfg["image_height"], cfg["image_width"])
    batch = (jax.random.uniform(ks[0], (B, 3) + shape),
             jax.random.uniform(ks[1], (max(S * T, 1), 3) + shape),
             jax.random.uniform(ks[2], (S, 3) + shape),
             jax.random.uniform(ks[3], (B, k, 3), minval=-1.0, maxval=1.0),
             jnp.array([1.0 if (j + 1 == L and s_ % 2 == 0) else 0.0
                        for s_ in range(S) for j in range(L)]))
    return step, (p, opt_state), batch


step, state, batch = critic_step() if args.net == "critic" else policy_step()
state = step(*state, *batch)
state[2].block_until_ready()
state = state[:2]
print(json.dumps({"ready": True, "jax": jax.__version__, "devices": str(jax.devices())}), flush=True)

for line in sys.stdin:
    cmd = line.split()
    if not cmd or cmd[0] == "quit":
        break
    n = int(cmd[1])
    t0 = time.perf_counter()
    for _ in range(n):
        *state, loss = step(*state, *batch)
    loss.block_until_ready()
    dt = time.perf_counter() - t0
    print(json.dumps({"ms_per_step": dt * 1e3 / n, "loss": float(loss)}), flush=True)
