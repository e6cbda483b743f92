"""Evaluation: Wilson intervals, the evaluate() library function and the eval.py CLI end to
end on a tiny (toy-model) checkpoint built here with the checkpoint module, in the fake env."""

import dataclasses
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.tasks.base import target_points
from hirt_jax import evaluate as E
from hirt_jax import rollout as R
from test_rollout import FakeEnv

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_wilson_known_values():
    # Reference values (Wilson 1927 / statsmodels proportion_confint(method="wilson")).
    lo, hi = E.wilson_interval(8, 10)
    assert lo == pytest.approx(0.4901625, abs=1e-6) and hi == pytest.approx(0.9433178, abs=1e-6)
    lo, hi = E.wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611252, abs=1e-6)
    lo, hi = E.wilson_interval(50, 50)
    assert lo == pytest.approx(0.9286524, abs=1e-6) and hi == 1.0
    lo, hi = E.wilson_interval(1, 2)
    assert lo == pytest.approx(0.0945312, abs=1e-6) and hi == pytest.approx(0.9054688, abs=1e-6)
    assert E.wilson_interval(0, 0) == (0.0, 1.0)
    # at none or all successes the bound is exactly the rate (plots draw rate - bound as an error bar)
    assert all(E.wilson_interval(0, n)[0] == 0.0 and E.wilson_interval(n, n)[1] == 1.0 for n in range(1, 300))


def test_eval_seeds_never_overlap_demo_seeds():
    from envs_mjx import seeds as S

    demo = set(range(S.DEMO_SEED_BASE, S.DEMO_SEED_END))
    for rng in S.PURPOSES:
        s = E.episode_seeds(50, seed=3, seed_range=rng)
        assert demo.isdisjoint(s.tolist()) and {S.purpose_of(int(x)) for x in s} == {rng}
        assert set(E.episode_seeds(50, 0, rng)).isdisjoint(E.episode_seeds(50, 1, rng))
    # The largest request of each range stays inside it: the ranges cannot meet.
    last = {r: E.episode_seeds(S.EVAL_SEED_STRIDE, S.EVAL_SEEDS - 1, r) for r in S.PURPOSES}
    first = {r: E.episode_seeds(S.EVAL_SEED_STRIDE, 0, r) for r in S.PURPOSES}
    assert last["reporting"].max() < first["selection"].min()
    assert first["reporting"].min() >= S.DEMO_SEED_END
    for bad in (dict(seed=-1), dict(seed=S.EVAL_SEEDS), dict(seed_range="demos")):
        with pytest.raises(E.EvalError):
            E.episode_seeds(5, **{"seed": 0, "seed_range": "reporting", **bad})


def test_demo_seeds_stay_in_the_demo_range():
    from envs_mjx import seeds as S

    S.check_demo_seeds(0, S.DEMO_SEED_END)
    for base, n in ((-2146483648, 10), (-1, 1), (S.DEMO_SEED_END - 5, 10)):
        with pytest.raises(S.SeedError, match="seed"):
            S.check_demo_seeds(base, n)


def _save_toy_checkpoints(run: str, params_by_step: dict, cfg=None) -> str:
    """A toy-model run dir with one checkpoint per {step: params} (the fake env's tasks)."""
    from hirt_jax import checkpoint, train_config

    cfg = cfg or train_config.model_api("toy").get_config("toy", "hirt")
    ck = checkpoint.RunCheckpointer(run)
    for step, params in params_by_step.items():
        ck.save(
            step,
            {"params": params, "opt_state": {"mu": np.zeros(1, np.float32)}},
            rng=np.zeros(2, np.uint32),
            config={"model": train_config.config_to_dict(cfg), "train": {}, "model_api": "toy"},
            norm_stats={"mean": [0.0, 0.0, 0.0], "std": [0.05, 0.05, 0.05]},
            meta={
                "model_api": "toy",
                "preset": "toy",
                "variant": "hirt",
                "tasks": ["fake"],
                "env_config": {},
                "image_size": 8,
            },
            val_loss=1.0 / step,
        )
    ck.close()
    return run


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    from hirt_jax import train_config

    api = train_config.model_api("toy")
    params = api.init_params(api.get_config("toy", "hirt"), jax.random.PRNGKey(0))
    return _save_toy_checkpoints(str(tmp_path_factory.mktemp("run")), {1: params})


def fake_factory(task, split):
    if task not in ("fake", "fake2"):
        raise ValueError(f"unknown task family {task!r}")
    return FakeEnv(episode_length=8, tol=0.15 if task == "fake" else 0.01)


def test_evaluate_library(tiny_ckpt, tmp_path):
    recs = E.evaluate(
        tiny_ckpt,
        intervals=(1, 4),
        episodes=5,
        env_factory=fake_factory,
        speed_calls=5,
        videos=1,
        out_dir=str(tmp_path),
        log=lambda *a: None,
    )
    assert [(r["task"], r["interval"]) for r in recs] == [("fake", 1), ("fake", 4)]
    for r in recs:
        assert r["episodes"] == 5 and 0 <= r["successes"] <= 5
        assert r["ci_low"] <= r["rate"] <= r["ci_high"]
        assert r["vlm_ms"] > 0 and r["policy_ms"] > 0 and r["device_kind"]
    assert recs[0]["vlm_calls_per_episode"] == 8 and recs[1]["vlm_calls_per_episode"] == 2
    assert len(os.listdir(tmp_path / "videos")) == 2
    # expert through the same path: the fake expert always succeeds
    ex = E.evaluate(None, tasks=["fake"], expert=True, episodes=4, env_factory=fake_factory, log=lambda *a: None)
    assert ex[0]["variant"] == "expert" and ex[0]["successes"] == 4
    # latency-aware mode with given timings: VLM 120 ms -> 3 ticks in turn for k = 1
    timed = dict(
        intervals=(1,),
        episodes=2,
        env_factory=fake_factory,
        timings_ms={"vlm_ms": 120.0, "policy_ms": 10.0},
        speed_calls=3,
        log=lambda *a: None,
    )
    la = E.evaluate(tiny_ckpt, latency_mode="in-turn", **timed)
    assert la[0]["policy_calls_per_episode"] == 3 and la[0]["hz_in_turn"] == pytest.approx(1e3 / 130)
    # one VLM worker beside the policy: d = 3 ticks, so k = 1 refreshes at ticks 0, 1, 4, 7 of 8
    one = E.evaluate(tiny_ckpt, latency_mode="parallel", vlm_in_flight=1, **timed)
    assert one[0]["vlm_calls_per_episode"] == 4 and one[0]["vlm_in_flight"] == 1 and one[0]["latency"] == 3


def test_eval_cli_end_to_end(tiny_ckpt, tmp_path, monkeypatch, capsys):
    import eval as cli

    monkeypatch.setattr(E, "_default_env_factory", lambda env_config: fake_factory)
    out = str(tmp_path / "ev")
    rc = cli.main(
        [
            "--ckpt",
            tiny_ckpt,
            tiny_ckpt,
            "--intervals",
            "1",
            "2",
            "--episodes",
            "3",
            "--tasks",
            "fake",
            "--out",
            out,
            "--speed-calls",
            "3",
            "--expert",
        ]
    )
    assert rc == 0
    txt = capsys.readouterr().out
    assert "average" in txt and "95% CI" in txt
    res = json.load(open(os.path.join(out, "results.json")))
    assert len(res["records"]) == 2 * 2 + 1  # ckpts x intervals + expert
    assert {
        "successes",
        "episodes",
        "rate",
        "ci_low",
        "ci_high",
        "mean_steps",
        "vlm_ms",
        "policy_ms",
        "hz_in_turn",
        "hz_parallel",
        "latency",
        "split",
    } <= set(res["records"][0])
    assert os.path.getsize(os.path.join(out, "success_vs_hz.png")) > 1000
    assert open(os.path.join(out, "results.csv")).readline().startswith("variant,")


@pytest.mark.parametrize(
    "kw,msg",
    [
        ({"intervals": (0,)}, "interval"),
        ({"intervals": (-2,)}, "interval"),
        ({"split": "nope"}, "split"),
        ({"tasks": ["nope"]}, "unknown task"),
        ({"latency_mode": "fast"}, "latency mode"),
        ({"episodes": 0}, "episodes"),
        ({"vlm_in_flight": 0}, "in flight"),
        ({"object_speed": -1.0}, "object_speed"),
        ({"object_speed": 0.0}, "object_speed= applies to the default envs"),
    ],
)
def test_bad_input_clear_errors(tiny_ckpt, kw, msg):
    with pytest.raises(E.EvalError, match=msg):
        E.evaluate(tiny_ckpt, env_factory=fake_factory, **{"episodes": 2, **kw})


def test_agent_objects_stay_in_process_random_weights_are_checked(tiny_ckpt):
    # an Agent object may have been modified (dataclasses.replace): workers cannot rebuild it
    with pytest.raises(E.EvalError, match="not agent="):
        E.evaluate(None, agent=E.expert_agent(["fake"]), tasks=["fake", "fake2"], processes=2, env_factory=fake_factory)
    with pytest.raises(E.EvalError, match="give one of"):
        E.evaluate(tiny_ckpt, random_weights={"preset": "tiny"}, tasks=["fake"])
    with pytest.raises(E.EvalError, match="random_weights= needs tasks"):
        E.evaluate(None, random_weights={"preset": "tiny"})
    with pytest.raises(E.EvalError, match="random_weights=.*presett"):
        E.evaluate(None, random_weights={"presett": "tiny"}, tasks=["fake"], env_factory=fake_factory)


def test_missing_checkpoint(tmp_path, capsys):
    with pytest.raises(E.EvalError, match="no checkpoint"):
        E.evaluate(str(tmp_path / "nothing"), env_factory=fake_factory)
    import eval as cli

    assert cli.main(["--ckpt", str(tmp_path / "nothing"), "--episodes", "2"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert cli.main(["--ckpt", str(tmp_path), "--intervals", "0"]) == 2
    capsys.readouterr()
    assert cli.main(["--ckpt", str(tmp_path / "nothing"), "--vlm-in-flight", "0"]) == 2
    assert "in flight" in capsys.readouterr().err  # refused before the checkpoint is looked for


def test_settings_survive_the_worker_spec_round_trip():
    st = E.EvalSettings.checked(intervals=(1, 4), episodes=3, latency_mode="parallel", vlm_in_flight=1, latency=2)
    assert E.EvalSettings.checked(**st.to_json()) == st


def test_zero_baseline_same_path(tiny_ckpt, tmp_path, monkeypatch, capsys):
    # The do-nothing baseline runs on the checkpoint's tasks through the same rollout path.
    z = E.evaluate(tiny_ckpt, episodes=4, env_factory=fake_factory, baseline="zero", log=lambda *a: None)
    assert [r["variant"] for r in z] == ["do-nothing"] and z[0]["task"] == "fake"
    assert z[0]["episodes"] == 4 and z[0]["interval"] == 1
    with pytest.raises(E.EvalError, match="baseline"):
        E.evaluate(tiny_ckpt, episodes=2, env_factory=fake_factory, baseline="random")
    import eval as cli

    monkeypatch.setattr(E, "_default_env_factory", lambda env_config: fake_factory)
    out = tmp_path / "ev"
    assert cli.main(["--ckpt", tiny_ckpt, "--episodes", "4", "--zero", "--speed-calls", "3", "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert "do-nothing" in log
    # eval.py runs the baseline through the checkpoint's own programs (one compile, not two),
    # with the same records as the baseline alone.
    assert log.count("[eval] compiling ") == 1, log
    recs = json.load(open(out / "results.json"))["records"]
    assert [r["variant"] for r in recs] == ["hirt", "do-nothing"]
    keys = ("successes", "episodes", "mean_steps_all", "seed_first", "interval", "task")
    assert {k: recs[1][k] for k in keys} == {k: z[0][k] for k in keys}


def test_concurrent_precompile_gives_the_same_records(tiny_ckpt, monkeypatch):
    # Two tasks' rollouts compiled in two threads, then run: the same results as compiling
    # one at a time and as plain jit (precompile disabled); with precompile every chunk runs
    # the ahead-of-time executable, so no rollout's jit cache ever compiles.
    kw = dict(
        tasks=["fake", "fake2"],
        intervals=(1, 2),
        episodes=6,
        batch_size=4,
        env_factory=fake_factory,
        speed_calls=3,
        log=lambda *a: None,
        with_baseline=True,
    )
    keep = ("task", "variant", "interval", "successes", "mean_steps_all", "vlm_calls_per_episode")
    built = []
    make = R.make_rollout

    def spy(*a, **k):
        built.append(make(*a, **k))
        return built[-1]

    monkeypatch.setattr(R, "make_rollout", spy)
    one = [{k: r[k] for k in keep} for r in E.evaluate(tiny_ckpt, compile_workers=1, **kw)]
    two = [{k: r[k] for k in keep} for r in E.evaluate(tiny_ckpt, compile_workers=2, **kw)]
    assert len(built) == 4 and all(r.jitted._cache_size() == 0 for r in built)
    monkeypatch.setattr(R.Rollout, "precompile", lambda self, keys, tokens, options=None: None)
    plain = [{k: r[k] for k in keep} for r in E.evaluate(tiny_ckpt, **kw)]
    assert one == two == plain
    # One worker process per task (the module-level fake factory is imported there): the
    # same records, with this process's speed probe written into them.
    procs = E.evaluate(tiny_ckpt, processes=2, **kw)
    assert [{k: r[k] for k in keep} for r in procs] == one
    assert all((r["vlm_ms"] > 0) == (r["variant"] == "hirt") for r in procs)
    with pytest.raises(E.EvalError, match="module-level"):
        E.evaluate(tiny_ckpt, processes=2, **{**kw, "env_factory": lambda t, s: fake_factory(t, s)})
    assert [(r["task"], r["variant"], r["interval"]) for r in one] == [
        ("fake", "hirt", 1),
        ("fake", "hirt", 2),
        ("fake", "do-nothing", 1),
        ("fake2", "hirt", 1),
        ("fake2", "hirt", 2),
        ("fake2", "do-nothing", 1),
    ]


def test_checkpoints_of_one_run_share_one_compile(tmp_path, monkeypatch):
    # A run's kept checkpoints (here: a moving policy, then one whose output is zero) on one
    # set of compiled programs: the records of each equal its own `evaluate`, the second
    # checkpoint runs the first one's executable (no rollout built or jit-compiled again),
    # and a checkpoint of another model config is refused by name.
    from hirt_jax import train_config

    api = train_config.model_api("toy")
    moving = api.init_params(api.get_config("toy", "hirt"), jax.random.PRNGKey(3))
    still = jax.tree.map(lambda x: x, moving)
    still["policy"] = {**moving["policy"], "w2": jnp.zeros_like(moving["policy"]["w2"])}
    run = _save_toy_checkpoints(str(tmp_path / "run"), {1: moving, 2: still})
    steps = [os.path.join(run, "checkpoints", s) for s in ("1", "2")]
    kw = dict(episodes=6, batch_size=4, env_factory=fake_factory, speed_calls=3, log=lambda *a: None)
    keep = ("task", "ckpt_step", "successes", "mean_steps_all", "vlm_calls_per_episode")
    alone = [[{k: r[k] for k in keep} for r in E.evaluate(p, seed_range="selection", **kw)] for p in steps]
    built = []
    make = R.make_rollout
    monkeypatch.setattr(R, "make_rollout", lambda *a, **k: built.append(make(*a, **k)) or built[-1])
    shared = [[{k: r[k] for k in keep} for r in recs] for _, recs in E.evaluate_checkpoints(steps, **kw)]
    assert shared == alone and [r[0]["ckpt_step"] for r in shared] == [1, 2]
    assert shared[0][0]["mean_steps_all"] != shared[1][0]["mean_steps_all"]  # the weights did change
    assert len(built) == 1 and built[0].jitted._cache_size() == 0
    other_cfg = api.get_config("toy", "hirt", hidden=32)
    other = _save_toy_checkpoints(
        str(tmp_path / "other"), {5: api.init_params(other_cfg, jax.random.PRNGKey(0))}, other_cfg
    )
    with pytest.raises(E.EvalError, match="another model config"):
        list(E.evaluate_checkpoints([steps[0], other], **kw))
    with pytest.raises(E.EvalError, match="no checkpoint at .*nothing"):
        next(E.evaluate_checkpoints([steps[0], str(tmp_path / "nothing")], **kw))


def worker_failing_factory(task, split):
    """fake_factory here, a crash in an evaluation worker process (another pid)."""
    if os.getpid() != int(os.environ["HIRT_TEST_PARENT_PID"]):
        raise RuntimeError(f"boom in the worker for {task}")
    return fake_factory(task, split)


def test_failed_worker_is_one_clear_error(tiny_ckpt, monkeypatch):
    import functools

    monkeypatch.setenv("HIRT_TEST_PARENT_PID", str(os.getpid()))
    lines = []
    with pytest.raises(E.EvalError, match=r"worker \d \(fake2?\) exited with code 1: .*boom in the worker"):
        E.evaluate(
            tiny_ckpt,
            tasks=["fake", "fake2"],
            episodes=2,
            batch_size=2,
            speed_calls=1,
            env_factory=worker_failing_factory,
            processes=2,
            log=lines.append,
        )
    assert any("Traceback" in ln for ln in lines)  # the worker's last output is logged
    assert E._import_path(functools.partial(fake_factory)) is None
    assert E._import_path(fake_factory) == "test_eval:fake_factory"


def test_precompiled_rollout_skips_the_jit_cache():
    env = FakeEnv(episode_length=5)
    run = R.make_rollout(
        env, R.null_vlm, lambda f, m, z: jnp.zeros((f.shape[0], 4)), R.Schedule.ideal(5, 1), 1, shard=False
    )
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    toks = jnp.ones((3, 4), jnp.int32)
    # the GPU compile options are real XLA option names (a typo fails this compile on CPU too)
    run.precompile(keys, toks, R.GPU_ROLLOUT_COMPILE_OPTIONS)
    run(keys, toks, R.Schedule.ideal(5, 2))
    assert run.jitted._cache_size() == 0  # served by the AOT executable
    run(jax.random.split(jax.random.PRNGKey(0), 2), toks[:2])  # other shapes: jit path
    assert run.jitted._cache_size() == 1


def test_rollout_compiler_options_gpu_only_and_user_flags_win(monkeypatch):
    assert R.rollout_compiler_options() == {}  # CPU backend here
    monkeypatch.setattr(R.jax, "default_backend", lambda: "gpu")
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_autotune_level=4")
    assert R.rollout_compiler_options() == {"xla_gpu_enable_triton_gemm": False}


def test_failure_counts_and_closest_approaches():
    succ = np.array([True, False, False, False, False])
    near_t = np.array([0.01, 0.04, 0.20, 0.30, 0.02])
    near_d = np.array([0.30, 0.01, 0.01, 0.30, 0.01])
    # success; near target (and a distractor); wrong object; never near; near target
    assert E.failure_counts(succ, near_t, near_d) == {"wrong_object": 1, "near_not_finished": 2, "never_near": 1}
    st = {
        "ee_pos": jnp.zeros((2, 3)),
        "target_pos": jnp.array([[0.0, 0.0, 0.1], [0.3, 0.4, 0.0]]),
        "distractor_pos": jnp.array([[0.0, 0.2, 0.0, 0.0, 0.0, 0.05], [1.0, 0.0, 0.0, 0.0, 0.0, 2.0]]),
    }
    dt, dd = R._distances(st, target_points)
    np.testing.assert_allclose(dt, [0.1, 0.5], rtol=1e-6)
    np.testing.assert_allclose(dd, [0.05, 1.0], rtol=1e-6)
    assert R._distances({**st, "distractor_pos": jnp.zeros((2, 2))}, target_points) is None
    assert R._distances({"ee_pos": st["ee_pos"]}, target_points) is None
    assert R._distances(st, None) is None


# -- the steps of `evaluate`, each alone ------------------------------------------------
def _stub_agent(**kw):
    """A learned agent's shape without weights: planning it compiles nothing."""
    return E.Agent(
        name="stub",
        vlm_fn=R.null_vlm,
        policy=E.zero_policy,
        context=1,
        max_text_len=8,
        tokenize=E._ignored_text_tokenize,
        tasks=(),
        env_config={},
        **kw,
    )


def _texts(env, keys, seeds):
    """Stand-in for `episode_instructions` (which compiles the env's layout draw)."""
    return ["reach the target" if int(s) % 2 else "go to the target" for s in seeds]


def test_plan_step_alone(tmp_path):
    st = E.EvalSettings.checked(
        intervals=(1, 4, 1),
        episodes=5,
        batch_size=2,
        videos=1,
        out_dir=str(tmp_path),
        with_baseline=True,
        seed=2,
        seed_range="selection",
    )
    assert st.intervals == (1, 4) and st.with_baseline
    job = E.prepare(
        st, tasks=["fake", "fake2", "fake"], agent=_stub_agent(), env_factory=fake_factory, log=lambda *a: None
    )
    assert job.tasks == ("fake", "fake2") and job.processes == 1 and not job.is_baseline
    plan = E.plan_evaluation(job, log=lambda *a: None, instructions=_texts)
    np.testing.assert_array_equal(plan.seeds, E.episode_seeds(5, 2, "selection"))
    assert plan.keys.shape == (5, 2) and plan.keys.dtype == jnp.uint32
    assert (plan.batch, plan.video_episodes) == E.chunk_layout(5, 2, len(jax.local_devices()), 1, True)
    assert plan.video_dir == os.path.join(str(tmp_path), "videos")
    b = plan.batch
    assert [n for _, n in plan.chunks()] == [min(b, 5 - c) for c in range(0, 5, b)]
    last, _ = plan.chunks()[-1]
    assert len(last) == b and last.max() == 4  # padded with the last episode
    tp = plan.tasks[0]
    assert [t.task for t in plan.tasks] == ["fake", "fake2"]
    assert tp.tokens.shape == (5, 8) and tp.tokens.dtype == np.int32
    assert [(s.interval, s.zero, s.variant, s.latency_mode) for s in tp.settings] == [
        (1, False, "stub", "none"),
        (4, False, "stub", "none"),
        (1, True, "do-nothing", "none"),
    ]
    assert tp.settings[1].schedule == R.Schedule.ideal(8, 4)
    # one program per (frames recorded, schedule length, ring size), shared by the settings:
    # the GIF-recording one for the first chunk, the plain one for the others
    expected = ((1, 8, 1), (0, 8, 1)) if b < 5 else ((1, 8, 1),)
    assert plan.video_episodes == 1 and tp.programs == expected
    assert not os.path.exists(plan.video_dir)  # planning writes nothing


def test_plan_step_latency_aware_and_intervals_collapse():
    log = []
    st = E.EvalSettings.checked(intervals=(1, 2), episodes=3, latency_mode="in-turn", with_baseline=True)
    job = E.prepare(st, tasks=["fake"], agent=_stub_agent(), env_factory=fake_factory, log=log.append)
    # VLM 120 ms + policy 10 ms, 50 ms ticks: a VLM call takes 3 ticks; the baseline is ideal
    sets = E.plan_evaluation(job, {"vlm_ms": 120.0, "policy_ms": 10.0}, log.append, _texts).tasks[0].settings
    assert sets[0].schedule.call_ticks[:3] == (3, 3, 3) and sets[1].schedule.call_ticks[:2] == (3, 1)
    assert sets[2].zero and sets[2].schedule == R.Schedule.ideal(8, 1) and sets[2].latency_mode == "none"
    # the VLM drives every action: interval 1 only, said once
    every = E.prepare(
        st, tasks=["fake"], agent=_stub_agent(vlm_every_step=True), env_factory=fake_factory, log=log.append
    )
    assert every.settings.intervals == (1,) and "interval 1 only" in log[-1]
    # the expert ignores the latent: one interval without latency-aware timing, no baseline
    ex = E.prepare(
        dataclasses.replace(st, latency_mode="none"),
        tasks=["fake"],
        agent=E.expert_agent(["fake"]),
        env_factory=fake_factory,
    )
    assert ex.settings.intervals == (1,)
    assert [s.zero for s in E.plan_evaluation(ex, None, log.append, _texts).tasks[0].settings] == [False]
    zero = E.prepare(st, E.AgentSource(baseline="zero"), ["fake"], env_factory=fake_factory)
    assert zero.is_baseline and zero.agent.name == "do-nothing" and zero.settings.intervals == (1,)


def test_records_step_alone():
    st = E.EvalSettings.checked(intervals=(2,), episodes=4, seed=1)
    plan = E.plan_evaluation(
        E.prepare(st, tasks=["fake"], agent=_stub_agent(), env_factory=fake_factory), None, lambda *a: None, _texts
    )
    tp = plan.tasks[0]
    out = E.SettingOutcome(
        success=np.array([True, False, True, False]),
        steps=np.array([3, 8, 5, 8], np.int32),
        near_target=np.array([0.0, 0.01, 0.0, 0.3], np.float32),
        near_distractor=np.array([0.2, 0.2, 0.2, 0.01], np.float32),
        vlm_calls=4,
        policy_calls=8,
        wall_s=2.0,
        first_chunk_s=1.0,
    )
    sp = {"vlm_ms": 30.0, "policy_ms": 10.0, "step_ms": 40.0, "device_kind": "cpu", "cpu": "x"}
    r = E.setting_record(plan, tp, tp.settings[0], out, sp, compile_s=5.0)
    assert (r["variant"], r["task"], r["interval"], r["successes"], r["episodes"]) == ("stub", "fake", 2, 2, 4)
    assert r["mean_steps"] == 4.0 and r["mean_steps_all"] == 6.0 and r["rate"] == 0.5
    assert (r["ci_low"], r["ci_high"]) == E.wilson_interval(2, 4)
    assert r["hz_in_turn"] == pytest.approx(1e3 / 25) and r["hz_parallel"] == pytest.approx(1e3 / 15)
    assert r["env_steps_per_s"] == 4 * 8 / 2.0 and r["seed_first"] == int(plan.seeds[0])
    assert r["failures"] == {"wrong_object": 1, "near_not_finished": 1, "never_near": 0}
    assert r["goal_failures"] is None and "wrong goal" not in E.format_table([r])
    start = np.full((4, 2), 0.1, np.float32)
    with_goals = dataclasses.replace(out, goal_start=start, goal_end=start - [0.05, 0.0])
    r = E.setting_record(plan, tp, tp.settings[0], with_goals, sp, compile_s=5.0)
    assert r["goal_failures"]["short_of_goal"] == 2 and "wrong goal" in E.format_table([r])
    assert "came closer" not in E.format_table([r])
    closest = dataclasses.replace(with_goals, goal_closest=np.array([0.0, 0.02, 0.0, 0.05], np.float32))
    r = E.setting_record(plan, tp, tp.settings[0], closest, sp, compile_s=5.0)
    assert r["goal_failures"]["came_towards"] == 2 and "2 came closer" in E.format_table([r])


def test_goal_failure_counts_say_where_the_object_was_left():
    # (to the named goal, to the other goal) at reset and at the end, m; episode 0 succeeded.
    start = np.array([[0.10, 0.10], [0.15, 0.08], [0.20, 0.12], [0.12, 0.12], [0.12, 0.12]])
    end = np.array([[0.01, 0.15], [0.06, 0.16], [0.25, 0.03], [0.115, 0.125], [0.20, 0.20]])
    success = np.array([True, False, False, False, False])
    g = E.goal_failure_counts(success, start, end)
    # 1: 9 cm closer to its goal (short); 2: ended at the other goal; 3: stayed; 4: pushed away
    assert {k: g[k] for k in ("wrong_goal", "short_of_goal", "not_moved")} == {
        "wrong_goal": 1,
        "short_of_goal": 1,
        "not_moved": 2,
    }
    assert g["final_goal_m"] == pytest.approx(np.median([0.06, 0.25, 0.115, 0.20]))
    assert "closest_goal_m" not in g and "came_towards" not in g
    # With the closest approaches: 1 and 4 came 9-10 cm closer at some tick (4 went on past it).
    closest = np.array([0.0, 0.05, 0.20, 0.115, 0.03])
    g = E.goal_failure_counts(success, start, end, closest)
    assert g["came_towards"] == 2 and g["closest_goal_m"] == pytest.approx(np.median([0.05, 0.20, 0.115, 0.03]))
    assert g["not_moved"] == 2  # the end-state counts are unchanged
    assert E.goal_failure_counts(np.ones(2, bool), start[:2], end[:2])["final_goal_m"] is None
