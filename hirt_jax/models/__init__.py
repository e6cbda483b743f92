"""hirt_jax.models: VLM-latent (InstructBLIP-structured), FiLM fast policy, MAP head.

See docs/MODELS.md and docs/ARCHITECTURE.md ("Models").
"""

from hirt_jax.models.config import (
    PRESETS,
    VARIANTS,
    HiRTConfig,
    LMConfig,
    LoRAConfig,
    MAPConfig,
    PolicyConfig,
    QFormerConfig,
    TextEncoderConfig,
    ViTConfig,
    get_config,
    parse_sets,
)
from hirt_jax.models.hirt import (
    HiRT,
    count_params,
    init_params,
    policy_action,
    policy_action_aux,
    policy_chunk,
    policy_logits,
    random_params,
    trainable_mask,
    vlm_features,
    vlm_features_frozen,
    vlm_latent,
    vlm_pool,
)
from hirt_jax.models.map_head import MAPHead

__all__ = [
    "PRESETS",
    "VARIANTS",
    "HiRTConfig",
    "LMConfig",
    "LoRAConfig",
    "MAPConfig",
    "PolicyConfig",
    "QFormerConfig",
    "TextEncoderConfig",
    "ViTConfig",
    "get_config",
    "parse_sets",
    "HiRT",
    "count_params",
    "init_params",
    "policy_action",
    "policy_action_aux",
    "policy_chunk",
    "policy_logits",
    "random_params",
    "trainable_mask",
    "vlm_features",
    "vlm_features_frozen",
    "vlm_latent",
    "vlm_pool",
    "MAPHead",
]
