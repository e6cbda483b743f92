"""HiRT configs: frozen (hashable) dataclasses, presets and ``get_config``.

``cfg`` is static under jit: ``jax.jit(functools.partial(vlm_latent, cfg))``.

Overrides (``get_config(preset, variant, **overrides)``):
  * a top-level field: ``latent_dim=32``, ``compute_dtype="bfloat16"``;
  * a sub-config field with ``section__field``: ``vit__depth=1``, ``policy__context_len=3``;
  * a whole sub-config as a dict: ``lora={"rank": 8, "alpha": 16}``.
Unknown names and bad values raise ``ValueError`` naming the valid choices.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

from hirt_jax import text as _text

VARIANTS = ("hirt", "hirt-ic", "hirt-cd", "hirt-as", "vanilla-vla", "rt1")
PRESETS = ("tiny", "base", "instructblip-7b")
DTYPES = ("float32", "bfloat16", "float16")
DEPTHWISE_IMPLS = ("auto", "shifted", "grouped")
# Numeric fields that may be 0 (off / none); every other int must be >= 1 and every other
# float finite and > 0.
MAY_BE_ZERO = (
    "lora.rank",
    "lora.alpha",
    "policy.head_channels",
    "policy.num_layers",
    "policy.se_ratio",
    "policy.keypoints",
    "policy.chunk_decay",
    "policy.action_bins",
    "vit.depth",
    "qformer.num_layers",
    "lm.depth",
    "text_encoder.depth",
)


@dataclass(frozen=True)
class ViTConfig:
    """EVA-CLIP-style pre-LN ViT (InstructBLIP ``vision_model``)."""

    image_size: int = 64  # the VLM resizes its input image to this
    patch_size: int = 8
    width: int = 64
    depth: int = 2
    num_heads: int = 2
    mlp_dim: int = 256
    layer_norm_eps: float = 1e-6


@dataclass(frozen=True)
class QFormerConfig:
    """BERT-style Q-Former (InstructBLIP ``qformer`` + ``query_tokens``)."""

    width: int = 64
    num_layers: int = 2
    num_heads: int = 2
    mlp_dim: int = 256
    num_queries: int = 8
    cross_attention_frequency: int = 2
    vocab_size: int = _text.VOCAB_SIZE
    max_position: int = 128
    layer_norm_eps: float = 1e-12


@dataclass(frozen=True)
class LMConfig:
    """LLaMA/Vicuna-style decoder (RMSNorm, rotary, SwiGLU); no lm_head (unused)."""

    width: int = 128
    depth: int = 2
    num_heads: int = 4
    mlp_dim: int = 256
    vocab_size: int = _text.VOCAB_SIZE
    rms_eps: float = 1e-6
    rope_theta: float = 10000.0


@dataclass(frozen=True)
class LoRAConfig:
    """LoRA on attention + MLP projections of ViT, Q-Former and LM."""

    rank: int = 4  # 0 disables LoRA (no lora_* leaves are created)
    alpha: float = 8.0
    freeze_base: bool = True  # trainable_mask: base VLM weights frozen


@dataclass(frozen=True)
class MAPConfig:
    num_heads: int = 2
    mlp_dim: int = 256


@dataclass(frozen=True)
class TextEncoderConfig:
    """Small instruction encoder used by the ``rt1`` variant instead of the VLM."""

    width: int = 64
    depth: int = 1
    num_heads: int = 2
    mlp_dim: int = 128


# One MBConv stage: (expand_ratio, kernel, stride, out_channels, repeats).
Stage = tuple[int, int, int, int, int]


@dataclass(frozen=True)
class PolicyConfig:
    """Fast latent-conditioned policy: FiLM EfficientNet + transformer + MAP head."""

    stem_channels: int = 8
    stem_stride: int = 2  # the first conv's stride (1 keeps objects of a few pixels whole)
    # FiLM after the stem too (at the stem's resolution), so the conditioning can select
    # colour channels before any block mixes them; False: FiLM after each MBConv block only.
    stem_film: bool = False
    stages: tuple[Stage, ...] = ((1, 3, 1, 8, 1), (4, 3, 2, 16, 1), (4, 3, 2, 24, 1), (4, 3, 2, 32, 1))
    head_channels: int = 64  # final 1x1 conv; 0 = none
    se_ratio: float = 0.25
    gn_groups: int = 8  # GroupNorm groups (gcd with channels is used)
    token_dim: int = 64
    num_layers: int = 1  # transformer layers (0 = none)
    num_heads: int = 2
    mlp_dim: int = 128
    map_heads: int = 2
    map_mlp_dim: int = 128
    head_hidden: int = 128  # action MLP hidden width
    context_len: int = 6  # T frames
    use_front: bool = False  # frames carry [wrist, front] stacked on the channel axis
    max_spatial_tokens: int = 64  # size of the learned spatial position table
    # A linear head on the pooled feature that predicts the task's target position
    # (`data.aux_targets`: the named disc or button, push's goal, pick_place's plate; training
    # only: the loss term is train_lib's aux_target_weight; the rollout never reads it).
    aux_target: bool = False
    # Spatial-softmax keypoints (Levine et al. 2016): K > 0 replaces the feature map's h*w cell
    # tokens per view by K tokens, each the expected (x, y) of one learned 1x1-conv channel's
    # softmax over the map; 0 keeps the cell tokens.
    keypoints: int = 0
    # The MAP head's probe plus a projection of the latent (hirt/ic/as), so the pooling's
    # attention over the visual tokens depends on the instruction; False: a learned constant.
    latent_query: bool = False
    # Action chunking (ACT, Zhao et al. 2023; beyond the paper): the head predicts the next C
    # actions and the rollout executes their temporal ensemble (`rollout.ChunkedPolicy`: at
    # each tick the mean of every live chunk's prediction for it, weighted exp(-chunk_decay *
    # age in ticks)). 1: the paper's single action.
    action_chunk: int = 1
    chunk_decay: float = 0.0
    # A binned Δxyz head (beyond the paper, whose head regresses it with an MSE loss): K > 0
    # predicts, per axis, logits over K bins spanning [-action_bin_range, action_bin_range]
    # normalised units (targets outside fall in the end bins), trained by cross-entropy; the
    # action is the most likely bin's centre, so a multimodal choice is not averaged. 0: the
    # paper's regression.
    action_bins: int = 0
    action_bin_range: float = 3.0
    # How the MBConv blocks' depthwise convolutions run (`film_cnn.DepthwiseConv`): 'auto'
    # (k x k shifted multiply-adds on the CPU, XLA's grouped convolution elsewhere),
    # 'shifted' or 'grouped'. The same parameters and values either way; speed only.
    depthwise: str = "auto"


@dataclass(frozen=True)
class HiRTConfig:
    preset: str = "tiny"
    variant: str = "hirt"
    vit: ViTConfig = field(default_factory=ViTConfig)
    qformer: QFormerConfig = field(default_factory=QFormerConfig)
    lm: LMConfig = field(default_factory=LMConfig)
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    vlm_map: MAPConfig = field(default_factory=MAPConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    latent_dim: int = 64
    # Tokens per instruction (byte-level: BOS + bytes + EOS). Must hold the longest
    # instruction of the task suite whole (59 tokens; tests/test_text_lengths.py).
    max_text_len: int = 64
    compute_dtype: str = "float32"
    param_dtype: str = "float32"

    # ---- variant-derived properties (read by data / train / rollout) ----
    @property
    def uses_vlm(self) -> bool:
        """False for ``rt1`` (vlm_latent is then a text encoder that ignores the image)."""
        return self.variant != "rt1"

    @property
    def context_len(self) -> int:
        """T, number of wrist frames policy_action expects."""
        return self.policy.context_len

    @property
    def vlm_every_step(self) -> bool:
        """True for ``vanilla-vla``: the rollout must refresh the latent each step."""
        return self.variant == "vanilla-vla"

    @property
    def async_sampling(self) -> bool:
        """Training data flag: VLM frame drawn at random inside the window (False: latest)."""
        return self.variant != "hirt-as"

    @property
    def has_fast_policy(self) -> bool:
        return self.variant != "vanilla-vla"

    @property
    def use_cross_attn(self) -> bool:
        return self.variant in ("hirt", "hirt-ic", "hirt-as")

    @property
    def use_prefix(self) -> bool:
        return self.variant in ("hirt", "hirt-ic", "hirt-as")

    @property
    def aux_target(self) -> bool:
        """True when the policy has the auxiliary target head (`policy.aux_target`)."""
        return self.policy.aux_target

    @property
    def action_chunk(self) -> int:
        """C, the actions one policy call predicts (`policy.action_chunk`)."""
        return self.policy.action_chunk

    @property
    def action_bins(self) -> int:
        """K of the binned Δxyz head (`policy.action_bins`), 0 for the paper's regression head."""
        return self.policy.action_bins

    @property
    def chunk_decay(self) -> float:
        """The chunk ensemble's weight decay per tick of age (`policy.chunk_decay`)."""
        return self.policy.chunk_decay

    @property
    def num_views(self) -> int:
        return 2 if self.policy.use_front else 1

    @property
    def policy_inputs(self) -> tuple[str, ...]:
        """Cameras of the policy's per-step input, stacked on channels (data.gather, rollout)."""
        return ("wrist", "front") if self.policy.use_front else ("wrist",)

    def validate(self) -> "HiRTConfig":
        def err(msg):
            raise ValueError(f"HiRTConfig({self.preset}/{self.variant}): {msg}")

        if self.variant not in VARIANTS:
            err(f"unknown variant {self.variant!r}; choose one of {VARIANTS}")
        for name in ("compute_dtype", "param_dtype"):
            if getattr(self, name) not in DTYPES:
                err(f"{name}={getattr(self, name)!r}; choose one of {DTYPES}")
        for name, val in _numeric_fields(self):
            lo = 0 if name in MAY_BE_ZERO else 1
            if isinstance(val, int) and val < lo:
                err(f"{name}={val!r} must be an integer >= {lo}")
            if isinstance(val, float) and not (math.isfinite(val) and (val > 0 or (lo == 0 and val == 0))):
                err(f"{name}={val!r} must be a finite number {'>= 0' if lo == 0 else '> 0'}")
        v, q, l, p = self.vit, self.qformer, self.lm, self.policy
        if v.image_size % v.patch_size:
            err(f"vit.image_size {v.image_size} not divisible by patch_size {v.patch_size}")
        for nm, w, h in (
            ("vit", v.width, v.num_heads),
            ("qformer", q.width, q.num_heads),
            ("lm", l.width, l.num_heads),
            ("policy", p.token_dim, p.num_heads),
            ("policy(map)", p.token_dim, p.map_heads),
            ("vlm_map", l.width, self.vlm_map.num_heads),
            ("text_encoder", self.text_encoder.width, self.text_encoder.num_heads),
        ):
            if h <= 0 or w % h:
                err(f"{nm}: width {w} not divisible by num_heads {h}")
        if (l.width // l.num_heads) % 2:
            err("lm head dim must be even (rotary embeddings)")
        if q.cross_attention_frequency < 1:
            err("qformer.cross_attention_frequency must be >= 1")
        if self.max_text_len + 2 > q.max_position and self.uses_vlm:
            pass  # Q-Former positions only index text tokens; checked at call time
        if self.lora.rank < 0:
            err("lora.rank must be >= 0")
        if p.context_len < 1:
            err("policy.context_len must be >= 1")
        if self.variant == "hirt-ic" and p.context_len != 1:
            err("hirt-ic uses a 1-frame context (policy.context_len=1)")
        if self.latent_dim < 1:
            err("latent_dim must be >= 1")
        if not p.stages:
            err("policy.stages must not be empty")
        for s in p.stages:
            if len(s) != 5 or min(s) < 1:
                err(f"policy stage {s}: want (expand, kernel, stride, out_channels, repeats) >= 1")
        if p.depthwise not in DEPTHWISE_IMPLS:
            err(f"policy.depthwise={p.depthwise!r}; choose one of {DEPTHWISE_IMPLS}")
        if p.action_bins == 1:
            err("policy.action_bins=1: use 0 (regression) or at least 2 bins")
        if p.action_bins and p.aux_target:
            err(
                "policy.action_bins with policy.aux_target: the binned head has no auxiliary target path; "
                "drop one (without the head, also --set aux_target_weight=0)"
            )
        return self


def _numeric_fields(cfg, prefix: str = ""):
    """(dotted name, value) of every int / float field (not bool) of cfg and its sections."""
    for f in dataclasses.fields(cfg):
        val = getattr(cfg, f.name)
        if dataclasses.is_dataclass(val):
            yield from _numeric_fields(val, f"{prefix}{f.name}.")
        elif isinstance(val, (int, float)) and not isinstance(val, bool):
            yield f"{prefix}{f.name}", val


def _tiny() -> HiRTConfig:
    # CPU preset that keeps the paper's proportion: the VLM costs ~9x the fast policy per
    # call (vlm_latent ~110 MFLOPs vs policy_action ~13 MFLOPs at batch 1, 6 frames of 64x64),
    # so the VLM refresh interval matters. The ViT is wider than the dataclass defaults
    # (128, 4 heads, mlp 512); the policy's first stage downsamples (stride 2) and its
    # CNN / transformer are slimmer (expand 3, head 32, tokens 32).
    return HiRTConfig(
        preset="tiny",
        vit=ViTConfig(width=128, num_heads=4, mlp_dim=512),
        policy=PolicyConfig(
            stages=((1, 3, 2, 8, 1), (3, 3, 2, 16, 1), (3, 3, 2, 24, 1), (3, 3, 1, 32, 1)),
            head_channels=32,
            token_dim=32,
            mlp_dim=64,
            map_mlp_dim=64,
            head_hidden=64,
        ),
    )


def _base() -> HiRTConfig:
    # VLM of a few hundred million params (ViT-B/16, BERT-base Q-Former, ~150M LLaMA);
    # fast policy at the paper's simulation size (EfficientNet-B3 widths + FiLM ~35M).
    return HiRTConfig(
        preset="base",
        vit=ViTConfig(image_size=224, patch_size=16, width=768, depth=12, num_heads=12, mlp_dim=3072),
        qformer=QFormerConfig(
            width=768,
            num_layers=12,
            num_heads=12,
            mlp_dim=3072,
            num_queries=32,
            cross_attention_frequency=2,
            max_position=512,
        ),
        lm=LMConfig(width=1024, depth=12, num_heads=16, mlp_dim=2816),
        lora=LoRAConfig(rank=16, alpha=32.0),
        vlm_map=MAPConfig(num_heads=16, mlp_dim=4096),
        text_encoder=TextEncoderConfig(width=256, depth=2, num_heads=4, mlp_dim=1024),
        policy=_b3_policy(),
        latent_dim=512,
        max_text_len=64,
    )


def _b3_policy() -> PolicyConfig:
    # EfficientNet-B3 (width 1.2, depth 1.4): stem 40, head 1536.
    return PolicyConfig(
        stem_channels=40,
        stages=(
            (1, 3, 1, 24, 2),
            (6, 3, 2, 32, 3),
            (6, 5, 2, 48, 3),
            (6, 3, 2, 96, 5),
            (6, 5, 1, 136, 5),
            (6, 5, 2, 232, 6),
            (6, 3, 1, 384, 2),
        ),
        head_channels=1536,
        gn_groups=8,
        token_dim=512,
        num_layers=4,
        num_heads=8,
        mlp_dim=2048,
        map_heads=8,
        map_mlp_dim=1024,
        head_hidden=512,
        context_len=6,
        max_spatial_tokens=64,
    )


def _instructblip_7b() -> HiRTConfig:
    return HiRTConfig(
        preset="instructblip-7b",
        vit=ViTConfig(image_size=224, patch_size=14, width=1408, depth=39, num_heads=16, mlp_dim=6144),
        qformer=QFormerConfig(
            width=768,
            num_layers=12,
            num_heads=12,
            mlp_dim=3072,
            num_queries=32,
            cross_attention_frequency=2,
            vocab_size=30523,
            max_position=512,
        ),
        lm=LMConfig(width=4096, depth=32, num_heads=32, mlp_dim=11008, vocab_size=32001),
        lora=LoRAConfig(rank=16, alpha=32.0),
        vlm_map=MAPConfig(num_heads=32, mlp_dim=4096),
        text_encoder=TextEncoderConfig(width=256, depth=2, num_heads=4, mlp_dim=1024),
        policy=_b3_policy(),
        latent_dim=512,
        max_text_len=64,
    )


_PRESETS = {"tiny": _tiny, "base": _base, "instructblip-7b": _instructblip_7b}


def _variant_defaults(cfg: HiRTConfig) -> HiRTConfig:
    if cfg.variant in ("hirt-ic", "vanilla-vla"):
        cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, context_len=1))
    return cfg


def coerce(name: str, cur: Any, val: Any, what: str = "override") -> Any:
    """`val` as a value of the config field `name` whose current value is `cur`: an int for
    a float field becomes a float, a list for a tuple field a tuple, a dict for a section
    updates it; any other mismatch raises ValueError ("{what} NAME: want int, got ...")."""
    if dataclasses.is_dataclass(cur):
        if isinstance(val, type(cur)):
            return val
        if not isinstance(val, dict):
            raise ValueError(f"{what} {name}: want a dict or {type(cur).__name__}, got {type(val).__name__}")
        return _replace(cur, val, prefix=name + ".")
    if isinstance(cur, bool):
        if not isinstance(val, bool):
            raise ValueError(f"{what} {name}: want bool, got {val!r}")
        return val
    if isinstance(cur, int):
        if isinstance(val, bool) or not isinstance(val, int):
            raise ValueError(f"{what} {name}: want int, got {val!r}")
        return val
    if isinstance(cur, float):
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise ValueError(f"{what} {name}: want float, got {val!r}")
        return float(val)
    if isinstance(cur, tuple):
        return tuple(tuple(v) if isinstance(v, list) else v for v in val)
    if isinstance(cur, str) and not isinstance(val, str):
        raise ValueError(f"{what} {name}: want str, got {val!r}")
    return val


def _replace(obj, updates: dict, prefix: str = ""):
    names = [f.name for f in dataclasses.fields(obj)]
    new = {}
    for k, v in updates.items():
        if k not in names:
            raise ValueError(f"unknown config field {prefix}{k!r}; valid: {names}")
        new[k] = coerce(prefix + k, getattr(obj, k), v)
    return dataclasses.replace(obj, **new)


def parse_value(s: str) -> Any:
    """A command-line override value: JSON where it parses ("1e-3", "true", "[1, 2]"), then
    "True"/"False" in any case as bools, else the string itself."""
    try:
        return json.loads(s)
    except ValueError:
        low = s.lower()
        if low in ("true", "false"):
            return low == "true"
        return s


def split_sets(sets) -> list[tuple[str, str]]:
    """Command-line overrides ["lr_policy = 1e-3", ...] -> [("lr_policy", "1e-3"), ...]
    (stripped, in order). Raises ValueError on a string without "="."""
    out = []
    for item in sets or ():
        if "=" not in item:
            raise ValueError(f"--set {item!r}: want key=value, e.g. compute_dtype=bfloat16")
        k, v = (x.strip() for x in item.split("=", 1))
        out.append((k, v))
    return out


def parse_sets(sets) -> dict:
    """["compute_dtype=bfloat16", "policy.context_len=3"] -> `get_config` keyword overrides
    ({"compute_dtype": "bfloat16", "policy__context_len": 3}); values by `parse_value`.
    Raises ValueError on a string without "="."""
    return {k.replace(".", "__"): parse_value(v) for k, v in split_sets(sets)}


def get_config(preset: str = "tiny", variant: str = "hirt", **overrides) -> HiRTConfig:
    """Builds a validated HiRTConfig (see module doc for the override syntax)."""
    if preset not in _PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {PRESETS}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {VARIANTS}")
    cfg = _variant_defaults(dataclasses.replace(_PRESETS[preset](), variant=variant))
    nested: dict[str, dict] = {}
    flat: dict[str, Any] = {}
    for k, v in overrides.items():
        if "__" in k:
            sec, sub = k.split("__", 1)
            nested.setdefault(sec, {})[sub] = v
        else:
            if k in ("preset", "variant"):
                raise ValueError(f"pass {k} positionally, not as an override")
            flat[k] = v
    top = [f.name for f in dataclasses.fields(cfg)]
    for sec in nested:
        if sec not in top or not dataclasses.is_dataclass(getattr(cfg, sec)):
            raise ValueError(
                f"unknown config section {sec!r} in override; sections: "
                f"{[n for n in top if dataclasses.is_dataclass(getattr(cfg, n))]}"
            )
    cfg = _replace(cfg, flat)
    for sec, upd in nested.items():
        cfg = dataclasses.replace(cfg, **{sec: _replace(getattr(cfg, sec), upd, prefix=sec + ".")})
    return cfg.validate()
