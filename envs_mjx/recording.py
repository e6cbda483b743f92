"""Recording scripted-expert demos into the chunked HDF5 container (see envs_mjx/dataset.py);
the command line is `python -m envs_mjx.record` (envs_mjx/record.py).

    meta = record(["reach/red", "button"], episodes_per_task=50, split="seen", out=DIR)
    meta = record(["reach", "push"], episodes_per_task="1000,push=4000", split="seen", out=DIR)

Per task, attempts run in batches of `batch` envs (one jitted vmap of a loop that ends when
the batch's last episode is done); attempt i uses seed `seed_base + i` (default
`seeds.DEMO_SEED_BASE`; evaluation uses the disjoint ranges from `seeds.EVAL_SEED_BASE` on).
Successful episodes are kept, cut at the step the task succeeded, until the task has
its count of them (`tasks.episode_counts`: one for every task, or per family). Batch j of
task k is shard `shard-{k * 1000 + j:05d}.h5`, written to a temp file and renamed, and
meta.json is rewritten (also atomically) after every shard: a killed run leaves only whole
shards and a rerun of the same command skips them. The same command gives the same bytes (no
timestamps in the HDF5 files, deterministic seeds and batch composition).

Step t of an episode stores the observation before action t: front/wrist frames, the
flattened privileged state (keys sorted; layout in meta["state_layout"], zero-padded to
meta["state_dim"]) and the expert's action.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import dataset as ds
from envs_mjx import runtime
from envs_mjx._paths import dir_problem
from envs_mjx.console import progress_bar
from envs_mjx.env import EnvConfig, make_env
from envs_mjx.seeds import DEMO_SEED_BASE, EVAL_SEED_BASE, check_demo_seeds
from envs_mjx.tasks import episode_counts, episodes_meta

SHARDS_PER_TASK = 1000
MAX_ATTEMPTS_FACTOR = 4  # give up on a task after this many attempts per wanted episode


def state_layout(env) -> list[tuple[str, int]]:
    """[(key, size)] of the flattened privileged state, keys sorted."""
    shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs["state"]
    return [(k, int(np.prod(shapes[k].shape))) for k in sorted(shapes)]


def flatten_state(st: dict, dim: int) -> jax.Array:
    """obs["state"] dict -> float32 [dim] (sorted keys, zero-padded)."""
    v = jnp.concatenate([jnp.ravel(st[k]).astype(jnp.float32) for k in sorted(st)])
    return jnp.pad(v, (0, dim - v.shape[0]))


def make_batch_fn(env, state_dim: int, action_noise: float = 0.0):
    """jit of keys [B, 2] -> dict of per-step arrays [B, T, ...], length [B], success [B],
    and the task info (for instructions); a batch stops at its last episode's done
    (`Env.expert_batch(until_done=True)`). action_noise > 0 (metres): DART noise on the
    executed Δxyz, the stored labels stay the expert's (`Env.expert_episode`)."""

    def keep(s, a, s2):
        return {
            "front": s.obs["front"],
            "wrist": s.obs["wrist"],
            "action": a,
            "state": flatten_state(s.obs["state"], state_dim),
            "done": s2.done,
        }

    def episodes(keys):
        s, traj = env.expert_batch(keys, keep, action_noise=action_noise, until_done=True)
        done = traj["done"]
        length = jnp.where(done.any(1), jnp.argmax(done, 1) + 1, env.episode_length)
        return traj, length.astype(jnp.int32), s.success, s.info["task"]

    return jax.jit(episodes)


# Built once per process and setup: a second `record` call of the same setup (a resume, a
# second dataset, the tests) reuses the env and the compiled program instead of tracing and
# compiling MJX again (tens of seconds on 2 cores).
@functools.lru_cache(maxsize=8)
def _cached_env(task: str, split: str, cfg: EnvConfig):
    return make_env(task, split, cfg)


@functools.lru_cache(maxsize=8)
def _compiled_batch_fn(task: str, split: str, cfg: EnvConfig, state_dim: int, action_noise: float, batch: int):
    keys = ds.episode_keys(np.arange(batch))
    return make_batch_fn(_cached_env(task, split, cfg), state_dim, action_noise).lower(keys).compile()


def env_hash_payload(env) -> dict:
    return {
        "env_config": env.cfg.to_dict(),
        "split": env.split,
        "mjcf_sha256": hashlib.sha256(env.xml.encode()).hexdigest(),
    }


def env_hash(task: str, split: str = "seen", cfg: EnvConfig | None = None) -> str:
    """Per-task hash of env config + MJCF (what meta["task_hashes"][task] stores)."""
    return ds.config_hash(env_hash_payload(make_env(task, split, cfg or EnvConfig())))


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
                raise ds.DatasetError(
                    f"cannot resume into {out!r}: {e}; delete {name} to re-record it or use a new --out"
                ) from None
    return found


def _needs_recording(k: int, done: dict, wanted: int, batch: int, max_attempts: int) -> bool:
    """Whether task number k, which wants `wanted` episodes, has a shard left to record (the
    record loop's walk over its shards, on the finished ones only)."""
    got = 0
    for j in range(SHARDS_PER_TASK):
        if got >= wanted or j * batch >= max_attempts:
            return False
        name = ds.SHARD_FMT.format(k * SHARDS_PER_TASK + j)
        if name not in done:
            return True
        got += done[name][0]
    return False


def compile_batch_fns(
    tasks: list[str],
    split: str,
    cfg: EnvConfig,
    state_dim: int,
    action_noise: float,
    batch: int,
    workers=None,
    log=print,
) -> dict:
    """{task: the compiled `make_batch_fn` program for keys [batch, 2]}, compiled `workers`
    threads at a time (default: min(tasks, CPU count, 8)): tracing holds the GIL, XLA's
    compilation runs outside it, so tasks' compilations overlap."""
    if not tasks:
        return {}
    n = runtime.compile_workers(len(tasks), workers)
    t0 = time.perf_counter()

    def compile_one(task):
        return _compiled_batch_fn(task, split, cfg, state_dim, action_noise, batch)

    with ThreadPoolExecutor(n) as ex:
        out = dict(zip(tasks, ex.map(compile_one, tasks)))
    if log:
        log(f"compiled the expert programs of {len(tasks)} task(s) in {time.perf_counter() - t0:.0f} s ({n} at a time)")
    return out


def record(
    tasks: list[str],
    episodes_per_task: int | str,
    split: str,
    out: str,
    batch: int = 16,
    seed_base: int = DEMO_SEED_BASE,
    cfg: EnvConfig | None = None,
    progress: bool = True,
    action_noise: float = 0.0,
    log=print,
) -> dict:
    """Record (or resume) a dataset; returns the final meta dict. episodes_per_task: an int
    or a per-family spec (`envs_mjx.tasks.episode_counts`). action_noise: std (m) of
    the DART noise added to the executed Δxyz (labels stay clean; see make_batch_fn).
    progress: a bar on a terminal, periodic lines otherwise; log: where the per-task lines
    go (None: nowhere)."""
    cfg = cfg or EnvConfig()
    if not cfg.render:
        raise ValueError("record needs EnvConfig(render=True): demos store camera frames")
    if cfg.instructions == "heldout":
        raise ValueError("demos never use the held-out paraphrases (EnvConfig.instructions='heldout'); record 'train'")
    counts = episode_counts(tasks, episodes_per_task)
    if batch < 1:
        raise ValueError("--batch must be >= 1")
    if not 0.0 <= action_noise <= cfg.max_delta:
        raise ValueError(f"--action-noise {action_noise} must be in [0, max_delta = {cfg.max_delta}] m")
    max_attempts = {t: n * MAX_ATTEMPTS_FACTOR for t, n in counts.items()}
    most = max(max_attempts.values())
    check_demo_seeds(seed_base, most)
    if -(-most // batch) > SHARDS_PER_TASK:
        raise ValueError(f"too many shards per task; raise --batch above {most // SHARDS_PER_TASK}")
    if problem := dir_problem(out):
        raise ValueError(f"--out {out}: {problem}")
    os.makedirs(out, exist_ok=True)

    envs = {t: _cached_env(t, split, cfg) for t in tasks}
    layouts = {t: state_layout(e) for t, e in envs.items()}
    state_dim = max(sum(s for _, s in lay) for lay in layouts.values())
    task_hashes = {t: ds.config_hash(env_hash_payload(e)) for t, e in envs.items()}
    meta = {
        "format_version": ds.FORMAT_VERSION,
        "tasks": tasks,
        "split": split,
        "episodes_per_task": episodes_meta(counts),
        "batch": batch,
        "seed_base": seed_base,
        "env_config": cfg.to_dict(),
        "task_hashes": task_hashes,
        "state_layout": {t: [list(x) for x in lay] for t, lay in layouts.items()},
        "state_dim": state_dim,
        "image_size": cfg.image_size,
        "episode_length": {t: e.episode_length for t, e in envs.items()},
        "action": ["dx", "dy", "dz", "grip"],
        "seed_rule": "episode seed = seed_base + attempt index per task",
        "demo_seed_base": DEMO_SEED_BASE,
        "eval_seed_base": EVAL_SEED_BASE,
    }
    if action_noise > 0:  # absent when 0, so noise-free recordings keep their hash
        meta["action_noise"] = float(action_noise)
    meta["hash_fields"] = sorted(k for k in meta if k != "hash_fields")
    meta["config_hash"] = ds.config_hash({k: meta[k] for k in meta["hash_fields"]})
    mpath = os.path.join(out, ds.META_NAME)
    if os.path.exists(mpath):
        old = ds.read_meta(out)
        if old["config_hash"] != meta["config_hash"]:
            raise ds.DatasetError(
                f"{out!r} holds a different recording (config hash {old['config_hash']} != "
                f"{meta['config_hash']}); use a new --out or delete it"
            )
    done = existing_shards(out, meta["config_hash"], cfg.image_size, state_dim)
    shards: list[str] = []
    meta.update(shards=shards, n_steps=0, n_episodes=0, complete=False)
    todo = [t for k, t in enumerate(tasks) if _needs_recording(k, done, counts[t], batch, max_attempts[t])]
    fns = compile_batch_fns(todo, split, cfg, state_dim, float(action_noise), batch, log=log)
    bar = progress_bar(total=sum(counts.values()), desc="record", unit="ep", enabled=progress, log=log)
    for k, task in enumerate(tasks):
        env, got, t0 = envs[task], 0, time.time()
        wanted, attempts = counts[task], max_attempts[task]
        for j in range(SHARDS_PER_TASK):
            if got >= wanted or j * batch >= attempts:
                break
            name = ds.SHARD_FMT.format(k * SHARDS_PER_TASK + j)
            path = os.path.join(out, name)
            if name in done:  # finished by an earlier run
                n_ep, n_st = done[name]
            else:
                seeds = seed_base + j * batch + np.arange(batch)
                traj, length, success, tinfo = jax.device_get(fns[task](ds.episode_keys(seeds)))
                eps = []
                for i in np.flatnonzero(success)[: wanted - got]:
                    L = int(length[i])
                    info_i = jax.tree_util.tree_map(lambda x: x[i], tinfo)
                    eps.append(
                        {
                            "front": traj["front"][i, :L],
                            "wrist": traj["wrist"][i, :L],
                            "action": traj["action"][i, :L],
                            "state": traj["state"][i, :L],
                            "length": L,
                            "seed": int(seeds[i]),
                            "success": True,
                            "task": task,
                            "instruction": env.instruction(info_i, int(seeds[i])),
                        }
                    )
                ds.write_shard(path, eps, meta["config_hash"], cfg.image_size, state_dim)
                n_ep, n_st = len(eps), int(sum(e["length"] for e in eps))
            got += n_ep
            shards.append(name)
            meta["n_steps"] += n_st
            meta["n_episodes"] += n_ep
            ds.write_atomic_json(mpath, meta)
            bar.update(n_ep)
        bar.write(f"{task}: {got} episodes ({time.time() - t0:.0f} s)")
        if got < wanted:
            print(
                f"warning: {task}: only {got}/{wanted} successful episodes in {attempts} attempts",
                file=sys.stderr,
            )
    bar.close()
    meta["complete"] = True
    ds.write_atomic_json(mpath, meta)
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
