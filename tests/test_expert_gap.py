"""The on-policy expert comparison: the policy drives, the expert is asked at every state."""

import jax
import jax.numpy as jnp
import numpy as np

from hirt_jax.experiments import expert_gap as G


def _to_target(frames, mask, latent):
    s = frames[:, -1]  # (ee_pos, finger_width, target_pos)
    dxyz = jnp.clip(s[:, 4:7] - s[:, 0:3], -0.02, 0.02)
    return jnp.concatenate([dxyz, jnp.zeros_like(dxyz[:, :1])], axis=-1)


def _zero(frames, mask, latent):
    return jnp.zeros((frames.shape[0], 4), jnp.float32)


def test_the_policy_drives_and_the_expert_is_logged_beside_it(reach_env, reach_fns):
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(3, dtype=jnp.uint32) + 2_000_000)
    tokens = jnp.zeros((3, 8), jnp.int32)
    vlm = lambda image, tok: jnp.zeros((image.shape[0], 1), jnp.float32)  # noqa: E731
    n = reach_env.episode_length

    still = G.rollout_with_expert(reach_env, vlm, _zero, ("state",), 1, tokens, keys, reach_fns)
    assert still["act_policy"].shape == (n, 3, 4) and not still["success"].any() and still["alive"].all()
    # The gripper never moved, so the expert is asked the same state every tick.
    np.testing.assert_allclose(still["state_ee_pos"], np.broadcast_to(still["state_ee_pos"][:1], (n, 3, 3)), atol=1e-3)
    (row,) = G.phase_table(still)
    assert row["ticks"] == 3 * n and row["policy_mm"] == 0.0 and row["expert_mm"] > 5.0
    np.testing.assert_allclose(
        row["abs_diff_xyz_mm"], np.abs(still["act_expert"][..., :3]).mean((0, 1)) * 1e3, atol=0.06
    )
    assert G.object_paths(still, reach_env.goal_points) is None  # reach moves no object

    shown = G.rollout_with_expert(reach_env, vlm, _zero, ("state",), 1, tokens, keys, reach_fns, expert_drives=True)
    assert shown["success"].all() and not shown["act_policy"].any()  # the expert's own path

    driven = G.rollout_with_expert(reach_env, vlm, _to_target, ("state",), 1, tokens, keys, reach_fns)
    assert driven["success"].all()
    # Ticks after an episode's success are not counted; before it, the controller and the
    # expert both head for the target, so they disagree less than standing still does.
    assert not driven["alive"][-1].any() and G.phase_table(driven)[0]["ticks"] < 3 * n
    assert np.mean(G.phase_table(driven)[0]["abs_diff_xyz_mm"]) < np.mean(row["abs_diff_xyz_mm"])


def test_object_paths_say_where_the_object_went():
    n = 5
    obj = np.zeros((n, 2, 3))
    obj[:, 0, 0] = np.linspace(0.0, 0.2, n)  # episode 0: straight at its goal, then past it
    obj[:, 1, 1] = np.linspace(0.0, 0.1, n)  # episode 1: sideways
    goal = np.zeros((n, 2, 3))
    goal[:, :, 0] = 0.1
    out = {"success": np.array([False, False]), "state_obj": obj, "state_goal": goal}
    rows = G.object_paths(out, lambda s: (s["obj"], s["goal"], s["goal"][..., None, :]))
    assert rows[0] == {"success": False, "start_m": 0.1, "moved_m": 0.2, "cos_to_goal": 1.0, "closest_m": 0.0}
    assert rows[1]["cos_to_goal"] == 0.0 and rows[1]["closest_m"] == 0.1 and rows[1]["moved_m"] == 0.1
