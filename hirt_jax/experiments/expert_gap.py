"""Where does a policy leave the expert's path? Its own rollout, the expert asked at every state.

    python -m hirt_jax.experiments.expert_gap --ckpt RUN --task push [--episodes 32] [--out FILE.npz]

The checkpoint's policy drives the env (interval k = 1, selection seeds, seen split); at every
tick the task's scripted expert is also run on the visited state, with its own phase machine
(`TaskFamily.expert`, re-planned from the state as in the demos), and its action is logged
beside the policy's. Behaviour cloning only ever sees the expert's states; this shows what
the expert would do in the policy's. Per expert phase (the expert state's first entry, for
the families whose experts are phase machines): ticks spent there, the mean |Δxyz| of the
expert's and the policy's actions and the mean absolute difference per axis (mm), and how
often the gripper commands disagree. For families with a goal analysis (push, pick_place:
`TaskFamily.goal_points`), also where each episode took its object: how far it moved, the
cosine between that displacement and the start-to-goal direction, and the closest the object
came to its goal. Only ticks before an episode's success count.

Prints a table and one JSON line; `--out FILE.npz` also writes every tick's arrays.
"""

from __future__ import annotations

import argparse
import json
import sys

from envs_mjx import runtime

runtime.setup()
import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import dataset
from hirt_jax import evaluate as EV
from hirt_jax import rollout as R


def rollout_with_expert(
    env, vlm_fn, policy_fn, views, context, tokens, keys, env_fns=None, expert_drives: bool = False
) -> dict:
    """Runs policy_fn(frames, mask, latent) -> action [B,4] in env for env.episode_length
    ticks from vmap(env.reset)(keys) (uint32 [B,2]), the VLM on every tick's front frame,
    and env.expert on every visited state. Returns numpy arrays with a leading tick axis N:
    act_policy / act_expert f32 [N,B,4], phase int32 [N,B] (-1 where the expert state has no
    phase), alive bool [N,B] (not yet succeeded before the tick), success bool [B], and the
    privileged state of every tick as state_<key> [N,B,...]. env_fns: the env's batched
    (reset, step) if already compiled (default: jit(vmap(env.reset)), jit(vmap(env.step)));
    expert_drives: apply the expert's actions instead (the reference: the expert's own path)."""
    reset, step = env_fns or (jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step)))
    expert = jax.jit(jax.vmap(env.expert))
    act = jax.jit(lambda frames, mask, image, tok: policy_fn(frames, mask, vlm_fn(image, tok)))
    history = jax.jit(lambda frames, mask, obs: R.push_frame(frames, mask, R.policy_image(obs, views)))

    st = reset(keys)
    frames, mask = R.init_history(R.policy_image(st.obs, views), context)
    es = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (keys.shape[0],) + jnp.shape(x)), env.expert_init())
    logs = {"act_policy": [], "act_expert": [], "phase": [], "alive": []}
    states = []
    for _ in range(env.episode_length):
        a_p = act(frames, mask, st.obs["front"], tokens)
        a_e, es = expert(st.obs["state"], es)
        phase = es[0] if isinstance(es, tuple) else jnp.full(keys.shape[0], -1)
        logs["act_policy"].append(np.asarray(a_p, np.float32))
        logs["act_expert"].append(np.asarray(a_e, np.float32))
        logs["phase"].append(np.asarray(phase, np.int32))
        logs["alive"].append(~np.asarray(st.success))
        states.append(jax.tree_util.tree_map(np.asarray, st.obs["state"]))
        st = step(st, a_e if expert_drives else a_p)
        frames, mask = history(frames, mask, st.obs)
    out = {k: np.stack(v) for k, v in logs.items()}
    out["success"] = np.asarray(st.success)
    for k in states[0]:
        out[f"state_{k}"] = np.stack([s[k] for s in states])
    return out


def phase_table(out: dict) -> list[dict]:
    """Per expert phase (alive ticks only): ticks, |Δxyz| of expert and policy (mm, mean over
    ticks), mean |policy - expert| per axis (mm), gripper disagreement (fraction)."""
    rows = []
    alive = out["alive"]
    for p in np.unique(out["phase"][alive]):
        m = alive & (out["phase"] == p)
        ae, ap = out["act_expert"][m], out["act_policy"][m]
        rows.append(
            {
                "phase": int(p),
                "ticks": int(m.sum()),
                "expert_mm": round(float(np.linalg.norm(ae[:, :3], axis=-1).mean() * 1e3), 1),
                "policy_mm": round(float(np.linalg.norm(ap[:, :3], axis=-1).mean() * 1e3), 1),
                "abs_diff_xyz_mm": [round(float(v), 1) for v in np.abs(ap[:, :3] - ae[:, :3]).mean(0) * 1e3],
                "grip_disagree": round(float(((ap[:, 3] > 0.5) != (ae[:, 3] > 0.5)).mean()), 3),
            }
        )
    return rows


def object_paths(out: dict, goal_points) -> list[dict] | None:
    """Per episode, for tasks with a goal analysis: start distance of the object to its goal,
    how far the object moved (start to end, m), the cosine of that displacement with the
    start-to-goal direction, and the closest the object came to its goal (m)."""
    state = {k[len("state_") :]: v for k, v in out.items() if k.startswith("state_")}
    points = goal_points(state)  # (object [N,B,3], goal [N,B,3], other goals [N,B,n,3]) or None
    if points is None:
        return None
    obj, goal, _ = points
    obj, goal = np.asarray(obj)[..., :2], np.asarray(goal)[..., :2]
    to_goal = goal[0] - obj[0]
    moved = obj[-1] - obj[0]
    dist = np.linalg.norm(obj - goal, axis=-1)
    rows = []
    for b in range(obj.shape[1]):
        m = np.linalg.norm(moved[b])
        cos = float(moved[b] @ to_goal[b] / (m * np.linalg.norm(to_goal[b]))) if m > 1e-4 else 0.0
        rows.append(
            {
                "success": bool(out["success"][b]),
                "start_m": round(float(dist[0, b]), 3),
                "moved_m": round(float(m), 3),
                "cos_to_goal": round(cos, 2),
                "closest_m": round(float(dist[:, b].min()), 3),
            }
        )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="a run directory written by train.py")
    p.add_argument("--task", required=True, help="one task of the run, e.g. push")
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--which", default="best", help="checkpoint: best, latest or a step")
    p.add_argument("--out", default=None, help="also write every tick's arrays to this .npz")
    p.add_argument("--expert-drives", action="store_true", help="apply the expert's actions (its own path)")
    a = p.parse_args(argv)
    try:
        if a.episodes < 1:
            raise EV.EvalError(f"--episodes {a.episodes}: want >= 1")
        agent = EV.load_agent(a.ckpt, a.which)
        if not callable(agent.policy) or isinstance(agent.policy, (R.ChunkedPolicy, R.ExpertPolicy)):
            raise EV.EvalError(f"{a.ckpt}: expert_gap needs a single-action policy (no action chunks)")
        env = EV.build_envs(EV._default_env_factory(agent.env_config), [a.task], "seen")[a.task]
    except EV.EvalError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    seeds = EV.episode_seeds(a.episodes, 0, "selection")
    keys = dataset.episode_keys(seeds)
    tokens = jnp.asarray(EV.instruction_tokens(agent, EV.episode_instructions(env, keys, seeds)))
    out = rollout_with_expert(
        env, agent.vlm_fn, agent.policy, agent.views, agent.context, tokens, keys, expert_drives=a.expert_drives
    )
    phases = phase_table(out)
    paths = object_paths(out, env.goal_points)
    n_ok = int(out["success"].sum())
    who = "the expert" if a.expert_drives else "the policy"
    print(f"{a.task}: {n_ok}/{a.episodes} succeeded, {who} driving (selection seeds, k = 1)")
    print("phase  ticks  |expert| mm  |policy| mm  |policy - expert| x / y / z mm  gripper disagree")
    for r in phases:
        dx, dy, dz = r["abs_diff_xyz_mm"]
        print(
            f"{r['phase']:>5}  {r['ticks']:>5}  {r['expert_mm']:>11}  {r['policy_mm']:>11}  "
            f"{dx:>9} / {dy} / {dz}  {r['grip_disagree']:>16}"
        )
    summary = {"task": a.task, "episodes": a.episodes, "expert_drives": a.expert_drives, "successes": n_ok}
    summary["phases"] = phases
    if paths is not None:
        fail = [r for r in paths if not r["success"]]
        if fail:
            summary["failed_objects"] = {
                "episodes": len(fail),
                "median_moved_m": float(np.median([r["moved_m"] for r in fail])),
                "moved_past_start_distance": sum(r["moved_m"] > r["start_m"] for r in fail),
                "towards_goal_cos_gt_0.7": sum(r["cos_to_goal"] > 0.7 for r in fail),
                "median_closest_m": float(np.median([r["closest_m"] for r in fail])),
            }
            print("failed episodes' objects:", json.dumps(summary["failed_objects"]))
        summary["episodes_detail"] = paths
    print(json.dumps(summary))
    if a.out:
        np.savez_compressed(a.out, **out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
