"""The commands of [project.scripts] (pyproject.toml): each target is importable and callable,
answers --help with exit status 0, and is a module that sets its process up before jax."""

import os
import re
import tomllib

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
with open(os.path.join(ROOT, "pyproject.toml"), "rb") as _f:
    SCRIPTS = tomllib.load(_f)["project"]["scripts"]


def test_the_documented_commands_are_declared():
    assert {"hirt-train", "hirt-eval", "hirt-record", "hirt-check-experts", "hirt-demo"} <= set(SCRIPTS)


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_script_target_is_importable_and_callable(name, capsys):
    import importlib

    module, _, func = SCRIPTS[name].partition(":")
    target = getattr(importlib.import_module(module), func)
    assert callable(target)
    with pytest.raises(SystemExit) as e:  # what the installed script runs, with --help
        target(["--help"])
    assert e.value.code == 0
    assert "usage:" in capsys.readouterr().out


@pytest.mark.parametrize("script", sorted(f for f in os.listdir(os.path.join(ROOT, "bench")) if f.endswith(".sh")))
def test_bench_shell_scripts_parse(script):
    import subprocess

    r = subprocess.run(["bash", "-n", os.path.join(ROOT, "bench", script)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_gpu_report_refuses_a_phase_it_does_not_know_before_any_work(tmp_path):
    import subprocess

    script = os.path.join(ROOT, "bench", "gpu_report.sh")
    env = {**os.environ, "W": str(tmp_path / "w")}
    for args, msg in (
        (["bogus"], "unknown phase 'bogus'"),
        (["train"], "train needs a cap in seconds"),
        (["record", "eval", "100", "curve"], "curve needs a cap in seconds"),
    ):
        r = subprocess.run(["bash", script, *args], capture_output=True, text=True, env=env, cwd=tmp_path)
        assert r.returncode == 2 and msg in r.stdout, (r.stdout, r.stderr)
    assert not (tmp_path / "w" / "demos").exists()


def test_gpu_report_packs_a_trained_run_and_another_machine_unpacks_it(tmp_path):
    """After a phase, each trained run's best checkpoint lands in $OUT/ckpt-RUN.tgz; a fresh
    $W with CKPTS naming that folder gets the run back, marked trained, before any phase."""
    import subprocess
    import sys

    import numpy as np

    from hirt_jax import checkpoint as C

    w1, w2 = tmp_path / "w1", tmp_path / "w2"
    ck = C.RunCheckpointer(str(w1 / "runs" / "r"), keep_last=1)
    state = {"params": {"w": np.ones(3, np.float32)}, "opt_state": {"m": np.zeros(3, np.float32)}}
    for step, v in [(1, 0.5), (2, 3.0)]:
        ck.save(step, state, rng=np.zeros(2, np.uint32), config={}, norm_stats={}, meta={}, val_loss=v)
    ck.close()
    (w1 / "runs" / "r" / "trained").touch()
    for w in (w1, w2):  # an existing curve makes the curve phase a no-op
        (w / "curve").mkdir(parents=True)
        (w / "curve" / "learning_curve.json").write_text("{}")
    env = {
        **os.environ,
        "RUNS": "r:--seed 0",
        "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"],
    }
    script = os.path.join(ROOT, "bench", "gpu_report.sh")
    r = subprocess.run(
        ["bash", script, "curve", "1"], capture_output=True, text=True, env={**env, "W": str(w1)}, cwd=ROOT
    )
    assert r.returncode == 0 and "r: best step 1 packed" in r.stdout, (r.stdout, r.stderr)
    env2 = {**env, "W": str(w2), "CKPTS": str(w1 / "out")}
    r = subprocess.run(["bash", script, "curve", "1"], capture_output=True, text=True, env=env2, cwd=ROOT)
    assert r.returncode == 0 and "r unpacked from" in r.stdout, (r.stdout, r.stderr)
    assert (w2 / "runs" / "r" / "trained").exists()
    assert C.committed_steps(str(w2 / "runs" / "r" / "checkpoints")) == [1]


def _gpu_report_with_fake_python(tmp_path, fake_body, args, **env):
    """Runs bench/gpu_report.sh ARGS with W=tmp_path/w, LOG=tmp_path/calls.log and a fake
    `python` (the bash script FAKE_BODY) first on PATH; asserts it exits 0.
    -> (its stdout, the lines the fake wrote to LOG)."""
    import subprocess

    bin_dir, log = tmp_path / "bin", tmp_path / "calls.log"
    bin_dir.mkdir()
    fake = bin_dir / "python"
    fake.write_text("#!/bin/bash\n" + fake_body)
    fake.chmod(0o755)
    env = {
        **os.environ,
        "W": str(tmp_path / "w"),
        "LOG": str(log),
        "PATH": str(bin_dir) + os.pathsep + os.environ["PATH"],
        **env,
    }
    script = os.path.join(ROOT, "bench", "gpu_report.sh")
    r = subprocess.run(["bash", script, *args], capture_output=True, text=True, env=env, cwd=ROOT)
    assert r.returncode == 0, (r.stdout, r.stderr)
    return r.stdout, log.read_text().splitlines() if log.exists() else []


def test_gpu_report_evaluates_one_split_at_a_time_with_its_runs_side_by_side(tmp_path):
    """The eval phase starts a split's evaluations together and the next split only once they
    have ended (a fake `python` on PATH logs when each evaluation starts and ends)."""
    w = tmp_path / "w"
    for n in ("a", "b"):
        (w / "runs" / n).mkdir(parents=True)
        (w / "runs" / n / "trained").touch()
    fake = (
        '[ "$1" = eval.py ] || exit 0\n'
        'split=$(echo "$@" | sed "s/.*--split \\([^ ]*\\).*/\\1/")\n'
        'echo "start $split" >> "$LOG"; sleep 1; echo "end $split" >> "$LOG"\n'
    )
    _, calls = _gpu_report_with_fake_python(
        tmp_path, fake, ["eval", "60"], RUNS="a:--seed 0;b:--seed 0", SEEDS="reporting", SPLITS="seen unseen-scene"
    )
    assert sorted(calls[:2]) == ["start seen"] * 2 and sorted(calls[2:4]) == ["end seen"] * 2, calls
    assert sorted(calls[4:]) == ["end unseen-scene"] * 2 + ["start unseen-scene"] * 2, calls


def test_gpu_report_select_evaluates_the_step_with_most_selection_successes_on_reporting_seeds(tmp_path):
    """The select phase draws each trained run's curve on selection seeds and evaluates its
    `selected_step` (not its best by validation loss) on reporting seeds, split by split; a
    run not trained yet is left out (a fake `python` on PATH writes the curve and logs each
    evaluation's checkpoint, seeds and split)."""
    w = tmp_path / "w"
    (w / "runs" / "a").mkdir(parents=True)
    (w / "runs" / "a" / "trained").touch()
    (w / "runs" / "b").mkdir(parents=True)
    fake = (
        'arg() { echo "$@" | sed "s/.*$1 \\([^ ]*\\).*/\\1/"; }\n'
        'if [ "$2" = hirt_jax.experiments.learning_curve ]; then out=$(arg --out "$@"); mkdir -p "$out";\n'
        '  printf \'{\\n "points": [],\\n "selected_step": 7\\n}\\n\' > "$out/learning_curve.json";\n'
        '  echo "curve $(arg --run "$@")" >> "$LOG"; fi\n'
        '[ "$1" = eval.py ] && echo "eval $(arg --ckpt "$@") $(arg --seeds "$@") $(arg --split "$@")" >> "$LOG"\n'
        "exit 0\n"
    )
    out, calls = _gpu_report_with_fake_python(
        tmp_path, fake, ["select", "60"], RUNS="a:--seed 0;b:--seed 1", SPLITS="seen unseen-combo"
    )
    assert "a: selected step 7" in out and "b: not trained to its last step yet" in out, out
    ckpt = f"{w}/runs/a/checkpoints/7"
    assert calls == [
        f"curve {w}/runs/a",
        f"eval {ckpt} reporting seen",
        f"eval {ckpt} reporting unseen-combo",
    ]


def test_gpu_report_caps_each_phase_by_what_is_left_of_call_s(tmp_path):
    """With CALL_S, a phase's cap is what is left of the call less 30 s for packing, and a
    phase with nothing left is skipped (said so), so the results are packed before the call's
    limit; a CALL_S that is no number is refused before any work."""
    import subprocess

    (tmp_path / "w" / "runs" / "a").mkdir(parents=True)
    (tmp_path / "w" / "runs" / "a" / "trained").touch()
    out, _ = _gpu_report_with_fake_python(
        tmp_path, "exit 0\n", ["train", "400", "eval", "5"], RUNS="a:--seed 0", SEEDS="selection", CALL_S="45"
    )
    cap = int(re.search(r"train: cap (\d+) s", out).group(1))
    assert 10 <= cap <= 15 and "eval: cap 5 s" in out, out
    (tmp_path / "short").mkdir()
    out, _ = _gpu_report_with_fake_python(tmp_path / "short", "exit 0\n", ["train", "400"], CALL_S="20")
    assert "train skipped: CALL_S=20 leaves no time for it" in out, out
    r = subprocess.run(
        ["bash", os.path.join(ROOT, "bench", "gpu_report.sh"), "train", "9"],
        capture_output=True,
        text=True,
        env={**os.environ, "CALL_S": "ten", "W": str(tmp_path / "never")},
    )
    assert r.returncode == 2 and "CALL_S='ten': want the call's limit in whole seconds" in r.stdout
    assert not (tmp_path / "never").exists()


LEVER_FILES = sorted(f for f in os.listdir(os.path.join(ROOT, "bench")) if f.startswith("levers_"))


@pytest.mark.parametrize("levers", LEVER_FILES)
def test_every_lever_line_is_a_valid_gpu_recipe_run(levers):
    """Each line of a lever file (NAME FLAGS...) parses as train.py flags on the gpu recipe
    and gives valid model and training configs, so a sweep's runs fail on none of them."""
    import shlex

    from hirt_jax import train_config as TC
    from hirt_jax.cli.train import parse_args

    with open(os.path.join(ROOT, "bench", levers)) as f:
        lines = [ln.split(None, 1) for ln in f if ln.strip() and not ln.startswith("#")]
    assert lines
    for name, *flags in lines:
        a = parse_args(["--recipe", "gpu", *shlex.split(flags[0] if flags else "")])
        api = TC.model_api(a.model_api)
        TC.make_configs(api, a.preset, a.variant, [*a.recipe_sets, *a.sets], steps=a.steps, batch_size=a.batch_size)


def _train_throughput_bench():
    """bench/train_throughput.py as a module (bench/ is no package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "train_throughput", os.path.join(ROOT, "bench", "train_throughput.py")
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_train_throughput_counts_the_step_flops_on_the_cpu():
    """The bench's FLOPs (what the MFU divides by) come from the step lowered for the CPU; a GPU
    process gets them from `--flops-only` in a CPU subprocess: the same count as in process,
    growing with the batch (the GPU plugin's compiled analysis counts far less)."""
    bench = _train_throughput_bench()
    args = ("hirt_jax.models", "tiny", "rt1")
    f2 = bench.step_flops(*args, 2, 16, ["policy.context_len=2"])
    f4 = bench.step_flops(*args, 4, 16, ["policy.context_len=2"])
    assert f2 > 1e6 and 1.5 < f4 / f2 <= 2.0  # the per-sample work doubles; the optimiser's does not
    assert bench.cpu_step_flops(*args, 2, 16, ["policy.context_len=2"])() == f2


def test_train_throughput_random_weights_have_the_init_state_tree():
    """bench/train_throughput.py --weights random: `random_params` gives the init's tree, shapes
    and dtypes without the init program, and the flag is refused for a model API without it."""
    import jax

    from hirt_jax import data as D
    from hirt_jax import models as M
    from hirt_jax import train_config as TC
    from hirt_jax import train_lib as TL

    bench = _train_throughput_bench()
    api = TC.model_api("hirt_jax.models")
    mcfg, tcfg = TC.make_configs(api, "tiny", "hirt", [], steps=10, batch_size=2, val_fraction=0.0)
    s = TL.build(api, mcfg, tcfg, D.synthetic_demos(2, 10, 16))
    got = jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), TL.init_state(s, M.random_params(mcfg)))
    want = jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), TL.abstract_state(s))
    assert got == want
    with pytest.raises(SystemExit) as e:
        bench.main(["--model", "toy", "--weights", "random"])
    assert e.value.code == 2
