"""Demo container loader: round trip and clear one-line errors (synthetic data, no env)."""

import json
import os

import numpy as np
import pytest

from envs_mjx import dataset as ds
from envs_mjx import seeds

H, S = 8, 5


def _eps(n, L=3, seed0=0):
    r = np.random.default_rng(seed0)
    return [
        {
            "front": r.integers(0, 255, (L, H, H, 3), dtype=np.uint8),
            "wrist": r.integers(0, 255, (L, H, H, 3), dtype=np.uint8),
            "action": r.normal(size=(L, 4)).astype(np.float32),
            "state": r.normal(size=(L, S)).astype(np.float32),
            "length": L,
            "seed": seed0 + i,
            "success": True,
            "task": "button",
            "instruction": f"press the red button {i}",
        }
        for i in range(n)
    ]


def _make(tmp_path, shards=((2, 3), (1, 4))):
    out = str(tmp_path / "d")
    os.makedirs(out)
    meta = {"format_version": ds.FORMAT_VERSION, "image_size": H, "state_dim": S, "tasks": ["button"]}
    meta["hash_fields"] = sorted(meta)
    meta["config_hash"] = ds.config_hash({k: meta[k] for k in meta["hash_fields"]})
    names = []
    for j, (n, L) in enumerate(shards):
        names.append(ds.SHARD_FMT.format(j))
        ds.write_shard(os.path.join(out, names[-1]), _eps(n, L, 10 * j), meta["config_hash"], H, S)
    meta.update(shards=names, n_steps=sum(n * L for n, L in shards), complete=True)
    ds.write_atomic_json(os.path.join(out, ds.META_NAME), meta)
    return out, meta


def test_round_trip(tmp_path):
    out, meta = _make(tmp_path)
    d = ds.load(out)
    assert d.n_episodes == 3 and d.n_steps == 10
    assert d.front.shape == (10, H, H, 3) and d.front.dtype == np.uint8
    assert d.state.shape == (10, S) and d.action.dtype == np.float32
    np.testing.assert_array_equal(d.ep_offset, [0, 3, 6])
    np.testing.assert_array_equal(d.ep_length, [3, 3, 4])
    ep = d.episode(2)
    np.testing.assert_array_equal(ep["front"], _eps(1, 4, 10)[0]["front"])
    assert ep["instruction"] == "press the red button 0" and ep["seed"] == 10
    assert ds.load(out, images=False).front.shape[0] == 0
    assert ds.load(out, expected_hash=meta["config_hash"]).n_episodes == 3


def _err(out, **kw):
    with pytest.raises(ds.DatasetError) as e:
        ds.load(out, **kw)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_missing(tmp_path):
    assert "not found" in _err(str(tmp_path / "nope"))
    os.makedirs(tmp_path / "empty")
    assert "meta.json" in _err(str(tmp_path / "empty"))
    out, _ = _make(tmp_path)
    os.remove(os.path.join(out, ds.SHARD_FMT.format(1)))
    assert "missing" in _err(out)


def test_truncated_shard(tmp_path):
    out, _ = _make(tmp_path)
    p = os.path.join(out, ds.SHARD_FMT.format(0))
    data = open(p, "rb").read()
    open(p, "wb").write(data[: len(data) // 2])
    assert "shard" in _err(out)


def test_mismatches(tmp_path):
    out, meta = _make(tmp_path)
    assert "hash" in _err(out, expected_hash="0" * 16)
    mpath = os.path.join(out, ds.META_NAME)
    bad = dict(meta, state_dim=S + 1)
    json.dump(bad, open(mpath, "w"))
    assert "config_hash" in _err(out)  # hand-edited meta no longer matches its hash
    bad = dict(meta, format_version=99)
    json.dump(bad, open(mpath, "w"))
    assert "format_version" in _err(out)
    json.dump(dict(meta, complete=False), open(mpath, "w"))
    assert "unfinished" in _err(out)


def test_seed_ranges_disjoint():
    assert seeds.EVAL_SEED_BASE == 1_000_000 and seeds.DEMO_SEED_BASE == 0
    k = np.asarray(ds.episode_keys([0, 1, seeds.EVAL_SEED_BASE]))
    assert len({tuple(x) for x in k}) == 3
