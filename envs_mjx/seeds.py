"""The three disjoint episode-seed ranges: demos, model selection and reporting.

    demos      [0, 1_000_000)           recorded demonstrations (`envs_mjx.record`)
    reporting  [1_000_000, 2_000_000)   the numbers a result table reports
    selection  [2_000_000, 3_000_000)   choosing settings, checkpoints and recipes

Evaluation episode i of evaluation seed s (0 <= s < EVAL_SEEDS) in a range uses
`base + EVAL_SEED_STRIDE * s + i` with i < EVAL_SEED_STRIDE, so no evaluation episode can
be a demo episode, and settings chosen on selection seeds are never scored on them.
An episode's PRNG key is `jax.random.PRNGKey(seed)` (`envs_mjx.dataset.episode_keys`).
"""

from __future__ import annotations

import numpy as np

DEMO_SEED_BASE = 0
DEMO_SEED_END = 1_000_000
EVAL_SEED_STRIDE = 100_000
EVAL_SEEDS = 10  # evaluation seeds per range: 10 x 100_000 episodes
RANGES = {"reporting": 1_000_000, "selection": 2_000_000}
EVAL_SEED_BASE = RANGES["reporting"]  # the lowest evaluation seed (meta.json "eval_seed_base")
PURPOSES = tuple(RANGES)


class SeedError(ValueError):
    """A seed request outside its range (message is one line)."""


def check_demo_seeds(seed_base: int, attempts: int) -> None:
    """Raise SeedError unless demo attempts seed_base .. seed_base + attempts - 1 stay in the
    demo range."""
    if isinstance(seed_base, bool) or not isinstance(seed_base, (int, np.integer)) or seed_base < 0:
        raise SeedError(f"demo seed base must be an integer >= 0, got {seed_base!r}")
    if seed_base + attempts > DEMO_SEED_END:
        raise SeedError(
            f"demo seeds {seed_base} .. {seed_base + attempts - 1} leave the demo range "
            f"[0, {DEMO_SEED_END}); lower --seed-base or record fewer episodes"
        )


def eval_seeds(episodes: int, seed: int = 0, purpose: str = "reporting") -> np.ndarray:
    """int64 [episodes]: the episode seeds of evaluation seed `seed` in the `purpose` range."""
    if purpose not in RANGES:
        raise SeedError(f"unknown seed range {purpose!r}; choose one of {', '.join(PURPOSES)}")
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise SeedError(f"episodes must be an integer >= 1, got {episodes!r}")
    if episodes > EVAL_SEED_STRIDE:
        raise SeedError(f"at most {EVAL_SEED_STRIDE} episodes per setting, got {episodes}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < EVAL_SEEDS:
        raise SeedError(f"evaluation seed must be an integer in [0, {EVAL_SEEDS}), got {seed!r}")
    return RANGES[purpose] + EVAL_SEED_STRIDE * int(seed) + np.arange(episodes, dtype=np.int64)


def purpose_of(episode_seed: int) -> str:
    """'demos', 'reporting' or 'selection': the range an episode seed belongs to."""
    if DEMO_SEED_BASE <= episode_seed < DEMO_SEED_END:
        return "demos"
    for name, base in RANGES.items():
        if base <= episode_seed < base + EVAL_SEEDS * EVAL_SEED_STRIDE:
            return name
    raise SeedError(f"episode seed {episode_seed} is in no seed range")
