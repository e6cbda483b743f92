"""Rollout semantics tests, on a tiny pure-JAX stand-in env with the Env API of docs/ARCHITECTURE.md,.

A point mass in 3-D chases a random target. Images are 8x8 and *encode the state*:
front[..., 0] = step_count, front[..., 1] = quantised pos x, front[..., 2] = a per-seed byte;
wrist[..., 0] = step_count, wrist[..., 1] = quantised pos y, wrist[..., 2] = quantised pos z.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

H = 8


@struct.dataclass
class FakeState:
    pos: jax.Array
    target: jax.Array
    obs: dict
    reward: jax.Array
    success: jax.Array
    done: jax.Array
    step_count: jax.Array
    info: dict


def _q(x):
    return jnp.clip(jnp.round(x * 100.0 + 128.0), 0, 255).astype(jnp.uint8)


class FakeEnv:
    def __init__(self, episode_length: int = 12, max_delta: float = 0.05, tol: float = 0.03):
        self.episode_length = episode_length
        self.max_delta = max_delta
        self.tol = tol

    def _obs(self, pos, target, t, seed_byte):
        front = jnp.stack(
            [jnp.full((H, H), t % 256, jnp.uint8), jnp.full((H, H), _q(pos[0])), jnp.full((H, H), seed_byte)], -1
        )
        wrist = jnp.stack(
            [jnp.full((H, H), t % 256, jnp.uint8), jnp.full((H, H), _q(pos[1])), jnp.full((H, H), _q(pos[2]))], -1
        )
        return {"front": front, "wrist": wrist, "state": {"pos": pos, "target": target}}

    def reset(self, key):
        k1, k2 = jax.random.split(key)
        target = jax.random.uniform(k1, (3,), minval=-0.3, maxval=0.3)
        seed_byte = jax.random.randint(k2, (), 0, 256).astype(jnp.uint8)
        pos = jnp.zeros(3)
        t = jnp.zeros((), jnp.int32)
        return FakeState(
            pos,
            target,
            self._obs(pos, target, t, seed_byte),
            jnp.float32(0.0),
            jnp.array(False),
            jnp.array(False),
            t,
            {"seed_byte": seed_byte},
        )

    def step(self, s: FakeState, action):
        pos = s.pos + jnp.clip(action[:3], -self.max_delta, self.max_delta)
        t = s.step_count + 1
        dist = jnp.linalg.norm(pos - s.target)
        success = dist < self.tol
        done = success | (t >= self.episode_length)
        return s.replace(
            pos=pos,
            obs=self._obs(pos, s.target, t, s.info["seed_byte"]),
            reward=-dist,
            success=success,
            done=done,
            step_count=t,
        )

    def instruction(self, info_host, rng=0) -> str:
        return ["reach the target", "go to the target"][int(rng) % 2]

    def expert_init(self):
        return jnp.zeros((), jnp.int32)

    def expert(self, state, es):
        a = jnp.clip(state["target"] - state["pos"], -self.max_delta, self.max_delta)
        return jnp.concatenate([a, jnp.ones(1)]), es + 1


def probe_vlm(image, tokens):
    """latent [B,2] = (step encoded in the front image, token sum)."""
    return jnp.stack([image[:, 0, 0, 0].astype(jnp.float32), tokens.sum(-1).astype(jnp.float32)], -1)


def probe_policy(frames, mask, latent):
    """action [B,4] = (latent step, newest frame step, #real frames, oldest frame step)."""
    return jnp.stack(
        [
            latent[:, 0],
            frames[:, -1, 0, 0, 0].astype(jnp.float32),
            mask.sum(-1).astype(jnp.float32),
            frames[:, 0, 0, 0, 0].astype(jnp.float32),
        ],
        -1,
    )


def feedback_vlm(image, tokens):
    f = image[:, 0, 0].astype(jnp.float32) / 255.0  # [B,3]
    return jnp.concatenate([f, jnp.sin(f * 3.0)], -1)  # [B,6]


def feedback_policy(frames, mask, latent):
    """A smooth policy whose action depends on the frames, mask and latent (closes the loop)."""
    f = frames[:, :, 0, 0].astype(jnp.float32) / 255.0  # [B,T,3]
    f = (f * mask[..., None]).sum(1) / mask.sum(1, keepdims=True)
    z = jnp.concatenate([f, latent], -1)  # [B,9]
    w = jnp.sin(jnp.arange(z.shape[-1] * 4, dtype=jnp.float32).reshape(z.shape[-1], 4))
    return 0.05 * jnp.tanh(z @ w - 0.3)


# ----------------------------------------------------------------------------------------
import numpy as np
import pytest

from hirt_jax.rollout import BATCHED_FIELDS, EXPERT, Schedule, make_rollout, null_vlm, rollout

T_CTX = 3
B = 4


def _keys(seeds):
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.uint32))


def _tokens(b):
    return jnp.tile(jnp.arange(1, 6, dtype=jnp.int32)[None], (b, 1))


def reference_loop(env, vlm_fn, policy_fn, keys, tokens, length, k, d, context):
    """Plain Python, straight from the rule: VLM at t % k == 0 on o_t; at tick t the policy
    uses the newest latent launched at t_k with t_k + d <= t (or t_k = 0)."""
    step = jax.jit(jax.vmap(env.step))
    state = jax.vmap(env.reset)(keys)
    wr = [state.obs["wrist"]]
    latents, actions = {}, []
    success = np.zeros(keys.shape[0], bool)
    finished = np.zeros(keys.shape[0], bool)
    steps = np.zeros(keys.shape[0], np.int32)
    for t in range(length):
        if t % k == 0:
            latents[t] = vlm_fn(state.obs["front"], tokens)
        use = max(tk for tk in latents if tk == 0 or tk + d <= t)
        hist = [wr[max(0, t - context + 1 + i)] for i in range(context)]
        mask = jnp.asarray([[t - context + 1 + i >= 0 for i in range(context)]] * keys.shape[0])
        a = policy_fn(jnp.stack(hist, 1), mask, latents[use])
        actions.append(np.asarray(a))
        state = step(state, a)
        wr.append(state.obs["wrist"])
        counting = ~finished
        s_now = counting & np.asarray(state.success)
        steps += counting
        success |= s_now
        finished |= s_now | np.asarray(state.done)
    return success, steps, np.stack(actions)


@pytest.mark.parametrize("k,d", [(1, 0), (2, 0), (3, 1), (4, 2), (2, 3), (1, 2)])
def test_latent_changes_exactly_at_scheduled_steps(k, d):
    n = 12
    env = FakeEnv(episode_length=100)
    sch = Schedule.ideal(n, k, d)
    res = rollout(env, probe_vlm, probe_policy, _keys(range(B)), _tokens(B), sch, T_CTX, record_actions=True)
    a = np.asarray(res.actions)  # [N,B,4]
    expect = [max(tk for tk in range(0, t + 1, k) if tk == 0 or tk + d <= t) for t in range(n)]
    np.testing.assert_array_equal(a[:, 0, 0], expect)
    np.testing.assert_array_equal(a[:, :, 1], np.arange(n)[:, None].repeat(B, 1))  # newest = o_t
    np.testing.assert_array_equal(a[:, 0, 2], np.minimum(np.arange(n) + 1, T_CTX))  # mask
    np.testing.assert_array_equal(a[:, 0, 3], np.maximum(np.arange(n) - T_CTX + 1, 0))  # pad rep
    assert int(res.n_vlm) == len(range(0, n, k)) and int(res.n_policy) == n


@pytest.mark.parametrize("k,d,m", [(1, 3, 1), (2, 3, 1), (1, 4, 2), (3, 1, 1), (2, 5, 1), (1, 0, 1)])
def test_vlm_in_flight_limit_skips_launches_while_busy(k, d, m):
    n = 16
    launches = []  # straight from the rule: a due tick launches unless m launches are undelivered
    for t in range(0, n, k):
        if t == 0 or sum(lt != 0 and lt + d > t for lt in launches) < m:
            launches.append(t)
    sch = Schedule.ideal(n, k, d, vlm_in_flight=m)
    np.testing.assert_array_equal(np.flatnonzero(sch.vlm_launch), launches)
    assert sch.n_slots <= m + 1
    res = rollout(
        FakeEnv(episode_length=100),
        probe_vlm,
        probe_policy,
        _keys(range(2)),
        _tokens(2),
        sch,
        T_CTX,
        record_actions=True,
    )
    used = [max(lt for lt in launches if lt == 0 or lt + d <= t) for t in range(n)]
    np.testing.assert_array_equal(np.asarray(res.actions)[:, 0, 0], used)
    assert int(res.n_vlm) == len(launches)
    if d > k and m == 1:  # one worker: after launch 0 (delivered at once), every k * ceil(d / k) ticks
        assert launches[1] == k and np.all(np.diff(launches[1:]) == k * -(-d // k))
    unlimited = Schedule.ideal(n, k, d)
    assert Schedule.ideal(n, k, d, vlm_in_flight=n) == unlimited
    assert (sch == unlimited) == (sch.n_vlm_calls == unlimited.n_vlm_calls)


def test_vlm_in_flight_in_parallel_latency_mode():
    # VLM 0.12 s -> d = 3 ticks; policy every tick; k = 1: one worker relaunches every 3 ticks
    # (launch 0 is delivered at tick 0, so the worker is free at tick 1)
    s = Schedule.latency_aware(12, 1, 0.12, 0.01, ctrl_dt=0.05, mode="parallel", vlm_in_flight=1)
    np.testing.assert_array_equal(np.flatnonzero(s.vlm_launch), [0, 1, 4, 7, 10])
    assert s.vlm_in_flight == 1 and Schedule.latency_aware(12, 1, 0.12, 0.01, mode="parallel").n_vlm_calls == 12
    # policy calls of h = 2 ticks (0.07 s): d = 3 > k * h = 2, so a refresh every
    # P = ceil(3 / 2) = 2 calls = 4 ticks after the free one at tick 2
    s2 = Schedule.latency_aware(16, 1, 0.12, 0.07, ctrl_dt=0.05, mode="parallel", vlm_in_flight=1)
    assert set(s2.call_ticks) == {2}
    np.testing.assert_array_equal(np.flatnonzero(s2.vlm_launch), [0, 2, 6, 10, 14])
    turn = Schedule.latency_aware(12, 1, 0.12, 0.01, mode="in-turn", vlm_in_flight=1)
    assert turn == Schedule.latency_aware(12, 1, 0.12, 0.01, mode="in-turn") and turn.vlm_in_flight == 1
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="in flight"):
            Schedule.ideal(10, 1, 2, vlm_in_flight=bad)


@pytest.mark.parametrize("k,d", [(1, 0), (3, 2), (2, 5)])
def test_scan_equals_python_loop(k, d):
    env = FakeEnv(episode_length=10, tol=0.12)
    keys, toks = _keys([3, 7, 11, 19]), _tokens(4)
    res = rollout(env, feedback_vlm, feedback_policy, keys, toks, Schedule.ideal(10, k, d), T_CTX, record_actions=True)
    succ, steps, acts = reference_loop(env, feedback_vlm, feedback_policy, keys, toks, 10, k, d, T_CTX)
    np.testing.assert_allclose(np.asarray(res.actions), acts, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(res.success), succ)
    np.testing.assert_array_equal(np.asarray(res.steps), steps)


def test_envs_in_batch_are_independent():
    env = FakeEnv(episode_length=10, tol=0.12)
    sch = Schedule.ideal(10, 2, 1)
    run = make_rollout(env, feedback_vlm, feedback_policy, sch, T_CTX, record_actions=True)
    r1 = run(_keys([1, 2, 3, 4]), _tokens(4))
    r2 = run(_keys([1, 2, 99, 4]), _tokens(4))
    a1, a2 = np.asarray(r1.actions), np.asarray(r2.actions)
    keep = [0, 1, 3]
    np.testing.assert_array_equal(a1[:, keep], a2[:, keep])
    np.testing.assert_array_equal(np.asarray(r1.steps)[keep], np.asarray(r2.steps)[keep])
    assert not np.array_equal(a1[:, 2], a2[:, 2])


def test_expert_through_same_path_and_success_stops_counting():
    env = FakeEnv(episode_length=30, tol=0.03)
    res = rollout(env, null_vlm, EXPERT, _keys(range(6)), _tokens(6), Schedule.ideal(30, 4), T_CTX, record_frames=2)
    assert bool(res.success.all())
    # target within 0.3 per axis, 0.05 per step -> at most 6 ticks
    assert int(res.steps.max()) <= 7 and int(res.steps.min()) >= 1
    assert res.front.shape == (31, 2, H, H, 3)
    np.testing.assert_array_equal(np.asarray(res.front[:, 0, 0, 0, 0]), np.arange(31))


def test_latency_aware_in_turn_schedule():
    # T_vlm 0.12 s + T_pol 0.01 s -> a VLM call takes 3 ticks, a policy-only call 1 tick.
    s = Schedule.latency_aware(12, 2, 0.12, 0.01, ctrl_dt=0.05, mode="in-turn")
    assert s.call_ticks[:4] == (3, 1, 3, 1)
    np.testing.assert_array_equal(np.flatnonzero(s.policy_call), [0, 3, 4, 7, 8, 11])
    np.testing.assert_array_equal(np.flatnonzero(s.vlm_launch), [0, 4, 8])
    np.testing.assert_array_equal(np.flatnonzero(s.release), [0, 3, 6, 7, 10, 11])
    # run it: the applied action is held between releases
    env = FakeEnv(episode_length=100)
    res = rollout(env, probe_vlm, probe_policy, _keys(range(2)), _tokens(2), s, T_CTX, record_actions=True)
    a = np.asarray(res.actions)[:, 0]
    np.testing.assert_array_equal(a[:, 1], [0, 0, 0, 3, 3, 3, 4, 7, 7, 7, 8, 11])  # obs tick
    np.testing.assert_array_equal(a[:, 0], [0, 0, 0, 0, 0, 0, 4, 4, 4, 4, 8, 8])  # latent
    assert int(res.n_vlm) == 3 and int(res.n_policy) == 6


def test_latency_aware_parallel_schedule_and_time_scale():
    # VLM 0.12 s -> d = 3; policy 0.07 s -> every 2 ticks; k = 2 policy calls
    s = Schedule.latency_aware(12, 2, 0.12, 0.07, ctrl_dt=0.05, mode="parallel")
    assert s.vlm_delay == 3 and set(s.call_ticks) == {2}
    np.testing.assert_array_equal(np.flatnonzero(s.vlm_launch), [0, 4, 8])
    np.testing.assert_array_equal(np.flatnonzero(s.release), [0, 3, 5, 7, 9, 11])
    s2 = Schedule.latency_aware(12, 1, 0.03, 0.01, ctrl_dt=0.05, mode="parallel", time_scale=4.0)
    assert s2.vlm_delay == 3 and set(s2.call_ticks) == {1}
    fast = Schedule.latency_aware(12, 1, 0.0, 0.01, mode="in-turn")
    assert fast == Schedule.ideal(12, 1, 0).__class__.from_calls(12, lambda n: 1, 1, 0, "in-turn")


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_bad_interval_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="interval"):
        Schedule.ideal(10, bad)
    with pytest.raises(ValueError, match="latency"):
        Schedule.ideal(10, 1, -1)
    with pytest.raises(ValueError, match="latency mode"):
        Schedule.latency_aware(10, 1, 0.1, 0.01, mode="sideways")


def test_intervals_and_zero_action_share_one_compiled_program():
    # Schedule arrays and the zero-action flag are traced: k = 1, 2, 4 (d = 0) and the
    # do-nothing baseline run on one compiled program with the results of separate builds.
    env = FakeEnv(episode_length=10, tol=0.12)
    keys, toks = _keys([3, 7, 11, 19]), _tokens(4)
    run = make_rollout(
        env, feedback_vlm, feedback_policy, Schedule.ideal(10, 1), T_CTX, record_actions=True, shard=False
    )
    for k in (1, 2, 4):
        got = run(keys, toks, Schedule.ideal(10, k))
        ref = rollout(
            env,
            feedback_vlm,
            feedback_policy,
            keys,
            toks,
            Schedule.ideal(10, k),
            T_CTX,
            record_actions=True,
            shard=False,
        )
        np.testing.assert_allclose(np.asarray(got.actions), np.asarray(ref.actions), rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(got.steps), np.asarray(ref.steps))
        assert int(got.n_vlm) == len(range(0, 10, k))
    z = run(keys, toks, Schedule.ideal(10, 1), zero_action=True)
    assert not np.asarray(z.actions).any()
    assert run.jitted._cache_size() == 1
    with pytest.raises(ValueError, match="does not fit"):
        run(keys, toks, Schedule.ideal(12, 1))


def _linear_vlm(w, image, tokens):
    return image[:, 0, 0].astype(jnp.float32) @ w  # [B,3] @ [3,D] -> [B,D]


def _linear_policy(w, frames, mask, latent):
    return 0.01 * jnp.tanh(latent @ w)  # [B,D] @ [D,4] -> [B,4]


def test_bound_params_are_jit_arguments_not_constants():
    # Weights bound in Partials (VLM and policy) travel as traced arguments: the program
    # holds no copy of them, whereas closed-over weights appear as dense constants.
    from jax.tree_util import Partial

    env = FakeEnv(episode_length=4)
    keys, toks = _keys([1, 2, 3, 4]), _tokens(4)
    wv = jax.random.normal(jax.random.PRNGKey(0), (3, 2048))
    wp = jax.random.normal(jax.random.PRNGKey(1), (2048, 4))
    sch = Schedule.ideal(4, 1)

    def hlo_chars(vlm, pol):
        return len(make_rollout(env, vlm, pol, sch, T_CTX, shard=False).lower(keys, toks).as_text())

    bound = hlo_chars(Partial(_linear_vlm, wv), Partial(_linear_policy, wp))
    vlm_closed = hlo_chars(lambda im, tk: _linear_vlm(wv, im, tk), Partial(_linear_policy, wp))
    pol_closed = hlo_chars(Partial(_linear_vlm, wv), lambda f, m, z: _linear_policy(wp, f, m, z))
    assert vlm_closed > bound + 6144 * 4 and pol_closed > bound + 8192 * 4, (bound, vlm_closed, pol_closed)
    # and the bound rollout computes what the closed-over one does
    a = make_rollout(
        env, Partial(_linear_vlm, wv), Partial(_linear_policy, wp), sch, T_CTX, record_actions=True, shard=False
    )(keys, toks)
    b = make_rollout(
        env,
        lambda im, tk: _linear_vlm(wv, im, tk),
        lambda f, m, z: _linear_policy(wp, f, m, z),
        sch,
        T_CTX,
        record_actions=True,
        shard=False,
    )(keys, toks)
    np.testing.assert_allclose(np.asarray(a.actions), np.asarray(b.actions), rtol=1e-5, atol=1e-7)


class NoStateEnv(FakeEnv):
    """An env whose observations hold cameras only (no privileged state)."""

    def _obs(self, pos, target, t, seed_byte):
        obs = super()._obs(pos, target, t, seed_byte)
        return {"front": obs["front"], "wrist": obs["wrist"]}


def test_envs_without_privileged_state_roll_out_without_closest_approaches():
    env = NoStateEnv(episode_length=6)
    res = rollout(env, probe_vlm, probe_policy, _keys(range(2)), _tokens(2), Schedule.ideal(6, 2), T_CTX)
    ref = rollout(
        FakeEnv(episode_length=6), probe_vlm, probe_policy, _keys(range(2)), _tokens(2), Schedule.ideal(6, 2), T_CTX
    )
    assert res.near_target is None and res.near_distractor is None
    np.testing.assert_array_equal(res.steps, ref.steps)
    np.testing.assert_array_equal(res.success, ref.success)


class GoalEnv(FakeEnv):
    """FakeEnv whose moved point is an object to bring to `target` (the named goal), with the
    mirrored point `-target` as the other goal."""

    def goal_points(self, state):
        return state["pos"], state["target"], -state["target"][:, None]


def test_goal_distances_are_taken_at_reset_and_after_the_last_counted_tick():
    env, keys = GoalEnv(episode_length=12), _keys(range(3))
    still = lambda frames, mask, latent: jnp.zeros((frames.shape[0], 4))  # noqa: E731
    sched = Schedule.ideal(12, 1)
    res = rollout(env, null_vlm, EXPERT, keys, _tokens(3), sched, 1)
    target = np.asarray(jax.vmap(env.reset)(keys).target)
    r = np.linalg.norm(target[:, :2], axis=-1)
    np.testing.assert_allclose(res.goal_start, np.stack([r, r], -1), rtol=1e-5)  # the object starts at 0
    end = np.asarray(res.goal_end)
    assert res.success.all() and (end[:, 0] < env.tol).all()
    np.testing.assert_allclose(end[:, 1], 2 * r, atol=env.tol)  # at the goal: twice as far from its mirror
    idle = rollout(env, null_vlm, still, keys, _tokens(3), sched, 1)
    assert not idle.success.any()
    np.testing.assert_allclose(idle.goal_end, idle.goal_start)  # nothing moved
    # Every episode succeeds at its first tick (tolerance 10 m) while the object keeps moving
    # +x: the end distances are those after tick 1, not after the scan's last tick.
    drift = lambda frames, mask, latent: jnp.tile(jnp.array([1.0, 0, 0, 0]), (frames.shape[0], 1))  # noqa: E731
    moved = rollout(GoalEnv(episode_length=12, tol=10.0), null_vlm, drift, keys, _tokens(3), sched, 1)
    assert moved.success.all() and (np.asarray(moved.steps) == 1).all()
    after_one = np.array([env.max_delta, 0.0])
    np.testing.assert_allclose(moved.goal_end[:, 0], np.linalg.norm(after_one - target[:, :2], axis=-1), rtol=1e-5)
    # The closest approach: the reset distance when nothing moves, at most the end distance,
    # and, for an object driven past its goal (never a success), the minimum along its path.
    np.testing.assert_allclose(idle.goal_closest, idle.goal_start[:, 0])
    assert (np.asarray(res.goal_closest) <= end[:, 0] + 1e-7).all()
    past = rollout(GoalEnv(episode_length=12, tol=0.0), null_vlm, drift, keys, _tokens(3), sched, 1)
    assert not past.success.any()
    xs = env.max_delta * np.arange(13)  # reset and 12 ticks of +x at max_delta
    ref = np.hypot(xs[None, :] - target[:, :1], target[:, 1:2]).min(1)
    np.testing.assert_allclose(past.goal_closest, ref, rtol=1e-5, atol=1e-7)
    assert (np.asarray(past.goal_closest) < np.asarray(past.goal_end)[:, 0] - 1e-3).any()  # went past
    batched = {f for f in res._fields if getattr(res, f) is not None and np.ndim(getattr(res, f)) >= 1}
    assert batched - {"actions", "front", "wrist"} <= set(BATCHED_FIELDS)  # what `rollout` strips padding from
    plain = rollout(FakeEnv(episode_length=12), null_vlm, EXPERT, keys, _tokens(3), sched, 1)
    assert plain.goal_start is None and plain.goal_end is None and plain.goal_closest is None
