"""Evaluate your own policy in the batched envs: a hand-written controller as the fast system.

    python examples/own_policy.py                      # reach, 32 episodes, selection seeds

The fast policy here reads the privileged state (end effector, finger opening, target
position) and steps straight at the target; a real one reads camera frames
(views=("wrist", "front")) and the latent of its slow system (vlm_fn), which `evaluate_agent`
refreshes every k ticks with a latency of d ticks: see `hirt_jax.harness`.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from envs_mjx import runtime  # noqa: E402

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax.numpy as jnp  # noqa: E402

from hirt_jax import harness  # noqa: E402


def step_to_target(frames, mask, latent):
    """frames float32 [B, T, 7] = (ee_pos 3, finger_width 1, target_pos 3) -> action [B, 4]."""
    del mask, latent
    s = frames[:, -1]
    dxyz = jnp.clip(s[:, 4:7] - s[:, 0:3], -0.02, 0.02)
    return jnp.concatenate([dxyz, jnp.zeros_like(dxyz[:, :1])], axis=-1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["reach"])
    p.add_argument("--episodes", type=int, default=32)
    a = p.parse_args(argv)
    agent = harness.make_agent(step_to_target, name="step-to-target", views=("state",), env_config={"render": False})
    records = harness.evaluate_agent(
        agent, a.tasks, episodes=a.episodes, batch_size=a.episodes, seed_range="selection", log=lambda *x: None
    )
    for r in records:
        print(f"{r['task']:10s} {r['successes']}/{r['episodes']} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
