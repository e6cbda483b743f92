"""Privileged-state policy: the pipeline's ceiling, through the same training and rollout code.

A small MLP from the privileged state (`hirt_jax.data.state_keys`: end effector, finger
opening, target position; for push and pick_place the block and goal positions instead,
state_dim 10) and an instruction embedding to the expert's action. It implements the
Models API of docs/ARCHITECTURE.md, so `train_lib.train` trains it and `evaluate` rolls it
out like HiRT; its per-step input is the "state" view:

  latent = vlm_latent(cfg, params, image, tokens)       # image ignored; int32 [B,L] -> f32 [B, latent_dim]
  dxyz, grip = policy_action(cfg, params, frames, mask, latent)
                                                        # f32 [B,T,F] (metres), bool [B,T] -> f32 [B,3], [B]

The instruction embedding (mean of learned byte embeddings) lets one model serve several
task families; the target itself comes from the state, so no grounding is learned here.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from hirt_jax import text as _text

STATE_SCALE = 10.0  # metres -> decimetres: inputs of order 1


@dataclasses.dataclass(frozen=True)
class StatePolicyConfig:
    preset: str = "mlp"
    variant: str = "state"
    hidden: int = 256
    depth: int = 3
    latent_dim: int = 32
    state_dim: int = 7  # ee_pos 3 + finger_width 1 + target_pos 3 (push, pick_place: 10)
    max_text_len: int = 64
    context_len: int = 1
    compute_dtype: str = "float32"
    # The goal features (every feature after ee_pos and finger_width) rounded to a grid of
    # this many metres, in training and rollout alike (0 = exact): a stand-in for a
    # perception that localises the objects only this well; the gripper stays exact.
    goal_grid_m: float = 0.0

    async_sampling = True
    aux_target = False
    vlm_every_step = False
    policy_inputs = ("state",)

    def validate(self) -> "StatePolicyConfig":
        for name in ("hidden", "depth", "latent_dim", "state_dim", "max_text_len", "context_len"):
            if getattr(self, name) < 1:
                raise ValueError(f"StatePolicyConfig.{name}={getattr(self, name)} must be >= 1")
        if not 0.0 <= self.goal_grid_m < 1.0:
            raise ValueError(f"StatePolicyConfig.goal_grid_m={self.goal_grid_m} must be in [0, 1) m")
        if self.compute_dtype != "float32":
            raise ValueError("StatePolicyConfig.compute_dtype: only float32")
        return self


def get_config(preset: str = "mlp", variant: str = "state", **overrides) -> StatePolicyConfig:
    if preset != "mlp" or variant != "state":
        raise ValueError(f"state policy: preset 'mlp', variant 'state' (got {preset!r}, {variant!r})")
    names = [f.name for f in dataclasses.fields(StatePolicyConfig)]
    bad = [k for k in overrides if k not in names or k in ("preset", "variant")]
    if bad:
        raise ValueError(f"unknown config field {bad[0]!r}; valid: {names[2:]}")
    return StatePolicyConfig(**overrides).validate()


class _Instruction(nn.Module):
    latent_dim: int

    @nn.compact
    def __call__(self, tokens):  # int32 [B, L] -> f32 [B, latent_dim]
        emb = nn.Embed(_text.VOCAB_SIZE, 32, name="embed")(tokens)
        m = (tokens != _text.PAD_ID)[..., None].astype(emb.dtype)
        pooled = (emb * m).sum(1) / jnp.maximum(m.sum(1), 1.0)
        return jnp.tanh(nn.Dense(self.latent_dim, name="proj")(pooled))


class _MLP(nn.Module):
    hidden: int
    depth: int

    @nn.compact
    def __call__(self, state, latent):  # f32 [B, F], [B, Dz] -> [B, 4]
        x = jnp.concatenate([state * STATE_SCALE, latent], -1)
        for i in range(self.depth):
            x = nn.gelu(nn.Dense(self.hidden, name=f"fc{i}")(x))
        return nn.Dense(4, name="out")(x)


def init_params(cfg: StatePolicyConfig, key: jax.Array) -> dict:
    k1, k2 = jax.random.split(key)
    tokens = jnp.ones((1, cfg.max_text_len), jnp.int32)
    vlm = _Instruction(cfg.latent_dim).init(k1, tokens)["params"]
    pol = _MLP(cfg.hidden, cfg.depth).init(k2, jnp.zeros((1, cfg.state_dim)), jnp.zeros((1, cfg.latent_dim)))["params"]
    return {"vlm": vlm, "policy": pol}


def vlm_latent(
    cfg: StatePolicyConfig, params: Any, image: jax.Array, tokens: jax.Array, qformer_tokens: jax.Array | None = None
) -> jax.Array:
    """image ignored; tokens int32 [B, L] -> f32 [B, latent_dim]."""
    del image, qformer_tokens
    return _Instruction(cfg.latent_dim).apply({"params": params["vlm"]}, tokens)


def policy_action(
    cfg: StatePolicyConfig, params: Any, frames: jax.Array, frame_mask: jax.Array, latent: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """frames f32 [B, T, state_dim] (the newest step last), frame_mask ignored (the newest
    step is always valid) -> (dxyz f32 [B, 3] normalised, grip logit f32 [B])."""
    del frame_mask
    out = _MLP(cfg.hidden, cfg.depth).apply({"params": params["policy"]}, perceived_state(cfg, frames[:, -1]), latent)
    return out[:, :3], out[:, 3]


def perceived_state(cfg: StatePolicyConfig, state: jax.Array) -> jax.Array:
    """f32 [B, state_dim] -> the same with the goal features (after ee_pos 3 and finger_width
    1) rounded to the `goal_grid_m` grid (unchanged when it is 0)."""
    state = state.astype(jnp.float32)
    if cfg.goal_grid_m == 0:
        return state
    g = cfg.goal_grid_m
    return jnp.concatenate([state[:, :4], jnp.round(state[:, 4:] / g) * g], -1)


def trainable_mask(cfg: StatePolicyConfig, params: Any) -> dict:
    """Everything trains."""
    return jax.tree_util.tree_map(lambda _: True, params)
