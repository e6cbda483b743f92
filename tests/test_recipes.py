"""Named recipes: valid configs for their own model, and train.py fills left-out flags from them."""

import os

import pytest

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
