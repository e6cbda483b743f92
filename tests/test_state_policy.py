"""The privileged-state policy (the pipeline's ceiling) through the training and rollout code."""

import dataclasses

import jax

import jax.numpy as jnp
import numpy as np
import pytest

from hirt_jax import data as D
from hirt_jax import rollout as R
from hirt_jax import train_config as TC
from hirt_jax import train_lib as TL

API = TC.model_api("hirt_jax.models.state_policy")
# Two tasks whose flattened states put the policy's keys at different offsets.
LAYOUTS = {
    "reach/red": [["distractor_pos", 6], ["ee_pos", 3], ["finger_width", 1], ["target_pos", 3]],
    "press/blue": [["ee_pos", 3], ["finger_width", 1], ["press", 3], ["target_pos", 3]],
}


def reach_demos(n_episodes=16, length=10, seed=0):
    """Demos whose action is the clipped step from the end effector to the target: learnable
    from the state, not from the (random) images."""
    base = D.synthetic_demos(n_episodes, length, 8, seed=seed, tasks=tuple(LAYOUTS))
    rng = np.random.default_rng(seed)
    n = len(base.action)
    ee, tgt = rng.uniform(0.2, 0.6, (n, 3)), rng.uniform(0.2, 0.6, (n, 3))
    width = rng.uniform(0, 0.08, (n, 1))
    state = np.zeros((n, 13), np.float32)
    for e, (o, ln) in enumerate(zip(base.ep_offset, base.ep_length)):
        feats = {
            "ee_pos": ee[o : o + ln],
            "finger_width": width[o : o + ln],
            "target_pos": tgt[o : o + ln],
            "distractor_pos": rng.uniform(0, 1, (ln, 6)),
            "press": rng.uniform(0, 1, (ln, 3)),
        }
        state[o : o + ln, : 13 if base.ep_task[e] == "reach/red" else 10] = np.concatenate(
            [feats[k] for k, _ in LAYOUTS[base.ep_task[e]]], 1
        )
    grip = np.array([t == "press/blue" for t in base.ep_task]).repeat(base.ep_length)[:, None]
    action = np.concatenate([np.clip(tgt - ee, -0.02, 0.02), grip], 1).astype(np.float32)
    return dataclasses.replace(base, state=state, action=action, meta={**base.meta, "state_layout": LAYOUTS})


def test_policy_state_cuts_each_tasks_layout():
    d = reach_demos(4, 3)
    feats = D.policy_state(d)
    assert feats.shape == (len(d.action), 7) and feats.dtype == np.float32
    for e in range(4):
        o = d.ep_offset[e]
        lay = dict((k, n) for k, n in LAYOUTS[d.ep_task[e]])
        start = {k: sum(n for kk, n in LAYOUTS[d.ep_task[e]][:i]) for i, (k, _) in enumerate(LAYOUTS[d.ep_task[e]])}
        np.testing.assert_array_equal(
            feats[o, 4:], d.state[o, start["target_pos"] : start["target_pos"] + lay["target_pos"]]
        )
        np.testing.assert_array_equal(feats[o, :3], d.state[o, start["ee_pos"] : start["ee_pos"] + 3])
    with pytest.raises(D.DataError, match="state layout"):
        D.policy_state(dataclasses.replace(d, meta={}))


def test_rollout_state_view_matches_the_recorded_features():
    obs = {
        "state": {
            "ee_pos": jnp.ones((2, 3)),
            "finger_width": jnp.full((2, 1), 0.5),
            "target_pos": jnp.arange(6.0).reshape(2, 3),
            "press": jnp.zeros((2, 3)),
        }
    }
    x = R.policy_image(obs, ("state",))
    np.testing.assert_array_equal(x[1], [1, 1, 1, 0.5, 3, 4, 5])
    with pytest.raises(ValueError, match="cannot be mixed"):
        R.policy_image({**obs, "wrist": jnp.zeros((2, 8, 8, 3), jnp.uint8)}, ("state", "wrist"))


def test_state_policy_learns_the_reach_mapping(tmp_path):
    demos = reach_demos()
    mcfg, tcfg = TC.make_configs(
        API,
        "mlp",
        "state",
        steps=300,
        batch_size=32,
        lr_policy=3e-3,
        warmup_steps=20,
        val_fraction=0.25,
        val_every=300,
        log_every=50,
        weight_decay=0.0,
    )
    res = TL.train(str(tmp_path / "run"), API, mcfg, tcfg, demos, progress=False)
    setup = res["setup"]
    untrained = TL.validate(setup, TL.init_state(setup)["params"])
    # Held-out episodes: the untrained model sits near the targets' variance (3 dims + BCE);
    # the mapping is a clipped difference of two inputs, so the trained one goes far lower.
    assert untrained > 2.0, untrained
    assert res["val_loss"] < 0.5, (untrained, res["val_loss"])


def test_state_policy_refuses_image_augmentation(tmp_path):
    mcfg, tcfg = TC.make_configs(API, "mlp", "state", steps=1, aug_shift=4)
    with pytest.raises(TC.TrainError, match="augmentation"):
        TL.build(API, mcfg, tcfg, reach_demos(2, 3))


def test_push_state_features_are_block_and_goal():
    st = {
        "ee_pos": jnp.ones((2, 3)),
        "finger_width": jnp.full((2, 1), 0.5),
        "block_pos": jnp.arange(6.0).reshape(2, 3),
        "goal_pos": -jnp.arange(6.0).reshape(2, 3),
        "distractor_xy": jnp.zeros((2, 4)),
    }
    assert D.state_keys(st) == ("ee_pos", "finger_width", "block_pos", "goal_pos")
    np.testing.assert_array_equal(R.policy_image({"state": st}, ("state",))[1], [1, 1, 1, 0.5, 3, 4, 5, -3, -4, -5])
    with pytest.raises(D.DataError, match="no state-policy goal features"):
        D.state_keys({"ee_pos": 0, "finger_width": 0})
    moving = {"ee_pos": 0, "finger_width": 0, "block_pos": 0, "block_vel": 0, "distractor_pos": 0}
    assert D.state_keys(moving) == ("ee_pos", "finger_width", "block_pos", "block_vel")  # dynamic_pick


def test_mixed_feature_widths_and_wrong_state_dim_are_refused(tmp_path):
    d = reach_demos(4, 3)
    push = [("ee_pos", 3), ("finger_width", 1), ("block_pos", 3), ("goal_pos", 3)]
    mixed = dataclasses.replace(d, meta={**d.meta, "state_layout": {**LAYOUTS, "press/blue": push}})
    with pytest.raises(D.DataError, match="differ in width"):
        D.policy_state(mixed)
    mcfg, tcfg = TC.make_configs(
        TC.model_api("hirt_jax.models.state_policy"), "mlp", "state", ["state_dim=10"], steps=2, batch_size=4
    )
    with pytest.raises(TC.TrainError, match="--set state_dim=7"):
        TL.train(str(tmp_path / "run"), TC.model_api("hirt_jax.models.state_policy"), mcfg, tcfg, d)


def test_goal_grid_rounds_the_goal_features_only_and_the_policy_sees_nothing_finer():
    from hirt_jax.models import state_policy as SP

    cfg = SP.get_config(goal_grid_m=0.02, state_dim=10)
    s = jnp.array([[0.513, -0.127, 0.251, 0.04, 0.509, 0.131, 0.02, 0.462, -0.071, 0.0]])
    got = np.asarray(SP.perceived_state(cfg, s))
    np.testing.assert_allclose(got[0, :4], np.asarray(s)[0, :4])  # gripper exact
    np.testing.assert_allclose(got[0, 4:], [0.50, 0.14, 0.02, 0.46, -0.08, 0.0], atol=1e-6)
    p = SP.init_params(cfg, jax.random.PRNGKey(0))
    z = jnp.zeros((1, cfg.latent_dim))
    act = jax.jit(lambda f: SP.policy_action(cfg, p, f, jnp.ones((1, 1), bool), z))
    same_cell = s.at[0, 4].add(-0.004).at[0, 7].add(-0.003)  # the block and goal moved within their cells
    np.testing.assert_array_equal(act(s[:, None])[0], act(same_cell[:, None])[0])
    assert not np.allclose(act(s[:, None])[0], act(s.at[0, 4].add(0.02)[:, None])[0])  # the next cell
    exact = SP.get_config(state_dim=10)
    np.testing.assert_array_equal(SP.perceived_state(exact, s), s)
    with pytest.raises(ValueError, match="goal_grid_m"):
        SP.get_config(goal_grid_m=-0.01)
