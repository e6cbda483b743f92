"""The speed protocol (used by eval.py and bench/).

* Per-module latency at batch 1: the VLM (`vlm_fn`), the policy (`policy_fn`), and a whole
  control step without physics and rendering (frame-history update + VLM + policy, i.e. the
  k = 1 agent step), each jitted, after warm-up, median of >= 100 calls (`block_until_ready`
  on every call), on named hardware (`hardware_info`: jax device kind and the CPU model).
* Effective control rate for VLM interval k:
    run in turn:  1 / (T_policy + T_vlm / k)
    in parallel:  1 / max(T_policy, T_vlm / k)
* Batched rollout throughput (env steps per second with the models in the loop) is measured
  separately by bench/rollout_throughput.py.
"""

from __future__ import annotations

import platform
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from hirt_jax.rollout import as_jit_arg, push_frame

MIN_CALLS = 100


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def hardware_info() -> dict:
    """{'device_kind', 'platform', 'n_devices', 'cpu', 'jax'} of this process."""
    d = jax.devices()[0]
    return {
        "device_kind": d.device_kind,
        "platform": d.platform,
        "n_devices": jax.device_count(),
        "cpu": cpu_model(),
        "jax": jax.__version__,
    }


def time_calls(fn: Callable, *args, n: int = MIN_CALLS, warmup: int = 3) -> dict:
    """Median / p10 / p90 wall time (ms) of `fn(*args)` (already jitted or not), each call
    blocked until ready, after `warmup` calls (the first compiles)."""
    if n < 1:
        raise ValueError("n must be >= 1")
    for _ in range(max(1, warmup)):
        jax.block_until_ready(fn(*args))
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts[i] = time.perf_counter() - t0
    ms = ts * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "p10_ms": float(np.percentile(ms, 10)),
        "p90_ms": float(np.percentile(ms, 90)),
        "n": n,
    }


def effective_hz(t_policy_ms: float, t_vlm_ms: float, k: int, mode: str = "in-turn") -> float:
    """Control rate (Hz) for VLM interval k from per-call latencies in ms."""
    if k < 1:
        raise ValueError(f"interval must be >= 1, got {k}")
    if mode == "in-turn":
        t = t_policy_ms + t_vlm_ms / k
    elif mode == "parallel":
        t = max(t_policy_ms, t_vlm_ms / k)
    else:
        raise ValueError(f"mode must be 'in-turn' or 'parallel', got {mode!r}")
    return float("inf") if t <= 0 else 1e3 / t


def compile_modules(
    vlm_fn: Callable,
    policy_fn: Callable,
    image_hw: tuple[int, int],
    context: int,
    token_len: int,
    key: Any = None,
    views: int = 1,
    workers: int = 3,
    compiler_options: dict | None = None,
    frame_spec: Any = None,
) -> list[tuple[str, Callable, tuple]]:
    """Ahead-of-time compiles the three programs `measure_modules` times, `workers` at a time
    (threads: XLA compiles outside the GIL), so a caller can compile them while it compiles
    other programs and time them later (`time_modules`) on a quiet machine.
    vlm_fn(image uint8 [1,H,W,3], tokens int32 [1,L]) -> latent [1,D]; policy_fn(frames
    [1,T,...], mask bool [1,T], latent [1,D]) -> action float32 [1,4]; image_hw: (H, W) in
    pixels; context: T frames; token_len: L tokens. "step" is the k = 1 agent step: VLM,
    `rollout.push_frame` of the newest frame, policy.
    compiler_options: XLA options for these compiles (evaluation passes the rollouts' own).
    frame_spec: shape/dtype of one per-tick policy input (`rollout.policy_input_spec`);
    default uint8 [H, W, 3 * views] camera images.
    Each executable is called once here too: a first call has one-off costs (on a GPU sweep
    the three warm-ups plus 300 timed calls took 10.6 s where the timed calls need ~3 s), and
    they belong with the compile, not with the quiet-machine timing.
    Returns [(name, executable, args)] for "vlm", "policy" and "step"."""
    H, W = image_hw
    key = jax.random.PRNGKey(0) if key is None else key
    k1, k2, k3 = jax.random.split(key, 3)
    image = jax.random.randint(k1, (1, H, W, 3), 0, 256).astype(jnp.uint8)
    if frame_spec is None or frame_spec.dtype == jnp.uint8:
        shape = (H, W, 3 * views) if frame_spec is None else tuple(frame_spec.shape)
        frames = jax.random.randint(k2, (1, context, *shape), 0, 256).astype(jnp.uint8)
    else:  # a non-image policy input (the privileged state view)
        frames = jax.random.normal(k2, (1, context, *frame_spec.shape)).astype(frame_spec.dtype)
    wrist = frames[:, -1]
    mask = jnp.ones((1, context), bool)
    tokens = jnp.ones((1, token_len), jnp.int32)
    # Params as arguments, not constants (as in the rollout): each timed call includes the
    # host-side flattening of the parameter pytree (microseconds; inside the rollout's scan
    # it is paid once per episode).
    vlm_p, pol_p = as_jit_arg(vlm_fn), as_jit_arg(policy_fn)

    def apply(f, *a):
        return f(*a)

    z = jax.eval_shape(apply, vlm_p, image, tokens)  # the latent's shape: no VLM compile
    latent = jax.random.normal(k3, z.shape).astype(z.dtype)

    def agent_step(vlm_p, pol_p, frames, mask, image, wrist, tokens):
        z = vlm_p(image, tokens)
        frames, mask = push_frame(frames, mask, wrist)
        return pol_p(frames, mask, z), frames, mask

    jobs = (
        ("vlm", apply, (vlm_p, image, tokens)),
        ("policy", apply, (pol_p, frames, mask, latent)),
        ("step", agent_step, (vlm_p, pol_p, frames, mask, image, wrist, tokens)),
    )

    def build(job):
        name, fn, args = job
        exe = jax.jit(fn).lower(*args).compile(compiler_options=compiler_options or None)
        jax.block_until_ready(exe(*args))
        return name, exe, args

    if workers <= 1:
        return [build(j) for j in jobs]
    with ThreadPoolExecutor(min(workers, len(jobs))) as ex:
        return list(ex.map(build, jobs))


def time_modules(compiled: list[tuple[str, Callable, tuple]], n: int = MIN_CALLS) -> dict:
    """Median / p10 / p90 latency (ms) of each `compile_modules` program at batch 1.
    Returns {'vlm_ms', 'policy_ms', 'step_ms', '*_p10_ms', '*_p90_ms', 'n', **hardware_info()}."""
    out = {"n": n}
    for name, fn, args in compiled:
        r = time_calls(fn, *args, n=n)
        out[f"{name}_ms"] = r["median_ms"]
        out[f"{name}_p10_ms"] = r["p10_ms"]
        out[f"{name}_p90_ms"] = r["p90_ms"]
    out.update(hardware_info())
    return out


def measure_modules(
    vlm_fn: Callable,
    policy_fn: Callable,
    image_hw: tuple[int, int],
    context: int,
    token_len: int,
    n: int = MIN_CALLS,
    key: Any = None,
    views: int = 1,
) -> dict:
    """Latency (ms) at batch 1 of the VLM, the policy and the whole agent step (no physics,
    no rendering). vlm_fn(image [1,H,W,3] u8, tokens [1,L]) -> latent [1,D];
    policy_fn(frames [1,T,H,W,3*views] u8, mask [1,T], latent [1,D]) -> action [1,4].
    Returns {'vlm_ms', 'policy_ms', 'step_ms', '*_p10_ms', '*_p90_ms', 'n', **hardware_info()}.
    """
    return time_modules(compile_modules(vlm_fn, policy_fn, image_hw, context, token_len, key=key, views=views), n=n)


def hz_table(t_policy_ms: float, t_vlm_ms: float, intervals) -> list[dict]:
    """[{'interval', 'hz_in_turn', 'hz_parallel'}] for each k."""
    return [
        {
            "interval": int(k),
            "hz_in_turn": effective_hz(t_policy_ms, t_vlm_ms, k, "in-turn"),
            "hz_parallel": effective_hz(t_policy_ms, t_vlm_ms, k, "parallel"),
        }
        for k in intervals
    ]


def format_hz_table(rows: list[dict]) -> str:
    """`hz_table` rows as the text table the benches print."""
    lines = [f"{'k':>3s} {'Hz in turn':>11s} {'Hz parallel':>12s}"]
    lines += [f"{h['interval']:3d} {h['hz_in_turn']:11.1f} {h['hz_parallel']:12.1f}" for h in rows]
    return "\n".join(lines)
