"""Pretrained-weight conversion (no torch at run time).

``load_vlm_weights(path) -> (vlm_config_overrides, vlm_params)`` accepts a Hugging Face
InstructBLIP checkpoint directory or an Orbax checkpoint written by
``convert_instructblip(..., save_to=...)``. See docs/PRETRAINED.md.
"""

from hirt_jax.weights.instructblip import (  # noqa: F401
    WeightConversionError,
    convert_instructblip,
    load_vlm_weights,
    merge_pretrained,
    read_hf_config,
    vlm_config_from_hf,
)
from hirt_jax.weights.tokenizer import InstructionTokenizer, load_tokenizer  # noqa: F401
