"""hirt_jax.experiments.heatmap: the k x d grid with a stand-in evaluate (no rollout here)."""

import csv
import json

from hirt_jax.experiments import heatmap as H


def fake_evaluate(calls):
    def evaluate(ckpt, *, tasks, intervals, latency, latency_mode, episodes, seed_range, log, **kw):
        calls.append((intervals, latency, latency_mode, seed_range))
        return [
            {
                "variant": "hirt",
                "task": t,
                "interval": k,
                "successes": (3 * k + latency + i) % (episodes + 1),
                "episodes": episodes,
            }
            for k in intervals
            for i, t in enumerate(tasks)
        ] + [{"variant": "do-nothing", "task": tasks[0], "interval": 1, "successes": 0, "episodes": episodes}]

    return evaluate


def test_every_k_d_cell_pooled_over_tasks_and_resumed(tmp_path):
    calls = []
    tasks = ["dynamic_pick", "dynamic_reach"]
    kw = dict(tasks=tasks, evaluate=fake_evaluate(calls), log=lambda *_: None)
    cells = H.heatmap("RUN", [4, 1, 2], [2, 0], 8, **kw)
    assert sorted(cells) == ["1,0", "1,2", "2,0", "2,2", "4,0", "4,2"]
    assert calls == [((1, 2, 4), 0, "none", "reporting"), ((1, 2, 4), 2, "none", "reporting")]
    c = cells["4,2"]
    assert (c["successes"], c["episodes"]) == ((14 % 9) + (15 % 9), 16)
    assert c["per_task"] == {"dynamic_pick": [14 % 9, 8], "dynamic_reach": [15 % 9, 8]}
    assert c["ci95"][0] < c["rate"] < c["ci95"][1]
    # A grown grid evaluates only its new cells; the old ones are kept as they were.
    calls.clear()
    more = H.heatmap("RUN", [1, 2, 4, 8], [0, 2], 8, done=cells, **kw)
    assert calls == [((8,), 0, "none", "reporting"), ((8,), 2, "none", "reporting")]
    assert {k: more[k] for k in cells} == cells
    H.write(more, str(tmp_path), {"ckpt": "RUN"}, "t")
    rows = list(csv.DictReader(open(tmp_path / "heatmap.csv")))
    assert len(rows) == 8 and {(r["k"], r["d"]) for r in rows} >= {("8", "2"), ("1", "0")}
    assert json.load(open(tmp_path / "heatmap.json"))["cells"]["8,2"] == more["8,2"]
    assert (tmp_path / "heatmap.png").stat().st_size > 1000


def test_a_killed_run_keeps_the_latencies_it_finished():
    calls, saved = [], []
    evaluate = fake_evaluate(calls)

    def dies_at_the_second_latency(*a, **kw):
        if len(calls) == 1:
            raise KeyboardInterrupt
        return evaluate(*a, **kw)

    kw = dict(tasks=["dynamic_reach"], log=lambda *_: None, save=saved.append)
    try:
        H.heatmap("RUN", [1, 2], [0, 4], 8, evaluate=dies_at_the_second_latency, **kw)
    except KeyboardInterrupt:
        pass
    assert len(saved) == 1 and sorted(saved[0]) == ["1,0", "2,0"]
    calls.clear()
    cells = H.heatmap("RUN", [1, 2], [0, 4], 8, done=saved[0], evaluate=evaluate, **kw)
    assert calls == [((1, 2), 4, "none", "reporting")] and sorted(cells) == ["1,0", "1,4", "2,0", "2,4"]


def test_bad_grids_are_refused_in_one_line_before_any_work(tmp_path, capsys):
    for args, says in (
        (["--latencies", "-1"], "latencies"),
        (["--intervals", "0"], "interval"),
        (["--vlm-in-flight", "0"], "in flight"),
        ([], "no checkpoint"),
    ):
        assert H.main(["--ckpt", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and says in err[0], (args, err)
    assert not (tmp_path / "o").exists()


def test_a_heat_map_of_another_vlm_limit_is_not_continued(tmp_path, capsys):
    run, out = tmp_path / "run", tmp_path / "o"
    run.mkdir()
    meta = {"ckpt": str(run), "tasks": None, "seeds": "reporting", "episodes": 64}
    out.mkdir()  # an earlier map without the limit (pipelined VLM)
    (out / "heatmap.json").write_text(json.dumps({**meta, "cells": {}}))
    before = (out / "heatmap.json").read_text()
    assert H.main(["--ckpt", str(run), "--out", str(out), "--vlm-in-flight", "1"]) == 2
    assert "another heat map" in capsys.readouterr().err
    assert (out / "heatmap.json").read_text() == before
