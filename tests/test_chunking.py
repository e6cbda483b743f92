"""Action chunking: chunk targets and masks at episode ends, the chunk loss, the temporal
ensemble's arithmetic through the jitted rollout, and a toy model trained with chunks that
loads as a `ChunkedPolicy`."""

import math
import types

import jax.numpy as jnp
import numpy as np
import pytest
from jax.tree_util import Partial
from test_rollout import FakeEnv, _keys, _tokens

from hirt_jax import data as D
from hirt_jax import evaluate as E
from hirt_jax import train_config as TC
from hirt_jax import train_lib as TL
from hirt_jax.rollout import ChunkedPolicy, Schedule, make_rollout


def test_chunk_targets_are_the_next_actions_masked_past_the_episode_end():
    demos = D.synthetic_demos(2, 5, 8, seed=0)  # two episodes of 5 steps
    chunk, mask = D.action_chunks(demos, 3)
    assert chunk.shape == (10, 3, 4) and mask.shape == (10, 3)
    a = np.asarray(demos.action)
    np.testing.assert_array_equal(chunk[1], a[1:4])
    np.testing.assert_array_equal(mask[2], [True, True, True])
    # the episode's last two steps: the slots past step 4 repeat it, masked out
    np.testing.assert_array_equal(mask[3], [True, True, False])
    np.testing.assert_array_equal(mask[4], [True, False, False])
    np.testing.assert_array_equal(chunk[4], a[[4, 4, 4]])
    np.testing.assert_array_equal(chunk[5], a[5:8])  # the second episode starts afresh
    idx = {"frame_idx": np.zeros((2, 1), np.int32), "frame_mask": np.ones((2, 1), bool)}
    idx.update(vlm_idx=np.array([3, 4]), ep=np.array([0, 0]), step_idx=np.array([3, 4]))
    arrays = {"wrist": demos.wrist, "front": demos.front, "action": a, "tokens": np.zeros((2, 4), np.int32)}
    batch = D.gather({**arrays, "action_chunk": chunk, "chunk_mask": mask}, idx, xp=np)
    np.testing.assert_array_equal(batch["chunk_mask"], mask[[3, 4]])
    np.testing.assert_array_equal(batch["action_chunk"], chunk[[3, 4]])


def test_chunk_loss_averages_the_live_steps_and_validation_keeps_the_current_tick():
    stats = {"mean": jnp.zeros(3), "std": jnp.ones(3)}
    pred = jnp.array([[[1.0, 0, 0], [2.0, 0, 0]], [[0.0, 0, 0], [3.0, 0, 0]]])  # [B=2, C=2, 3]
    api = types.SimpleNamespace(
        vlm_latent=lambda cfg, p, image, tokens: jnp.zeros((2, 1)),
        policy_chunk=lambda cfg, p, f, m, z: (pred, jnp.zeros((2, 2))),
    )
    batch = {
        "image": None,
        "tokens": None,
        "frames": None,
        "frame_mask": None,
        "action": jnp.zeros((2, 4)),
        "action_chunk": jnp.zeros((2, 2, 4)),
        "chunk_mask": jnp.array([[True, True], [True, False]]),
    }
    loss, m = TL.loss_fn(api, None, "float32", stats, {}, batch)
    bce = math.log(2.0)  # a zero logit against an open gripper
    np.testing.assert_allclose(loss, (1 + 4 + 0) / 3 + bce, rtol=1e-6)  # the masked 9 is left out
    np.testing.assert_allclose(m["mse"], (1 + 0) / 2, rtol=1e-6)  # the current tick's action
    np.testing.assert_allclose(TL._bc_loss((loss, m))[0], 0.5 + bce, rtol=1e-6)


def _probe_chunk(scale, frames, mask, latent):
    """The chunk made at tick t (the wrist frame's step byte): slot j = t + 10 j in every Δxyz
    axis (times `scale`), the gripper closed from even ticks only."""
    t = frames[:, -1, 0, 0, 0].astype(jnp.float32)  # [B]
    j = jnp.arange(3, dtype=jnp.float32)
    v = scale * (t[:, None] + 10.0 * j[None])  # [B, 3]
    grip = jnp.broadcast_to((t % 2 == 0).astype(jnp.float32)[:, None], v.shape)
    return jnp.stack([v, v, v, grip], -1)  # [B, 3, 4]


def _ensemble_reference(t, decay, scale, horizon=3):
    """The executed action at tick t from the rule: the chunks made at ticks t - a, a < C,
    their slot a, weighted exp(-decay a)."""
    ages = [a for a in range(horizon) if t - a >= 0]
    w = np.exp(-decay * np.asarray(ages, np.float64))
    v = np.array([scale * ((t - a) + 10.0 * a) for a in ages])
    g = np.array([float((t - a) % 2 == 0) for a in ages])
    return float((w * v).sum() / w.sum()), float((w * g).sum() / w.sum() > 0.5)


@pytest.mark.parametrize("decay", [0.0, 0.7])
def test_rollout_executes_the_temporal_ensemble_of_the_chunks(decay):
    env = FakeEnv(episode_length=7, tol=0.0)  # never succeeds: every tick counts
    scale = 1e-4
    pol = ChunkedPolicy(Partial(_probe_chunk, scale), 3, decay)
    run = make_rollout(
        env, lambda im, tk: jnp.zeros((im.shape[0], 1)), pol, Schedule.ideal(7, 1), 2, record_actions=True, shard=False
    )
    acts = np.asarray(run(_keys([1, 2]), _tokens(2)).actions).transpose(1, 0, 2)  # [B, N, 4]
    for t in range(7):
        want_v, want_g = _ensemble_reference(t, decay, scale)
        np.testing.assert_allclose(acts[:, t, :3], want_v, rtol=1e-5, atol=1e-9)
        np.testing.assert_array_equal(acts[:, t, 3], want_g)
    # called as a plain policy_fn it is the fresh chunk's first action
    frames = jnp.full((1, 2, 8, 8, 3), 4, jnp.uint8)
    np.testing.assert_allclose(np.asarray(pol(frames, jnp.ones((1, 2), bool), jnp.zeros((1, 1))))[0], [4e-4] * 3 + [1])


def test_toy_trained_on_chunks_learns_and_loads_as_a_chunked_policy(tmp_path):
    api = TC.model_api("toy")
    mcfg, tcfg = TC.make_configs(
        api,
        "toy",
        "hirt",
        ["action_chunk=3", "chunk_decay=0.5"],
        steps=60,
        batch_size=8,
        lr_policy=1e-2,
        lr_vlm=3e-3,
        warmup_steps=5,
        val_fraction=0.0,
        val_every=60,
        log_every=20,
        weight_decay=0.0,
    )
    res = TL.train(str(tmp_path / "run"), api, mcfg, tcfg, D.synthetic_demos(2, 6, 16, seed=1), progress=False)
    first, last = np.mean([l for _, l in res["history"][:3]]), np.mean([l for _, l in res["history"][-3:]])
    assert last < first / 2, (first, last)
    agent = E.load_agent(str(tmp_path / "run"))
    assert isinstance(agent.policy, ChunkedPolicy) and (agent.policy.horizon, agent.policy.decay) == (3, 0.5)
    run = make_rollout(
        FakeEnv(episode_length=4),
        agent.vlm_fn,
        agent.policy,
        Schedule.ideal(4, 1),
        agent.context,
        record_actions=True,
        shard=False,
    )
    acts = np.asarray(run(_keys([3]), _tokens(1)).actions)
    assert np.all(np.isfinite(acts)) and set(np.unique(acts[..., 3])) <= {0.0, 1.0}


def test_chunks_refuse_the_aux_target_loss_and_models_without_chunks(tmp_path):
    api = TC.model_api("toy")
    demos = D.synthetic_demos(2, 4, 16, seed=2)
    mcfg, tcfg = TC.make_configs(api, "toy", "hirt", ["action_chunk=2"], steps=2, batch_size=4)
    no_chunks = types.SimpleNamespace(**{**vars(api), "policy_chunk": None})
    with pytest.raises(TC.TrainError, match="predicts one action a tick"):
        TL.build(no_chunks, mcfg, tcfg, demos)
    with pytest.raises(TC.TrainError, match="auxiliary target head"):
        TC.make_configs(api, "toy", "hirt", ["action_chunk=2", "aux_target_weight=1.0"], steps=2, batch_size=4)
    with pytest.raises(TC.TrainError, match="action_chunk=0"):
        TC.make_configs(api, "toy", "hirt", ["action_chunk=0"])
