"""Faults and hostile input: kills at any moment (inside checkpoint writes and deletions
too), damaged checkpoints and shards, diverging updates and bad flags. Every bad input is
refused with one line naming the problem and the fix, before any expensive work and without
changing what is already written. Toy model and synthetic demos: seconds per test."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import _kill_child
from envs_mjx import dataset as ds
from envs_mjx import record as rec
from envs_mjx import recording
from hirt_jax import checkpoint as C
from hirt_jax import data as D
from hirt_jax import evaluate as E
from hirt_jax import train_config as TC
from hirt_jax import train_lib as TL

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
API = TC.model_api("toy")
DEMOS = D.synthetic_demos(6, (6, 10), 16, seed=1)
BASE = dict(
    steps=8,
    batch_size=4,
    val_every=2,
    log_every=1,
    warmup_steps=2,
    val_fraction=0.2,
    val_batches=1,
    lr_policy=3e-3,
    lr_vlm=1e-3,
    keep_last=1,
)  # = _kill_child.CFG


def _cfg(**kw):
    return TC.make_configs(API, "toy", "hirt", **{**BASE, **kw})


def _train(run, **kw):
    mcfg, tcfg = _cfg()
    return TL.train(str(run), API, mcfg, tcfg, DEMOS, progress=False, log=lambda *a: None, **kw)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _snapshot(path):
    """{relative path: bytes} of every file under `path` (to prove nothing was changed)."""
    out = {}
    for d, _, files in os.walk(path):
        for f in files:
            p = os.path.join(d, f)
            out[os.path.relpath(p, path)] = open(p, "rb").read()
    return out


def _one_line(msg):
    assert msg and "\n" not in msg.strip() and "Traceback" not in msg, msg
    return msg


# ----------------------------------------------------------------------------- checkpoints


def test_half_deleted_step_is_never_offered(tmp_path):
    """A kill inside the clean-up of an old step used to leave params / opt_state without
    config and commit marker, offered as the latest checkpoint (raw KeyError on load)."""
    run = tmp_path / "run"
    _train(run, stop_after=2)
    ck = run / "checkpoints"
    shutil.copytree(ck / "2", ck / "4")  # what an interrupted recursive delete leaves
    for item in ("config", "meta", "norm_stats", "commit_success.txt"):
        p = ck / "4" / item
        os.remove(p) if p.is_file() else shutil.rmtree(p)
    assert C.load_policy(str(run), which="latest")[3]["step"] == 2
    assert C.RunCheckpointer(str(run)).latest_step() == 2
    with pytest.raises(C.CheckpointError, match="not a complete checkpoint") as e:
        C.load_policy(str(ck / "4"))
    _one_line(str(e.value))
    res = _train(run, resume=True)  # resumes from 2; the debris goes to the trash
    assert res["step"] == 8 and not (ck / C.TRASH).exists()
    _check_offered(str(ck))


def test_deletion_is_a_rename(tmp_path, monkeypatch):
    """Deleting an old step renames it out of the step names first: a crash part-way
    through the removal of its files leaves no damaged step under a step name."""
    run = tmp_path / "run"
    _train(run, stop_after=2)
    real_rmtree = shutil.rmtree

    def dying_rmtree(path, *a, **kw):  # one item goes, then the process "dies"
        if not os.path.exists(path):
            return real_rmtree(path, *a, **kw)
        for d, subdirs, _ in os.walk(path):
            if "config" in subdirs:
                real_rmtree(os.path.join(d, "config"))
                break
        raise KeyboardInterrupt("killed while deleting")

    monkeypatch.setattr(shutil, "rmtree", dying_rmtree)
    with pytest.raises(KeyboardInterrupt):
        _train(run, resume=True)  # the saves from step 4 on retire old steps
    monkeypatch.undo()
    ck = str(run / "checkpoints")
    for n in sorted(n for n in os.listdir(ck) if n.isdigit()):
        assert C.load_policy(os.path.join(ck, n))[3]["step"] == int(n)
    assert _train(run, resume=True)["step"] == 8


def test_every_load_failure_is_a_checkpoint_error(tmp_path):
    run = tmp_path / "run"
    _train(run, stop_after=2)
    step = run / "checkpoints" / "2"
    cfg_file = step / "config" / "metadata"
    good = cfg_file.read_text()
    for bad in (
        "{not json",
        "[]",
        json.dumps({"model": {"latent_dim": -3}, "train": {}}),
        json.dumps({**json.loads(good), "model": {"nope": 1}}),
    ):
        cfg_file.write_text(bad)
        with pytest.raises(C.CheckpointError) as e:
            C.load_policy(str(run))
        _one_line(str(e.value))
    cfg_file.write_text(good)
    for f in (step / "params").rglob("*"):  # array data gone, markers left
        if f.is_file() and "d" in f.relative_to(step / "params").parts[:-1]:
            f.unlink()
    with pytest.raises(C.CheckpointError, match="unreadable checkpoint") as e:
        C.load_policy(str(run))
    _one_line(str(e.value))
    with pytest.raises(C.CheckpointError, match="which="):
        C.load_policy(str(run), which="worst")


def test_checkpoint_names_no_module_to_import(tmp_path):
    """config.json's model_api used to be passed to importlib (\"this\" printed the Zen)."""
    run = tmp_path / "run"
    _train(run, stop_after=2)
    cfg_file = run / "checkpoints" / "2" / "config" / "metadata"
    cfg_file.write_text(json.dumps({**json.loads(cfg_file.read_text()), "model_api": "this"}))
    sys.modules.pop("this", None)
    with pytest.raises(C.CheckpointError, match="unknown model API 'this'") as e:
        C.load_policy(str(run))
    _one_line(str(e.value))
    with pytest.raises(E.EvalError, match="unknown model API"):
        E.load_agent(str(run))
    assert "this" not in sys.modules
    with pytest.raises(TC.TrainError, match="registered: hirt_jax.models, .*toy"):
        TC.model_api("os")
    with pytest.raises(TC.TrainError):
        TC.model_api(["toy"])


def test_metrics_truncated_to_the_restored_step(tmp_path):
    run = tmp_path / "run"
    _train(run, stop_after=3)  # records of steps 1, 2, 3
    # as after a kill between step 3's record and its checkpoint: the resume restores step 2
    _train(tmp_path / "ref", stop_after=2)
    shutil.rmtree(run / "checkpoints")
    os.rename(tmp_path / "ref" / "checkpoints", run / "checkpoints")
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 4, "lo')  # torn last line
    _train(run, resume=True)
    steps = [json.loads(line)["step"] for line in open(run / "metrics.jsonl")]
    assert steps == list(range(1, 9)), steps


# ----------------------------------------------------------------------------- divergence


def _nan_after(n):
    """An optimiser step that turns the updates into NaN from its n-th update on, with the
    loss of that step still finite (it is computed before the update)."""
    real = TL.optim.make_optimizer

    def make(*a, **kw):
        return optax.chain(real(*a, **kw), optax.scale_by_schedule(lambda c: jnp.where(c >= n, jnp.nan, 1.0)))

    return make


def test_non_finite_update_is_never_saved(tmp_path, monkeypatch):
    monkeypatch.setattr(TL, "_FN_CACHE", {})
    monkeypatch.setattr(TL.optim, "make_optimizer", _nan_after(2))
    mcfg, tcfg = _cfg(val_every=1)
    with pytest.raises(TL.NonFiniteLoss) as e:
        TL.train(str(tmp_path), API, mcfg, tcfg, DEMOS, progress=False)
    _, params, _, meta = C.load_policy(str(tmp_path), which="latest")
    assert all(np.isfinite(x).all() for x in _leaves(params)) and meta["step"] == 2
    assert "non-finite update (parameters or optimiser state) at step 3" in str(e.value)
    assert "last good checkpoint: step 2" in str(e.value)


@pytest.mark.parametrize(
    "sets",
    [
        ["lr_policy=NaN"],
        ["lr_policy=Infinity"],
        ["lr_vlm=-1e-3"],
        ["lr_policy=-Infinity"],
        ["val_every=0"],
        ["log_every=0"],
        ["val_every=-1"],
        ["val_fraction=1.5"],
        ["val_fraction=-0.1"],
        ["warmup_steps=-10"],
        ["steps=0"],
        ["batch_size=0"],
        ["keep_last=0"],
        ["prefetch=0"],
        ["grad_accum=0"],
        ["val_batches=0"],
        ["clip_norm=NaN"],
        ["weight_decay=-1"],
        ["seed=-1"],
        ["aug_shift=-1"],
        ["aug_jitter=2"],
        ["end_lr_frac=NaN"],
        ["device_data_max_frac=1.5"],
        ["image_size=-16"],
        ["latent_dim=0"],
        ["hidden=-1"],
    ],
)
def test_config_refuses_nonsense(sets):
    key = sets[0].split("=")[0]
    with pytest.raises(TC.TrainError, match=key) as e:
        TC.make_configs(API, "toy", "hirt", sets, steps=4, batch_size=4)
    _one_line(str(e.value))


def test_model_and_env_configs_refuse_nonsense():
    api = TC.model_api("hirt_jax.models")
    for s in (
        "latent_dim=0",
        "vit.layer_norm_eps=NaN",
        "lm.rope_theta=-1",
        "policy.mlp_dim=0",
        "lora.alpha=Infinity",
        "max_text_len=-4",
    ):
        with pytest.raises(TC.TrainError, match=s.split("=")[0]):
            TC.make_configs(api, "tiny", "hirt", [s])
    from envs_mjx.env import EnvConfig

    for kw in (
        {"solver_iterations": 0},
        {"ls_iterations": -1},
        {"ctrl_dt": float("nan")},
        {"max_delta": float("inf")},
        {"episode_length": 2.5},
    ):
        with pytest.raises(ValueError, match=next(iter(kw))):
            EnvConfig(**kw)


# ----------------------------------------------------------------------------- demo data


def _eps(n=1, L=2, H=16, S=3, task="reach/red"):
    return [
        {
            "front": np.zeros((L, H, H, 3), np.uint8),
            "wrist": np.zeros((L, H, H, 3), np.uint8),
            "action": np.zeros((L, 4), np.float32),
            "state": np.zeros((L, S), np.float32),
            "length": L,
            "seed": i,
            "success": True,
            "task": task,
            "instruction": "touch it",
        }
        for i in range(n)
    ]


def _dataset(path, H=16, S=3):
    os.makedirs(path)
    meta = {"format_version": ds.FORMAT_VERSION, "image_size": H, "state_dim": S}
    meta["hash_fields"] = sorted(meta)
    meta["config_hash"] = ds.config_hash({k: meta[k] for k in meta["hash_fields"]})
    ds.write_shard(os.path.join(path, "shard-00000.h5"), _eps(2, 3, H, S), meta["config_hash"], H, S)
    meta.update(shards=["shard-00000.h5"], n_steps=6, complete=True)
    with open(os.path.join(path, ds.META_NAME), "w") as f:
        json.dump(meta, f)
    return meta


def _load_err(path):
    with pytest.raises(ds.DatasetError) as e:
        ds.load(str(path))
    return _one_line(str(e.value))


def test_shard_format_version_is_checked(tmp_path):
    _dataset(tmp_path / "d")
    assert ds.load(str(tmp_path / "d")).n_episodes == 2
    with h5py.File(tmp_path / "d" / "shard-00000.h5", "r+") as f:
        f.attrs["format_version"] = 99
    assert "format_version 99" in _load_err(tmp_path / "d")
    with h5py.File(tmp_path / "d" / "shard-00000.h5", "r+") as f:
        del f.attrs["format_version"]
    assert "format_version None" in _load_err(tmp_path / "d")


def test_loader_messages_and_confined_shard_paths(tmp_path):
    meta = _dataset(tmp_path / "d")
    (tmp_path / "file").write_text("x")
    assert "is a file, not a dataset directory" in _load_err(tmp_path / "file")
    os.remove(tmp_path / "d" / "shard-00000.h5")
    os.mkdir(tmp_path / "d" / "shard-00000.h5")
    assert "is a directory, not an HDF5 file" in _load_err(tmp_path / "d")
    for name in ("../d2/shard-00000.h5", "/etc/hostname", "..", "", 3):
        with open(tmp_path / "d" / ds.META_NAME, "w") as f:
            json.dump({**meta, "shards": [name]}, f)
        assert "not a file name inside the dataset directory" in _load_err(tmp_path / "d")


def test_record_resume_refuses_foreign_or_damaged_shards(tmp_path):
    """A reused shard used to be trusted by name: one of another recording was kept (and the
    dataset then failed to load), a truncated one gave a raw OSError."""
    from envs_mjx.env import EnvConfig

    out = tmp_path / "rec"
    os.makedirs(out)
    shard = out / "shard-00000.h5"
    ds.write_shard(str(shard), _eps(1, 2, 16, 3), "feedfeedfeedfeed", 16, 3)
    for expect in ("different recordings", "unreadable HDF5 shard"):
        if expect == "unreadable HDF5 shard":
            shard.write_bytes(shard.read_bytes()[:2000])
        before = _snapshot(out)
        with pytest.raises(ds.DatasetError) as e:
            recording.record(["reach/red"], 1, "seen", str(out), batch=1, cfg=EnvConfig(image_size=16), progress=False)
        msg = _one_line(str(e.value))
        assert expect in msg and "delete shard-00000.h5 to re-record it" in msg, msg
        assert _snapshot(out) == before


# ----------------------------------------------------------------------------- CLIs


@pytest.fixture(scope="module")
def train_cli():
    import runpy

    return runpy.run_path(os.path.join(ROOT, "train.py"))["main"]


def _train_err(cli, argv):
    with pytest.raises(SystemExit) as e:
        cli(["--model-api", "toy", "--no-progress", *argv])
    msg = str(e.value.code)
    assert e.value.code not in (0, None) and msg.startswith("train.py: error: "), msg
    return _one_line(msg)


def test_train_cli_zero_and_negative_counts(train_cli, tmp_path):
    """--steps 0 trained 700 steps and --batch-size 0 used 16, both exiting 0."""
    out = tmp_path / "run"
    nodata = ["--data", str(tmp_path / "nodata"), "--out", str(out)]
    for flag, v in (
        ("--steps", "0"),
        ("--steps", "-5"),
        ("--batch-size", "0"),
        ("--batch-size", "-1"),
        ("--episodes", "0"),
        ("--eval-episodes", "-1"),
    ):
        assert f"{flag} {v}" in _train_err(train_cli, [flag, v, *nodata])
    assert "lr_policy=nan" in _train_err(train_cli, ["--set", "lr_policy=NaN", *nodata])
    assert "seed=-3" in _train_err(train_cli, ["--seed", "-3", *nodata])
    assert "unknown model API" in _train_err(train_cli, ["--model-api", "this", *nodata])
    assert not out.exists()


def test_train_cli_refuses_in_a_subprocess_before_importing_jax():
    code = textwrap.dedent("""
        import runpy, sys
        sys.argv = ["train.py", "--steps", "0"]
        try:
            runpy.run_path("train.py", run_name="__main__")
        finally:
            assert "jax" not in sys.modules, "jax was imported before the refusal"
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and r.stderr.strip() == "train.py: error: --steps 0: want an integer >= 1"


def test_train_cli_bad_paths_and_eval_flags_before_work(train_cli, tmp_path):
    """--out <file> failed after the data build and init; --eval-intervals abc only after
    the whole run, and --eval-intervals 0 exited 0."""
    f = tmp_path / "file"
    f.write_text("keep me")
    nodata = ["--data", str(tmp_path / "nodata")]
    assert "--out" in _train_err(train_cli, [*nodata, "--out", str(f)])
    assert "--out" in _train_err(train_cli, [*nodata, "--out", str(f / "sub")])
    assert f.read_text() == "keep me"
    out = ["--out", str(tmp_path / "run")]
    assert "--eval-intervals 'abc'" in _train_err(train_cli, [*nodata, *out, "--eval-intervals", "abc"])
    for bad in ("0", "1,-2", ","):
        assert "interval" in _train_err(train_cli, [*nodata, *out, "--eval-intervals", bad])
    assert "is a file, not a dataset directory" in _train_err(
        train_cli, ["--data", str(f), *out, "--eval-episodes", "0"]
    )
    assert not (tmp_path / "run").exists()


def _container(path, demos):
    """`demos` as a demo directory (one shard), as envs_mjx.record writes it."""
    os.makedirs(path)
    eps = []
    for i, (o, n) in enumerate(zip(demos.ep_offset, demos.ep_length)):
        s = slice(int(o), int(o + n))
        eps.append(
            {k: getattr(demos, k)[s] for k in ds.STEP_FIELDS}
            | {
                "length": int(n),
                "seed": int(demos.ep_seed[i]),
                "success": True,
                "task": str(demos.ep_task[i]),
                "instruction": str(demos.ep_instruction[i]),
            }
        )
    meta = {
        "format_version": ds.FORMAT_VERSION,
        "image_size": int(demos.wrist.shape[1]),
        "state_dim": int(demos.state.shape[1]),
        "tasks": sorted(set(demos.ep_task)),
        "env_config": {"image_size": int(demos.wrist.shape[1])},
    }
    meta["hash_fields"] = sorted(meta)
    meta["config_hash"] = ds.config_hash({k: meta[k] for k in meta["hash_fields"]})
    ds.write_shard(
        os.path.join(path, "shard-00000.h5"), eps, meta["config_hash"], meta["image_size"], meta["state_dim"]
    )
    meta.update(shards=["shard-00000.h5"], n_steps=int(len(demos.action)), complete=True)
    with open(os.path.join(path, ds.META_NAME), "w") as f:
        json.dump(meta, f)


def test_failed_final_evaluation_exits_non_zero(train_cli, tmp_path, monkeypatch):
    data = str(tmp_path / "demos")
    _container(data, D.synthetic_demos(4, 6, 16, seed=4))

    def broken(*a, **kw):
        raise RuntimeError("no env for this task")

    monkeypatch.setattr(E, "evaluate", broken)
    run = tmp_path / "run"
    msg = _train_err(
        train_cli,
        [
            "--data",
            data,
            "--out",
            str(run),
            "--steps",
            "2",
            "--batch-size",
            "4",
            "--set",
            "val_every=2",
            "--eval-episodes",
            "2",
            "--no-baseline",
        ],
    )
    assert "final evaluation failed (RuntimeError: no env for this task)" in msg and "eval.py --ckpt" in msg
    assert json.loads((run / "main_job_summary.json").read_text())["step"] == 2
    assert C.committed_steps(str(run / "checkpoints")) == [2]


def _main_err(main, argv, capsys):
    try:
        code = main(argv)
    except SystemExit as e:  # argparse-style refusals
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code not in (0, None), (code, err)
    assert err and "Traceback" not in "\n".join(err), err
    return err[-1]


@pytest.mark.parametrize(
    "flags, expect",
    [
        (["--batch-size", "0"], "batch size"),
        (["--batch-size", "-1"], "batch size"),
        (["--episodes", "0"], "episodes"),
        (["--intervals", "0"], "interval"),
        (["--videos", "-1"], "videos"),
        (["--speed-calls", "0"], "speed calls"),
        (["--time-scale", "nan"], "time scale"),
        (["--processes", "0"], "processes"),
        (["--compile-workers", "0"], "compile workers"),
        (["--vlm-ms", "-1"], "vlm_ms"),
        (["--latency", "-1"], "latency"),
        (["--split", "nope"], "split"),
    ],
)
def test_eval_cli_flags_checked_before_loading(flags, expect, tmp_path, capsys):
    """eval.py --batch-size 0 / -1 gave raw tracebacks after compiling everything."""
    import runpy

    main = runpy.run_path(os.path.join(ROOT, "eval.py"))["main"]
    line = _main_err(main, ["--ckpt", str(tmp_path / "missing"), *flags], capsys)
    assert line.startswith("eval.py: error: ") and expect in line, line


def test_eval_cli_bad_out_and_missing_ckpt(tmp_path, capsys):
    import runpy

    main = runpy.run_path(os.path.join(ROOT, "eval.py"))["main"]
    f = tmp_path / "file"
    f.write_text("keep me")
    assert "output directory" in _main_err(main, ["--ckpt", str(tmp_path / "missing"), "--out", str(f)], capsys)
    assert "no checkpoint at" in _main_err(main, ["--ckpt", str(tmp_path), str(tmp_path / "missing")], capsys)
    assert f.read_text() == "keep me"


def test_record_and_check_experts_bad_outputs(tmp_path, capsys):
    """record --out <file> gave a raw traceback; check_experts --json <dir> failed only
    after the whole check (the results were lost)."""
    from envs_mjx import check_experts

    f = tmp_path / "file"
    f.write_text("keep me")
    line = _main_err(rec.main, ["--out", str(f), "--tasks", "reach/red"], capsys)
    assert "--out" in line and "not a directory" in line
    line = _main_err(rec.main, ["--out", str(f / "sub"), "--tasks", "reach/red"], capsys)
    assert "--out" in line
    line = _main_err(check_experts.main, ["--json", str(tmp_path), "--tasks", "nope"], capsys)
    assert "--json" in line and "is a directory" in line
    line = _main_err(check_experts.main, ["--json", str(f / "r.json"), "--tasks", "nope"], capsys)
    assert "--json" in line
    assert f.read_text() == "keep me"


# ----------------------------------------------------------------------------- kills

_COUNTING: dict = {}  # run dir and counts while the in-process baseline is counted


def _count_in_process(event, args):
    if _COUNTING:
        _COUNTING["hook"](event, args)


sys.addaudithook(_count_in_process)  # audit hooks cannot be removed: idle unless counting


def _child(run, kill):
    spec = {"run": str(run), "kill": kill}
    return subprocess.run(
        [sys.executable, "-u", os.path.join(ROOT, "tests", "_kill_child.py"), json.dumps(spec)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _check_offered(ck):
    """After a kill: no step name holds a damaged step, and every offered step loads."""
    names = [n for n in os.listdir(ck) if n.isdigit()] if os.path.isdir(ck) else []
    assert all(C.is_committed(os.path.join(ck, n)) for n in names), sorted(os.listdir(ck))
    for s in C.committed_steps(ck):
        _, params, _, meta = C.load_policy(os.path.join(ck, str(s)))
        assert meta["step"] == s and all(np.isfinite(x).all() for x in _leaves(params))


def _kill_cycles(tmp_path, kills, seed):
    """An uninterrupted run (in this process, its file-system events counted), then one kill
    per entry of `kills` in a row on another run dir: a child process resumes it and is
    SIGKILLed at a random event of that kind among those its remaining work should reach.
    A last resume (in this process) runs to the end. Asserts every kill happened, no
    damaged step is ever offered, every resume restored the latest committed step, and the
    end state and metrics equal the uninterrupted run's bit for bit."""
    assert BASE == _kill_child.CFG
    rng = np.random.default_rng(seed)
    base, counts = tmp_path / "base", {"any": 0, "save": 0, "delete": 0}
    _COUNTING["hook"] = _kill_child.counter(str(base), counts)
    try:
        want = _train(base)
    finally:
        _COUNTING.clear()
    run, ck = tmp_path / "run", str(tmp_path / "run" / "checkpoints")
    for i, kind in enumerate(kills):
        done = max(C.committed_steps(ck), default=0)
        left = counts[kind] * (BASE["steps"] - done) // BASE["steps"]
        n = int(rng.integers(1, max(left // 2, 1) + 1))
        r = _child(run, [kind, n])
        assert r.returncode == -signal.SIGKILL, (i, kind, n, r.returncode, r.stderr[-3000:])
        resumed = re.findall(r"resumed .* at step (\d+)", r.stdout)  # absent if killed before
        assert resumed in ([], [str(done)] if done else []), (i, done, resumed)
        _check_offered(ck)
    done = max(C.committed_steps(ck), default=0)
    logs = []
    mcfg, tcfg = _cfg()
    got = TL.train(str(run), API, mcfg, tcfg, DEMOS, resume=True, progress=False, log=logs.append)
    assert [m for m in logs if m.startswith("resumed")] == ([f"resumed {run} at step {done}"] if done else [])
    assert got["step"] == BASE["steps"]
    for a, b in zip(_leaves(want["state"]), _leaves(got["state"]), strict=True):
        np.testing.assert_array_equal(a, b)
    steps = [json.loads(line)["step"] for line in open(run / "metrics.jsonl")]
    assert steps == list(range(1, BASE["steps"] + 1)), steps


def test_kills_during_saves_and_deletions_resume_bit_equal(tmp_path):
    _kill_cycles(tmp_path, ["delete", "save", "any"], seed=0)


@pytest.mark.slow
def test_many_random_kills_resume_bit_equal(tmp_path):
    _kill_cycles(
        tmp_path,
        ["delete", "save", "any", "delete", "any", "save", "any", "delete", "any", "save", "any", "any"],
        seed=1,
    )


# ----------------------------------------------------------------------------- renderer


def test_capsule_seen_from_inside_hits_the_outer_hemisphere():
    """The near root of an end sphere was accepted anywhere on the sphere: from the centre of
    a capsule (0.05, 0.1) looking along +z the hit was at 0.05 m (inside) instead of 0.15 m."""
    import mujoco
    from envs_mjx import render as R

    assert float(R._hit_capsule([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.05, 0.1])) == pytest.approx(0.15)
    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="capsule" size="0.05 0.1"/></worldbody></mujoco>')
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng, gid = np.random.default_rng(0), np.zeros(1, np.int32)
    o = rng.uniform(-0.08, 0.08, (200, 3)) * [1, 1, 2]  # most origins inside
    v = rng.normal(size=(200, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    got = np.asarray(R._hit_capsule(list(o.T), list(v.T), [0.05, 0.1]))
    ref = np.array([mujoco.mj_ray(m, d, o[i], v[i], None, 1, -1, gid) for i in range(200)])
    ref = np.where(ref < 0, np.inf, ref)
    np.testing.assert_allclose(got, ref, atol=1e-5)


def _box_faces(m, g):
    """Faces (axis, offset, (lo, hi) on the other two axes) of an axis-aligned box geom in its
    body frame, or [] for other geoms."""
    import mujoco

    if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX or not np.allclose(np.abs(m.geom_quat[g]), [1, 0, 0, 0]):
        return []
    c, s = m.geom_pos[g], m.geom_size[g]
    faces = []
    for ax in range(3):
        rest = [i for i in range(3) if i != ax]
        span = [(c[i] - s[i], c[i] + s[i]) for i in rest]
        faces += [(ax, round(c[ax] + sg * s[ax], 6), rest, span) for sg in (-1, 1)]
    return faces


def test_no_coplanar_faces_of_differently_coloured_panda_boxes():
    """Coplanar faces of two boxes of one body in different colours z-fight (the finger and
    its pad covered ~21 wrist-camera pixels with a noise pattern)."""
    from envs_mjx.panda import load_model

    m = load_model()
    boxes = [g for g in range(m.ngeom) if _box_faces(m, g)]
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            if m.geom_bodyid[a] != m.geom_bodyid[b] or np.allclose(m.geom_rgba[a], m.geom_rgba[b]):
                continue
            for ax, off, rest, span in _box_faces(m, a):
                for ax2, off2, _, span2 in _box_faces(m, b):
                    overlap = all(min(p[1], q[1]) - max(p[0], q[0]) > 1e-9 for p, q in zip(span, span2))
                    assert not (ax == ax2 and off == off2 and overlap), (m.geom(a).name, m.geom(b).name, ax, off)
