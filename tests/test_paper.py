"""The paper pipeline (hirt_jax.experiments.paper): plan, resume and tables, with a stand-in
runner that writes what train.py / eval.py / envs_mjx.record would (no training here; the
real `--quick` pipeline runs those commands)."""

import csv
import json
import os

import pytest

from hirt_jax.experiments import paper as P

CFG = P.PaperConfig(recipe="cpu", seeds=(0, 1, 2), episodes=4, demo_episodes=2)
LATENCY = {v: {"vlm_ms": 200.0, "policy_ms": 10.0} for v in P.STATIC_VARIANTS}


def _flag(argv, name):
    return argv[argv.index(name) + 1]


def successes(run: str, split: str, k: int, task: str, still: bool = False) -> int:
    """The stand-in evaluation's successes out of 4: a function of everything it depends on."""
    seed = int(run.rsplit("-s", 1)[1])
    return (seed + k + len(split) + len(task) + len(run) + 2 * still) % 5


class FakeRunner:
    def __init__(self):
        self.calls = []

    def __call__(self, argv, log_path):
        self.calls.append(argv)
        if argv[1] == "envs_mjx.record":
            os.makedirs(_flag(argv, "--out"), exist_ok=True)
            with open(os.path.join(_flag(argv, "--out"), "meta.json"), "w") as f:
                json.dump({"complete": True}, f)
        elif argv[1] == "hirt_jax.cli.train":
            os.makedirs(os.path.join(_flag(argv, "--out"), "checkpoints", "4"), exist_ok=True)
            with open(os.path.join(_flag(argv, "--out"), "main_job_summary.json"), "w") as f:
                json.dump({"step": 4}, f)
        elif argv[1] == "hirt_jax.cli.eval":
            run = os.path.basename(_flag(argv, "--ckpt"))
            split, mode = _flag(argv, "--split"), _flag(argv, "--latency-mode")
            still = "--object-speed" in argv and float(_flag(argv, "--object-speed")) == 0
            i = argv.index("--intervals") + 1
            ks = []
            while argv[i].isdigit():
                ks.append(int(argv[i]))
                i += 1
            tasks = ("dynamic_pick", "dynamic_reach") if run.startswith("dynamic") else ("reach", "button")
            recs = [
                {
                    "variant": run.rsplit("-s", 1)[0].split("-", 1)[1],
                    "task": t,
                    "split": split,
                    "interval": k,
                    "latency_mode": mode,
                    "episodes": 4,
                    "successes": successes(run, split, k, t, still),
                    "mean_steps": (12.0 if still else 10.0) if successes(run, split, k, t, still) else None,
                    "hz_parallel": 1000.0 / max(10.0, 200.0 / k),
                }
                for t in tasks
                for k in ks
            ]
            recs.append({"variant": "do-nothing", "task": tasks[0], "interval": 1, "episodes": 4, "successes": 0})
            os.makedirs(_flag(argv, "--out"), exist_ok=True)
            with open(os.path.join(_flag(argv, "--out"), "results.json"), "w") as f:
                json.dump({"records": recs}, f)
        else:
            raise AssertionError(argv)


def test_plan_covers_every_table():
    runs, cells = P.plan(CFG)
    assert len(runs) == (len(P.STATIC_VARIANTS) + len(P.DYNAMIC_VARIANTS)) * 3
    assert len({r.name for r in runs}) == len(runs)
    hirt_seen = [c for c in cells if c.run.name == "static-hirt-s0" and c.split == "seen"]
    assert hirt_seen[0].intervals == (1, 2, 4, 6, 8)
    assert {c.intervals for c in cells if c.run.variant == "hirt-as"} == {(1, 6)}
    dyn = [c for c in cells if c.run.data == "dynamic"]
    assert {(c.latency_mode, c.still) for c in dyn} == {("none", False), ("parallel", False), ("parallel", True)}
    assert {c.split for c in dyn} == {"seen"} and not any(c.still for c in cells if c.run.data == "static")


def test_pipeline_tables_pool_seeds_and_resume(tmp_path):
    out = str(tmp_path / "paper")
    runner = FakeRunner()
    tables = P.run_pipeline(CFG, out, runner, say=lambda *_: None, latency=LATENCY)
    runs, cells = P.plan(CFG)
    assert len(runner.calls) == 2 + len(runs) + len(cells)
    assert all("--seeds" in a and _flag(a, "--seeds") == "reporting" for a in runner.calls if "hirt_jax.cli.eval" in a)

    # Table 1's HiRT k = 4 row, seen split: pooled over tasks and the 3 seeds, per-seed spread.
    row = next(r for r in tables["table1"] if r["method"] == "HiRT (k = 4)")
    per_seed = [sum(successes(f"static-hirt-s{s}", "seen", 4, t) for t in ("reach", "button")) for s in (0, 1, 2)]
    c = row["seen"]
    assert (c["successes"], c["episodes"]) == (sum(per_seed), 24)
    assert c["seed_rates"] == pytest.approx([x / 8 for x in per_seed])
    assert c["hz"] == pytest.approx(1000.0 / 50.0)
    assert row["reach"]["episodes"] == 12  # one task, 3 seeds
    assert open(os.path.join(out, "tables", "missing.txt")).read() == ""
    md = open(os.path.join(out, "tables", "table1.md")).read()
    assert md.startswith("| method | Hz | reach | button | seen | unseen-scene | unseen-combo |")
    assert "3 seeds" in md and "HiRT (k = 4)" in md
    assert md.count("9.8 Hz; 76.4 / 80.8 / 76.0") == 2  # the paper's HiRT row beside both of ours
    t2 = next(r for r in tables["table2"] if r["method"] == "RT-1")
    lat = t2["latency-aware"]
    assert t2["time (s)"] == pytest.approx(lat["mean_steps"] * P.CTRL_DT) and lat["mean_steps"] == 10.0
    # Table 2's reference column: the same runs evaluated with --object-speed 0.
    still = [successes(f"dynamic-rt1-s{s}", "seen", 1, t, True) for s in (0, 1, 2) for t in P.DYNAMIC_TASKS]
    assert t2["objects still"]["successes"] == sum(still) != lat["successes"]
    assert t2["time still (s)"] == pytest.approx(t2["objects still"]["mean_steps"] * P.CTRL_DT)
    assert t2["time still (s)"] != t2["time (s)"]
    with open(os.path.join(out, "tables", "as.csv")) as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == {"HiRT-AS (k = 1)", "HiRT (k = 1)", "HiRT-AS (k = 6)", "HiRT (k = 6)"}
    assert os.path.getsize(os.path.join(out, "tables", "fig3.png")) > 0

    # A finished pipeline reruns nothing; a lost evaluation and a killed training are redone.
    runner.calls.clear()
    P.run_pipeline(CFG, out, runner, say=lambda *_: None, latency=LATENCY)
    assert runner.calls == []
    os.remove(os.path.join(out, "evals", "static-rt1-s1", "seen-none", "results.json"))
    os.remove(os.path.join(out, "runs", "dynamic-hirt-s2", "main_job_summary.json"))
    P.run_pipeline(CFG, out, runner, say=lambda *_: None, latency=LATENCY)
    kinds = [
        (a[1], os.path.basename(_flag(a, "--out" if a[1] != "hirt_jax.cli.eval" else "--ckpt"))) for a in runner.calls
    ]
    assert kinds == [("hirt_jax.cli.train", "dynamic-hirt-s2"), ("hirt_jax.cli.eval", "static-rt1-s1")]
    assert "--resume" in runner.calls[0]


def test_no_train_evaluates_only_finished_runs(tmp_path):
    # Two runs trained elsewhere: --no-train records and trains nothing, evaluates those two
    # runs' cells alone, and lists every other cell as missing.
    out = str(tmp_path / "paper")
    for name in ("static-hirt-s0", "static-rt1-s0"):
        os.makedirs(os.path.join(out, "runs", name, "checkpoints", "4"))
        with open(os.path.join(out, "runs", name, "main_job_summary.json"), "w") as f:
            json.dump({"step": 4}, f)
    os.makedirs(os.path.join(out, "runs", "static-hirt-s1", "checkpoints", "2"))  # still training
    runner = FakeRunner()
    tables = P.run_pipeline(CFG, out, runner, say=lambda *_: None, latency=LATENCY, train=False)
    assert {a[1] for a in runner.calls} == {"hirt_jax.cli.eval"}
    assert {os.path.basename(_flag(a, "--ckpt")) for a in runner.calls} == {"static-hirt-s0", "static-rt1-s0"}
    _, cells = P.plan(CFG)
    assert len(runner.calls) == sum(c.run.name in ("static-hirt-s0", "static-rt1-s0") for c in cells)
    row = next(r for r in tables["table1"] if r["method"] == "RT-1")
    assert row["seen"]["episodes"] == 8 and len(row["seen"]["seed_rates"]) == 1
    assert next(r for r in tables["table1"] if r["method"] == "Vanilla-VLA")["seen"] is None
    missing = open(os.path.join(out, "tables", "missing.txt")).read().split("\n")
    assert "static-hirt-s1 seen-none" in missing and "static-hirt-s0 seen-none" not in missing


def test_missing_cells_are_listed_not_invented(tmp_path):
    out = str(tmp_path / "paper")
    P.run_pipeline(CFG, out, FakeRunner(), say=lambda *_: None, latency=LATENCY)
    for s in (0, 1, 2):
        os.remove(os.path.join(out, "evals", f"static-hirt-cd-s{s}", "unseen-combo-none", "results.json"))
    tables = P.build_tables(CFG, out)
    row = next(r for r in tables["table3"] if r["method"] == "HiRT-CD")
    assert row["unseen-combo"] is None and row["seen"] is not None
    assert "| HiRT-CD |" in open(os.path.join(out, "tables", "table3.md")).read()
    missing = open(os.path.join(out, "tables", "missing.txt")).read().split("\n")
    assert "static-hirt-cd-s0 unseen-combo-none" in missing


@pytest.mark.parametrize(
    "over, msg",
    [({"seeds": (0, 0)}, "distinct"), ({"intervals": (1, 2, 4)}, "must hold"), ({"recipe": "nope"}, "unknown recipe")],
)
def test_bad_config_is_refused_before_work(tmp_path, over, msg):
    import dataclasses

    runner = FakeRunner()
    with pytest.raises(ValueError, match=msg):
        P.run_pipeline(dataclasses.replace(CFG, **over), str(tmp_path / "p"), runner, latency=LATENCY)
    assert runner.calls == [] and not os.path.exists(tmp_path / "p")


def test_failed_step_names_its_log(tmp_path):
    def failing(argv, log):
        raise RuntimeError(f"exited with 1; see {log}")

    with pytest.raises(RuntimeError, match="record-static.log"):
        P.run_pipeline(CFG, str(tmp_path / "p"), failing, say=lambda *_: None, latency=LATENCY)


def test_parallel_jobs_give_the_same_tables(tmp_path):
    one = P.run_pipeline(CFG, str(tmp_path / "a"), FakeRunner(), say=lambda *_: None, latency=LATENCY)
    runner = FakeRunner()
    four = P.run_pipeline(CFG, str(tmp_path / "b"), runner, say=lambda *_: None, latency=LATENCY, jobs=4)
    assert json.dumps(one, sort_keys=True) == json.dumps(four, sort_keys=True)
    assert len(runner.calls) == 2 + sum(len(x) for x in P.plan(CFG))


def test_runs_trained_with_other_settings_are_refused_before_work(tmp_path):
    """A finished run whose config.json is not what its recipe trains now (the recipe changed
    since) would be tabulated as the current recipe's: the pipeline refuses, naming the run and
    the field, before anything runs; a field added since the run trained counts at its default."""
    from hirt_jax import train_config as TC
    from hirt_jax.cli import train as T

    out = str(tmp_path / "paper")
    runner = FakeRunner()
    quiet = dict(say=lambda *_: None, latency=LATENCY)
    P.run_pipeline(CFG, out, runner, **quiet)
    runs, _ = P.plan(CFG)

    def write_config(run, edit=lambda c: None):
        api, m, t = T.configs_from_args(T.parse_args(P.train_argv(CFG, out, run)[2:]))
        c = {"model": TC.config_to_dict(m), "train": TC.config_to_dict(t), "model_api": api.name}
        edit(c)
        with open(os.path.join(out, "runs", run.name, "config.json"), "w") as f:
            json.dump(c, f)

    write_config(runs[0])
    write_config(runs[1], lambda c: c["model"]["policy"].pop("depthwise"))  # written before the field existed
    write_config(runs[2], lambda c: c["train"].update(log_every=7))  # changes nothing trained or chosen
    runner.calls.clear()
    P.run_pipeline(CFG, out, runner, **quiet)
    assert runner.calls == []
    write_config(runs[3], lambda c: c["train"].update(lr_policy=0.5))
    with pytest.raises(P.StaleRunError, match=rf"1 finished run.*{runs[3].name} \(differs in train.lr_policy\)"):
        P.run_pipeline(CFG, out, runner, **quiet)
    assert runner.calls == []


def test_set_reaches_every_training_run_and_a_bad_one_is_refused_before_work(tmp_path, capsys):
    """`--set KEY=VALUE` overrides a field of every run's training (e.g. to regenerate tables of
    an earlier recipe setting); a field no config has is refused in one line, nothing written."""
    import dataclasses

    from hirt_jax.cli import train as T

    out = str(tmp_path / "bad")
    assert P.main(["--out", out, "--recipe", "cpu", "--set", "policy.nope=1"]) == 1
    err = capsys.readouterr().err.strip()
    assert "unknown config field policy.'nope'" in err and len(err.splitlines()) == 1
    assert P.main(["--out", out, "--recipe", "cpu", "--set", "stem_film"]) == 2
    assert "want KEY=VALUE" in capsys.readouterr().err
    assert not os.path.exists(out)

    cfg = dataclasses.replace(CFG, train_args=("--set", "policy.stem_film=false"))
    runner = FakeRunner()
    P.run_pipeline(cfg, str(tmp_path / "p"), runner, say=lambda *_: None, latency=LATENCY)
    trains = [a for a in runner.calls if a[1] == "hirt_jax.cli.train"]
    assert len(trains) == len(P.plan(cfg)[0])
    for argv in trains:
        _, mcfg, _ = T.configs_from_args(T.parse_args(argv[2:]))
        assert mcfg.policy.stem_film is False
    assert T.configs_from_args(T.parse_args(P.train_argv(CFG, "o", P.plan(CFG)[0][0])[2:]))[1].policy.stem_film


def test_fig3_ticks_leave_out_rates_whose_labels_would_overlap():
    assert P.spaced_ticks([2.54, 2.61, 5.1, 10.1, 15.2, 20.3, 51.6]) == [2.5, 5.1, 10.1, 15.2, 20.3, 51.6]
    assert P.spaced_ticks([20.3, 2.5, 2.5]) == [2.5, 20.3] and P.spaced_ticks([]) == []
