"""Latency-aware evaluation of the scripted expert: does a VLM-every-step controller lose on
moving targets? (the paper's real-world dynamic experiment, subsection "Performance on real-world
dynamic manipulation tasks", table tab:dynamics.)

The scripted expert (privileged state, no learning) is the decision-maker; it acts through
the same rollout path as a checkpoint (`hirt_jax.rollout.expert_policy`), on the static
`Schedule` that `hirt_jax.evaluate` builds for `--latency-mode` (see rollout.py's docstring):

    none        one action per tick (the ideal simulation setting)
    in-turn k   VLM then policy on one device: a VLM call takes ceil((T_vlm+T_pol)/ctrl_dt)
                ticks during which the previous action is held; other calls ceil(T_pol/ctrl_dt)
    parallel k  VLM beside the policy: latent d = ceil(T_vlm/ctrl_dt) ticks stale, policy
                every ceil(T_pol/ctrl_dt) ticks

Default timings (VLM 230 ms, policy 15 ms, ctrl_dt 50 ms) are chosen to reproduce the
paper's 4.1 Hz for a VLM-every-step policy: 1 / (230 + 15) ms = 4.08 Hz (Table 1, Vanilla-
VLA; HiRT: 9.8 Hz). The paper gives no per-module times; these are our assumption.

Compile cost: one jit per task (not per schedule). The schedule's per-tick arrays are passed
as jit *arguments* (scanned xs; the conds' predicates stay unbatched scalars), the latent
ring is sized for the largest schedule; everything else is `rollout_from_state` itself.
`--hold spread` (a diagnostic, NOT the project's semantics): the expert's Δxyz of a call is
divided by the number of ticks that action stays applied (from the schedule's release
ticks), so a slow call moves the arm once by the Δ it decided, spread over its hold, instead
of re-applying Δ every tick (the env integrates a held Δ: ee_target += Δ per tick). With
`--hold repeat` (default) the divisor is 1.0 everywhere, which is bit-identical to the plain
rollout. Both run in the same jit.

`--check-eval` reruns one cell through `hirt_jax.evaluate.evaluate` (the eval.py path:
`eval.py --expert --latency-mode in-turn --vlm-ms 230 --policy-ms 15`) and asserts that the
results are identical.

    python bench/latency_dynamic.py [--episodes 64] [--tasks dynamic_reach dynamic_pick reach]
        [--vlm-ms 230 --policy-ms 15 --time-scale 1] [--check-eval] [--out FILE.json]

Physics only (EnvConfig(render=False): images are zeros; the expert reads obs["state"]).
Prints a table (success, 95% Wilson CI, mean steps to success, ticks per action) and JSON.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import jax.numpy as jnp
import numpy as np

from hirt_jax import evaluate as E
from hirt_jax import rollout as R
from hirt_jax import speed

SETTINGS = (("none", 1), ("in-turn", 1), ("in-turn", 6), ("in-turn", 8), ("parallel", 1))


class _ArgSchedule:
    """Duck-typed Schedule for rollout_from_state: ring size static, per-tick arrays traced."""

    def __init__(self, n_slots: int, xs: dict):
        self.n_slots, self._xs = n_slots, xs

    def xs(self):
        return self._xs


def schedule(mode: str, k: int, n: int, vlm_ms: float, pol_ms: float, ctrl_dt: float, time_scale: float) -> R.Schedule:
    """Exactly the schedule hirt_jax.evaluate.evaluate builds for these arguments."""
    if mode == "none":
        return R.Schedule.ideal(n, k, 0)
    return R.Schedule.latency_aware(n, k, vlm_ms / 1e3, pol_ms / 1e3, ctrl_dt=ctrl_dt, mode=mode, time_scale=time_scale)


def action_holds(sch: R.Schedule) -> np.ndarray:
    """float32 [N]: entry n = ticks that policy call n's action stays applied (release n to
    release n+1 or the episode end); 1.0 for calls never released."""
    n = sch.length
    rel = np.flatnonzero(sch.release)
    out = np.ones(n, np.float32)
    out[: len(rel)] = np.diff(np.append(rel, n))
    return out


def spread_policy(policy: R.Policy, holds) -> R.Policy:
    """Wraps a Policy: Δxyz of call n divided by holds[n] (grip unchanged)."""

    def init(state):
        return (jnp.zeros(state.success.shape[0], jnp.int32), policy.init(state))

    def act(carry, state, frames, mask, latent):
        n, inner = carry
        a, inner = policy.act(inner, state, frames, mask, latent)
        h = holds[jnp.minimum(n, holds.shape[0] - 1)][:, None]
        return jnp.concatenate([a[:, :3] / h, a[:, 3:]], -1), (n + 1, inner)

    return R.Policy(init, act)


def run_task(env, task, settings, episodes, seed, vlm_ms, pol_ms, ctrl_dt, time_scale, log, holds_modes=("repeat",)):
    n = int(env.episode_length)
    seeds = E.episode_seeds(episodes, seed)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds % (2**32), jnp.uint32))
    tokens = jnp.zeros((episodes, 8), jnp.int32)  # the expert's null VLM ignores the text
    scheds = [schedule(m, k, n, vlm_ms, pol_ms, ctrl_dt, time_scale) for m, k in settings]
    n_slots = max(s.n_slots for s in scheds)
    expert = R.expert_policy(env)

    @jax.jit
    def run(keys, xs, holds):
        st0 = jax.vmap(env.reset)(keys)
        return R.rollout_from_state(
            env, R.null_vlm, spread_policy(expert, holds), st0, tokens, _ArgSchedule(n_slots, xs), context=1
        )

    out = []
    for hold, ((mode, k), sch) in [(h, ms) for h in holds_modes for ms in zip(settings, scheds)]:
        holds = action_holds(sch) if hold == "spread" else np.ones(n, np.float32)
        t0 = time.perf_counter()
        res = jax.device_get(run(keys, sch.xs(), jnp.asarray(holds)))
        wall = time.perf_counter() - t0
        succ, steps = np.asarray(res.success), np.asarray(res.steps)
        s = int(succ.sum())
        lo, hi = E.wilson_interval(s, episodes)
        rec = {
            "task": task,
            "hold": hold,
            "mode": mode,
            "interval": k,
            "vlm_delay_ticks": int(sch.vlm_delay),
            "episodes": episodes,
            "successes": s,
            "rate": s / episodes,
            "ci_low": lo,
            "ci_high": hi,
            "mean_steps": float(steps[succ].mean()) if s else None,
            "episode_length": n,
            "policy_calls_per_episode": int(res.n_policy),
            "vlm_calls_per_episode": int(res.n_vlm),
            "ticks_per_action": n / int(res.n_policy),
            "call_ticks_first": list(sch.call_ticks[:8]),
            "hz_in_turn_continuous": speed.effective_hz(pol_ms * time_scale, vlm_ms * time_scale, k, "in-turn")
            if mode == "in-turn"
            else None,
            "seed_first": int(seeds[0]),
            "wall_s": wall,
            "_success": succ.tolist(),
            "_steps": steps.tolist(),
        }
        out.append(rec)
        log(
            f"[latency] {task:14s} {hold:6s} {mode:8s} k={k}: {s}/{episodes} [{lo:.2f}, {hi:.2f}] "
            f"steps {rec['mean_steps']} ticks/action {rec['ticks_per_action']:.2f} ({wall:.1f}s)"
        )
    return out


def table(records) -> str:
    head = (
        f"{'task':14s} {'hold':6s} {'mode':8s} {'k':>2s} {'d':>2s} {'ticks/act':>9s} {'success':>9s} "
        f"{'95% Wilson CI':>14s} {'mean steps':>10s}"
    )
    lines = [head, "-" * len(head)]
    for r in records:
        ms = "-" if r["mean_steps"] is None else f"{r['mean_steps']:.1f}"
        lines.append(
            f"{r['task']:14s} {r['hold']:6s} {r['mode']:8s} {r['interval']:2d} {r['vlm_delay_ticks']:2d} "
            f"{r['ticks_per_action']:9.2f} {r['successes']:4d}/{r['episodes']:<4d} "
            f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}] {ms:>10s}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["dynamic_reach", "dynamic_pick", "reach"])
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--vlm-ms", type=float, default=230.0)
    p.add_argument("--policy-ms", type=float, default=15.0)
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument(
        "--hold",
        nargs="+",
        default=["repeat"],
        choices=("repeat", "spread"),
        help="repeat: the project's semantics; spread: diagnostic (see the docstring)",
    )
    p.add_argument("--render", action="store_true", help="render cameras too (slow; not needed)")
    p.add_argument(
        "--check-eval",
        action="store_true",
        help="rerun <first task> in-turn k=1 through hirt_jax.evaluate.evaluate and compare",
    )
    p.add_argument("--out", default=None, help="write the JSON here too")
    a = p.parse_args(argv)

    factory = E._default_env_factory({"render": bool(a.render)})
    ctrl_dt = factory.ctrl_dt
    t_start = time.perf_counter()
    records = []
    for task in a.tasks:
        env = factory(task, "seen")
        tc = time.perf_counter()
        records += run_task(
            env,
            task,
            SETTINGS,
            a.episodes,
            a.seed,
            a.vlm_ms,
            a.policy_ms,
            ctrl_dt,
            a.time_scale,
            lambda s: print(s, flush=True),
            tuple(a.hold),
        )
        print(f"[latency] {task}: {time.perf_counter() - tc:.0f}s incl. compile", flush=True)

    check = None
    if a.check_eval:
        task = a.tasks[0]
        ev = E.evaluate(
            None,
            tasks=[task],
            intervals=[1],
            episodes=a.episodes,
            seed=a.seed,
            latency_mode="in-turn",
            expert=True,
            time_scale=a.time_scale,
            timings_ms={"vlm_ms": a.vlm_ms, "policy_ms": a.policy_ms},
            batch_size=a.episodes,
            env_factory=factory,
        )[0]
        mine = next(
            r
            for r in records
            if r["task"] == task and r["hold"] == "repeat" and r["mode"] == "in-turn" and r["interval"] == 1
        )
        check = {
            "task": task,
            "evaluate_successes": ev["successes"],
            "bench_successes": mine["successes"],
            "evaluate_mean_steps": ev["mean_steps"],
            "bench_mean_steps": mine["mean_steps"],
            "evaluate_policy_calls": ev["policy_calls_per_episode"],
            "bench_policy_calls": mine["policy_calls_per_episode"],
        }
        check["identical"] = (
            check["evaluate_successes"] == check["bench_successes"]
            and check["evaluate_mean_steps"] == check["bench_mean_steps"]
            and check["evaluate_policy_calls"] == check["bench_policy_calls"]
        )
        print(f"[latency] evaluate() cross-check: {check}", flush=True)

    meta = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "vlm_ms": a.vlm_ms,
        "policy_ms": a.policy_ms,
        "time_scale": a.time_scale,
        "ctrl_dt": ctrl_dt,
        "episodes": a.episodes,
        "seed": a.seed,
        "split": "seen",
        "render": bool(a.render),
        "wall_s_total": time.perf_counter() - t_start,
        **speed.hardware_info(),
    }
    print(table(records))
    doc = {
        "meta": meta,
        "records": [{k: v for k, v in r.items() if not k.startswith("_")} for r in records],
        "per_episode": {
            f"{r['task']}|{r['hold']}|{r['mode']}|k{r['interval']}": {"success": r["_success"], "steps": r["_steps"]}
            for r in records
        },
        "check_eval": check,
    }
    print(json.dumps({"meta": doc["meta"], "records": doc["records"], "check_eval": check}))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(doc, f, indent=1)
    return 0 if (check is None or check["identical"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
