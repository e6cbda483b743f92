"""Shows that the rollout's VLM cost per control step falls as 1/k (refresh interval k).

Runs whole episodes of the real rollout (`hirt_jax.rollout`, one jit, lax.scan + scalar
lax.cond) in a physics-free env (constant images, so only the models cost time), times one
episode per k (median of --reps after warm-up), counts the VLM / policy calls the rollout
executed, and fits time/step = a + b / k (a: policy + overhead, b: one VLM call).

    python bench/vlm_interval_cost.py                       # synthetic heavy VLM, cheap policy
    python bench/vlm_interval_cost.py --vlm model --preset tiny   # the real HiRT modules

Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hirt_jax import rollout as R
from hirt_jax import speed


@struct.dataclass
class NullState:
    obs: dict
    success: jax.Array
    done: jax.Array
    step_count: jax.Array


class NullEnv:
    """No physics, no rendering: constant images, (practically) never succeeds."""

    def __init__(self, size: int, length: int):
        self.size, self.episode_length = size, length

    def reset(self, key):
        img = jax.random.randint(key, (self.size, self.size, 3), 0, 256).astype(jnp.uint8)
        return NullState({"front": img, "wrist": img}, jnp.array(False), jnp.array(False), jnp.zeros((), jnp.int32))

    def step(self, s, a):
        img = s.obs["front"] + (a[0] > 1e9).astype(jnp.uint8)  # depend on the action
        # success depends on the action, so XLA cannot dead-code the models away
        return s.replace(obs={"front": img, "wrist": img}, step_count=s.step_count + 1, success=a[0] > 1e9)


def synthetic(width: int, depth: int, latent: int = 64):
    k = jax.random.split(jax.random.PRNGKey(0), depth + 2)
    ws = [jax.random.normal(k[i], (width, width)) / np.sqrt(width) for i in range(depth)]
    w_in = jax.random.normal(k[-2], (48, width)) * 0.1
    w_out = jax.random.normal(k[-1], (width, latent)) * 0.1

    def pool(img):
        x = img.astype(jnp.float32) / 255.0
        H = x.shape[-3]
        return x.reshape(*x.shape[:-3], 4, H // 4, 4, H // 4, 3).mean((-4, -2)).reshape(*x.shape[:-3], 48)

    def vlm(image, tokens):  # [B,H,W,3] -> [B,latent]
        h = jnp.tile(pool(image)[:, None] @ w_in, (1, 16, 1))  # 16 "tokens"
        for w in ws:
            h = jnp.tanh(h @ w)
        return h.mean(1) @ w_out

    wp = jax.random.normal(k[0], (48 + latent, 4)) * 0.01

    def policy(frames, mask, z):
        return jnp.concatenate([pool(frames[:, -1]), z], -1) @ wp

    return vlm, policy


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--vlm", choices=("synthetic", "model"), default="synthetic")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--variant", default="hirt")
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--intervals", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--steps", type=int, default=48)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--size", type=int, default=64)
    a = p.parse_args(argv)

    context = 3
    if a.vlm == "model":
        from hirt_jax.evaluate import random_agent

        ag = random_agent(a.preset, a.variant)  # params bound as jit arguments
        vlm, policy, context, L = ag.vlm_fn, ag.policy, ag.context, ag.max_text_len
    else:
        vlm, policy = synthetic(a.width, a.depth)
        L = 16
    env = NullEnv(a.size, a.steps)
    keys = jax.random.split(jax.random.PRNGKey(1), a.batch)
    tokens = jnp.ones((a.batch, L), jnp.int32)
    rows = []
    for k in a.intervals:
        run = R.make_rollout(env, vlm, policy, R.Schedule.ideal(a.steps, k), context)
        res = jax.block_until_ready(run(keys, tokens))  # compile + warm-up
        ts = []
        for _ in range(a.reps):
            t0 = time.perf_counter()
            jax.block_until_ready(run(keys, tokens))
            ts.append(time.perf_counter() - t0)
        t = float(np.median(ts))
        rows.append(
            {
                "interval": k,
                "ms_per_step": 1e3 * t / a.steps,
                "vlm_calls": int(res.n_vlm),
                "policy_calls": int(res.n_policy),
            }
        )
    ks = np.array([r["interval"] for r in rows], float)
    y = np.array([r["ms_per_step"] for r in rows])
    A = np.stack([np.ones_like(ks), 1 / ks], 1)
    (fa, fb), *_ = np.linalg.lstsq(A, y, rcond=None)
    pred = A @ np.array([fa, fb])
    r2 = 1 - ((y - pred) ** 2).sum() / max(((y - y.mean()) ** 2).sum(), 1e-12)
    print(
        f"VLM interval cost ({a.vlm}{'' if a.vlm == 'synthetic' else ' ' + a.preset}), "
        f"batch {a.batch}, {a.steps} steps, {speed.hardware_info()['device_kind']} / "
        f"{speed.cpu_model()}"
    )
    print(f"{'k':>3s} {'ms/step':>9s} {'fit a+b/k':>10s} {'VLM calls':>10s} {'policy calls':>13s}")
    for r, pr in zip(rows, pred):
        print(f"{r['interval']:3d} {r['ms_per_step']:9.3f} {pr:10.3f} {r['vlm_calls']:10d} {r['policy_calls']:13d}")
    print(f"fit: a = {fa:.3f} ms/step (policy+env+overhead), b = {fb:.3f} ms per VLM call, R^2 = {r2:.3f}")
    print(
        json.dumps(
            {
                "bench": "vlm_interval_cost",
                "vlm": a.vlm,
                "preset": a.preset,
                "batch": a.batch,
                "steps": a.steps,
                "rows": rows,
                "fit_a_ms": fa,
                "fit_b_ms": fb,
                "r2": r2,
                **speed.hardware_info(),
            }
        )
    )


if __name__ == "__main__":
    main()
