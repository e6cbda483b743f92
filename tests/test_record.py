"""Recorder: a tiny recording loads back, is byte-identical on rerun, and resumes."""
import os

import numpy as np

from envs_mjx import dataset as ds
from envs_mjx.env import EnvConfig
from envs_mjx.record import record


def _files(d):
    return {f: open(os.path.join(d, f), "rb").read() for f in sorted(os.listdir(d))}


def test_record_load_deterministic_resume(tmp_path):
    cfg = EnvConfig(image_size=16)
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    meta = record(["dynamic_reach"], 2, "seen", a, batch=2, cfg=cfg, progress=False)
    assert meta["complete"] and meta["n_episodes"] == 2
    d = ds.load(a)
    assert d.front.shape[1:] == (16, 16, 3) and d.front.dtype == np.uint8
    assert d.state.shape == (d.n_steps, meta["state_dim"]) and d.action.shape == (d.n_steps, 4)
    assert set(d.ep_task) == {"dynamic_reach"} and d.ep_success.all()
    assert all(s < ds.EVAL_SEED_BASE for s in d.ep_seed)
    assert all(isinstance(s, str) and s for s in d.ep_instruction)
    assert not [f for f in os.listdir(a) if ".tmp" in f]
    before = _files(a)
    mtime = os.path.getmtime(os.path.join(a, "shard-00000.h5"))
    record(["dynamic_reach"], 2, "seen", a, batch=2, cfg=cfg, progress=False)    # resume: skips the shard
    assert os.path.getmtime(os.path.join(a, "shard-00000.h5")) == mtime
    assert _files(a) == before
    record(["dynamic_reach"], 2, "seen", b, batch=2, cfg=cfg, progress=False)
    assert _files(b) == before                          # same command -> same bytes
