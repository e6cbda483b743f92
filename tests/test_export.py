"""LeRobot export / import: the v3.0 layout checked with pyarrow, and exact round trips
(synthetic container, no env, a few seconds)."""

import io
import json
import os

import numpy as np
import pytest

if os.environ.get("CI"):
    import pyarrow  # noqa: F401  (CI installs the test extra: never skip there)
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from envs_mjx import dataset as ds  # noqa: E402
from envs_mjx import export as X  # noqa: E402

H, S = 8, 5
LAYOUT = [["ee_pos", 3], ["grip", 1], ["t", 1]]


def _eps(n, L, seed0, task):
    r = np.random.default_rng(seed0)
    return [
        {
            "front": r.integers(0, 256, (L, H, H, 3), dtype=np.uint8),
            "wrist": r.integers(0, 256, (L, H, H, 3), dtype=np.uint8),
            "action": r.normal(size=(L, 4)).astype(np.float32),
            "state": r.normal(size=(L, S)).astype(np.float32),
            "length": L,
            "seed": seed0 + i,
            "success": True,
            "task": task,
            "instruction": f"{task.split('/')[0]} the {task.split('/')[-1]} one, variant {i % 2}",
        }
        for i in range(n)
    ]


def _files(d):
    return {f: open(os.path.join(d, f), "rb").read() for f in sorted(os.listdir(d))}


@pytest.fixture
def container(tmp_path):
    """Two tasks, shards of 2, 0 (an empty batch) and 3 episodes, as envs_mjx.record writes them."""
    out = str(tmp_path / "demos")
    os.makedirs(out)
    meta = {
        "format_version": ds.FORMAT_VERSION,
        "image_size": H,
        "state_dim": S,
        "tasks": ["button/red", "reach/blue"],
        "env_config": {"image_size": H, "ctrl_dt": 0.05},
        "state_layout": {"button/red": LAYOUT, "reach/blue": LAYOUT},
        "action": ["dx", "dy", "dz", "grip"],
    }
    meta["hash_fields"] = sorted(meta)
    meta["config_hash"] = ds.config_hash({k: meta[k] for k in meta["hash_fields"]})
    shards = {
        "shard-00000.h5": _eps(2, 3, 0, "button/red"),
        "shard-00001.h5": [],
        "shard-01000.h5": _eps(3, 4, 100, "reach/blue"),
    }
    for name, eps in shards.items():
        ds.write_shard(os.path.join(out, name), eps, meta["config_hash"], H, S)
    meta.update(shards=list(shards), n_steps=18, n_episodes=5, complete=True)
    ds.write_atomic_json(os.path.join(out, ds.META_NAME), meta)
    return out


def test_layout_and_schema(container, tmp_path):
    out = str(tmp_path / "lr")
    info = X.export_lerobot(container, out, file_mb=1e-4, log=None)  # tiny files: one per episode
    assert X.check_lerobot(out) == info
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (5, 18, 4)
    assert info["splits"] == {"train": "0:5"} and info["video_path"] is None
    f = info["features"]
    assert f["observation.images.front"] == {
        "dtype": "image",
        "shape": [H, H, 3],
        "names": ["height", "width", "channels"],
    }
    assert f["observation.state"]["names"] == ["ee_pos_0", "ee_pos_1", "ee_pos_2", "grip", "t"]
    assert f["action"]["names"] == ["dx", "dy", "dz", "grip"]
    assert {k: f[k]["dtype"] for k in ("timestamp", "frame_index", "episode_index", "index", "task_index")} == {
        "timestamp": "float32",
        "frame_index": "int64",
        "episode_index": "int64",
        "index": "int64",
        "task_index": "int64",
    }

    files = X._parquet_files(os.path.join(out, "data"))
    assert [os.path.relpath(p, out) for p in files] == [f"data/chunk-000/file-{i:03d}.parquet" for i in range(5)]
    sch = pq.read_schema(files[0])
    assert sch.field("observation.images.wrist").type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert sch.field("observation.state").type == pa.list_(pa.float32(), S)
    assert sch.field("timestamp").type == pa.float32() and sch.field("index").type == pa.int64()
    hf = json.loads(sch.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.images.front"] == {"_type": "Image"}

    # frame 4 = episode 1, frame 1, as a LeRobot reader sees it
    d = ds.load(container)
    t = pa.concat_tables([pq.read_table(p) for p in files]).sort_by("index")
    row = t.slice(4, 1).to_pylist()[0]
    from PIL import Image

    png = row["observation.images.front"]["bytes"]
    assert png.startswith(b"\x89PNG")
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(png))), d.front[4])
    np.testing.assert_array_equal(np.asarray(row["observation.state"], np.float32), d.state[4])
    assert (row["episode_index"], row["frame_index"]) == (1, 1)
    assert row["timestamp"] == pytest.approx(0.05)

    eps = pq.read_table(os.path.join(out, "meta/episodes/chunk-000/file-000.parquet")).to_pylist()
    assert [e["length"] for e in eps] == [3, 3, 4, 4, 4]
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps][:2] == [(0, 3), (3, 6)]
    assert [e["data/file_index"] for e in eps] == [0, 1, 2, 3, 4]
    assert eps[2]["tasks"] == [str(d.ep_instruction[2])] and eps[2]["hirt_jax.seed"] == 100
    tasks = pq.read_table(os.path.join(out, "meta/tasks.parquet"))
    assert tasks.schema.pandas_metadata["index_columns"] == ["task"]
    task_of = dict(zip(tasks.column("task_index").to_pylist(), tasks.column("task").to_pylist()))
    assert task_of[row["task_index"]] == d.ep_instruction[1]
    stats = json.load(open(os.path.join(out, "meta/stats.json")))
    np.testing.assert_allclose(stats["action"]["mean"], d.action.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["q50"], np.quantile(d.action, 0.5, axis=0), rtol=1e-6)
    img = d.wrist.reshape(-1, 3) / 255.0
    assert np.shape(stats["observation.images.wrist"]["std"]) == (3, 1, 1)
    np.testing.assert_allclose(np.ravel(stats["observation.images.wrist"]["std"]), img.std(0), rtol=1e-9)
    np.testing.assert_allclose(np.ravel(stats["observation.images.wrist"]["q10"]), np.quantile(img, 0.1, axis=0))
    assert stats["index"]["count"] == [18]

    # the check catches a broken layout
    info_path = os.path.join(out, "meta/info.json")
    json.dump(dict(info, total_frames=17), open(info_path, "w"))
    with pytest.raises(X.ExportError, match="17"):
        X.check_lerobot(out)


def test_round_trip_exact(container, tmp_path):
    lr, back = str(tmp_path / "lr"), str(tmp_path / "back")
    assert X.main(["--format", "lerobot", container, lr, "-q"]) == 0
    assert X.main(["import", "--format", "lerobot", lr, back, "-q"]) == 0
    assert _files(back) == _files(container)  # the same shards and meta.json, byte for byte
    a, b = ds.load(container), ds.load(back)
    for k in ds.STEP_FIELDS + ds.EPISODE_FIELDS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert X.main(["--format", "lerobot", container, lr, "-q"]) == 2  # refuses a non-empty OUT


def test_import_other_lerobot_dataset(container, tmp_path):
    """A dataset without our metadata (as LeRobot tools would write it) imports by feature name."""
    lr, back = str(tmp_path / "lr"), str(tmp_path / "back")
    X.export_lerobot(container, lr, log=None)
    os.remove(os.path.join(lr, X.OURS_PATH))
    meta = X.import_lerobot(lr, back, log=None)
    a, b = ds.load(container), ds.load(back)
    for k in ("front", "wrist", "action", "state", "ep_offset", "ep_length", "ep_instruction"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert list(b.ep_seed) == [-1] * 5 and list(b.ep_task) == list(a.ep_instruction)
    assert meta["source"]["format"] == "lerobot" and meta["image_size"] == H
    with pytest.raises(X.ExportError, match="--front"):
        X.import_lerobot(lr, str(tmp_path / "x"), front="observation.images.top", log=None)
