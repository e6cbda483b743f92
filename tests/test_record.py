"""Recorder: a tiny recording loads back, is byte-identical on rerun, and resumes."""

import os

import numpy as np

from envs_mjx import dataset as ds
from envs_mjx.env import EnvConfig
from envs_mjx.recording import record
from envs_mjx.seeds import EVAL_SEED_BASE


def _files(d):
    return {f: open(os.path.join(d, f), "rb").read() for f in sorted(os.listdir(d))}


def test_record_load_deterministic_resume(tmp_path):
    cfg = EnvConfig(image_size=16)
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    meta = record(["dynamic_reach"], 2, "seen", a, batch=2, cfg=cfg, progress=False)
    assert meta["complete"] and meta["n_episodes"] == 2 and meta["episodes_per_task"] == 2
    d = ds.load(a)
    assert d.front.shape[1:] == (16, 16, 3) and d.front.dtype == np.uint8
    assert d.state.shape == (d.n_steps, meta["state_dim"]) and d.action.shape == (d.n_steps, 4)
    assert set(d.ep_task) == {"dynamic_reach"} and d.ep_success.all()
    assert all(s < EVAL_SEED_BASE for s in d.ep_seed)
    assert all(isinstance(s, str) and s for s in d.ep_instruction)
    assert not [f for f in os.listdir(a) if ".tmp" in f]
    before = _files(a)
    mtime = os.path.getmtime(os.path.join(a, "shard-00000.h5"))
    record(["dynamic_reach"], 2, "seen", a, batch=2, cfg=cfg, progress=False)  # resume: skips the shard
    assert os.path.getmtime(os.path.join(a, "shard-00000.h5")) == mtime
    assert _files(a) == before
    record(["dynamic_reach"], 2, "seen", b, batch=2, cfg=cfg, progress=False)
    assert _files(b) == before  # same command -> same bytes
    record(["dynamic_reach"], "2", "seen", b, batch=2, cfg=cfg, progress=False)  # the CLI's "2": same hash
    assert _files(b) == before


def test_per_family_counts_record_that_many_of_each_task(tmp_path):
    out = str(tmp_path / "d")
    cfg = EnvConfig(image_size=16)
    tasks, counts = ["dynamic_reach", "dynamic_reach/red"], "1,dynamic_reach/red=2"
    meta = record(tasks, counts, "seen", out, batch=2, cfg=cfg, progress=False)
    assert meta["episodes_per_task"] == {"dynamic_reach": 1, "dynamic_reach/red": 2} and meta["n_episodes"] == 3
    assert sorted(ds.load(out).ep_task) == ["dynamic_reach", "dynamic_reach/red", "dynamic_reach/red"]
    before = _files(out)
    record(tasks, counts, "seen", out, batch=2, cfg=cfg, progress=False)
    assert _files(out) == before  # resumed: every shard kept


def test_action_noise_keeps_clean_labels(tmp_path):
    """DART noise changes the visited states, not the labels (the expert's clipped action)."""
    import pytest

    cfg = EnvConfig(image_size=16)
    clean = record(["dynamic_reach"], 2, "seen", str(tmp_path / "c"), batch=2, cfg=cfg, progress=False)
    noisy = record(
        ["dynamic_reach"], 2, "seen", str(tmp_path / "n"), batch=2, cfg=cfg, progress=False, action_noise=0.01
    )
    assert noisy["action_noise"] == 0.01 and "action_noise" not in clean
    assert noisy["config_hash"] != clean["config_hash"]
    c, n = ds.load(str(tmp_path / "c")), ds.load(str(tmp_path / "n"))
    np.testing.assert_array_equal(c.state[0], n.state[0])  # same reset (same seeds)
    L = min(c.ep_length[0], n.ep_length[0])
    assert not np.allclose(c.state[1:L], n.state[1:L])  # noise moved the arm
    assert np.abs(n.action[:, :3]).max() <= cfg.max_delta + 1e-6  # labels: clean, clipped
    with pytest.raises(ValueError, match="action-noise"):
        record(["dynamic_reach"], 2, "seen", str(tmp_path / "x"), cfg=cfg, action_noise=0.5)


def test_until_done_keeps_the_full_scans_steps_and_stops_at_the_batchs_last_done():
    """The recorder's batched while loop (`expert_batch(until_done=True)`) keeps what the
    fixed-length scan keeps up to each episode's done step, ends in the same state, and
    stops at the batch's last done (zeros after it)."""
    import jax

    from envs_mjx.env import make_env

    env = make_env("dynamic_reach", "seen", EnvConfig(image_size=16))
    keep = lambda s, a, s2: {"action": a, "ee": s.obs["state"]["ee_pos"], "done": s2.done}  # noqa: E731
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    run = lambda until: jax.jit(lambda k: env.expert_batch(k, keep, until_done=until))(keys)  # noqa: E731
    (s_scan, k_scan), (s_loop, k_loop) = run(False), run(True)
    np.testing.assert_array_equal(s_scan.step_count, s_loop.step_count)
    np.testing.assert_array_equal(s_scan.success, s_loop.success)
    assert bool(s_loop.success.all())
    ends = [int(np.argmax(np.asarray(k_scan["done"][b]))) + 1 for b in range(3)]  # the steps the episodes ended
    assert len(set(ends)) > 1 and max(ends) < env.episode_length
    for b, n in enumerate(ends):
        assert int(np.argmax(np.asarray(k_loop["done"][b]))) + 1 == n
        for f in ("action", "ee"):
            np.testing.assert_allclose(k_loop[f][b, :n], k_scan[f][b, :n], atol=1e-5)
    assert not np.asarray(k_loop["ee"][:, max(ends) :]).any()  # never stepped past the last done
    assert np.asarray(k_loop["ee"][:, max(ends) - 1]).all()
