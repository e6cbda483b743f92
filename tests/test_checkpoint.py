"""Checkpoints: round trip through load_policy, exact kill-and-resume, retention, refusals."""

import json
import os

import jax
import numpy as np
import pytest

from hirt_jax import checkpoint as C
from hirt_jax import data as D
from hirt_jax import train_config as TC
from hirt_jax import train_lib as TL

API = TC.model_api("toy")
DEMOS = D.synthetic_demos(6, (6, 10), 16, seed=1)


def _cfg(**kw):
    base = dict(
        steps=8,
        batch_size=4,
        val_every=4,
        log_every=2,
        warmup_steps=2,
        val_fraction=0.2,
        val_batches=1,
        lr_policy=3e-3,
        lr_vlm=1e-3,
        aug_shift=1,
        aug_jitter=0.1,
    )
    base.update(kw)
    return TC.make_configs(API, "toy", "hirt", **base)


def _equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_and_load_policy(tmp_path):
    mcfg, tcfg = _cfg()  # one config for the whole file: it compiles once
    res = TL.train(str(tmp_path), API, mcfg, tcfg, DEMOS, progress=False, meta_extra={"data": "x"}, stop_after=4)
    cfg, params, stats, meta = C.load_policy(str(tmp_path))
    assert cfg == mcfg
    _equal(params, res["params"])
    assert stats == res["setup"].stats and len(stats["mean"]) == 3
    assert meta["image_size"] == 16 and meta["tasks"] == ["reach/red", "press/blue"]
    assert meta["step"] == 4 and meta["variant"] == "hirt" and meta["data"] == "x"
    assert meta["train_config"]["batch_size"] == 4 and "env_config" in meta
    # a step directory and the checkpoints directory work too
    for p in (tmp_path / "checkpoints", tmp_path / "checkpoints" / "4"):
        _equal(C.load_policy(str(p))[1], params)
    assert (tmp_path / "metrics.jsonl").exists() and os.listdir(tmp_path / "tb")
    recs = [json.loads(l) for l in open(tmp_path / "metrics.jsonl")]
    assert recs[-1]["step"] == 4 and "val_loss" in recs[-1] and "samples_per_s" in recs[-1]


def test_kill_and_resume_is_exact(tmp_path):
    mcfg, tcfg = _cfg()
    full = TL.train(str(tmp_path / "a"), API, mcfg, tcfg, DEMOS, progress=False)
    part = TL.train(str(tmp_path / "b"), API, mcfg, tcfg, DEMOS, progress=False, stop_after=3)
    assert part["step"] == 3
    rest = TL.train(str(tmp_path / "b"), API, mcfg, tcfg, DEMOS, progress=False, resume=True)
    assert rest["step"] == 8
    _equal(rest["state"], full["state"])


def test_weight_average_resumes_exactly_and_is_what_inference_loads(tmp_path):
    mcfg, tcfg = _cfg(ema_decay=0.9)
    one = TL.train(str(tmp_path / "one"), API, mcfg, tcfg, DEMOS, progress=False, stop_after=1)
    init, raw = TL.init_state(one["setup"])["params"], one["state"]["params"]
    # step 0's decay is min(0.9, 1/10): the average is 0.1 init + 0.9 of the first update
    for e, p0, p1 in zip(*(jax.tree_util.tree_leaves(t) for t in (one["params"], init, raw))):
        np.testing.assert_allclose(np.asarray(e), 0.1 * np.asarray(p0) + 0.9 * np.asarray(p1), rtol=1e-6, atol=1e-7)
    full = TL.train(str(tmp_path / "a"), API, mcfg, tcfg, DEMOS, progress=False)
    TL.train(str(tmp_path / "b"), API, mcfg, tcfg, DEMOS, progress=False, stop_after=3)
    rest = TL.train(str(tmp_path / "b"), API, mcfg, tcfg, DEMOS, progress=False, resume=True)
    _equal(rest["state"], full["state"])
    raw, ema = full["state"]["params"], full["state"]["ema"]
    assert not np.allclose(*(np.asarray(jax.tree_util.tree_leaves(t)[-1]) for t in (raw, ema)))
    _, params, _, meta = C.load_policy(str(tmp_path / "a"), which="latest")
    _equal(params, ema)
    assert meta["weights"] == "ema"
    with pytest.raises(TC.TrainError, match="ema_decay=1.0"):
        _cfg(ema_decay=1.0)


def test_refusals(tmp_path):
    mcfg, tcfg = _cfg()
    TL.train(str(tmp_path), API, mcfg, tcfg, DEMOS, progress=False, stop_after=2)
    before = sorted(os.listdir(tmp_path / "checkpoints"))
    with pytest.raises(TC.TrainError, match="already holds checkpoints"):
        TL.train(str(tmp_path), API, mcfg, tcfg, DEMOS, progress=False)
    m2, _ = TC.make_configs(API, "toy", "hirt", ["latent_dim=8"], steps=2, batch_size=4)
    with pytest.raises(C.CheckpointError, match="another config.*latent_dim"):
        TL.train(str(tmp_path), API, m2, tcfg, DEMOS, progress=False, resume=True)
    assert sorted(os.listdir(tmp_path / "checkpoints")) == before
    with pytest.raises(C.CheckpointError, match="no checkpoint"):
        C.load_policy(str(tmp_path / "nope"))


def test_keeps_last_n_and_best(tmp_path):
    ck = C.RunCheckpointer(str(tmp_path), keep_last=2)
    state = {"params": {"w": np.ones(3, np.float32)}, "opt_state": {"m": np.zeros(3, np.float32)}}
    for step, v in [(1, 5.0), (2, 0.5), (3, 4.0), (4, 3.0), (5, 6.0)]:
        ck.save(step, state, rng=np.zeros(2, np.uint32), config={}, norm_stats={}, meta={}, val_loss=v)
    assert sorted(ck.mngr.all_steps()) == [2, 4, 5]  # last two + best (val 0.5)
    assert ck.best_val() == 0.5
    ck.close()


def test_loading_a_policy_imports_no_training_code():
    """checkpoint.py and what it builds on (train_config.py) import neither the training
    library nor the optimiser, anywhere in the file: inference loads checkpoints without them."""
    import ast

    for mod in (C, TC):
        tree = ast.parse(open(mod.__file__, encoding="utf-8").read())
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {f"{n.module}.{a.name}" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
        assert not {x for x in names if "train_lib" in x or x.startswith(("optax", "hirt_jax.optim"))}, (
            mod.__name__,
            names,
        )


def test_pack_run_carries_the_best_step_and_unpacks_to_a_loadable_run(tmp_path):
    mcfg, tcfg = _cfg()
    run = tmp_path / "run-a"
    TL.train(str(run), API, mcfg, tcfg, DEMOS, progress=False)  # checkpoints at steps 4 and 8
    best = C.load_policy(str(run))
    step = C.pack_run(str(run), str(tmp_path / "a.tgz"))
    assert step == best[3]["step"]
    out = C.unpack_run(str(tmp_path / "a.tgz"), str(tmp_path / "elsewhere"))
    assert os.path.basename(out) == "run-a" and os.path.isfile(os.path.join(out, "metrics.jsonl"))
    assert C.committed_steps(os.path.join(out, "checkpoints")) == [step]
    got = C.load_policy(out)
    assert got[0] == mcfg and got[3]["step"] == step
    _equal(got[1], best[1])
    assert C.pack_run(str(run), str(tmp_path / "l.tgz"), which="latest") == 8
    assert C.pack_run(str(run), str(tmp_path / "s.tgz"), which="4") == 4  # a step, as the shell passes it
    out4 = C.unpack_run(str(tmp_path / "s.tgz"), str(tmp_path / "step4"))
    assert C.committed_steps(os.path.join(out4, "checkpoints")) == [4]
    with pytest.raises(C.CheckpointError, match="step 5 is not among"):
        C.pack_run(str(run), str(tmp_path / "x.tgz"), which=5)
    with pytest.raises(C.CheckpointError, match="choose best, latest or a step"):
        C.pack_run(str(run), str(tmp_path / "x.tgz"), which="newest")
    assert not (tmp_path / "x.tgz").exists()
    with pytest.raises(C.CheckpointError, match="exists"):
        C.unpack_run(str(tmp_path / "a.tgz"), str(tmp_path / "elsewhere"))
    with pytest.raises(C.CheckpointError, match="no checkpoints"):
        C.pack_run(str(tmp_path / "empty"), str(tmp_path / "e.tgz"))
    import tarfile

    with tarfile.open(tmp_path / "bad.tgz", "w:gz") as t:
        t.add(str(run / "config.json"), arcname="run-a/../evil.json")
    with pytest.raises(C.CheckpointError, match="unexpected entry"):
        C.unpack_run(str(tmp_path / "bad.tgz"), str(tmp_path / "x"))
    assert not (tmp_path / "evil.json").exists()
