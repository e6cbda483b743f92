"""Demos in the LeRobot dataset format (v3.0 layout): export, import, schema check.

    python -m envs_mjx.export --format lerobot DEMOS OUT        # container -> LeRobot dataset
    python -m envs_mjx.export import --format lerobot SRC OUT   # LeRobot dataset -> container
    python -m envs_mjx.export check --format lerobot SRC        # layout / schema check only

Needs pyarrow (`pip install -e '.[lerobot]'`); no LeRobot, pandas, HF datasets or ffmpeg.

Export layout (LeRobot codebase_version v3.0; many episodes per file):
  meta/info.json     fps (1 / ctrl_dt), features, totals, path templates, splits
  meta/stats.json    per feature: min, max, mean, std, count, q01 q10 q50 q90 q99 (images:
                     per channel, shape [3, 1, 1], in [0, 1])
  meta/tasks.parquet one row per distinct instruction: task_index, the task string as the
                     (pandas) index column `task`
  meta/episodes/chunk-000/file-000.parquet
                     episode_index, tasks, length, data/chunk_index, data/file_index,
                     dataset_from_index, dataset_to_index, meta/episodes/{chunk,file}_index,
                     stats/<feature>/<stat>, plus hirt_jax.{task,seed,success,shard}
  meta/hirt_jax.json the container's meta.json (env config, seeds, hashes, shard list)
  data/chunk-000/file-000.parquet (a new file past --file-mb, a new chunk every 1000 files)
                     one row per step, one row group per episode:
                     observation.images.front / .wrist  image (PNG bytes, struct{bytes, path})
                     observation.state  float32 [S]     action  float32 [4] (dx, dy, dz, grip)
                     timestamp float32, frame_index, episode_index, index, task_index int64
The instruction of an episode is its task string. Frames are lossless PNG, so import gives
back the exact arrays; importing an export of ours rewrites the same shards from
meta/hirt_jax.json and the hirt_jax.* columns (the same bytes as the original container).
Other LeRobot datasets import when their image features (not video) hold two square RGB
cameras of one size and their action has 4 values (--front/--wrist/--state/--action name
the features); their episodes get seed -1 and their task string as task name.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import numpy as np

from envs_mjx import dataset as ds

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk directory (LeRobot's default)
DATA_FILE_MB = 100  # LeRobot's default data file size
VIDEO_FILE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
OURS_PATH = "meta/hirt_jax.json"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
FRONT, WRIST, STATE, ACTION = "observation.images.front", "observation.images.wrist", "observation.state", "action"
DEFAULT_FEATURES = {  # LeRobot adds these to every dataset
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
EPISODE_COLUMNS = (
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
    "meta/episodes/chunk_index",
    "meta/episodes/file_index",
)
INFO_KEYS = (
    "codebase_version",
    "robot_type",
    "total_episodes",
    "total_frames",
    "total_tasks",
    "chunks_size",
    "data_files_size_in_mb",
    "video_files_size_in_mb",
    "fps",
    "splits",
    "data_path",
    "video_path",
    "features",
)


class ExportError(Exception):
    """A dataset that cannot be exported, imported or that breaks the layout (one line)."""


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ExportError("the LeRobot format needs pyarrow: pip install -e '.[lerobot]'") from None
    return pa, pq


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _unpng(b: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(b)) as im:
        return np.asarray(im.convert("RGB"), np.uint8)


# ----------------------------------------------------------------------------- stats


def _hist_quantile(cum: np.ndarray, n: int, q: float) -> float:
    """np.quantile (linear) of n uint8 values given their cumulative histogram."""
    pos = q * (n - 1)
    lo, hi = int(np.floor(pos)), int(np.ceil(pos))
    v_lo, v_hi = np.searchsorted(cum, lo + 1), np.searchsorted(cum, hi + 1)
    return float(v_lo + (v_hi - v_lo) * (pos - lo))


def feature_stats(x: np.ndarray, image: bool = False) -> dict:
    """LeRobot's per-feature statistics of x [N, ...]: vectors per dimension, images
    ([N, H, W, 3] uint8) per channel as [3, 1, 1] in [0, 1]. Exact, quantiles included
    (images through a 256-bin histogram per channel, so memory stays small)."""
    qkeys = [f"q{round(q * 100):02d}" for q in QUANTILES]
    if image:
        C = x.shape[-1]
        out = {k: [] for k in ("min", "max", "mean", "std", *qkeys)}
        vals = np.arange(256, dtype=np.float64)
        for c in range(C):
            h = np.bincount(np.ascontiguousarray(x[..., c]).reshape(-1), minlength=256).astype(np.float64)
            n = int(h.sum())
            nz = np.flatnonzero(h)
            mean = float((h * vals).sum() / n)
            out["min"].append(float(nz[0]))
            out["max"].append(float(nz[-1]))
            out["mean"].append(mean)
            out["std"].append(float(np.sqrt((h * (vals - mean) ** 2).sum() / n)))
            cum = np.cumsum(h)
            for q, k in zip(QUANTILES, qkeys):
                out[k].append(_hist_quantile(cum, n, q))
        res = {k: (np.asarray(v) / 255.0).reshape(C, 1, 1).tolist() for k, v in out.items()}
    else:
        flat = x.reshape(len(x), -1).astype(np.float64)
        res = {"min": flat.min(0), "max": flat.max(0), "mean": flat.mean(0), "std": flat.std(0)}
        for q, k in zip(QUANTILES, qkeys):
            res[k] = np.quantile(flat, q, axis=0)
        res = {k: v.tolist() for k, v in res.items()}
    res["count"] = [int(len(x))]
    return res


def _all_stats(cols: dict, features: dict) -> dict:
    return {k: feature_stats(cols[k], image=features[k]["dtype"] == "image") for k in features}


# ----------------------------------------------------------------------------- export


def _features(demos: ds.Demos) -> dict:
    H = int(demos.meta["image_size"])
    S = int(demos.state.shape[1])
    layouts = {json.dumps(v) for v in (demos.meta.get("state_layout") or {}).values()}
    names = None
    if len(layouts) == 1:  # one layout for every task: name each dimension
        names = [f"{k}_{i}" if n > 1 else k for k, n in json.loads(layouts.pop()) for i in range(n)]
        names += [f"pad_{i}" for i in range(S - len(names))]
        if len(names) != S:
            names = None
    img = {"dtype": "image", "shape": [H, H, 3], "names": ["height", "width", "channels"]}
    return {
        FRONT: dict(img),
        WRIST: dict(img),
        STATE: {"dtype": "float32", "shape": [S], "names": names},
        ACTION: {
            "dtype": "float32",
            "shape": [4],
            "names": list(demos.meta.get("action") or ["dx", "dy", "dz", "grip"]),
        },
        **json.loads(json.dumps(DEFAULT_FEATURES)),
    }


def _arrow_type(pa, ft: dict):
    if ft["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    t = {
        "float32": pa.float32(),
        "float64": pa.float64(),
        "int64": pa.int64(),
        "int32": pa.int32(),
        "bool": pa.bool_(),
        "string": pa.string(),
    }[ft["dtype"]]
    return t if list(ft["shape"]) == [1] else pa.list_(t, int(ft["shape"][0]))


def _hf_features(features: dict) -> dict:
    """The Hugging Face `datasets` feature JSON of the data table (parquet schema metadata)."""
    out = {}
    for k, ft in features.items():
        if ft["dtype"] == "image":
            out[k] = {"_type": "Image"}
        elif list(ft["shape"]) == [1]:
            out[k] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            out[k] = {
                "feature": {"dtype": ft["dtype"], "_type": "Value"},
                "length": int(ft["shape"][0]),
                "_type": "List",
            }
    return out


def _schema(pa, features: dict):
    meta = {b"huggingface": json.dumps({"info": {"features": _hf_features(features)}}).encode()}
    return pa.schema([(k, _arrow_type(pa, ft)) for k, ft in features.items()], metadata=meta)


def _tasks_table(pa, tasks: list[str]):
    """meta/tasks.parquet as pandas writes DataFrame({'task_index'}, index=Index(tasks, name='task'))."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("task", pa.string())], metadata={b"pandas": json.dumps(pandas_meta).encode()}
    )
    return pa.table({"task_index": np.arange(len(tasks), dtype=np.int64), "task": tasks}, schema=schema)


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=4)
        f.write("\n")
    os.replace(tmp, path)


def export_lerobot(
    demos_dir: str, out: str, robot_type: str = "franka_panda", file_mb: float = DATA_FILE_MB, log=print
) -> dict:
    """Write the demo container `demos_dir` as a LeRobot v3.0 dataset in `out` (a new or
    empty directory). Returns the info.json dict."""
    pa, pq = _pa()
    if os.path.exists(out) and os.listdir(out):
        raise ExportError(f"{out!r} is not empty; choose a new output directory")
    demos = ds.load(demos_dir)
    meta = demos.meta
    ctrl_dt = float((meta.get("env_config") or {}).get("ctrl_dt", 0.05))
    fps = round(1.0 / ctrl_dt)
    if abs(fps * ctrl_dt - 1.0) > 1e-6:
        raise ExportError(f"ctrl_dt {ctrl_dt} s is not 1/integer: LeRobot needs an integer fps")
    features = _features(demos)
    E, N = demos.n_episodes, demos.n_steps
    if E == 0:
        raise ExportError(f"{demos_dir!r} holds no episodes")
    tasks = list(dict.fromkeys(str(s) for s in demos.ep_instruction))  # first-seen order
    task_index = {t: i for i, t in enumerate(tasks)}
    ep_task_index = np.array([task_index[str(s)] for s in demos.ep_instruction], np.int64)
    shard_of = np.empty(E, object)
    i = 0
    for name in meta["shards"]:  # episodes are concatenated in shard order
        n = _shard_episodes(os.path.join(demos_dir, name))
        shard_of[i : i + n] = name
        i += n

    cols = {
        FRONT: demos.front,
        WRIST: demos.wrist,
        STATE: demos.state,
        ACTION: demos.action,
        "episode_index": np.repeat(np.arange(E, dtype=np.int64), demos.ep_length),
        "index": np.arange(N, dtype=np.int64),
        "task_index": np.repeat(ep_task_index, demos.ep_length),
    }
    cols["frame_index"] = cols["index"] - np.repeat(demos.ep_offset, demos.ep_length)
    cols["timestamp"] = (cols["frame_index"] / fps).astype(np.float32)
    schema = _schema(pa, features)

    os.makedirs(os.path.join(out, "meta"), exist_ok=True)
    chunk, file, writer, written, ep_rows = 0, 0, None, 0.0, []
    try:
        for e in range(E):
            s = slice(int(demos.ep_offset[e]), int(demos.ep_offset[e] + demos.ep_length[e]))
            arrays = []
            for k, ft in features.items():
                v = cols[k][s]
                if ft["dtype"] == "image":
                    arrays.append(pa.array([{"bytes": _png(im), "path": None} for im in v], type=schema.field(k).type))
                elif list(ft["shape"]) == [1]:
                    arrays.append(pa.array(v.reshape(-1), type=schema.field(k).type))
                else:
                    arrays.append(
                        pa.FixedSizeListArray.from_arrays(
                            pa.array(np.ascontiguousarray(v).reshape(-1)), int(ft["shape"][0])
                        )
                    )
            table = pa.Table.from_arrays(arrays, schema=schema)
            if writer is not None and written + table.nbytes / 2**20 > file_mb:
                writer.close()
                writer, written = None, 0.0
                chunk, file = _next_file(chunk, file)
            if writer is None:
                path = os.path.join(out, DATA_PATH.format(chunk_index=chunk, file_index=file))
                os.makedirs(os.path.dirname(path), exist_ok=True)
                writer = pq.ParquetWriter(path, schema, compression="snappy", use_dictionary=True)
            writer.write_table(table)  # one row group per episode
            written += table.nbytes / 2**20
            ep_stats = _all_stats({k: cols[k][s] for k in features}, features)
            row = {
                "episode_index": e,
                "tasks": [tasks[ep_task_index[e]]],
                "length": int(demos.ep_length[e]),
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": s.start,
                "dataset_to_index": s.stop,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
            for k, st in ep_stats.items():
                for sk, sv in st.items():
                    row[f"stats/{k}/{sk}"] = sv
            row.update(
                {
                    "hirt_jax.task": str(demos.ep_task[e]),
                    "hirt_jax.seed": int(demos.ep_seed[e]),
                    "hirt_jax.success": bool(demos.ep_success[e]),
                    "hirt_jax.shard": str(shard_of[e]),
                }
            )
            ep_rows.append(row)
    finally:
        if writer is not None:
            writer.close()

    path = os.path.join(out, EPISODES_PATH.format(chunk_index=0, file_index=0))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), path, compression="snappy")
    pq.write_table(_tasks_table(pa, tasks), os.path.join(out, TASKS_PATH))
    _write_json(os.path.join(out, STATS_PATH), _all_stats(cols, features))
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": E,
        "total_frames": N,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": int(max(1, round(file_mb))),
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": fps,
        "splits": {"train": f"0:{E}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
    }
    _write_json(os.path.join(out, INFO_PATH), info)
    _write_json(os.path.join(out, OURS_PATH), {"container_meta": meta, "exported_from": os.path.abspath(demos_dir)})
    if log is not None:
        log(f"{E} episodes, {N} frames, {len(tasks)} tasks -> {out} (LeRobot {CODEBASE_VERSION}, {fps} fps)")
    return info


def _shard_episodes(path: str) -> int:
    import h5py

    with h5py.File(path, "r") as f:
        return int(f.attrs["n_episodes"])


# ----------------------------------------------------------------------------- check


def _read_json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise ExportError(f"{path}: unreadable ({e.__class__.__name__}: {e})") from None


def _parquet_files(d: str) -> list[str]:
    """d/chunk-*/file-*.parquet, in chunk and file order."""
    if not os.path.isdir(d):
        return []
    return sorted(
        os.path.join(d, c, f)
        for c in os.listdir(d)
        if os.path.isdir(os.path.join(d, c))
        for f in os.listdir(os.path.join(d, c))
        if f.endswith(".parquet")
    )


def check_lerobot(root: str) -> dict:
    """Check `root` against the LeRobot v3.0 on-disk layout (info.json schema, the parquet
    schema of every data file against the features, episode boundaries, tasks, stats).
    Returns info.json; raises ExportError (one line) at the first violation."""
    pa, pq = _pa()
    if not os.path.isfile(os.path.join(root, INFO_PATH)):
        raise ExportError(f"{root!r} is not a LeRobot dataset (no {INFO_PATH})")
    info = _read_json(os.path.join(root, INFO_PATH))
    missing = [k for k in INFO_KEYS if k not in info]
    if missing:
        raise ExportError(f"{INFO_PATH} lacks {', '.join(missing)}")
    if info["codebase_version"] != CODEBASE_VERSION:
        raise ExportError(f"codebase_version {info['codebase_version']!r}, this reader knows {CODEBASE_VERSION}")
    if not (isinstance(info["fps"], int) and info["fps"] > 0):
        raise ExportError(f"fps {info['fps']!r} must be a positive integer")
    feats = info["features"]
    for k, ft in DEFAULT_FEATURES.items():
        if feats.get(k, {}).get("dtype") != ft["dtype"] or list(feats[k]["shape"]) != [1]:
            raise ExportError(f"feature {k!r} must be {ft['dtype']} [1] (LeRobot default feature)")
    for k, ft in feats.items():
        if not {"dtype", "shape"} <= set(ft) or "names" not in ft:
            raise ExportError(f"feature {k!r} needs dtype, shape and names")
        if ft["dtype"] == "video":
            if not info.get("video_path"):
                raise ExportError(f"video feature {k!r} but no video_path")
    files = _parquet_files(os.path.join(root, "data"))
    if not files:
        raise ExportError(f"{root}: no data/chunk-*/file-*.parquet")
    expect = {k: _arrow_type(pa, ft) for k, ft in feats.items() if ft["dtype"] != "video"}
    n_rows, index = 0, []
    for p in files:
        sch = pq.read_schema(p)
        for k, t in expect.items():
            if k not in sch.names:
                raise ExportError(f"{p}: no column {k!r}")
            got = sch.field(k).type
            ok = (
                got == t
                or (pa.types.is_list(got) or pa.types.is_fixed_size_list(got))
                and pa.types.is_fixed_size_list(t)
                and got.value_type == t.value_type
            )
            if not ok:
                raise ExportError(f"{p}: column {k!r} is {got}, feature says {t}")
        tab = pq.read_table(p, columns=["index", "episode_index", "frame_index", "timestamp", "task_index"])
        n_rows += tab.num_rows
        index.append(tab)
    if n_rows != info["total_frames"]:
        raise ExportError(f"data holds {n_rows} frames, info.json says {info['total_frames']}")
    t = pa.concat_tables(index)
    idx = t.column("index").to_numpy()
    if not np.array_equal(np.sort(idx), np.arange(n_rows)):
        raise ExportError("the `index` column is not 0..total_frames-1")
    ep_files = _parquet_files(os.path.join(root, "meta", "episodes"))
    if not ep_files:
        raise ExportError(f"{root}: no meta/episodes/chunk-*/file-*.parquet")
    eps = pa.concat_tables([pq.read_table(p) for p in ep_files], promote_options="default")
    missing = [c for c in EPISODE_COLUMNS if c not in eps.column_names]
    if missing:
        raise ExportError(f"meta/episodes lacks {', '.join(missing)}")
    if eps.num_rows != info["total_episodes"]:
        raise ExportError(f"meta/episodes has {eps.num_rows} rows, info.json says {info['total_episodes']}")
    e = {c: eps.column(c).to_pylist() for c in ("episode_index", "length", "dataset_from_index", "dataset_to_index")}
    if e["episode_index"] != list(range(eps.num_rows)):
        raise ExportError("meta/episodes episode_index is not 0..total_episodes-1")
    if (
        any(b - a != n for a, b, n in zip(e["dataset_from_index"], e["dataset_to_index"], e["length"]))
        or e["dataset_from_index"][:1] not in ([], [0])
        or e["dataset_to_index"][-1:] not in ([], [n_rows])
        or e["dataset_from_index"][1:] != e["dataset_to_index"][:-1]
    ):
        raise ExportError("meta/episodes dataset_from_index / dataset_to_index do not tile the frames")
    order = np.argsort(idx)
    ep_col = t.column("episode_index").to_numpy()[order]
    if not np.array_equal(ep_col, np.repeat(np.arange(eps.num_rows), e["length"])):
        raise ExportError("frames' episode_index disagrees with meta/episodes")
    tasks = pq.read_table(os.path.join(root, TASKS_PATH))
    idx = (tasks.schema.pandas_metadata or {}).get("index_columns") or [None]
    # the task strings are the pandas index: named `task` (LeRobot main) or unnamed
    # (`__index_level_0__`, LeRobot 0.4); readers set the name on load
    if (
        len(idx) != 1
        or idx[0] not in tasks.column_names
        or not (
            pa.types.is_string(tasks.schema.field(idx[0]).type)
            or pa.types.is_large_string(tasks.schema.field(idx[0]).type)
        )
    ):
        raise ExportError(f"{TASKS_PATH} must hold the task strings as its pandas index column")
    if tasks.num_rows != info["total_tasks"] or tasks.column("task_index").to_pylist() != list(range(tasks.num_rows)):
        raise ExportError(f"{TASKS_PATH}: task_index is not 0..total_tasks-1")
    ti = t.column("task_index").to_numpy()
    if len(ti) and (ti.min() < 0 or ti.max() >= tasks.num_rows):
        raise ExportError("a frame's task_index is not in meta/tasks.parquet")
    stats = _read_json(os.path.join(root, STATS_PATH))
    for k, ft in feats.items():
        if ft["dtype"] in ("string", "video"):
            continue
        st = stats.get(k)
        if not st or not {"min", "max", "mean", "std", "count"} <= set(st):
            raise ExportError(f"{STATS_PATH} lacks min/max/mean/std/count of {k!r}")
        want = (3, 1, 1) if ft["dtype"] == "image" else tuple(ft["shape"])
        if np.shape(st["mean"]) != want:
            raise ExportError(f"{STATS_PATH}: {k} stats have shape {np.shape(st['mean'])}, want {want}")
    return info


# ----------------------------------------------------------------------------- import


def _pick(feats: dict, key: str, kind: str) -> dict:
    if key not in feats:
        raise ExportError(f"no feature {key!r} (have {', '.join(sorted(feats))}); name the {kind} with --{kind}")
    return feats[key]


def import_lerobot(
    src: str, out: str, front: str = FRONT, wrist: str = WRIST, state: str = STATE, action: str = ACTION, log=print
) -> dict:
    """Read the LeRobot v3.0 dataset `src` into a demo container in `out` (new or empty).
    Returns the container's meta dict. An export of ours comes back as the same shards and
    meta.json; other datasets get a container of their own (see the module doc)."""
    pa, pq = _pa()
    info = check_lerobot(src)
    if os.path.exists(out) and os.listdir(out):
        raise ExportError(f"{out!r} is not empty; choose a new output directory")
    feats = info["features"]
    for key, kind in ((front, "front"), (wrist, "wrist")):
        ft = _pick(feats, key, kind)
        if ft["dtype"] != "image":
            raise ExportError(
                f"{key!r} is a {ft['dtype']} feature; import reads image features (PNG/JPEG "
                "frames in parquet), not videos"
            )
    H = int(feats[front]["shape"][0])
    for key in (front, wrist):
        shp = list(feats[key]["shape"])
        if shp != [H, H, 3]:
            raise ExportError(
                f"{key!r} has shape {shp}; the container needs square RGB frames of one size ([{H}, {H}, 3])"
            )
    if list(_pick(feats, action, "action")["shape"]) != [4]:
        raise ExportError(
            f"{action!r} has shape {feats[action]['shape']}; the container's action is (dx, dy, dz, grip)"
        )
    has_state = state in feats
    cols = [front, wrist, action, "index", "episode_index"] + ([state] if has_state else [])
    table = pa.concat_tables([pq.read_table(p, columns=cols) for p in _parquet_files(os.path.join(src, "data"))])
    table = table.sort_by("index")
    N = table.num_rows

    def vec(k):
        c = table.column(k).combine_chunks()
        return np.asarray(c.flatten().to_numpy(zero_copy_only=False), np.float32).reshape(N, -1)

    def imgs(k):
        out_ = np.empty((N, H, H, 3), np.uint8)
        for i, v in enumerate(table.column(k).to_pylist()):
            im = _unpng(v["bytes"])
            if im.shape != (H, H, 3):
                raise ExportError(f"{k} frame {i} is {im.shape}, info.json says [{H}, {H}, 3]")
            out_[i] = im
        return out_

    arrays = {
        "front": imgs(front),
        "wrist": imgs(wrist),
        "action": vec(action),
        "state": vec(state) if has_state else np.zeros((N, 1), np.float32),
    }
    eps = (
        pa.concat_tables(
            [pq.read_table(p) for p in _parquet_files(os.path.join(src, "meta", "episodes"))], promote_options="default"
        )
        .sort_by("episode_index")
        .to_pylist()
    )
    ours_path = os.path.join(src, OURS_PATH)
    ours = _read_json(ours_path) if os.path.isfile(ours_path) else None
    ours = ours if ours and all("hirt_jax.shard" in e for e in eps) else None

    episodes = []
    for e in eps:
        a, b = int(e["dataset_from_index"]), int(e["dataset_to_index"])
        task_str = (e["tasks"] or [""])[0]
        episodes.append(
            {
                **{k: v[a:b] for k, v in arrays.items()},
                "length": b - a,
                "seed": int(e.get("hirt_jax.seed", -1)) if ours else -1,
                "success": bool(e.get("hirt_jax.success", True)),
                "task": str(e["hirt_jax.task"]) if ours else task_str,
                "instruction": task_str,
                "shard": e.get("hirt_jax.shard"),
            }
        )
    os.makedirs(out, exist_ok=True)
    if ours:
        meta = dict(ours["container_meta"])
        names = list(meta["shards"])
    else:
        S = arrays["state"].shape[1]
        names = [ds.SHARD_FMT.format(j) for j in range(max(1, -(-len(episodes) // 64)))]
        for j, ep in enumerate(episodes):
            ep["shard"] = names[j // 64]
        meta = {
            "format_version": ds.FORMAT_VERSION,
            "image_size": H,
            "state_dim": S,
            "tasks": sorted({ep["task"] for ep in episodes}),
            "split": "lerobot",
            "action": ["dx", "dy", "dz", "grip"],
            "env_config": {"image_size": H, "ctrl_dt": 1.0 / info["fps"]},
            "source": {
                "format": "lerobot",
                "codebase_version": info["codebase_version"],
                "robot_type": info.get("robot_type"),
                "features": {"front": front, "wrist": wrist, "state": state if has_state else None, "action": action},
            },
        }
        meta["hash_fields"] = sorted(meta)
        meta["config_hash"] = ds.config_hash({k: meta[k] for k in meta["hash_fields"]})
    S = int(meta["state_dim"])
    if arrays["state"].shape[1] != S:
        raise ExportError(f"{state!r} has {arrays['state'].shape[1]} values, the container meta says {S}")
    by_shard = {n: [] for n in names}
    for ep in episodes:
        if ep["shard"] not in by_shard:
            raise ExportError(f"episode of shard {ep['shard']!r}, which meta/hirt_jax.json does not list")
        by_shard[ep["shard"]].append(ep)
    for name in names:
        ds.write_shard(os.path.join(out, name), by_shard[name], meta["config_hash"], H, S)
    meta.update(shards=names, n_steps=N, n_episodes=len(episodes), complete=True)
    ds.write_atomic_json(os.path.join(out, ds.META_NAME), meta)
    ds.load(out, images=False)  # validates what was written
    if log is not None:
        log(f"{len(episodes)} episodes, {N} steps in {len(names)} shards -> {out}")
    return meta


# ----------------------------------------------------------------------------- CLI


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    mode = argv.pop(0) if argv and argv[0] in ("import", "check") else "export"
    p = argparse.ArgumentParser(
        prog=f"python -m envs_mjx.export{'' if mode == 'export' else ' ' + mode}",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--format", default="lerobot", choices=("lerobot",))
    if mode == "export":
        p.add_argument("demos", metavar="DEMOS", help="demo container (envs_mjx.record --out)")
        p.add_argument("out", metavar="OUT", help="new LeRobot dataset directory")
        p.add_argument("--robot-type", default="franka_panda")
        p.add_argument(
            "--file-mb",
            type=float,
            default=DATA_FILE_MB,
            help=f"start a new data file past this size (default {DATA_FILE_MB})",
        )
    elif mode == "import":
        p.add_argument("src", metavar="SRC", help="LeRobot v3.0 dataset directory")
        p.add_argument("out", metavar="OUT", help="new demo container directory")
        for k, d in (("front", FRONT), ("wrist", WRIST), ("state", STATE), ("action", ACTION)):
            p.add_argument(f"--{k}", default=d, help=f"feature read as {k} (default {d})")
    else:
        p.add_argument("src", metavar="SRC", help="LeRobot dataset directory")
    p.add_argument("-q", "--quiet", action="store_true", help="print errors only")
    a = p.parse_args(argv)
    log = None if a.quiet else print
    try:
        if mode == "export":
            if a.file_mb <= 0:
                raise ExportError("--file-mb must be > 0")
            export_lerobot(a.demos, a.out, robot_type=a.robot_type, file_mb=a.file_mb, log=log)
            check_lerobot(a.out)
        elif mode == "import":
            import_lerobot(a.src, a.out, a.front, a.wrist, a.state, a.action, log=log)
        else:
            info = check_lerobot(a.src)
            if log:
                log(
                    f"{a.src}: LeRobot {info['codebase_version']} layout OK ({info['total_episodes']} episodes, "
                    f"{info['total_frames']} frames)"
                )
    except (ExportError, ds.DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
