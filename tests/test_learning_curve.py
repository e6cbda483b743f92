"""hirt_jax.experiments.learning_curve: its parts without a training run."""

import json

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


def test_a_run_without_checkpoints_is_refused_in_one_line(tmp_path, capsys):
    assert LC.main(["--run", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no checkpoints" in err[0]
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit):
        LC.main(["--run", str(tmp_path), "--out", str(tmp_path / "o"), "--episodes", "0"])
