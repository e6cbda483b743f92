"""The recorded-demo container: loader, validator and shard writer (`envs_mjx.recording`
records into it).

Container (see docs/ARCHITECTURE.md, "Demo container"): a directory with `meta.json` and
shards `shard-XXXXX.h5`. Each shard holds whole successful episodes, steps concatenated:
  front, wrist  uint8   [N, H, W, 3]     action  float32 [N, 4]     state  float32 [N, S]
  ep_offset, ep_length, ep_seed  int64 [E]   ep_success bool [E]
  ep_task, ep_instruction        utf-8 str [E]
`ep_offset` is relative to its shard; `load` rebases it onto the concatenated arrays.

Seeds: demo episode i (0-based attempt index) of a task uses seed `seed_base + i`, inside the
demo range of `envs_mjx.seeds` (record.py refuses anything else); evaluation episodes come
from the disjoint reporting and selection ranges.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Any

import numpy as np

FORMAT_VERSION = 1
META_NAME = "meta.json"
SHARD_FMT = "shard-{:05d}.h5"

STEP_FIELDS = ("front", "wrist", "action", "state")
EPISODE_FIELDS = ("ep_offset", "ep_length", "ep_seed", "ep_success", "ep_task", "ep_instruction")


class DatasetError(Exception):
    """A missing, truncated, corrupt or mismatched demo dataset (message is one line)."""


@dataclasses.dataclass(frozen=True)
class Demos:
    """All episodes of a dataset, shards concatenated (N steps, E episodes).

    front, wrist: uint8 [N, H, W, 3] (empty [0, H, W, 3] when loaded with images=False);
    action: float32 [N, 4]; state: float32 [N, S]; ep_offset/ep_length/ep_seed: int64 [E]
    (ep_offset indexes the step arrays); ep_success: bool [E]; ep_task, ep_instruction:
    str [E] (numpy object arrays); meta: the parsed meta.json.
    """

    front: np.ndarray
    wrist: np.ndarray
    action: np.ndarray
    state: np.ndarray
    ep_offset: np.ndarray
    ep_length: np.ndarray
    ep_seed: np.ndarray
    ep_success: np.ndarray
    ep_task: np.ndarray
    ep_instruction: np.ndarray
    meta: dict

    @property
    def n_episodes(self) -> int:
        return int(self.ep_length.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.action.shape[0])

    def episode(self, i: int) -> dict:
        """Step arrays of episode i (views) plus its per-episode fields."""
        s = slice(int(self.ep_offset[i]), int(self.ep_offset[i] + self.ep_length[i]))
        out = {k: getattr(self, k)[s] for k in STEP_FIELDS if getattr(self, k).shape[0]}
        out.update(
            task=str(self.ep_task[i]),
            instruction=str(self.ep_instruction[i]),
            seed=int(self.ep_seed[i]),
            success=bool(self.ep_success[i]),
        )
        return out


def config_hash(payload: Any) -> str:
    """sha256 (hex, 16 chars) of a JSON-serialisable payload, key order independent."""
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def read_meta(path: str) -> dict:
    mpath = os.path.join(path, META_NAME)
    if os.path.exists(path) and not os.path.isdir(path):
        raise DatasetError(
            f"dataset {path!r} is a file, not a dataset directory (give the directory "
            f"that holds {META_NAME} and the shards)"
        )
    if not os.path.isdir(path):
        raise DatasetError(f"dataset {path!r} not found (record one with `python -m envs_mjx.record --out {path}`)")
    if not os.path.isfile(mpath):
        raise DatasetError(
            f"dataset {path!r} has no {META_NAME} (incomplete recording? rerun envs_mjx.record to resume)"
        )
    try:
        with open(mpath) as f:
            meta = json.load(f)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{mpath}: unreadable meta.json ({e.__class__.__name__}: {e})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{mpath}: meta.json is not a JSON object (not written by envs_mjx.record?)")
    ver = meta.get("format_version")
    if ver != FORMAT_VERSION:
        raise DatasetError(
            f"{mpath}: format_version {ver!r}, this loader reads {FORMAT_VERSION} (re-record the dataset)"
        )
    for k in ("config_hash", "shards", "image_size", "state_dim"):
        if k not in meta:
            raise DatasetError(f"{mpath}: meta.json lacks {k!r} (not written by envs_mjx.record?)")
    shards = meta["shards"]
    bad = [n for n in shards if not is_shard_name(n)] if isinstance(shards, list) else [shards]
    if bad:
        raise DatasetError(
            f"{mpath}: shard entry {bad[0]!r} is not a file name inside the dataset "
            "directory (meta.json edited by hand?)"
        )
    payload = {k: meta.get(k) for k in meta.get("hash_fields", [])}
    if meta.get("hash_fields") and config_hash(payload) != meta["config_hash"]:
        raise DatasetError(f"{mpath}: config_hash does not match its own env config (meta.json edited by hand?)")
    return meta


def is_shard_name(name) -> bool:
    """A plain file name: shards live directly in the dataset directory, never elsewhere."""
    return (
        isinstance(name, str)
        and name not in ("", ".", "..")
        and os.path.basename(name) == name
        and not any(c in name for c in "\\\0")
    )


def _read_shard(fpath: str, meta: dict, images: bool) -> dict:
    import h5py

    if os.path.isdir(fpath):
        raise DatasetError(
            f"shard {fpath!r} listed in meta.json is a directory, not an HDF5 file "
            "(remove it and rerun envs_mjx.record to resume)"
        )
    if not os.path.isfile(fpath):
        raise DatasetError(f"shard {fpath!r} listed in meta.json is missing (rerun envs_mjx.record to resume)")
    H = meta["image_size"]
    S = meta["state_dim"]
    try:
        with h5py.File(fpath, "r") as f:
            if f.attrs.get("config_hash") != meta["config_hash"]:
                raise DatasetError(
                    f"{fpath}: config_hash {f.attrs.get('config_hash')!r} != meta.json "
                    f"{meta['config_hash']!r} (shards from different recordings mixed)"
                )
            ver = f.attrs.get("format_version")
            ver = ver.item() if isinstance(ver, np.generic) else ver
            if not isinstance(ver, int) or ver != FORMAT_VERSION:
                raise DatasetError(
                    f"{fpath}: shard format_version {ver!r}, this loader reads {FORMAT_VERSION} (re-record the dataset)"
                )
            missing = [k for k in STEP_FIELDS + EPISODE_FIELDS if k not in f]
            if missing:
                raise DatasetError(f"{fpath}: missing dataset(s) {', '.join(missing)} (truncated shard?)")
            out = {}
            for k in EPISODE_FIELDS:
                out[k] = f[k][()]
            for k in ("ep_task", "ep_instruction"):
                out[k] = np.array([v.decode() if isinstance(v, bytes) else str(v) for v in out[k]], dtype=object)
            for k in STEP_FIELDS:
                if k in ("front", "wrist") and not images:
                    d = f[k]
                    out[k] = np.zeros((0, *d.shape[1:]), d.dtype)
                    out[k + "_shape"] = d.shape
                    out[k + "_dtype"] = d.dtype
                else:
                    out[k] = f[k][()]
                    out[k + "_shape"] = out[k].shape
                    out[k + "_dtype"] = out[k].dtype
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError) as e:
        raise DatasetError(
            f"{fpath}: unreadable HDF5 shard ({e.__class__.__name__}: {str(e).splitlines()[0]})"
        ) from None

    expect = {
        "front": ((H, H, 3), np.uint8),
        "wrist": ((H, H, 3), np.uint8),
        "action": ((4,), np.float32),
        "state": ((S,), np.float32),
    }
    n = out["action_shape"][0]
    for k, (tail, dt) in expect.items():
        shp, got_dt = out[k + "_shape"], out[k + "_dtype"]
        if tuple(shp[1:]) != tail or got_dt != dt or shp[0] != n:
            raise DatasetError(
                f"{fpath}: {k} has shape {tuple(shp)} {got_dt}, expected [{n}, "
                f"{', '.join(map(str, tail))}] {np.dtype(dt)}"
            )
    E = out["ep_length"].shape[0]
    for k in EPISODE_FIELDS:
        if out[k].shape != (E,):
            raise DatasetError(f"{fpath}: {k} has shape {out[k].shape}, expected [{E}]")
    off, ln = out["ep_offset"].astype(np.int64), out["ep_length"].astype(np.int64)
    if E and (off[0] != 0 or np.any(off[1:] != np.cumsum(ln)[:-1]) or ln.sum() != n or np.any(ln <= 0)):
        raise DatasetError(f"{fpath}: ep_offset/ep_length do not tile the {n} steps (truncated shard?)")
    return out


def check_shard(fpath: str, config_hash: str, image_size: int, state_dim: int) -> tuple[int, int]:
    """(episodes, steps) of one shard, checked as `load` checks it (config hash, format
    version, fields, shapes; images are not read). Raises DatasetError."""
    sh = _read_shard(
        fpath, {"config_hash": config_hash, "image_size": image_size, "state_dim": state_dim}, images=False
    )
    return int(sh["ep_length"].shape[0]), int(sh["action_shape"][0])


def load(path: str, images: bool = True, expected_hash: str | None = None) -> Demos:
    """Load and validate a demo directory; raises `DatasetError` (one line) on any problem.

    images=False skips the frame arrays (front/wrist come back with 0 rows) for fast
    statistics. expected_hash: the config hash the caller's env produces
    (`envs_mjx.recording.env_hash`); a mismatch means the demos came from another env.
    """
    meta = read_meta(path)
    known = {meta["config_hash"], *meta.get("task_hashes", {}).values()}
    if expected_hash is not None and expected_hash not in known:
        raise DatasetError(
            f"dataset {path!r} was recorded with env config hash {meta['config_hash']}, "
            f"current env has {expected_hash} (re-record or use matching EnvConfig)"
        )
    if not meta.get("complete", True):
        raise DatasetError(
            f"dataset {path!r} is an unfinished recording (rerun the same envs_mjx.record command to resume)"
        )
    if not meta["shards"]:
        raise DatasetError(f"dataset {path!r} has no shards (recording never finished a shard)")
    parts = [_read_shard(os.path.join(path, s), meta, images) for s in meta["shards"]]
    cat = {}
    for k in STEP_FIELDS + EPISODE_FIELDS:
        cat[k] = np.concatenate([p[k] for p in parts], axis=0)
    lengths = [p["ep_length"] for p in parts]
    starts = np.cumsum([0] + [int(l.sum()) for l in lengths[:-1]])
    cat["ep_offset"] = np.concatenate([p["ep_offset"].astype(np.int64) + s for p, s in zip(parts, starts)])
    n_total = meta.get("n_steps")
    if n_total is not None and n_total != cat["action"].shape[0]:
        raise DatasetError(f"dataset {path!r}: meta.json says {n_total} steps, shards hold {cat['action'].shape[0]}")
    for k in ("ep_length", "ep_seed"):
        cat[k] = cat[k].astype(np.int64)
    cat["ep_success"] = cat["ep_success"].astype(bool)
    return Demos(meta=meta, **cat)


def episode_keys(seeds):
    """jax.Array of PRNG keys, uint32 [len(seeds), 2], for episode seeds (recording and evaluation both use this)."""
    import jax
    import jax.numpy as jnp

    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(np.asarray(seeds, np.int64) % (2**31), jnp.uint32))


# ----------------------------------------------------------------------------- writing


def write_atomic_json(path: str, obj: dict) -> None:
    """Write `obj` as JSON to `path` through a temporary file and a rename (meta.json)."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_shard(path: str, eps: list[dict], config_hash: str, image_size: int, state_dim: int) -> None:
    """Atomically write the episodes `eps` (dicts of per-step arrays + per-episode fields)
    as one shard: a temporary file, then a rename."""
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
        f.attrs["format_version"] = FORMAT_VERSION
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
        f.create_dataset(
            "ep_instruction", data=np.array([e["instruction"] for e in eps], dtype=object), dtype=strs, **kw
        )
    os.replace(tmp, path)
