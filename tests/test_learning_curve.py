"""hirt_jax.experiments.learning_curve: its parts without a training run."""

import json
import os

import pytest

from hirt_jax.experiments import learning_curve as LC


def test_validation_losses_read_from_the_metrics_log(tmp_path):
    rows = [{"step": 50, "loss": 3.0}, {"step": 100, "loss": 2.5, "val_loss": 2.4}, {"step": 200, "val_loss": 2.1}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert LC.validation_losses(str(tmp_path)) == {100: 2.4, 200: 2.1}
    assert LC.validation_losses(str(tmp_path / "missing")) == {}


def test_pooled_success_over_tasks_with_wilson_interval():
    p = LC.pooled([{"successes": 3, "episodes": 10}, {"successes": 7, "episodes": 10}])
    assert (p["successes"], p["episodes"], p["rate"]) == (10, 20, 0.5)
    lo, hi = p["ci95"]
    assert 0.29 < lo < 0.5 < hi < 0.71


def test_selection_by_success_breaks_ties_by_validation_loss_then_step():
    def q(step, successes, val_loss):
        return {"step": step, "successes": successes, "val_loss": val_loss}

    assert LC.select_step([q(1000, 50, 0.3), q(2000, 60, 0.4), q(3000, 55, 0.2)]) == 2000
    assert LC.select_step([q(1000, 60, 0.3), q(2000, 60, 0.2), q(3000, 60, None)]) == 2000
    assert LC.select_step([q(1000, 60, None), q(2000, 60, None)]) == 2000
    with pytest.raises(ValueError, match="no points"):
        LC.select_step([])


def test_a_run_without_checkpoints_is_refused_in_one_line(tmp_path, capsys):
    assert LC.main(["--run", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no checkpoints" in err[0]
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit):
        LC.main(["--run", str(tmp_path), "--out", str(tmp_path / "o"), "--episodes", "0"])


def test_a_killed_curve_continues_where_it_stopped(tmp_path, monkeypatch, capsys):
    # Two kept checkpoints; the first run of the CLI is "killed" after its first point (the
    # partial file is all that is left), the second evaluates only the missing step.
    import functools

    import jax

    from hirt_jax import evaluate as E
    from hirt_jax import train_config
    from test_eval import _save_toy_checkpoints, fake_factory

    api = train_config.model_api("toy")
    params = api.init_params(api.get_config("toy", "hirt"), jax.random.PRNGKey(0))
    run = _save_toy_checkpoints(str(tmp_path / "run"), {1: params, 2: params})
    evaluated = []
    real_evaluate = E.evaluate_checkpoints

    def fake_envs(paths, **kw):
        for path, recs in real_evaluate(paths, **{**kw, "env_factory": fake_factory}):
            evaluated.append(int(os.path.basename(path)))
            yield path, recs

    monkeypatch.setattr(E, "evaluate_checkpoints", fake_envs)
    out = tmp_path / "curve"
    args = ["--run", run, "--episodes", "3", "--out", str(out)]

    real_curve = LC.curve
    monkeypatch.setattr(LC, "curve", functools.partial(_curve_killed_after_one, real_curve))
    with pytest.raises(KeyboardInterrupt):
        LC.main(args)
    monkeypatch.setattr(LC, "curve", real_curve)
    kept = json.loads((out / "learning_curve.partial.json").read_text())
    assert [q["step"] for q in kept["points"]] == [1] and not (out / "learning_curve.json").exists()
    capsys.readouterr()
    assert LC.main(args) == 0
    assert evaluated == [1, 2]  # step 1 once (before the kill), step 2 once (after)
    assert "continuing: 1 step(s)" in capsys.readouterr().out
    final = json.loads((out / "learning_curve.json").read_text())
    assert [q["step"] for q in final["points"]] == [1, 2] and all(q["episodes"] == 3 for q in final["points"])
    assert final["selected_step"] == LC.select_step(final["points"])
    assert not (out / "learning_curve.partial.json").exists() and (out / "learning_curve.png").exists()


def _curve_killed_after_one(real_curve, *a, on_point=None, **kw):
    def then_kill(point):
        on_point(point)
        raise KeyboardInterrupt

    return real_curve(*a, on_point=then_kill, **kw)
