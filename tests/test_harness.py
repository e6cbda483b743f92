"""Bring-your-own-policy harness: a user's jittable functions through the project's rollout."""

import jax.numpy as jnp
import numpy as np
import pytest

from hirt_jax import evaluate as E
from hirt_jax import harness


def step_to_target(frames, mask, latent):
    s = frames[:, -1]  # (ee_pos, finger_width, target_pos)
    dxyz = jnp.clip(s[:, 4:7] - s[:, 0:3], -0.02, 0.02)
    return jnp.concatenate([dxyz, jnp.zeros_like(dxyz[:, :1])], axis=-1)


def test_bad_arguments_are_refused_in_one_line():
    f = step_to_target
    for kw, msg in [
        (dict(policy_fn=3), "policy_fn must be a function"),
        (dict(policy_fn=f, vlm_fn="x"), "vlm_fn must be a function"),
        (dict(policy_fn=f, context=0), "context must be an int >= 1"),
        (dict(policy_fn=f, views=("wrist", "state")), "views must be distinct cameras"),
        (dict(policy_fn=f, views=("top",)), "views must be distinct cameras"),
        (dict(policy_fn=f, max_text_len=0), "max_text_len must be an int >= 1"),
    ]:
        with pytest.raises(E.EvalError, match=msg):
            harness.make_agent(**kw)
    agent = harness.make_agent(f, views=("state",))
    with pytest.raises(E.EvalError, match="tasks must be a non-empty list"):
        harness.evaluate_agent(agent, "reach")
    with pytest.raises(E.EvalError, match="processes= does not apply"):
        harness.evaluate_agent(agent, ["reach"], processes=2)


def test_a_controller_solves_reach_and_the_latent_arrives_on_schedule():
    """A user's pair of functions through the rollout: the slow one runs every k-th tick (fewer
    calls at k = 4), its latent reaches the fast one (here a gain of 1: without it the
    controller would not move), the controller succeeds and the do-nothing baseline does not."""
    seen = []

    def vlm_fn(image, tokens):
        return jnp.ones((image.shape[0], 1), jnp.float32)

    def policy_fn(frames, mask, latent):
        seen.append(latent.shape)
        return step_to_target(frames, mask, latent) * latent[:, :1]

    agent = harness.make_agent(policy_fn, vlm_fn, name="p-ctrl", views=("state",), env_config={"render": False})
    recs = harness.evaluate_agent(
        agent,
        ["reach"],
        intervals=(1, 4),
        episodes=3,
        batch_size=3,
        seed_range="selection",
        with_baseline=True,
        speed_calls=2,
        log=lambda *a: None,
    )
    by = {(r["variant"], r["interval"]): r for r in recs}
    assert by[("p-ctrl", 1)]["successes"] == 3 and by[("p-ctrl", 4)]["successes"] == 3
    assert by[("do-nothing", 1)]["successes"] == 0
    assert by[("p-ctrl", 4)]["vlm_calls_per_episode"] < by[("p-ctrl", 1)]["vlm_calls_per_episode"]
    np.testing.assert_equal(set(seen), {(3, 1), (1, 1)})  # rollout batch, speed probe batch 1
