"""Training windows from recorded demos: validation, episode split, pure (seed, step) sampling.

A training sample is built around a target step `t` of one episode:
- `frames`     uint8 [T, H, W, 3]  wrist images of steps t-T+1 .. t (T = cfg.context_len);
                                   steps before the episode start repeat the first frame
- `frame_mask` bool  [T]           False on those padded slots
- `image`      uint8 [H, W, 3]     the VLM's front image at step `vlm_t`
- `tokens`     int32 [L]           the episode's instruction tokens
- `action`     float32 [4]         the demo action at t (dx, dy, dz, grip), *unnormalised*
- `action_chunk` float32 [C, 4], `chunk_mask` bool [C]  the actions at t .. t+C-1 and which of
                                   them lie inside the episode (models with C > 1 action chunks)
Asynchronous sampling (paper, "Asynchronous Operation and Sampling"): `vlm_t` is drawn
uniformly from the valid part of the window, max(t-T+1, 0) .. t; with
`async_sampling=False` (variant hirt-as) `vlm_t = t`.

Sampling is a pure function of (key, step): `sample_indices(fold_in(key, step), ...)` gives
the same windows whether the data lives on the device (gathered with `jnp.take` inside the
jitted train step) or on the host (`HostLoader`, numpy gather in a prefetch thread), and
whether a run is uninterrupted or resumed.

The module reads the demo container of docs/ARCHITECTURE.md through duck typing (any
object with the fields `front, wrist, action, ep_offset, ep_length, ep_task,
ep_instruction, meta`), so it works on `envs_mjx.dataset.Demos` and on `synthetic_demos`.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from typing import Any, Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np

REQUIRED_FIELDS = ("front", "wrist", "action", "ep_offset", "ep_length", "ep_instruction")


class DataError(ValueError):
    """A dataset that cannot be trained on; the message is one line."""


# ----------------------------------------------------------------------------- demos


@dataclasses.dataclass(frozen=True)
class SyntheticDemos:
    """Same fields as `envs_mjx.dataset.Demos` (random content), for tests and benches."""

    front: np.ndarray  # uint8 [N, H, W, 3]
    wrist: np.ndarray  # uint8 [N, H, W, 3]
    action: np.ndarray  # float32 [N, 4]
    state: np.ndarray  # float32 [N, S]
    ep_offset: np.ndarray  # int64 [E]
    ep_length: np.ndarray  # int64 [E]
    ep_seed: np.ndarray  # int64 [E]
    ep_task: np.ndarray  # str [E]
    ep_instruction: np.ndarray  # str [E]
    meta: dict


def synthetic_demos(
    n_episodes: int = 6,
    length: int | tuple[int, int] = 12,
    image_size: int = 16,
    seed: int = 0,
    tasks: tuple[str, ...] = ("reach/red", "press/blue"),
) -> SyntheticDemos:
    """Random demos with the container's fields. The action is a simple function of the
    wrist image (mean colour of channel 0 / 1 / 2 and a brightness threshold for grip) so a
    policy can actually learn it."""
    rng = np.random.default_rng(seed)
    if isinstance(length, int):
        lengths = np.full(n_episodes, length)
    else:
        lengths = rng.integers(length[0], length[1] + 1, n_episodes)
    n = int(lengths.sum())
    hw = (image_size, image_size, 3)

    def images():  # a random colour per step plus pixel noise
        base = rng.integers(0, 256, (n, 1, 1, 3))
        return np.clip(base + rng.integers(-40, 41, (n, *hw)), 0, 255).astype(np.uint8)

    wrist, front = images(), images()
    m = wrist.reshape(n, -1, 3).mean(1) / 255.0
    action = np.concatenate([(m - 0.5) * 0.02, (m[:, :1] > 0.5)], 1).astype(np.float32)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    ep_task = np.array([tasks[i % len(tasks)] for i in range(n_episodes)], dtype=object)
    ep_instr = np.array([f"{t.split('/')[0]} the {t.split('/')[-1]} thing" for t in ep_task], dtype=object)
    meta = {
        "format_version": 1,
        "env_config": {"image_size": image_size},
        "tasks": list(tasks),
        "split": "seen",
        "synthetic": True,
    }
    return SyntheticDemos(
        front,
        wrist,
        action,
        np.zeros((n, 1), np.float32),
        offsets,
        lengths.astype(np.int64),
        np.arange(n_episodes, dtype=np.int64),
        ep_task,
        ep_instr,
        meta,
    )


# The privileged features of the "state" policy input, in this order (metres; finger
# opening 0..0.08 m): what a policy needs to reach or press a known target.
POLICY_STATE_KEYS = ("ee_pos", "finger_width", "target_pos")
# The goal features of families without a single target (after ee_pos, finger_width): the
# first set that a task's privileged state holds. push and pick_place: 10 features; the
# drawers and dynamic_pick (the moving block and its velocity): 9.
GOAL_KEY_SETS = (
    ("target_pos",),
    ("block_pos", "goal_pos"),
    ("block_pos", "plate_pos"),
    ("handle_pos", "drawer_q"),
    ("block_pos", "block_vel"),
)
# The auxiliary target (`aux_targets`): the position where a task's motion ends, the first of
# these a task's privileged state holds (the named disc, button or ball; push's goal;
# pick_place's plate; the drawers' handle; dynamic_pick's moving block).
AUX_TARGET_KEYS = ("target_pos", "goal_pos", "plate_pos", "handle_pos", "block_pos")


def state_keys(available) -> tuple[str, ...]:
    """The state policy's features of a task whose privileged state has the keys `available`:
    `POLICY_STATE_KEYS`, or ee_pos, finger_width and the first of `GOAL_KEY_SETS` it holds."""
    for goal in GOAL_KEY_SETS:
        if all(k in available for k in goal):
            return (*POLICY_STATE_KEYS[:2], *goal)
    raise DataError(f"no state-policy goal features among the privileged state keys {sorted(available)}")


def aux_target_key(available) -> tuple[str]:
    """The auxiliary target of a task whose privileged state has the keys `available`: the
    first of `AUX_TARGET_KEYS` it holds."""
    for k in AUX_TARGET_KEYS:
        if k in available:
            return (k,)
    raise DataError(f"no auxiliary target among the privileged state keys {sorted(available)}")


def policy_state(demos: Any, keys: tuple[str, ...] | Callable | None = None) -> np.ndarray:
    """float32 [N, F]: the `keys` (default: each task's `state_keys`; a function of a task's
    available keys picks them per task) of every step's privileged state, cut out of the
    flattened `demos.state` with each episode's layout (`meta["state_layout"][task]`, as
    `envs_mjx.record` writes it). Raises DataError when a task's layout lacks a key, or when
    the tasks' features differ in width."""
    layouts = (getattr(demos, "meta", {}) or {}).get("state_layout") or {}
    state = np.asarray(demos.state, np.float32)
    cols: dict[str, np.ndarray] = {}
    for task in {str(t) for t in demos.ep_task}:
        if task not in layouts:
            raise DataError(f"demos have no state layout for task {task!r} (re-record them)")
        offs, o = {}, 0
        for k, n in layouts[task]:
            offs[k] = (o, o + int(n))
            o += int(n)
        task_keys = state_keys(offs) if keys is None else keys(offs) if callable(keys) else keys
        missing = [k for k in task_keys if k not in offs]
        if missing:
            raise DataError(f"task {task!r} has no privileged {missing[0]!r} for the state policy")
        cols[task] = np.concatenate([np.arange(*offs[k]) for k in task_keys])
    width = {len(c) for c in cols.values()}
    if len(width) != 1:
        raise DataError(
            f"the state-policy features differ in width between the tasks {sorted(cols)} "
            f"({sorted(width)}): train one state policy per group of equal width"
        )
    out = np.zeros((len(state), width.pop()), np.float32)
    for e, (off, ln) in enumerate(zip(np.asarray(demos.ep_offset), np.asarray(demos.ep_length))):
        out[off : off + ln] = state[off : off + ln][:, cols[str(demos.ep_task[e])]]
    return out


def aux_targets(demos: Any, steps: np.ndarray) -> np.ndarray:
    """float32 [N, 3]: every step's auxiliary target position (each task's `aux_target_key`),
    standardised per axis by its mean and std over `steps` (the training steps; an axis that
    never varies, such as a goal disc's height, stays 0): the auxiliary target loss's labels."""
    pos = policy_state(demos, aux_target_key)
    mean, std = pos[steps].mean(0), np.maximum(pos[steps].std(0), 1e-6)
    return ((pos - mean) / std).astype(np.float32)


def action_chunks(demos: Any, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """(float32 [N, C, 4], bool [N, C]): each step's actions at t .. t+C-1 of its episode, and
    which of them exist (slots past the episode's last step repeat it, masked False)."""
    off, ln = np.asarray(demos.ep_offset, np.int64), np.asarray(demos.ep_length, np.int64)
    n = len(demos.action)
    end = np.zeros(n, np.int64)  # one past each step's episode's last step
    for o, l in zip(off, ln):
        end[o : o + l] = o + l
    want = np.arange(n)[:, None] + np.arange(chunk)[None, :]
    mask = want < end[:, None]
    idx = np.minimum(want, end[:, None] - 1)
    return np.asarray(demos.action, np.float32)[idx], mask


def demos_image_size(demos: Any) -> int:
    return int(np.shape(demos.wrist)[1])


def validate_demos(demos: Any, image_size: int | None = None, context_len: int | None = None) -> None:
    """Raise DataError (one line) unless `demos` is a consistent, non-empty container whose
    images match `image_size`."""
    for f in REQUIRED_FIELDS:
        if not hasattr(demos, f):
            raise DataError(f"demos lack the field {f!r}")
    front, wrist, action = demos.front, demos.wrist, demos.action
    n = len(action)
    if n == 0 or len(demos.ep_offset) == 0:
        raise DataError("demos hold no episodes")
    for name, a in (("front", front), ("wrist", wrist)):
        if a.dtype != np.uint8 or a.ndim != 4 or a.shape[-1] != 3 or a.shape[1] != a.shape[2]:
            raise DataError(
                f"demos field {name!r} must be uint8 [N,H,W,3] square images, got {a.dtype} {tuple(a.shape)}"
            )
        if a.shape[0] != n:
            raise DataError(f"demos field {name!r} has {a.shape[0]} steps but action has {n}")
    if action.ndim != 2 or action.shape[1] != 4:
        raise DataError(f"demos action must be [N, 4], got {tuple(action.shape)}")
    if not np.all(np.isfinite(np.asarray(action))):
        raise DataError("demos action contains non-finite values")
    off, ln = np.asarray(demos.ep_offset, np.int64), np.asarray(demos.ep_length, np.int64)
    if off.shape != ln.shape or len(demos.ep_instruction) != len(off):
        raise DataError("demos episode tables (ep_offset, ep_length, ep_instruction) differ in length")
    if np.any(ln <= 0) or np.any(off < 0) or np.any(off + ln > n):
        raise DataError("demos episode table points outside the step arrays (truncated dataset?)")
    if image_size is not None and front.shape[1] != image_size:
        raise DataError(
            f"image size {image_size} of the config disagrees with the data's "
            f"{front.shape[1]}x{front.shape[2]} (record at that size or --set image_size="
            f"{front.shape[1]})"
        )


def split_episodes(n_episodes: int, val_fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic held-out split: (train episode ids, val episode ids), both sorted.
    At least one training episode; at least one val episode when val_fraction > 0 and E >= 2."""
    perm = np.random.default_rng(seed).permutation(n_episodes)
    n_val = int(round(val_fraction * n_episodes))
    if val_fraction > 0 and n_episodes >= 2:
        n_val = max(1, n_val)
    n_val = min(n_val, n_episodes - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


# ----------------------------------------------------------------------------- index tables


@dataclasses.dataclass(frozen=True)
class Tables:
    """Host-side index tables (numpy)."""

    ep_start: np.ndarray  # int32 [N]  global index of the first step of the step's episode
    step_ep: np.ndarray  # int32 [N]  episode id of each step
    train_steps: np.ndarray  # int32 [Ntr] global step ids usable as targets (training episodes)
    val_steps: np.ndarray  # int32 [Nv]
    train_eps: np.ndarray  # int [Etr]
    val_eps: np.ndarray  # int [Ev]

    def sampler_tables(self) -> dict:
        """The tables `sample_indices` draws training windows from (targets, ep_start, step_ep)."""
        return {"targets": self.train_steps, "ep_start": self.ep_start, "step_ep": self.step_ep}


def build_tables(demos: Any, val_fraction: float, split_seed: int = 0) -> Tables:
    off, ln = np.asarray(demos.ep_offset, np.int64), np.asarray(demos.ep_length, np.int64)
    n = len(demos.action)
    ep_start = np.zeros(n, np.int32)
    step_ep = np.full(n, -1, np.int32)
    for e, (o, l) in enumerate(zip(off, ln)):
        ep_start[o : o + l] = o
        step_ep[o : o + l] = e
    tr, va = split_episodes(len(off), val_fraction, split_seed)

    def steps_of(eps):
        if len(eps) == 0:
            return np.zeros(0, np.int32)
        return np.concatenate([np.arange(off[e], off[e] + ln[e]) for e in eps]).astype(np.int32)

    return Tables(ep_start, step_ep, steps_of(tr), steps_of(va), tr, va)


def norm_stats(demos: Any, steps: np.ndarray) -> dict:
    """Mean / std of Δxyz over the given (training) steps: {'mean': [3], 'std': [3]} lists."""
    a = np.asarray(demos.action, np.float64)[steps, :3]
    mean, std = a.mean(0), a.std(0)
    std = np.maximum(std, 1e-6)
    return {"mean": mean.astype(np.float32).tolist(), "std": std.astype(np.float32).tolist()}


def normalise_action(action: jax.Array, stats: dict) -> jax.Array:
    """[..., 4] raw -> [..., 3] normalised Δxyz."""
    return (action[..., :3] - jnp.asarray(stats["mean"], jnp.float32)) / jnp.asarray(stats["std"], jnp.float32)


def denormalise_dxyz(dxyz: jax.Array, stats: dict) -> jax.Array:
    """[..., 3] normalised -> metres."""
    return dxyz * jnp.asarray(stats["std"], jnp.float32) + jnp.asarray(stats["mean"], jnp.float32)


# ----------------------------------------------------------------------------- sampling (pure)


def step_key(key: jax.Array, step, purpose: int) -> jax.Array:
    """The key of `purpose` (0 = window sampling, 1 = augmentation) at train step `step`."""
    return jax.random.fold_in(jax.random.fold_in(key, step), purpose)


def window_indices(
    t_global: jax.Array, ep_start: jax.Array, u: jax.Array, context_len: int, async_sampling: bool
) -> dict:
    """Index arithmetic for a batch of targets.

    t_global: int32 [B] global step ids; ep_start: int32 [B] their episodes' first step;
    u: float32 [B] uniform in [0, 1) (draws the VLM step). Returns
    frame_idx int32 [B, T], frame_mask bool [B, T], vlm_idx int32 [B] (global ids)."""
    T = context_len
    rel = jnp.arange(T, dtype=jnp.int32) - (T - 1)  # [T]: -(T-1) .. 0
    want = t_global[:, None] + rel[None, :]  # [B, T]
    frame_mask = want >= ep_start[:, None]
    frame_idx = jnp.maximum(want, ep_start[:, None])
    if async_sampling:
        lo = jnp.maximum(t_global - (T - 1), ep_start)  # first valid step of the window
        n_valid = t_global - lo + 1
        k = jnp.minimum(jnp.floor(u * n_valid).astype(jnp.int32), n_valid - 1)
        vlm_idx = lo + k
    else:
        vlm_idx = t_global
    return {"frame_idx": frame_idx.astype(jnp.int32), "frame_mask": frame_mask, "vlm_idx": vlm_idx.astype(jnp.int32)}


def sample_indices(
    key: jax.Array,
    target_steps: jax.Array,
    ep_start: jax.Array,
    step_ep: jax.Array,
    batch_size: int,
    context_len: int,
    async_sampling: bool,
) -> dict:
    """Draw `batch_size` windows uniformly over `target_steps` (with replacement).

    key: PRNG key for this step (fold_in(run key, step)); target_steps int32 [M];
    ep_start, step_ep int32 [N]. Returns window_indices(...) plus step_idx int32 [B] and
    ep int32 [B]."""
    k1, k2 = jax.random.split(key)
    j = jax.random.randint(k1, (batch_size,), 0, target_steps.shape[0])
    t = jnp.take(target_steps, j)
    start = jnp.take(ep_start, t)
    u = jax.random.uniform(k2, (batch_size,))
    out = window_indices(t, start, u, context_len, async_sampling)
    out["step_idx"] = t
    out["ep"] = jnp.take(step_ep, t)
    return out


def gather(arrays: dict, idx: dict, xp=jnp, views: tuple[str, ...] = ("wrist",)) -> dict:
    """Gather a batch. arrays: wrist/front uint8 [N,H,W,3], action f32 [N,4], tokens i32 [E,L],
    optionally state f32 [N,F] (`policy_state`); jnp arrays inside jit, or numpy with xp=np.
    views: the policy's per-step inputs, stacked on the last axis as the rollout's
    `policy_image` does: ("wrist",) -> frames [B,T,H,W,3]; ("wrist", "front") -> [B,T,H,W,6]
    (the models' `use_front` layout); ("state",) -> [B,T,F]. Also returns frame_mask [B,T],
    image [B,H,W,3], tokens [B,L], action [B,4], aux_target [B,3] when arrays hold it
    (`aux_targets`), and action_chunk [B,C,4] / chunk_mask [B,C] when they hold those
    (`action_chunks`). With the VLM's features cached per frame (arrays vlm_h [N,Nt,W],
    vlm_valid bool [N,Nt]: `train_lib.vlm_feature_arrays`) the VLM frame's vlm_h [B,Nt,W] and
    vlm_valid [B,Nt] replace image and tokens."""
    take = lambda a, i: xp.take(a, i, axis=0)
    frames = [take(arrays[v], idx["frame_idx"]) for v in views]
    frames = frames[0] if len(frames) == 1 else xp.concatenate(frames, axis=-1)
    out = {"frames": frames, "frame_mask": idx["frame_mask"], "action": take(arrays["action"], idx["step_idx"])}
    if "vlm_h" in arrays:
        out["vlm_h"] = take(arrays["vlm_h"], idx["vlm_idx"])
        out["vlm_valid"] = take(arrays["vlm_valid"], idx["vlm_idx"])
    else:
        out["image"] = take(arrays["front"], idx["vlm_idx"])
        out["tokens"] = take(arrays["tokens"], idx["ep"])
    if "aux_target" in arrays:
        out["aux_target"] = take(arrays["aux_target"], idx["step_idx"])
    for k in ("action_chunk", "chunk_mask"):
        if k in arrays:
            out[k] = take(arrays[k], idx["step_idx"])
    return out


# ----------------------------------------------------------------------------- augmentation


def augment(key: jax.Array, batch: dict, shift: int, jitter: float) -> dict:
    """Random shift (pad `shift` px by edge replication, crop back; DrQ-style) and colour
    jitter (per-sample brightness / contrast / per-channel gain of strength `jitter`). One
    draw per sample, shared by its T wrist frames and its front image (when the batch holds
    one: not with cached VLM features). uint8 in, uint8 out. shift = 0 and jitter = 0 return
    the batch unchanged."""
    if shift <= 0 and jitter <= 0:
        return batch
    frames, image = batch["frames"], batch.get("image")
    B, T, H, W, C = frames.shape
    k1, k2, k3, k4 = jax.random.split(key, 4)
    out = dict(batch)
    if shift > 0:
        off = jax.random.randint(k1, (B, 2), 0, 2 * shift + 1)

        def crop(img, o):  # img [..., H, W, 3]
            pad = [(0, 0)] * (img.ndim - 3) + [(shift, shift), (shift, shift), (0, 0)]
            p = jnp.pad(img, pad, mode="edge")
            start = (0,) * (img.ndim - 3) + (o[0], o[1], 0)
            return jax.lax.dynamic_slice(p, start, img.shape)

        frames = jax.vmap(crop)(frames, off)
        image = None if image is None else jax.vmap(crop)(image, off)
    if jitter > 0:
        b = jax.random.uniform(k2, (B, 1, 1, 1), minval=-jitter, maxval=jitter)
        c = jax.random.uniform(k3, (B, 1, 1, 1), minval=1 - jitter, maxval=1 + jitter)
        g = jax.random.uniform(k4, (B, 1, 1, 3), minval=1 - jitter / 2, maxval=1 + jitter / 2)

        def jit_col(img, extra):  # img uint8 [B, ..., H, W, 3]
            x = img.astype(jnp.float32) / 255.0
            sh = (B,) + (1,) * extra + (1, 1, 1)
            mean = x.mean(axis=(-3, -2, -1), keepdims=True)
            x = (x - mean) * c.reshape(sh) + mean + b.reshape(sh)
            x = x * jnp.tile(g, (1, 1, 1, x.shape[-1] // 3)).reshape((B,) + (1,) * extra + (1, 1, x.shape[-1]))
            return jnp.clip(jnp.round(x * 255.0), 0, 255).astype(jnp.uint8)

        frames, image = jit_col(frames, 1), None if image is None else jit_col(image, 0)
    out["frames"] = frames
    if image is not None:
        out["image"] = image
    return out


# ----------------------------------------------------------------------------- host loader


class HostLoader:
    """Host-side batches with a background prefetch thread, for datasets that do not fit on
    the device. Batch `step` is a pure function of (key, step) (same windows as the device
    path). `put` places a numpy batch on the device(s) (e.g. sharded along "data")."""

    def __init__(
        self,
        arrays: dict,
        tables_dev: dict,
        key: jax.Array,
        batch_size: int,
        context_len: int,
        async_sampling: bool,
        start_step: int,
        put: Callable[[dict], dict],
        prefetch: int = 2,
        views: tuple[str, ...] = ("wrist",),
    ):
        self.views = views
        self.arrays = arrays  # numpy arrays
        cpu = jax.devices("cpu")[0]
        self._tables = {k: jax.device_put(v, cpu) for k, v in tables_dev.items()}
        self._key = jax.device_put(key, cpu)
        self._sample = jax.jit(
            lambda k, s, tab: sample_indices(
                step_key(k, s, 0),
                tab["targets"],
                tab["ep_start"],
                tab["step_ep"],
                batch_size,
                context_len,
                async_sampling,
            )
        )
        self.put = put
        self.step = start_step
        self._q: queue.Queue = queue.Queue(maxsize=max(1, prefetch))
        self._stop = threading.Event()
        self._err: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def host_batch(self, step: int) -> dict:
        idx = jax.device_get(self._sample(self._key, step, self._tables))
        return gather(self.arrays, {k: np.asarray(v) for k, v in idx.items()}, xp=np, views=self.views)

    def _run(self):
        s = self.step
        try:
            while not self._stop.is_set():
                b = self.put(self.host_batch(s))
                while not self._stop.is_set():
                    try:
                        self._q.put((s, b), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                s += 1
        except BaseException as e:  # surfaced in __next__
            self._err = e
            self._q.put((None, None))

    def __iter__(self) -> Iterator[tuple[int, dict]]:
        return self

    def __next__(self) -> tuple[int, dict]:
        s, b = self._q.get()
        if s is None:
            raise RuntimeError(f"host loader failed: {self._err!r}") from self._err
        return s, b

    def close(self):
        self._stop.set()
        try:
            while True:
                self._q.get_nowait()
        except queue.Empty:
            pass
        self._thread.join(timeout=5)
