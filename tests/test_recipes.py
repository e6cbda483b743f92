"""Named recipes: valid configs for their own model, and train.py fills left-out flags from them."""

import dataclasses
import os

import pytest

from envs_mjx.tasks import FAMILIES, episode_counts
from hirt_jax import recipes as RC
from hirt_jax import train_config as TC


@pytest.mark.parametrize("name", sorted(RC.RECIPES))
def test_every_recipe_builds_valid_configs(name):
    r = RC.get_recipe(name)
    mcfg, tcfg = r.configs(TC.model_api(r.model_api))
    assert (tcfg.steps, tcfg.batch_size) == (r.steps, r.batch_size)
    assert mcfg.preset == r.preset and mcfg.variant == r.variant
    assert r.data_dir == os.path.join("demos", name)
    assert r.eval_episodes >= 1 and all(k >= 1 for k in r.eval_intervals)
    # Its demo counts parse for its own tasks and for every family (`--tasks all`).
    counts = episode_counts(list(r.tasks), r.episodes_per_task)
    assert set(counts) == set(r.tasks) and min(counts.values()) >= 1
    episode_counts(sorted(FAMILIES), r.episodes_per_task)


def test_the_gpu_recipe_records_more_push_demos_than_the_other_families():
    counts = episode_counts(["reach", "button", "push", "drawer_open"], RC.get_recipe("gpu").episodes_per_task)
    assert counts == {"reach": 1000, "button": 1000, "push": 4000, "drawer_open": 1000}


@pytest.mark.parametrize("name", ["cpu", "gpu"])
@pytest.mark.parametrize(
    "flags",
    [
        ["--preset", "base"],
        ["--model-api", "toy", "--preset", "toy"],
        ["--model-api", "hirt_jax.models.state_policy", "--preset", "mlp", "--variant", "state"],
    ],
)
def test_a_recipe_on_another_model_keeps_only_settings_that_model_takes(name, flags):
    """A recipe's model overrides, and the training settings that need its model (the gpu
    recipe's auxiliary target loss needs its aux head), apply to its own model only."""
    from hirt_jax.cli.train import parse_args as parse

    a = parse(["--recipe", name, *flags])
    _, tcfg = TC.make_configs(TC.model_api(a.model_api), a.preset, a.variant, a.recipe_sets)
    assert tcfg.aux_target_weight == 0.0


def test_unknown_recipe_is_refused():
    with pytest.raises(ValueError, match="unknown recipe 'nope'; choose one of cpu"):
        RC.get_recipe("nope")


def test_train_cli_takes_the_recipes_values_and_flags_win():
    from hirt_jax.cli.train import parse_args as parse

    a = parse([])
    r = RC.get_recipe("cpu")
    assert (a.recipe, a.steps, a.batch_size, a.preset, a.variant) == ("cpu", r.steps, r.batch_size, "tiny", "hirt")
    assert a.recipe_sets == [*r.model_sets, *r.train_sets]
    b = parse(["--recipe", "state", "--steps", "7"])
    assert b.steps == 7 and b.model_api == "hirt_jax.models.state_policy"
    # Another model: only the recipe's training overrides apply.
    c = parse(["--model-api", "toy"])
    assert c.recipe_sets == list(r.train_sets)


@pytest.mark.parametrize("name", ["cpu", "gpu"])
def test_every_variant_trains_under_the_pixel_recipes(name):
    """The paper's tables train every variant with the recipe unchanged: the recipe's context
    length applies to the fast policies and leaves HiRT-IC and Vanilla-VLA their one frame."""
    from hirt_jax.cli.train import parse_args as parse
    from hirt_jax.models.config import VARIANTS

    r = RC.get_recipe(name)
    api = TC.model_api(r.model_api)
    recipe_t = r.configs(api)[0].policy.context_len
    for v in VARIANTS:
        via_cli = TC.make_configs(api, r.preset, v, parse(["--recipe", name, "--variant", v]).recipe_sets)[0]
        mcfg = r.configs(api, variant=v)[0]
        want = 1 if v in ("hirt-ic", "vanilla-vla") else recipe_t
        assert mcfg.policy.context_len == via_cli.policy.context_len == want, v
    with pytest.raises(TC.TrainError, match="1-frame context"):
        r.configs(api, variant="hirt-ic", sets=["policy.context_len=2"])


def test_default_demos_of_another_recipe_setting_are_refused_and_kept(tmp_path):
    # A demos/<recipe> dir recorded by an earlier setting of the recipe (here: 128 demos per
    # task where the recipe now records more) is neither trained on silently nor overwritten.
    import json

    from hirt_jax.cli.train import ensure_demos

    r = RC.get_recipe("cpu")
    d = tmp_path / "cpu"
    d.mkdir()
    meta = {"complete": True, "tasks": list(r.tasks), "episodes_per_task": 128, "image_size": r.image_size}
    (d / "meta.json").write_text(json.dumps(meta))
    want = rf"128 demos per task, not the cpu recipe's {r.episodes_per_task}; move it aside .*--data"
    with pytest.raises(SystemExit, match=want):
        ensure_demos(str(d), True, r, list(r.tasks), r.episodes_per_task, log=lambda *a, **k: None)
    assert json.loads((d / "meta.json").read_text()) == meta
    for change, words in (
        ({"image_size": 16}, "16 px demos"),
        ({"tasks": ["reach"]}, "demos of reach, not of"),
        ({"env_config": {"front_view": "table"}}, "demos of the 'table' front view, not the cpu recipe's 'scene'"),
    ):
        (d / "meta.json").write_text(json.dumps({**meta, "episodes_per_task": r.episodes_per_task, **change}))
        with pytest.raises(SystemExit, match=words):
            ensure_demos(str(d), True, r, list(r.tasks), r.episodes_per_task, log=lambda *a, **k: None)
    # the recipe's own complete demos are used as they are; --data skips the check
    (d / "meta.json").write_text(json.dumps({**meta, "episodes_per_task": r.episodes_per_task}))
    ensure_demos(str(d), True, r, list(r.tasks), r.episodes_per_task, log=lambda *a, **k: None)
    (d / "meta.json").write_text(json.dumps(meta))
    ensure_demos(str(d), False, r, list(r.tasks), r.episodes_per_task, log=lambda *a, **k: None)
    # per-family counts: compared task by task
    more = dataclasses.replace(r, episodes_per_task="128,button=256")
    with pytest.raises(SystemExit, match="128 demos per task, not the cpu recipe's reach 128, button 256"):
        ensure_demos(str(d), True, more, list(r.tasks), more.episodes_per_task, log=lambda *a, **k: None)
    (d / "meta.json").write_text(json.dumps({**meta, "episodes_per_task": {"reach": 128, "button": 256}}))
    ensure_demos(str(d), True, more, list(r.tasks), more.episodes_per_task, log=lambda *a, **k: None)


def test_train_cli_tasks_all_resolves_every_family_into_its_own_demos_dir(tmp_path):
    """`--recipe gpu --tasks all` records every family, into demos/gpu-all (never into the
    recipe's own demos/gpu); a task that does not exist is refused before any work."""
    from envs_mjx.tasks import FAMILIES
    from hirt_jax.cli.train import check_args, parse_args

    a = parse_args(["--recipe", "gpu", "--tasks", "all", "--eval-episodes", "0", "--out", str(tmp_path / "run")])
    check_args(a)
    assert a.task_list == sorted(FAMILIES)
    r = RC.get_recipe("gpu")
    assert r.data_dir_for(a.task_list, a.all_tasks) == os.path.join("demos", "gpu-all")
    assert r.data_dir_for(["push", "reach", "button"], a.all_tasks) == r.data_dir
    assert r.data_dir_for(["pick_place/red/green"], a.all_tasks) == os.path.join("demos", "gpu-pick_place-red-green")
    bad = parse_args(["--tasks", "reach,lift", "--eval-episodes", "0", "--out", str(tmp_path / "run")])
    with pytest.raises(SystemExit, match="--tasks: .*lift"):
        check_args(bad)
    bad = parse_args(["--episodes", "100,psh=400", "--eval-episodes", "0", "--out", str(tmp_path / "run")])
    with pytest.raises(SystemExit, match="--episodes 100,psh=400: unknown task family 'psh'"):
        check_args(bad)
    assert not (tmp_path / "run").exists()
