"""Training: overfitting, frozen weights, host == device path, bf16 + accumulation,
non-finite stop, 4 devices == 1 device, CLI bad-input errors. Uses the toy model of the
Models API contract (hirt_jax.testing, model_api("toy")) so everything compiles in seconds."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from hirt_jax import data as D
from hirt_jax import train_config as TC
from hirt_jax import train_lib as TL

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
API = TC.model_api("toy")
FEW = D.synthetic_demos(2, 4, 16, seed=2)  # 8 windows
OVERFIT = dict(
    steps=150,
    batch_size=8,
    lr_policy=1e-2,
    lr_vlm=3e-3,
    warmup_steps=10,
    val_fraction=0.0,
    val_every=150,
    log_every=50,
    clip_norm=10.0,
    weight_decay=0.0,
)


def _leaves(t):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]


@pytest.fixture(scope="module")
def overfit(tmp_path_factory):
    mcfg, tcfg = TC.make_configs(API, "toy", "hirt", **OVERFIT)
    d = tmp_path_factory.mktemp("overfit")
    res = TL.train(str(d / "full"), API, mcfg, tcfg, FEW, progress=False)
    short = TL.train(str(d / "short"), API, mcfg, tcfg, FEW, progress=False, stop_after=5)
    return mcfg, tcfg, res, short, d


def test_overfit_handful_of_windows(overfit):
    _, _, res, _, _ = overfit
    first = np.mean([l for s, l in res["history"][:3]])
    last = np.mean([l for s, l in res["history"][-3:]])
    assert last < first / 10, (first, last)


def test_frozen_base_weights_and_both_lrs(overfit):
    _, _, res, _, _ = overfit
    init = TL.init_state(res["setup"])["params"]
    p = res["params"]
    np.testing.assert_array_equal(np.asarray(p["vlm"]["base"]["tok"]), np.asarray(init["vlm"]["base"]["tok"]))
    assert not np.array_equal(np.asarray(p["vlm"]["head"]["w"]), np.asarray(init["vlm"]["head"]["w"]))
    assert not np.array_equal(np.asarray(p["policy"]["w1"]), np.asarray(init["policy"]["w1"]))


def test_init_state_around_given_weights():
    """init_state(setup, params): the init's tree around the given weights, unchanged, and the
    EMA copy starting from them."""
    mcfg, tcfg = TC.make_configs(API, "toy", "hirt", **{**OVERFIT, "steps": 1, "ema_decay": 0.9})
    s = TL.build(API, mcfg, tcfg, FEW)
    init = TL.init_state(s)
    given = jax.tree_util.tree_map(lambda x: np.full(x.shape, 0.5, x.dtype), init["params"])
    state = TL.init_state(s, given)
    shapes = lambda t: jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), t)  # noqa: E731
    assert shapes(state) == shapes(init) == shapes(TL.abstract_state(s))
    for x in _leaves(state["params"]) + _leaves(state["ema"]):
        np.testing.assert_array_equal(x, 0.5)


def test_frozen_weights_get_no_gradient_computed():
    """The step differentiates through `freeze`: the frozen table's gradient is never formed, so
    the reported gradient norm is that of the trainable leaves alone."""
    mcfg, tcfg = TC.make_configs(API, "toy", "hirt", **{**OVERFIT, "steps": 1})
    s = TL.build(API, mcfg, tcfg, FEW)
    state = TL.init_state(s)
    params = jax.tree_util.tree_map(np.asarray, state["params"])
    _, m = s.step_fn(state, s.arrays_dev, jax.numpy.int32(0))
    trainable = API.trainable_mask(mcfg, params)
    grads = jax.grad(
        lambda p: TL.loss_fn(
            API,
            mcfg,
            "float32",
            s.stats,
            p,
            TL.train_batch(jax.random.PRNGKey(tcfg.seed), s.arrays_dev, 0, mcfg, tcfg, True),
        )[0]
    )(params)
    sq = lambda tree: sum(float((np.asarray(g, np.float64) ** 2).sum()) for g in jax.tree_util.tree_leaves(tree))  # noqa: E731
    kept = sq(jax.tree_util.tree_map(lambda g, t: g if t else np.zeros_like(g), grads, trainable))
    frozen = sq(jax.tree_util.tree_map(lambda g, t: np.zeros_like(g) if t else g, grads, trainable))
    assert frozen > 0  # the frozen table would have a gradient
    assert abs(float(m["grad_norm"]) ** 2 - kept) < 0.05 * frozen, (float(m["grad_norm"]) ** 2, kept, frozen)


def test_host_loader_equals_device_path(overfit):
    mcfg, tcfg, _, short, d = overfit
    assert short["setup"].on_device
    host = TL.train(
        str(d / "host"),
        API,
        mcfg,
        TC.TrainConfig(**{**tcfg.__dict__, "data_on_device": "host"}),
        FEW,
        progress=False,
        stop_after=5,
    )
    assert not host["setup"].on_device
    for a, b in zip(_leaves(host["state"]), _leaves(short["state"])):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_bf16_compute_and_grad_accumulation(tmp_path):
    mcfg, tcfg = TC.make_configs(
        API,
        "toy",
        "hirt",
        ["compute_dtype=bfloat16", "grad_accum=2"],
        steps=4,
        batch_size=4,
        val_fraction=0.0,
        val_every=4,
        log_every=1,
    )
    res = TL.train(str(tmp_path / "a"), API, mcfg, tcfg, FEW, progress=False, stop_after=1)
    init = TL.init_state(res["setup"])["params"]
    assert all(x.dtype == np.float32 for x in _leaves(res["params"]))
    assert np.isfinite(res["history"][0][1])
    for a, b in zip(_leaves(res["params"]), _leaves(init)):  # MultiSteps: no update after 1 of 2
        np.testing.assert_array_equal(a, b)
    res2 = TL.train(
        str(tmp_path / "a"), API, mcfg, tcfg, FEW, progress=False, resume=True
    )  # 2 updates (the first at lr 0: warm-up)
    assert not np.array_equal(_leaves(res2["params"])[-1], _leaves(init)[-1])


def test_non_finite_loss_stops_and_keeps_last_good(tmp_path):
    mcfg, tcfg = TC.make_configs(
        API,
        "toy",
        "hirt",
        steps=40,
        batch_size=4,
        lr_policy=1e30,
        lr_vlm=1e30,
        warmup_steps=0,
        clip_norm=0.0,
        val_fraction=0.0,
        val_every=1,
        log_every=1,
    )
    with pytest.raises(TL.NonFiniteLoss, match="non-finite .* last good checkpoint: step"):
        TL.train(str(tmp_path), API, mcfg, tcfg, FEW, progress=False)
    from hirt_jax import checkpoint as C

    _, params, _, meta = C.load_policy(str(tmp_path), which="latest")
    assert all(np.isfinite(x).all() for x in _leaves(params))


def test_four_devices_equal_one_device(overfit, tmp_path):
    mcfg, tcfg, _, short, _ = overfit
    script = textwrap.dedent(f"""
        import json, sys
        from envs_mjx import runtime
        runtime.setup()
        import jax, numpy as np
        from hirt_jax import data as D, train_config as TC, train_lib as TL
        assert jax.device_count() == 4
        api = TC.model_api("toy")
        mcfg, tcfg = TC.make_configs(api, "toy", "hirt", **json.loads(sys.argv[1]))
        res = TL.train(sys.argv[2], api, mcfg, tcfg, D.synthetic_demos(2, 4, 16, seed=2),
                       progress=False, stop_after=5)
        leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(res["state"])]
        np.savez(sys.argv[3], *leaves)
        # a batch size that does not divide the device count: a clear one-line error
        sys.argv = ["train.py"]
        import runpy
        train = runpy.run_path({os.path.join(ROOT, "train.py")!r})
        try:
            train["main"](["--model-api", "toy", "--batch-size", "6", "--data", "/nonexistent"])
        except SystemExit as e:
            print("ERR:", e)
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    out = subprocess.run(
        [sys.executable, "-c", script, json.dumps(OVERFIT), str(tmp_path / "run"), str(tmp_path / "p.npz")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "ERR: train.py: error: batch size 6 is not divisible by the 4 devices" in out.stdout
    got = np.load(tmp_path / "p.npz")
    want = _leaves(short["state"])
    assert len(got.files) == len(want)
    for i, w in enumerate(want):
        np.testing.assert_allclose(got[f"arr_{i}"], w, rtol=2e-5, atol=1e-6)


# ----------------------------------------------------------------------------- CLI


def write_container(path, demos):
    """A demo directory in the envs_mjx.dataset format (one shard)."""
    import h5py

    os.makedirs(path, exist_ok=True)
    h = "0123456789abcdef"
    with h5py.File(os.path.join(path, "shard-00000.h5"), "w") as f:
        f.attrs["config_hash"] = h
        f.attrs["format_version"] = 1
        for k in ("front", "wrist", "action", "state", "ep_offset", "ep_length", "ep_seed"):
            f[k] = getattr(demos, k)
        f["ep_success"] = np.ones(len(demos.ep_offset), bool)
        for k in ("ep_task", "ep_instruction"):
            f[k] = np.array([s.encode() for s in getattr(demos, k)], dtype=h5py.string_dtype())
    meta = {
        "format_version": 1,
        "config_hash": h,
        "shards": ["shard-00000.h5"],
        "image_size": int(demos.wrist.shape[1]),
        "state_dim": int(demos.state.shape[1]),
        "n_steps": int(len(demos.action)),
        "tasks": ["reach/red", "press/blue"],
        "env_config": {"image_size": int(demos.wrist.shape[1])},
    }
    with open(os.path.join(path, "meta.json"), "w") as f:
        json.dump(meta, f)


@pytest.fixture(scope="module")
def cli():
    from hirt_jax.cli import train

    return train.run  # train.py's main, returning the summary it prints


def _err(cli, argv):
    with pytest.raises(SystemExit) as e:
        cli(["--model-api", "toy", "--no-progress", "--eval-episodes", "0", *argv])
    msg = str(e.value)
    assert msg.startswith("train.py: error: ") and "\n" not in msg, msg
    return msg


def test_cli_bad_inputs(cli, tmp_path):
    data = str(tmp_path / "demos")
    write_container(data, D.synthetic_demos(4, 6, 16, seed=4))
    assert "not found" in _err(cli, ["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r0")])
    bad = tmp_path / "corrupt"
    bad.mkdir()
    (bad / "meta.json").write_text("{not json")
    assert "meta.json" in _err(cli, ["--data", str(bad), "--out", str(tmp_path / "r1")])
    assert "image size 32" in _err(cli, ["--data", data, "--out", str(tmp_path / "r2"), "--set", "image_size=32"])
    assert "--vlm-weights" in _err(cli, ["--data", data, "--vlm-weights", "x.safetensors"])
    assert "unknown config field" in _err(cli, ["--data", data, "--set", "nope=1"])
    run = str(tmp_path / "run")
    summary = cli(
        [
            "--model-api",
            "toy",
            "--no-progress",
            "--eval-episodes",
            "0",
            "--data",
            data,
            "--out",
            run,
            "--steps",
            "3",
            "--batch-size",
            "4",
            "--set",
            "val_every=3",
        ]
    )
    assert summary["step"] == 3
    before = sorted(os.listdir(os.path.join(run, "checkpoints")))
    assert "already holds checkpoints" in _err(
        cli, ["--data", data, "--out", run, "--steps", "3", "--batch-size", "4", "--set", "val_every=3"]
    )
    assert "another config" in _err(
        cli,
        [
            "--data",
            data,
            "--out",
            run,
            "--steps",
            "3",
            "--batch-size",
            "4",
            "--set",
            "val_every=3",
            "--set",
            "latent_dim=8",
            "--resume",
        ],
    )
    assert sorted(os.listdir(os.path.join(run, "checkpoints"))) == before
