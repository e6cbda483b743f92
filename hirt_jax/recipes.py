"""Named training recipes: everything `python train.py --recipe NAME` does, in one place.

A recipe names the demos it records when they are missing (tasks, episodes per task, image
size, DART noise, the front camera's pose), the model (Models API, preset, variant, config
overrides), the training (steps, batch, TrainConfig overrides) and the final evaluation
(episodes per task, VLM refresh intervals). `train.py` flags and `--set KEY=VALUE` override
any part; Python code gets the same run from `get_recipe(name)` (see `Recipe.configs`).

    from hirt_jax import recipes, train_config
    r = recipes.get_recipe("cpu")
    mcfg, tcfg = r.configs(train_config.model_api(r.model_api))

Measured success and wall time of each recipe: docs/RESULTS.md.
"""

from __future__ import annotations

import dataclasses
import os

# The CPU recipe's policy CNN for 32 px images: one stride-2 stage less than the tiny
# preset's, so the feature map stays 4 x 4.
_STAGES_32PX = "[[1,3,1,8,1],[3,3,2,16,1],[3,3,2,24,1],[3,3,1,32,1]]"
# The GPU recipe's policy CNN for 64 px images: the tiny preset's stages with the first one at
# stride 1, so the feature map is 8 x 8 (64 cell tokens per camera, 128 with both), and the
# other three expanding 4x instead of 3x (the setting measured, docs/RESULTS.md).
_STAGES_64PX_8X8 = "[[1,3,1,8,1],[4,3,2,16,1],[4,3,2,24,1],[4,3,1,32,1]]"


# Model fields a variant fixes itself (HiRT-IC: a 1-frame context; Vanilla-VLA, which has no
# fast policy, one frame), which a recipe's own overrides leave to it; a user's --set of them
# still goes through (and is refused where the variant forbids it).
VARIANT_FIELDS = {"hirt-ic": ("policy.context_len",), "vanilla-vla": ("policy.context_len",)}


@dataclasses.dataclass(frozen=True)
class Recipe:
    """One complete training setup. `model_sets` and `train_sets` are `train_config.make_configs`
    overrides ("key=value") of the model config (e.g. policy.context_len=2) and of the
    TrainConfig (e.g. lr_policy=1e-3). `model_sets` apply only to the recipe's own model API
    and preset, so they also hold the training settings that need its model (the auxiliary
    target loss's weight goes with its head)."""

    name: str
    summary: str
    tasks: tuple[str, ...]
    episodes_per_task: int | str  # or per family, "1000,push=4000" (envs_mjx.tasks.episode_counts)
    image_size: int
    action_noise: float = 0.0
    front_view: str = "scene"  # envs_mjx.env.EnvConfig.front_view of the recorded demos
    record_batch: int = 64
    model_api: str = "hirt_jax.models"
    preset: str = "tiny"
    variant: str = "hirt"
    model_sets: tuple[str, ...] = ()
    train_sets: tuple[str, ...] = ()
    steps: int = 700
    batch_size: int = 16
    eval_episodes: int = 32
    eval_intervals: tuple[int, ...] = (1, 4)

    @property
    def data_dir(self) -> str:
        """Where `train.py --recipe NAME` records (and finds) this recipe's demos."""
        return os.path.join("demos", self.name)

    def data_dir_for(self, tasks, all_tasks=()) -> str:
        """Where `train.py --recipe NAME --tasks ...` records its demos: `data_dir` for the
        recipe's own tasks, else demos/NAME-all (every family of `all_tasks`) or
        demos/NAME-<the tasks, sorted, joined by '+'>."""
        tasks = sorted(tasks)
        if tasks == sorted(self.tasks):
            return self.data_dir
        tag = "all" if all_tasks and tasks == sorted(all_tasks) else "+".join(t.replace("/", "-") for t in tasks)
        return os.path.join("demos", f"{self.name}-{tag}")

    def model_sets_for(self, variant: str) -> tuple[str, ...]:
        """The recipe's model overrides that apply to `variant` (`VARIANT_FIELDS` left out)."""
        fixed = VARIANT_FIELDS.get(variant, ())
        return tuple(s for s in self.model_sets if s.split("=", 1)[0] not in fixed)

    def configs(self, api, variant: str | None = None, sets=(), **train_kwargs):
        """(model config, TrainConfig) of this recipe; `sets` and `train_kwargs` win."""
        from hirt_jax import train_config

        variant = variant or self.variant
        kw = {"steps": self.steps, "batch_size": self.batch_size, **train_kwargs}
        return train_config.make_configs(
            api, self.preset, variant, [*self.model_sets_for(variant), *self.train_sets, *sets], **kw
        )


RECIPES: dict[str, Recipe] = {
    r.name: r
    for r in (
        Recipe(
            name="cpu",
            summary="the main job on a 2-core CPU, 10 to 20 minutes cold by the host: HiRT tiny at 32 px with a "
            "2-frame context, FiLM after the stem too and the auxiliary target loss, the VLM base frozen "
            "without LoRA (its pooling and projection train at 1e-3), reach + button, 384 demos per task, "
            "4,000 steps (at 0.08 to 0.15 s a step: record 1.5 to 4 min, train 6 to 12 min, evaluate ~2 min)",
            tasks=("reach", "button"),
            episodes_per_task=384,
            image_size=32,
            model_sets=(
                f"policy.stages={_STAGES_32PX}",
                "vit.image_size=32",
                "policy.context_len=2",
                "policy.use_front=true",
                "lora.rank=0",
                "policy.stem_film=true",
                "policy.aux_target=true",
                "aux_target_weight=0.3",
            ),
            train_sets=(
                "lr_policy=1e-3",
                "lr_vlm=1e-3",
                "warmup_steps=50",
                "aug_shift=2",
                "val_every=500",
                "log_every=50",
            ),
            steps=4000,
            batch_size=32,
            eval_episodes=32,
            eval_intervals=(1, 4),
        ),
        Recipe(
            name="gpu",
            summary="one H100/H200: HiRT tiny at 64 px on reach, button and push, 1,000 demos per task "
            "and 4,000 of push, an 8 x 8 policy feature map with FiLM after the stem too and the auxiliary "
            "target loss, the VLM base frozen without LoRA (its pooling and projection train at 1e-3), "
            "16,000 steps x 256 (on one H200: record ~2.5 min, train ~10.5 min)",
            tasks=("reach", "button", "push"),
            episodes_per_task="1000,push=4000",
            image_size=64,
            record_batch=500,
            model_sets=(
                "policy.use_front=true",
                "lora.rank=0",
                f"policy.stages={_STAGES_64PX_8X8}",
                "policy.max_spatial_tokens=128",
                "policy.stem_film=true",
                "policy.aux_target=true",
                "aux_target_weight=0.3",
            ),
            train_sets=(
                "lr_policy=1e-3",
                "lr_vlm=1e-3",
                "warmup_steps=200",
                "aug_shift=4",
                "val_every=500",
                "log_every=100",
                "keep_last=16",
            ),
            steps=16000,
            batch_size=256,
            eval_episodes=64,
            eval_intervals=(1, 2, 4, 6, 8),
        ),
        Recipe(
            name="state",
            summary="the pipeline's ceiling: an MLP on the privileged state (target given), "
            "reach + button, ~2 min of training on a 2-core CPU",
            tasks=("reach", "button"),
            episodes_per_task=256,
            image_size=16,
            model_api="hirt_jax.models.state_policy",
            preset="mlp",
            variant="state",
            train_sets=("lr_policy=3e-3", "warmup_steps=100", "weight_decay=0.0", "val_every=500", "log_every=100"),
            steps=3000,
            batch_size=256,
            eval_episodes=64,
            eval_intervals=(1,),
        ),
    )
}


def get_recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)}")
    return RECIPES[name]
