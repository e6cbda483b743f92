"""The auxiliary target head (policy.aux_target) and its training loss (aux_target_weight)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hirt_jax import data as D
from hirt_jax import models as M
from hirt_jax import train_config as TC
from hirt_jax import train_lib as TL

API = TC.model_api()
SMALL = [
    "policy.context_len=2",
    "policy.stages=[[1,3,2,8,1],[2,3,2,16,1]]",
    "policy.head_channels=0",
    "vit.image_size=16",
    "vit.depth=1",
    "lm.depth=1",
    "qformer.num_layers=1",
]


def _demos_with_targets(n_episodes=8, length=6, seed=0):
    base = D.synthetic_demos(n_episodes, length, 16, seed=seed, tasks=("reach/red",))
    rng = np.random.default_rng(seed)
    tgt = np.repeat(rng.uniform(-0.2, 0.6, (n_episodes, 3)), length, 0).astype(np.float32)
    state = np.concatenate([rng.uniform(0, 1, (len(tgt), 4)), tgt], 1).astype(np.float32)
    layout = {"reach/red": [["ee_pos", 3], ["finger_width", 1], ["target_pos", 3]]}
    return dataclasses.replace(base, state=state, meta={**base.meta, "state_layout": layout}), tgt


def test_aux_targets_are_the_standardised_target_positions():
    demos, tgt = _demos_with_targets()
    train = np.arange(0, len(tgt), 2)
    aux = D.aux_targets(demos, train)
    assert aux.shape == (len(tgt), 3) and aux.dtype == np.float32
    np.testing.assert_allclose(aux[train].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(aux[train].std(0), 1, atol=1e-4)
    np.testing.assert_allclose(aux * tgt[train].std(0) + tgt[train].mean(0), tgt, atol=1e-5)


def test_aux_targets_take_each_tasks_own_target_push_its_goal():
    """reach episodes label the named disc (target_pos), push episodes the goal disc (goal_pos),
    never the block; one standardisation over the pooled training steps."""
    n, length = 6, 5
    base = D.synthetic_demos(n, length, 16, seed=1, tasks=("reach/red", "push/red/green"))
    rng = np.random.default_rng(1)
    goal = np.repeat(rng.uniform(0.3, 0.6, (n, 3)), length, 0).astype(np.float32)
    block = rng.uniform(-1, 1, (n * length, 3)).astype(np.float32)
    layout = {
        "reach/red": [["ee_pos", 3], ["finger_width", 1], ["target_pos", 3], ["distractor_pos", 3]],
        "push/red/green": [["block_pos", 3], ["ee_pos", 3], ["finger_width", 1], ["goal_pos", 3]],
    }
    state = np.zeros((n * length, 10), np.float32)
    for e, (o, ln) in enumerate(zip(base.ep_offset, base.ep_length)):
        if str(base.ep_task[e]).startswith("reach"):
            state[o : o + ln, 4:7] = goal[o : o + ln]
            state[o : o + ln, 7:] = block[o : o + ln]  # the distractor: never the label
        else:
            state[o : o + ln, :3] = block[o : o + ln]
            state[o : o + ln, 7:] = goal[o : o + ln]
    demos = dataclasses.replace(base, state=state, meta={**base.meta, "state_layout": layout})
    assert {str(t).split("/")[0] for t in base.ep_task} == {"reach", "push"}
    train = np.arange(len(goal))
    aux = D.aux_targets(demos, train)
    np.testing.assert_allclose(aux * goal.std(0) + goal.mean(0), goal, atol=1e-5)
    assert D.aux_target_key({"ee_pos": 3, "block_pos": 3, "plate_pos": 3}) == ("plate_pos",)
    with pytest.raises(D.DataError, match="no auxiliary target"):
        D.aux_target_key({"ee_pos": 3, "finger_width": 1})


def test_aux_head_only_with_the_flag_and_never_changes_the_action():
    cfg = M.get_config("tiny", "hirt", **M.parse_sets(SMALL))
    cfg_aux = M.get_config("tiny", "hirt", **M.parse_sets([*SMALL, "policy.aux_target=true"]))
    p = M.init_params(cfg_aux, jax.random.PRNGKey(0))
    plain = jax.eval_shape(functools.partial(M.init_params, cfg), jax.random.PRNGKey(0))
    assert "aux_target" in p["policy"] and "aux_target" not in plain["policy"]
    frames = jax.random.randint(jax.random.PRNGKey(1), (3, 2, 16, 16, 3), 0, 256).astype(jnp.uint8)
    mask, z = jnp.ones((3, 2), bool), jax.random.normal(jax.random.PRNGKey(2), (3, cfg.latent_dim))
    dxyz, grip = jax.jit(functools.partial(M.policy_action, cfg_aux))(p, frames, mask, z)
    dxyz2, grip2, target = jax.jit(functools.partial(M.policy_action_aux, cfg_aux))(p, frames, mask, z)
    assert target.shape == (3, 3) and target.dtype == jnp.float32
    np.testing.assert_allclose(dxyz, dxyz2, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(grip, grip2, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="aux_target=true"):
        jax.eval_shape(functools.partial(M.policy_action_aux, cfg), plain, frames, mask, z)


def test_aux_weight_without_the_head_or_with_chunks_is_refused_with_the_configs():
    # Refused where the configs are made, before any demos are recorded or loaded.
    with pytest.raises(TC.TrainError, match="policy.aux_target=true, or --set aux_target_weight=0"):
        TC.make_configs(API, "tiny", "hirt", [*SMALL, "aux_target_weight=1.0"], steps=2, batch_size=4)
    chunked = [*SMALL, "policy.aux_target=true", "policy.action_chunk=2", "aux_target_weight=1.0"]
    with pytest.raises(TC.TrainError, match=r"action chunks \(policy.action_chunk=2\); add --set aux_target_weight=0"):
        TC.make_configs(API, "tiny", "hirt", chunked, steps=2, batch_size=4)
    with pytest.raises(TC.TrainError, match="drop one"):
        TC.make_configs(API, "tiny", "hirt", [*SMALL, "policy.aux_target=true", "policy.action_bins=5"])
    # Demos without the privileged state the labels come from (e.g. imported ones): the
    # error says how to train without the loss.
    demos, _ = _demos_with_targets()
    bare = dataclasses.replace(demos, meta={k: v for k, v in demos.meta.items() if k != "state_layout"})
    mcfg, tcfg = TC.make_configs(API, "tiny", "hirt", [*SMALL, "policy.aux_target=true", "aux_target_weight=1.0"])
    with pytest.raises(D.DataError, match="no state layout .*--set aux_target_weight=0"):
        TL.build(API, mcfg, tcfg, bare)


def test_gather_takes_the_aux_label_of_the_target_step():
    demos, _ = _demos_with_targets()
    arrays = {
        "wrist": demos.wrist,
        "front": demos.front,
        "action": demos.action,
        "tokens": np.zeros((len(demos.ep_length), 4), np.int32),
        "aux_target": np.arange(len(demos.action) * 3, dtype=np.float32).reshape(-1, 3),
    }
    idx = {
        "frame_idx": np.array([[3, 4], [7, 8]]),
        "frame_mask": np.ones((2, 2), bool),
        "vlm_idx": np.array([3, 8]),
        "ep": np.array([0, 1]),
        "step_idx": np.array([4, 8]),
    }
    batch = D.gather(arrays, idx, xp=np)
    np.testing.assert_array_equal(batch["aux_target"], arrays["aux_target"][[4, 8]])
    assert "aux_target" not in D.gather({k: v for k, v in arrays.items() if k != "aux_target"}, idx, xp=np)


def test_loss_adds_the_weighted_aux_error_and_validation_reports_bc_only():
    """loss_fn with a stand-in model whose aux prediction is known: the aux term is the summed
    squared error times the weight; validation (_bc_loss) keeps the BC loss alone."""
    import types

    stats = {"mean": jnp.zeros(3), "std": jnp.ones(3)}
    pred = jnp.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    api = types.SimpleNamespace(
        vlm_latent=lambda cfg, p, image, tokens: jnp.zeros((2, 1)),
        policy_action=lambda cfg, p, f, m, z: (jnp.zeros((2, 3)), jnp.zeros(2)),
        policy_action_aux=lambda cfg, p, f, m, z: (jnp.zeros((2, 3)), jnp.zeros(2), pred),
    )
    batch = {
        "image": None,
        "tokens": None,
        "frames": None,
        "frame_mask": None,
        "action": jnp.array([[0.5, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]]),
        "aux_target": jnp.zeros((2, 3)),
    }
    bc, m_bc = TL.loss_fn(api, None, "float32", stats, {}, batch)
    loss, m = TL.loss_fn(api, None, "float32", stats, {}, batch, aux_weight=0.5)
    np.testing.assert_allclose(m["aux"], (1 + 4 + 9 + 0) / 2)
    np.testing.assert_allclose(loss, bc + 0.5 * m["aux"], rtol=1e-6)
    assert "aux" not in m_bc
    val, _ = TL._bc_loss((loss, m))
    np.testing.assert_allclose(val, bc, rtol=1e-6)
