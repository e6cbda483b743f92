"""Record scripted-expert demos into the chunked HDF5 container (see envs_mjx/dataset.py).

    python -m envs_mjx.record --tasks all --episodes-per-task 50 --split seen --out DIR
    python -m envs_mjx.record --gif DIR --out docs/demos        # export GIFs of a dataset

Per task, attempts run in batches of --batch envs (one jitted vmap+scan per batch); attempt
i uses seed `--seed-base + i` (default `dataset.DEMO_SEED_BASE`; evaluation uses the
disjoint `EVAL_SEED_BASE` range). Successful episodes are kept, cut at the step the task
succeeded, until the task has --episodes-per-task of them. Batch j of task k is shard
`shard-{k * 1000 + j:05d}.h5`, written to a temp file and renamed, and meta.json is
rewritten (also atomically) after every shard: a killed run leaves only whole shards and a
rerun of the same command skips them. The same command gives the same bytes (no timestamps
in the HDF5 files, deterministic seeds and batch composition).

Step t of an episode stores the observation before action t: front/wrist frames, the
flattened privileged state (keys sorted; layout in meta["state_layout"], zero-padded to
meta["state_dim"]) and the expert's action.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import re
import sys
import time

from envs_mjx import runtime
runtime.setup()   # before jax: XLA flags, third-party noise filters
import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import dataset as ds
from envs_mjx._paths import dir_problem
from envs_mjx.console import add_verbosity_args, apply_verbosity, progress_bar
from envs_mjx.check_experts import resolve_tasks
from envs_mjx.env import EnvConfig, make_env
from envs_mjx.seeds import check_demo_seeds
from envs_mjx.tasks import SPLITS

SHARDS_PER_TASK = 1000
MAX_ATTEMPTS_FACTOR = 4          # give up on a task after this many attempts per wanted episode


def state_layout(env) -> list[tuple[str, int]]:
    """[(key, size)] of the flattened privileged state, keys sorted."""
    shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs["state"]
    return [(k, int(np.prod(shapes[k].shape))) for k in sorted(shapes)]


def flatten_state(st: dict, dim: int) -> jax.Array:
    """obs["state"] dict -> float32 [dim] (sorted keys, zero-padded)."""
    v = jnp.concatenate([jnp.ravel(st[k]).astype(jnp.float32) for k in sorted(st)])
    return jnp.pad(v, (0, dim - v.shape[0]))


def make_batch_fn(env, state_dim: int, action_noise: float = 0.0):
    """jit(vmap(episode)): keys [B, 2] -> dict of per-step arrays [B, T, ...], length [B],
    success [B], and the task info (for instructions).

    action_noise > 0 (metres): DART-style noise injection (Laskey et al., 2017). The env
    executes the expert's Δxyz plus Gaussian noise of this std per axis (gripper untouched),
    but the stored label is the expert's clean action for the state it saw. The reactive
    expert then corrects the drift, so the demos cover states slightly off the expert's own
    path: the states a learned policy reaches after small errors."""
    def episode(key):
        k_noise = jax.random.fold_in(key, 1)      # reset keeps `key`: noise 0 = old recordings

        def body(carry, t):
            s, es = carry
            a, es = env.expert(s.obs["state"], es)
            a = jnp.asarray(a, jnp.float32)
            executed = a
            if action_noise > 0:
                eps = jax.random.normal(jax.random.fold_in(k_noise, t), (3,), jnp.float32)
                executed = a.at[:3].add(action_noise * eps)
            s2 = env.step(s, executed)
            out = {"front": s.obs["front"], "wrist": s.obs["wrist"], "action": a,
                   "state": flatten_state(s.obs["state"], state_dim), "done": s2.done}
            return (s2, es), out

        s0 = env.reset(key)
        (s, _), traj = jax.lax.scan(body, (s0, env.expert_init()), jnp.arange(env.episode_length))
        length = jnp.where(traj["done"].any(), jnp.argmax(traj["done"]) + 1, env.episode_length)
        return traj, length.astype(jnp.int32), s.success, s.info["task"]

    return jax.jit(jax.vmap(episode))


def env_hash_payload(env) -> dict:
    return {"env_config": dataclasses.asdict(env.cfg), "split": env.split,
            "mjcf_sha256": hashlib.sha256(env.xml.encode()).hexdigest()}


def env_hash(task: str, split: str = "seen", cfg: EnvConfig | None = None) -> str:
    """Per-task hash of env config + MJCF (what meta["task_hashes"][task] stores)."""
    return ds.config_hash(env_hash_payload(make_env(task, split, cfg or EnvConfig())))


def _write_atomic_json(path: str, obj: dict) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_shard(path: str, eps: list[dict], config_hash: str, image_size: int, state_dim: int) -> None:
    """Atomically write the episodes `eps` (dicts of per-step arrays + per-episode fields)."""
    import h5py

    H = image_size
    lengths = np.array([e["length"] for e in eps], np.int64)
    n = int(lengths.sum())
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if eps else np.zeros(0, np.int64)

    def cat(k, tail, dt):
        return np.concatenate([e[k] for e in eps]).astype(dt) if eps else np.zeros((0, *tail), dt)

    tmp = f"{path}.tmp-{os.getpid()}"
    strs = h5py.string_dtype("utf-8")
    kw = dict(track_times=False)
    with h5py.File(tmp, "w", libver=("earliest", "v110"), track_order=False) as f:
        f.attrs["config_hash"] = config_hash
        f.attrs["format_version"] = ds.FORMAT_VERSION
        f.attrs["n_episodes"] = len(eps)
        f.attrs["n_steps"] = n
        for k in ("front", "wrist"):
            arr = cat(k, (H, H, 3), np.uint8)
            f.create_dataset(k, data=arr, chunks=(max(1, min(64, n)), H, H, 3) if n else None, **kw)
        f.create_dataset("action", data=cat("action", (4,), np.float32), **kw)
        f.create_dataset("state", data=cat("state", (state_dim,), np.float32), **kw)
        f.create_dataset("ep_offset", data=offsets, **kw)
        f.create_dataset("ep_length", data=lengths, **kw)
        f.create_dataset("ep_seed", data=np.array([e["seed"] for e in eps], np.int64), **kw)
        f.create_dataset("ep_success", data=np.array([e["success"] for e in eps], bool), **kw)
        f.create_dataset("ep_task", data=np.array([e["task"] for e in eps], dtype=object), dtype=strs, **kw)
        f.create_dataset("ep_instruction", data=np.array([e["instruction"] for e in eps], dtype=object),
                         dtype=strs, **kw)
    os.replace(tmp, path)


def existing_shards(out: str, config_hash: str, image_size: int, state_dim: int) -> dict:
    """{name: (episodes, steps)} of the shards an earlier run of this recording finished in
    `out`. Each is checked as the loader checks it (config hash, format version, fields,
    shapes) before anything is recorded; a shard of another recording or an unreadable one
    raises DatasetError (one line)."""
    found = {}
    for name in sorted(os.listdir(out)):
        if re.fullmatch(r"shard-\d{5}\.h5", name):
            try:
                found[name] = ds.check_shard(os.path.join(out, name), config_hash, image_size, state_dim)
            except ds.DatasetError as e:
                raise ds.DatasetError(f"cannot resume into {out!r}: {e}; delete {name} to re-record "
                                      "it or use a new --out") from None
    return found


def record(tasks: list[str], episodes_per_task: int, split: str, out: str, batch: int = 16,
           seed_base: int = ds.DEMO_SEED_BASE, cfg: EnvConfig | None = None, progress: bool = True,
           action_noise: float = 0.0, log=print) -> dict:
    """Record (or resume) a dataset; returns the final meta dict. action_noise: std (m) of
    the DART noise added to the executed Δxyz (labels stay clean; see make_batch_fn).
    progress: a bar on a terminal, periodic lines otherwise; log: where the per-task lines
    go (None: nowhere)."""
    cfg = cfg or EnvConfig()
    if not cfg.render:
        raise ValueError("record needs EnvConfig(render=True): demos store camera frames")
    if episodes_per_task < 1 or batch < 1:
        raise ValueError("--episodes-per-task and --batch must be >= 1")
    if not 0.0 <= action_noise <= cfg.max_delta:
        raise ValueError(f"--action-noise {action_noise} must be in [0, max_delta = {cfg.max_delta}] m")
    max_attempts = episodes_per_task * MAX_ATTEMPTS_FACTOR
    check_demo_seeds(seed_base, max_attempts)
    if -(-max_attempts // batch) > SHARDS_PER_TASK:
        raise ValueError(f"too many shards per task; raise --batch above {max_attempts // SHARDS_PER_TASK}")
    if problem := dir_problem(out):
        raise ValueError(f"--out {out}: {problem}")
    os.makedirs(out, exist_ok=True)

    envs = {t: make_env(t, split, cfg) for t in tasks}
    layouts = {t: state_layout(e) for t, e in envs.items()}
    state_dim = max(sum(s for _, s in lay) for lay in layouts.values())
    task_hashes = {t: ds.config_hash(env_hash_payload(e)) for t, e in envs.items()}
    meta = {"format_version": ds.FORMAT_VERSION, "tasks": tasks, "split": split,
            "episodes_per_task": episodes_per_task, "batch": batch, "seed_base": seed_base,
            "env_config": dataclasses.asdict(cfg), "task_hashes": task_hashes,
            "state_layout": {t: [list(x) for x in lay] for t, lay in layouts.items()},
            "state_dim": state_dim, "image_size": cfg.image_size,
            "episode_length": {t: e.episode_length for t, e in envs.items()},
            "action": ["dx", "dy", "dz", "grip"], "seed_rule": "episode seed = seed_base + attempt index per task",
            "demo_seed_base": ds.DEMO_SEED_BASE, "eval_seed_base": ds.EVAL_SEED_BASE}
    if action_noise > 0:          # absent when 0, so noise-free recordings keep their hash
        meta["action_noise"] = float(action_noise)
    meta["hash_fields"] = sorted(k for k in meta if k != "hash_fields")
    meta["config_hash"] = ds.config_hash({k: meta[k] for k in meta["hash_fields"]})
    mpath = os.path.join(out, ds.META_NAME)
    if os.path.exists(mpath):
        old = ds.read_meta(out)
        if old["config_hash"] != meta["config_hash"]:
            raise ds.DatasetError(f"{out!r} holds a different recording (config hash {old['config_hash']} != "
                                  f"{meta['config_hash']}); use a new --out or delete it")
    done = existing_shards(out, meta["config_hash"], cfg.image_size, state_dim)
    shards: list[str] = []
    meta.update(shards=shards, n_steps=0, n_episodes=0, complete=False)
    bar = progress_bar(total=episodes_per_task * len(tasks), desc="record", unit="ep", enabled=progress, log=log)
    for k, task in enumerate(tasks):
        env, fn, got, t0 = envs[task], None, 0, time.time()
        for j in range(SHARDS_PER_TASK):
            if got >= episodes_per_task or j * batch >= max_attempts:
                break
            name = ds.SHARD_FMT.format(k * SHARDS_PER_TASK + j)
            path = os.path.join(out, name)
            if name in done:                       # finished by an earlier run
                n_ep, n_st = done[name]
            else:
                fn = fn or make_batch_fn(env, state_dim, action_noise)
                seeds = seed_base + j * batch + np.arange(batch)
                traj, length, success, tinfo = jax.device_get(fn(ds.episode_keys(seeds)))
                eps = []
                for i in np.flatnonzero(success)[: episodes_per_task - got]:
                    L = int(length[i])
                    info_i = jax.tree_util.tree_map(lambda x: x[i], tinfo)
                    eps.append({"front": traj["front"][i, :L], "wrist": traj["wrist"][i, :L],
                                "action": traj["action"][i, :L], "state": traj["state"][i, :L],
                                "length": L, "seed": int(seeds[i]), "success": True, "task": task,
                                "instruction": env.instruction(info_i, int(seeds[i]))})
                write_shard(path, eps, meta["config_hash"], cfg.image_size, state_dim)
                n_ep, n_st = len(eps), int(sum(e["length"] for e in eps))
            got += n_ep
            shards.append(name)
            meta["n_steps"] += n_st
            meta["n_episodes"] += n_ep
            _write_atomic_json(mpath, meta)
            bar.update(n_ep)
        bar.write(f"{task}: {got} episodes ({time.time() - t0:.0f} s)")
        if got < episodes_per_task:
            print(f"warning: {task}: only {got}/{episodes_per_task} successful episodes in "
                  f"{max_attempts} attempts", file=sys.stderr)
    bar.close()
    meta["complete"] = True
    _write_atomic_json(mpath, meta)
    return meta


def export_gifs(data_dir: str, out: str, per_task: int = 1, scale: int = 3, fps: int = 10) -> list[str]:
    """Write `per_task` episodes of each task as GIFs (front | wrist side by side)."""
    import imageio.v2 as imageio

    demos = ds.load(data_dir)
    os.makedirs(out, exist_ok=True)
    written, seen = [], {}
    for i in range(demos.n_episodes):
        task = str(demos.ep_task[i])
        if seen.get(task, 0) >= per_task:
            continue
        seen[task] = seen.get(task, 0) + 1
        ep = demos.episode(i)
        frames = np.concatenate([ep["front"], ep["wrist"]], axis=2).repeat(scale, 1).repeat(scale, 2)
        path = os.path.join(out, f"{task.replace('/', '_')}_{seen[task] - 1}.gif")
        imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)
        written.append(path)
    return written


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="all", help="'all' or comma list, e.g. button,pick_place/red/green")
    p.add_argument("--episodes-per-task", type=int, default=50)
    p.add_argument("--split", default="seen", choices=SPLITS)
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, default=16, help="envs per jitted batch (= attempts per shard)")
    p.add_argument("--seed-base", type=int, default=ds.DEMO_SEED_BASE)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--gif", default=None, metavar="DATA_DIR", help="export GIFs of DATA_DIR into --out instead")
    p.add_argument("--action-noise", type=float, default=0.0,
                   help="DART noise: std (m) added to the executed expert Δxyz; labels stay clean (default 0)")
    p.add_argument("--no-progress", action="store_true")
    add_verbosity_args(p)
    a = p.parse_args(argv)
    if problem := dir_problem(a.out):
        print(f"error: --out {a.out}: {problem}", file=sys.stderr)
        return 2
    apply_verbosity(a)
    runtime.enable_compilation_cache()   # a second recording reuses the compiled expert rollouts
    try:
        if a.gif:
            for path in export_gifs(a.gif, a.out):
                print(path)
            return 0
        tasks = resolve_tasks(a.tasks)
        t0 = time.time()
        meta = record(tasks, a.episodes_per_task, a.split, a.out, a.batch, a.seed_base,
                      EnvConfig(image_size=a.image_size), progress=not (a.no_progress or a.quiet),
                      action_noise=a.action_noise, log=None if a.quiet else print)
    except (ValueError, ds.DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{meta['n_episodes']} episodes, {meta['n_steps']} steps in {len(meta['shards'])} shards "
          f"-> {a.out} ({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
