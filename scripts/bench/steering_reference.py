#!/usr/bin/env python3
"""Is steering towards a goal image learnable from our pretraining data at all, by a plain
net, in the time this machine has? A reference for issue 7, outside the Rust code on purpose.

A GNM-style early-fusion CNN (current and goal frames stacked channel-wise, four strided 3x3
convolutions, global average pooling, an MLP to the 24 waypoint numbers), in JAX with optax's
AdamW, trained with the waypoint MSE on the same samples our pretraining draws with hindsight
goals: the current frame of an expert episode, as goal the frame the expert saw 3 to 12 steps
later, as label the expert's 8 waypoints at the current step. Scenes are split: the last
`--val-scenes` generated scenes are held out. Printed: the held-out waypoint MSE against the
labels' variance, and the correlation of the first waypoint's turn (what the robot executes)
with its label, also for a copy trained without the goal (the goal channels zeroed), which
says how much of it the goal explains.

Data: `alldaynav --lake L lake export --out P` of a pretraining-data lake, then
`python3 scripts/bench/steering_reference.py P`. Set-up: `bash scripts/bench/setup.sh` (pip: jax,
optax, pillow, pyarrow).
"""

import argparse
import io
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pyarrow.parquet as pq
from PIL import Image


def load(folder, size):
    obs = pq.read_table(f"{folder}/observations/part-00000.parquet",
                        columns=["episode_id", "run_id", "step", "image"]).to_pylist()
    trs = pq.read_table(f"{folder}/transitions/part-00000.parquet",
                        columns=["episode_id", "step", "action"]).to_pylist()
    eps = pq.read_table(f"{folder}/episodes/part-00000.parquet",
                        columns=["episode_id", "goal_source"]).to_pylist()
    expert = {e["episode_id"] for e in eps if e["goal_source"] == "expert"}
    frames, runs = {}, {}
    for o in obs:
        ep = o["episode_id"]
        if ep not in expert or o["step"] < 0:
            continue
        img = Image.open(io.BytesIO(o["image"])).convert("RGB").resize(size, Image.BILINEAR)
        frames.setdefault(ep, {})[o["step"]] = np.asarray(img, dtype=np.float32) / 255.0
        runs[ep] = o["run_id"]
    labels = {}
    for t in trs:
        if t["episode_id"] in frames:
            labels.setdefault(t["episode_id"], {})[t["step"]] = np.asarray(t["action"], np.float32)
    episodes = []
    for ep in sorted(frames):
        n = max(frames[ep]) + 1
        if len(frames[ep]) != n:
            continue
        f = np.stack([frames[ep][s] for s in range(n)])
        lab = labels.get(ep, {})
        steps = sorted(s for s in lab if s < n)
        episodes.append((runs[ep], f, {s: lab[s] for s in steps}))
    return episodes


def samples(episodes, rng, lo, hi, per_episode_step=1):
    cur, goal, y = [], [], []
    for _, f, lab in episodes:
        n = len(f)
        for s, a in lab.items():
            for _ in range(per_episode_step):
                g = min(s + int(rng.integers(lo, hi + 1)), n - 1)
                cur.append(f[s])
                goal.append(f[g])
                y.append(a)
    return np.stack(cur), np.stack(goal), np.stack(y)


def init(key, widths, hidden, scheme, head="gnm"):
    """He-normal weights ("he"), or ours ("ours": `alldaynav_models::tiny::randomise`,
    uniform within 1/sqrt(fan-in), a standard deviation of 1/sqrt(3 fan-in)). With `head`
    "ours", the MLP is our policy's fused path instead (`fusion.out` to 64 wide, `head.fused`
    to 128, two residual layers, the output layer), to tell our head's shape from the rest of
    our net."""

    def weight(k, shape, fan_in, last=False):
        if scheme == "ours":
            a = 1.0 / np.sqrt(fan_in)
            return jax.random.uniform(k, shape, minval=-a, maxval=a)
        std = 0.01 if last else np.sqrt(2.0 / fan_in)
        return jax.random.normal(k, shape) * std

    params = []
    cin = 6
    for w in widths:
        key, k = jax.random.split(key)
        params.append((weight(k, (3, 3, cin, w), 9 * cin), jnp.zeros(w)))
        cin = w
    if head == "ours":
        widths = [(cin, 64), (64, 128), (128, 128), (128, 128), (128, 24)]
    else:
        widths = [(cin, hidden), (hidden, hidden), (hidden, 24)]
    keys = jax.random.split(key, len(widths))
    mlp = [(weight(k, (a, b), a, last=i == len(widths) - 1), jnp.zeros(b))
           for i, (k, (a, b)) in enumerate(zip(keys, widths))]
    return {"conv": params, "mlp": mlp}


def forward(params, cur, goal):
    x = jnp.concatenate([cur - 0.5, goal - 0.5], axis=-1)
    for w, b in params["conv"]:
        x = jax.lax.conv_general_dilated(x, w, (2, 2), "SAME",
                                         dimension_numbers=("NHWC", "HWIO", "NHWC")) + b
        x = jax.nn.gelu(x)
    x = x.mean(axis=(1, 2))
    mlp = params["mlp"]
    if len(mlp) == 5:
        # Ours: a linear layer to the model width, then the head's first layer.
        (wo, bo), (w1, b1) = mlp[0], mlp[1]
        h = jax.nn.gelu((x @ wo + bo) @ w1 + b1)
        residual = mlp[2:-1]
    else:
        (w1, b1) = mlp[0]
        h = jax.nn.gelu(x @ w1 + b1)
        residual = mlp[1:-1]
    for w, b in residual:
        h = h + jax.nn.gelu(h @ w + b)
    w3, b3 = mlp[-1]
    return jnp.tanh(h @ w3 + b3)


def run(train, val, args, use_goal):
    key = jax.random.PRNGKey(args.seed)
    params = init(key, [32, 64, 128, 128], 256, args.init, args.head)
    sched = optax.warmup_cosine_decay_schedule(0.0, args.lr, 50, args.steps, args.lr * 0.05)
    opt = optax.adamw(sched, weight_decay=0.01)
    state = opt.init(params)

    def loss_fn(p, c, g, y):
        return jnp.mean((forward(p, c, g) - y) ** 2)

    @jax.jit
    def step(p, s, c, g, y):
        loss, grads = jax.value_and_grad(loss_fn)(p, c, g, y)
        updates, s = opt.update(grads, s, p)
        return optax.apply_updates(p, updates), s, loss

    predict = jax.jit(forward)
    tc, tg, ty = train
    if not use_goal:
        tg = np.zeros_like(tg)
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    for i in range(args.steps):
        idx = rng.integers(0, len(ty), args.batch)
        params, state, loss = step(params, state, tc[idx], tg[idx], ty[idx])
        if (i + 1) % 100 == 0:
            print(f"  step {i + 1}: train mse {float(loss):.4f} ({time.time() - t0:.0f} s)",
                  flush=True)
    vc, vg, vy = val
    if not use_goal:
        vg = np.zeros_like(vg)
    pred = np.concatenate([np.asarray(predict(params, vc[i:i + 256], vg[i:i + 256]))
                           for i in range(0, len(vy), 256)])
    mse = float(np.mean((pred - vy) ** 2))
    var = float(np.mean(np.var(vy, axis=0)))
    turn = float(np.corrcoef(pred[:, 2], vy[:, 2])[0, 1])
    fwd = float(np.corrcoef(pred[:, 0], vy[:, 0])[0, 1])
    return mse, var, turn, fwd, time.time() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--val-scenes", type=int, default=3)
    ap.add_argument("--hindsight-min", type=int, default=3)
    ap.add_argument("--hindsight-max", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--init", choices=["he", "ours"], default="he")
    ap.add_argument("--head", choices=["gnm", "ours"], default="gnm",
                    help="the MLP after the CNN: GNM's, or our policy's fused path")
    ap.add_argument("--no-goal-zeroed", action="store_true",
                    help="skip the copy trained with the goal zeroed")
    args = ap.parse_args()
    t0 = time.time()
    eps = load(args.folder, (args.width, args.height))
    scenes = sorted({r for r, _, _ in eps})
    held = set(scenes[-args.val_scenes:])
    rng = np.random.default_rng(args.seed)
    train = samples([e for e in eps if e[0] not in held], rng, args.hindsight_min,
                    args.hindsight_max)
    val = samples([e for e in eps if e[0] in held], rng, args.hindsight_min, args.hindsight_max)
    print(f"{len(eps)} expert episodes, {len(train[2])} training and {len(val[2])} held-out "
          f"samples ({len(held)} scenes held out), loaded in {time.time() - t0:.0f} s")
    for use_goal in (True,) if args.no_goal_zeroed else (True, False):
        mse, var, turn, fwd, secs = run(train, val, args, use_goal)
        print(f"{'with the goal' if use_goal else 'goal zeroed  '}: held-out waypoint MSE "
              f"{mse:.4f} (label variance {var:.4f}, {1 - mse / var:.0%} explained); first "
              f"waypoint's turn correlation {turn:.2f}, forward {fwd:.2f}; {secs:.0f} s",
              flush=True)


if __name__ == "__main__":
    main()
