"""The instruction-sensitivity diagnostic: colour swaps, and losses equal to training's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.tasks import COLOUR_NAMES
from hirt_jax import data as D
from hirt_jax import train_config as TC
from hirt_jax import train_lib as TL
from hirt_jax.experiments import grounding as G


def test_swap_colours_moves_every_colour_word_and_nothing_else():
    for i, c in enumerate(COLOUR_NAMES):
        swapped = G.swap_colours(f"push the {c} block to the {c} goal")
        other = COLOUR_NAMES[(i + 3) % len(COLOUR_NAMES)]
        assert swapped == f"push the {other} block to the {other} goal" and other != c
    assert G.swap_colours("open the drawer") == "open the drawer"
    with pytest.raises(ValueError, match="itself"):
        G.swap_colours("reach the red spot", shift=len(COLOUR_NAMES))


def _toy(seed=0):
    api = TC.model_api("toy")
    cfg, _ = TC.make_configs(api, "toy", "hirt", [], steps=1)
    params = api.init_params(cfg, jax.random.PRNGKey(seed))
    demos = D.synthetic_demos(n_episodes=6, length=(5, 14), image_size=16, seed=seed)
    stats = D.norm_stats(demos, np.arange(len(demos.action)))
    return api, cfg, params, demos, stats


def test_step_losses_average_to_the_training_loss():
    api, cfg, params, demos, stats = _toy()
    tab = D.build_tables(demos, 0.0)
    steps = np.arange(len(demos.action), dtype=np.int32)
    arrays = {"wrist": demos.wrist, "front": demos.front, "action": demos.action}
    arrays["tokens"] = TL.tokenize_episodes(api, cfg, demos)
    got = G.step_losses(
        api, cfg, params, stats, arrays, {"ep_start": tab.ep_start, "step_ep": tab.step_ep}, steps, chunk=16
    )
    assert got.shape == steps.shape and np.isfinite(got).all()
    idx = {
        k: np.asarray(v)
        for k, v in D.window_indices(
            jnp.asarray(steps), jnp.asarray(tab.ep_start[steps]), jnp.zeros(len(steps)), cfg.context_len, False
        ).items()
    }
    idx.update(step_idx=steps, ep=tab.step_ep[steps])
    batch = {k: jnp.asarray(v) for k, v in D.gather(arrays, idx, xp=np, views=cfg.policy_inputs).items()}
    loss, _ = TL.loss_fn(api, cfg, "float32", stats, params, batch)
    np.testing.assert_allclose(got.mean(), float(loss), rtol=1e-5)


def test_a_policy_blind_to_the_latent_is_insensitive_and_one_that_reads_it_is_not():
    api, cfg, params, demos, stats = _toy()
    eps = np.arange(len(demos.ep_length))
    reads = G.instruction_sensitivity(api, cfg, params, stats, demos, eps)
    assert reads["episodes"] == 6 and sum(b["steps"] for b in reads["bins"]) == len(demos.action)
    assert [b["from"] for b in reads["bins"]] == [0, 4, 8, 12]
    assert abs(reads["swapped_loss"] - reads["loss"]) > 1e-4
    w1 = params["policy"]["w1"]
    blind = {**params, "policy": {**params["policy"], "w1": w1.at[-cfg.latent_dim :].set(0.0)}}
    res = G.instruction_sensitivity(api, cfg, blind, stats, demos, eps)
    assert res["swapped_loss"] == pytest.approx(res["loss"], abs=1e-6)
    with pytest.raises(G.GroundingError, match="validation episodes"):
        G.instruction_sensitivity(api, cfg, params, stats, demos, [])


def test_cli_refuses_a_missing_run_in_one_line(tmp_path, capsys):
    assert G.main(["--run", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err


def test_latent_colour_probe_reads_a_colour_the_latent_carries():
    # The toy latent is a function of the image and the instruction's byte embeddings: with the
    # image term's weights zeroed it is the instruction alone, so the colour is read exactly.
    api, cfg, params, demos, _ = _toy()
    demos = D.synthetic_demos(n_episodes=24, length=4, image_size=16, tasks=("reach/red", "press/blue", "reach/green"))
    head = params["vlm"]["head"]
    text_only = {**params, "vlm": {**params["vlm"], "head": {**head, "w": head["w"].at[:48].set(0.0)}}}
    res = G.latent_colour_probe(api, cfg, text_only, demos, np.arange(12), np.arange(12, 24))
    assert res["accuracy"] == 1.0 and res["chance"] == pytest.approx(1 / 3) and res["episodes"] == [12, 12]
    assert G.first_colour("press the blue thing") == COLOUR_NAMES.index("blue")
    assert G.first_colour("open the drawer") == -1
