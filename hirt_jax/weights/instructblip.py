"""Hugging Face InstructBLIP (Vicuna / LLaMA) checkpoint -> hirt_jax VLM parameter tree.

Input: a directory as written by transformers' ``InstructBlipForConditionalGeneration.
save_pretrained`` (``config.json`` + ``model.safetensors`` or ``model-XXXXX-of-XXXXX.safetensors``
shards with ``model.safetensors.index.json``), e.g. ``Salesforce/instructblip-vicuna-7b``.

The conversion streams: shards are opened one at a time with ``safetensors.safe_open(...,
framework="np")`` and read tensor by tensor, each tensor is transformed (transposed / reshaped)
into its destination numpy array and the source is dropped, so peak host memory is about one
copy of the converted tree plus one tensor. No torch at run time. BF16 tensors (numpy has no
bfloat16, so safetensors' numpy API refuses them) are read through the safetensors header
with ``ml_dtypes.bfloat16`` (a JAX dependency).

Every checkpoint tensor is accounted for: it is either converted or skipped *by name* (only
``language_model.lm_head.weight``: the HiRT latent uses the LM's last hidden states, never
its logits). Unknown, missing or mis-shaped tensors raise :class:`WeightConversionError`
listing all of them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
from pathlib import Path
from typing import Any, Iterator

import numpy as np

# Tensors present in every InstructBLIP-Vicuna checkpoint that the HiRT latent does not need.
# They are skipped explicitly, never silently: anything else unrecognised is an error.
SKIPPED_TENSORS = {
    "language_model.lm_head.weight": "LM head: HiRT pools the LM's last hidden states (MAP), "
    "it never computes token logits",
}

# Optional files written next to an Orbax checkpoint produced by this module.
_META_FILE = "hirt_vlm_weights.json"
_META_FORMAT = 1


class WeightConversionError(ValueError):
    """A checkpoint cannot be converted (message lists every offending tensor / field)."""


# --------------------------------------------------------------------------------------
# config.json
# --------------------------------------------------------------------------------------

# Defaults of transformers' config classes (5.x), applied to fields a config.json omits
# (older hub configs are sparse: e.g. the Vicuna text_config lists only a few fields).
_VISION_DEFAULTS = dict(
    hidden_size=1408,
    intermediate_size=6144,
    num_hidden_layers=39,
    num_attention_heads=16,
    image_size=224,
    patch_size=14,
    hidden_act="gelu",
    layer_norm_eps=1e-6,
    qkv_bias=True,
)
_QFORMER_DEFAULTS = dict(
    vocab_size=30522,
    hidden_size=768,
    num_hidden_layers=12,
    num_attention_heads=12,
    intermediate_size=3072,
    hidden_act="gelu",
    max_position_embeddings=512,
    layer_norm_eps=1e-12,
    pad_token_id=0,
    cross_attention_frequency=2,
)
_LLAMA_DEFAULTS = dict(
    vocab_size=32000,
    hidden_size=4096,
    intermediate_size=11008,
    num_hidden_layers=32,
    num_attention_heads=32,
    num_key_value_heads=None,
    head_dim=None,
    hidden_act="silu",
    max_position_embeddings=2048,
    rms_norm_eps=1e-6,
    rope_theta=10000.0,
    attention_bias=False,
    mlp_bias=False,
    tie_word_embeddings=False,
)


@dataclasses.dataclass(frozen=True)
class HFInstructBlipConfig:
    """The fields of an InstructBLIP ``config.json`` that the conversion uses (defaults filled)."""

    vision: dict
    qformer: dict
    text: dict
    num_query_tokens: int
    image_token_index: int | None


def _fill(section: dict | None, defaults: dict) -> dict:
    out = dict(defaults)
    for k, v in (section or {}).items():
        out[k] = v
    return out


def read_hf_config(path: str | os.PathLike) -> HFInstructBlipConfig:
    """Reads ``config.json`` (a file or the checkpoint directory holding it)."""
    p = Path(path)
    if p.is_dir():
        p = p / "config.json"
    if not p.is_file():
        raise WeightConversionError(f"no InstructBLIP config.json at {p}")
    raw = json.loads(p.read_text())
    if raw.get("model_type") != "instructblip":
        raise WeightConversionError(f"{p}: model_type is {raw.get('model_type')!r}, expected 'instructblip'")
    text_raw = raw.get("text_config") or {}
    text_type = text_raw.get("model_type", "opt")
    if text_type != "llama":
        raise WeightConversionError(
            f"{p}: text_config.model_type {text_type!r} is not supported; only LLaMA/Vicuna "
            "language models (e.g. Salesforce/instructblip-vicuna-7b) map onto the hirt_jax LM"
        )
    vision = _fill(raw.get("vision_config"), _VISION_DEFAULTS)
    qformer = _fill(raw.get("qformer_config"), _QFORMER_DEFAULTS)
    text = _fill(text_raw, _LLAMA_DEFAULTS)
    # transformers 5 writes rope_parameters; 4.x writes rope_theta / rope_scaling.
    rope = text.get("rope_parameters") or {}
    if rope:
        text["rope_theta"] = float(rope.get("rope_theta", text["rope_theta"]))
        if rope.get("rope_type", "default") != "default":
            raise WeightConversionError(f"{p}: rope_type {rope.get('rope_type')!r} unsupported")
    if text.get("rope_scaling"):
        raise WeightConversionError(f"{p}: rope_scaling {text['rope_scaling']!r} unsupported")
    if text["num_key_value_heads"] is None:
        text["num_key_value_heads"] = text["num_attention_heads"]
    if text["head_dim"] is None:
        text["head_dim"] = text["hidden_size"] // text["num_attention_heads"]
    for name, sec, act in (("vision", vision, "gelu"), ("qformer", qformer, "gelu"), ("text", text, "silu")):
        if sec["hidden_act"] != act:
            raise WeightConversionError(f"{p}: {name} hidden_act {sec['hidden_act']!r} unsupported (expected {act!r})")
    if text["attention_bias"] or text["mlp_bias"]:
        raise WeightConversionError(f"{p}: LLaMA attention_bias / mlp_bias are not supported")
    if not vision["qkv_bias"]:
        raise WeightConversionError(f"{p}: vision qkv_bias=False is not supported")
    for sec in (vision,):
        for k in ("image_size", "patch_size"):
            if isinstance(sec[k], (list, tuple)):
                if len(set(sec[k])) != 1:
                    raise WeightConversionError(f"{p}: non-square vision {k} {sec[k]}")
                sec[k] = int(sec[k][0])
    return HFInstructBlipConfig(
        vision=vision,
        qformer=qformer,
        text=text,
        num_query_tokens=int(raw.get("num_query_tokens", 32)),
        image_token_index=raw.get("image_token_index"),
    )


# --------------------------------------------------------------------------------------
# safetensors streaming
# --------------------------------------------------------------------------------------


def checkpoint_files(ckpt_dir: str | os.PathLike) -> list[Path]:
    """The safetensors files of a checkpoint directory, in shard order."""
    d = Path(ckpt_dir)
    index = d / "model.safetensors.index.json"
    if index.is_file():
        weight_map = json.loads(index.read_text()).get("weight_map", {})
        names = sorted(set(weight_map.values()))
        missing = [n for n in names if not (d / n).is_file()]
        if missing:
            raise WeightConversionError(f"{d}: shards listed in model.safetensors.index.json are missing: {missing}")
        return [d / n for n in names]
    single = d / "model.safetensors"
    if single.is_file():
        return [single]
    found = sorted(d.glob("*.safetensors"))
    if found:
        return found
    bins = sorted(d.glob("*.bin"))
    hint = (
        " (found PyTorch .bin files: re-save them as safetensors, e.g. with "
        "`model.save_pretrained(dir, safe_serialization=True)`)"
        if bins
        else ""
    )
    raise WeightConversionError(f"{d}: no *.safetensors weights{hint}")


def _header(path: Path) -> tuple[dict, int]:
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
    header.pop("__metadata__", None)
    return header, 8 + n


def iter_tensors(files: list[Path]) -> Iterator[tuple[str, np.ndarray]]:
    """Yields ``(name, numpy array)`` tensor by tensor over all shards (one tensor in memory)."""
    from safetensors import safe_open

    seen: dict[str, Path] = {}
    for path in files:
        header, data_start = _header(path)
        with safe_open(str(path), framework="np") as f:
            for name in f.keys():
                if name in seen:
                    raise WeightConversionError(f"tensor {name!r} appears in both {seen[name].name} and {path.name}")
                seen[name] = path
                info = header[name]
                if info["dtype"] == "BF16":
                    import ml_dtypes

                    b, e = info["data_offsets"]
                    shape = tuple(info["shape"])
                    arr = np.fromfile(path, dtype=np.uint16, count=(e - b) // 2, offset=data_start + b).view(
                        ml_dtypes.bfloat16
                    )
                    yield name, arr.reshape(shape)
                else:
                    yield name, f.get_tensor(name)


def tensor_shapes(files: list[Path]) -> dict[str, tuple[int, ...]]:
    """Names and shapes of all tensors, read from the headers only (no tensor data)."""
    out: dict[str, tuple[int, ...]] = {}
    for path in files:
        header, _ = _header(path)
        for k, v in header.items():
            out[k] = tuple(v["shape"])
    return out


# --------------------------------------------------------------------------------------
# config.json -> hirt_jax config overrides
# --------------------------------------------------------------------------------------


def vlm_config_from_hf(hf: HFInstructBlipConfig) -> dict[str, Any]:
    """``get_config`` overrides (``section__field``) that make our VLM match the checkpoint.

    Only VLM-architecture fields are set; the preset / variant / LoRA / MAP / policy stay the
    caller's choice: ``get_config(preset, variant, **overrides)``.
    """
    v, q, t = hf.vision, hf.qformer, hf.text
    problems = []
    if t["num_key_value_heads"] != t["num_attention_heads"]:
        problems.append(
            f"text num_key_value_heads {t['num_key_value_heads']} != num_attention_heads "
            f"{t['num_attention_heads']} (grouped-query attention is not implemented)"
        )
    if t["head_dim"] * t["num_attention_heads"] != t["hidden_size"]:
        problems.append(f"text head_dim {t['head_dim']} * heads != hidden_size {t['hidden_size']}")
    if t.get("tie_word_embeddings"):
        pass  # only the (unused) lm_head would be tied
    if problems:
        raise WeightConversionError("unsupported InstructBLIP config: " + "; ".join(problems))
    return {
        "vit__image_size": int(v["image_size"]),
        "vit__patch_size": int(v["patch_size"]),
        "vit__width": int(v["hidden_size"]),
        "vit__depth": int(v["num_hidden_layers"]),
        "vit__num_heads": int(v["num_attention_heads"]),
        "vit__mlp_dim": int(v["intermediate_size"]),
        "vit__layer_norm_eps": float(v["layer_norm_eps"]),
        "qformer__width": int(q["hidden_size"]),
        "qformer__num_layers": int(q["num_hidden_layers"]),
        "qformer__num_heads": int(q["num_attention_heads"]),
        "qformer__mlp_dim": int(q["intermediate_size"]),
        "qformer__num_queries": int(hf.num_query_tokens),
        "qformer__cross_attention_frequency": int(q["cross_attention_frequency"]),
        "qformer__vocab_size": int(q["vocab_size"]),
        "qformer__max_position": int(q["max_position_embeddings"]),
        "qformer__layer_norm_eps": float(q["layer_norm_eps"]),
        "lm__width": int(t["hidden_size"]),
        "lm__depth": int(t["num_hidden_layers"]),
        "lm__num_heads": int(t["num_attention_heads"]),
        "lm__mlp_dim": int(t["intermediate_size"]),
        "lm__vocab_size": int(t["vocab_size"]),
        "lm__rms_eps": float(t["rms_norm_eps"]),
        "lm__rope_theta": float(t["rope_theta"]),
    }


# --------------------------------------------------------------------------------------
# tensor name mapping
# --------------------------------------------------------------------------------------

# Subtrees of params["vlm"] that come from the checkpoint (everything else: HiRT additions).
PRETRAINED_SUBTREES = ("vision_model", "query_tokens", "qformer", "language_projection", "language_model")
# HiRT additions under params["vlm"], never in an InstructBLIP checkpoint (trained from scratch).
HIRT_ADDED_SUBTREES = ("map", "latent_proj")


def _is_constant_buffer(name: str) -> bool:
    """Non-trainable buffers some (older) checkpoints serialise; recomputed by our model."""
    return name == "qformer.embeddings.position_ids" or name.endswith(".rotary_emb.inv_freq")


def _check_buffer(name: str, x: np.ndarray, hf: HFInstructBlipConfig) -> str | None:
    x = np.asarray(x)
    if name == "qformer.embeddings.position_ids":
        want = np.arange(hf.qformer["max_position_embeddings"])[None]
        return None if x.shape == want.shape and np.array_equal(x, want) else "is not arange(max_position)"
    t = hf.text
    dh = t["head_dim"]
    want = 1.0 / (t["rope_theta"] ** (np.arange(0, dh, 2, dtype=np.float64) / dh))
    if x.shape != want.shape or not np.allclose(x.astype(np.float64), want, rtol=1e-2):
        return f"rotary inv_freq does not match rope_theta={t['rope_theta']} (rope scaling is unsupported)"
    return None


def _flax_path(name: str) -> tuple[str, ...]:
    """HF dotted name -> our module path (leaf name still HF's), e.g.
    ``vision_model.encoder.layers.3.mlp.fc1.weight`` -> (vision_model, encoder, layers_3, mlp, fc1, weight),
    ``language_model.model.norm.weight`` -> (language_model, norm, weight)."""
    parts = name.split(".")
    if parts[:2] == ["language_model", "model"]:
        parts = ["language_model"] + parts[2:]
    out: list[str] = []
    for p in parts:
        if p.isdigit() and out:
            out[-1] = f"{out[-1]}_{p}"
        else:
            out.append(p)
    return tuple(out)


def _conv_kernel(x):
    # torch Conv2d weight [out, in, kh, kw] -> flax nn.Conv kernel [kh, kw, in, out]
    return np.transpose(x, (2, 3, 1, 0))


def _linear_kernel(x):
    # torch Linear weight [out, in] -> flax kernel [in, out]
    return np.transpose(x)


def plan_tensor(name: str, shape: tuple[int, ...], target: dict[tuple[str, ...], tuple[int, ...]]):
    """How one checkpoint tensor lands in our tree.

    Returns a list of ``(our_path, transform)`` (usually one; the fused ViT ``qkv.bias`` gives
    two: ``q_bias`` and ``v_bias``), or None when the name is unknown. ``target`` maps our
    flattened leaf paths (under params["vlm"]) to shapes.
    """
    path = _flax_path(name)
    parent, leaf = path[:-1], path[-1]
    if leaf == "weight":
        if parent + ("kernel",) in target:
            return [(parent + ("kernel",), _conv_kernel if len(shape) == 4 else _linear_kernel)]
        for new in ("scale", "embedding"):  # LayerNorm / RMSNorm weight, Embed table
            if parent + (new,) in target:
                return [(parent + (new,), None)]
        return None
    if leaf == "bias" and parent[-1:] == ("qkv",) and parent[:-1] + ("q_bias",) in target:
        # HF >= 4.3x fuses [q_bias, 0, v_bias] into qkv.bias; we keep q_bias / v_bias. The key
        # bias (middle third) is dropped: it adds q.b_k, constant over keys for each query, which
        # the softmax cancels exactly, so dropping it never changes the output.
        d = shape[0] // 3
        return [
            (parent[:-1] + ("q_bias",), lambda x, d=d: x[:d]),
            (parent[:-1] + ("v_bias",), lambda x, d=d: x[2 * d :]),
        ]
    if path in target:
        return [(path, None)]
    return None


def _target_shapes(cfg) -> dict[tuple[str, ...], tuple[int, ...]]:
    """Flattened {path: shape} of the pretrained part of params["vlm"] for ``cfg`` (no compute)."""
    import functools

    import jax
    from flax import traverse_util

    from hirt_jax.models import init_params

    abstract = jax.eval_shape(functools.partial(init_params, cfg), jax.random.PRNGKey(0))
    flat = traverse_util.flatten_dict(abstract["vlm"])
    return {
        k: tuple(v.shape) for k, v in flat.items() if k[0] in PRETRAINED_SUBTREES and k[-1] not in ("lora_a", "lora_b")
    }


def _fmt(items, limit: int = 40) -> str:
    items = list(items)
    s = "\n  ".join(str(i) for i in items[:limit])
    more = f"\n  ... and {len(items) - limit} more" if len(items) > limit else ""
    return "\n  " + s + more


# --------------------------------------------------------------------------------------
# conversion
# --------------------------------------------------------------------------------------


def _np_dtype(dtype):
    if dtype in ("bfloat16", "bf16"):
        import ml_dtypes

        return np.dtype(ml_dtypes.bfloat16)
    return np.dtype(dtype)


def convert_instructblip(
    ckpt_dir: str | os.PathLike,
    *,
    dtype: str = "float32",
    save_to: str | os.PathLike | None = None,
    preset: str = "tiny",
) -> tuple[dict, dict]:
    """Converts a HF InstructBLIP-Vicuna checkpoint directory.

    Args:
      ckpt_dir: directory with ``config.json`` and safetensors weights.
      dtype: numpy dtype of the converted leaves ("float32" or "bfloat16").
      save_to: optional directory for an Orbax checkpoint of the result (reload with
        :func:`load_vlm_weights`).
      preset: preset used only to build the target tree shapes (the VLM fields are overridden
        from config.json, so the choice does not change the result).
    Returns:
      ``(overrides, vlm_params)``: ``get_config`` overrides (``vit__width=...``) and a nested
      dict of numpy arrays with the checkpoint-provided subtrees of ``params["vlm"]``
      (vision_model, query_tokens, qformer, language_projection, language_model). Merge it
      into freshly initialised params with :func:`merge_pretrained` (LoRA, MAP, latent_proj
      keep their init).
    Raises:
      WeightConversionError listing every unknown, missing or mis-shaped tensor.
    """
    from flax import traverse_util

    from hirt_jax.models import get_config

    ckpt_dir = Path(ckpt_dir)
    hf = read_hf_config(ckpt_dir)
    overrides = vlm_config_from_hf(hf)
    try:
        cfg = get_config(preset, "hirt", **overrides, lora__rank=0)
    except ValueError as e:
        raise WeightConversionError(f"{ckpt_dir}: config.json gives an invalid hirt_jax config: {e}") from e
    target = _target_shapes(cfg)
    files = checkpoint_files(ckpt_dir)
    out_dtype = _np_dtype(dtype)

    # Plan every tensor from the headers first: report all problems before reading any data.
    shapes = tensor_shapes(files)
    unknown, misshaped, plans, filled = [], [], {}, {}
    for name, shape in sorted(shapes.items()):
        if name in SKIPPED_TENSORS or _is_constant_buffer(name):
            continue
        plan = plan_tensor(name, shape, target)
        if plan is None:
            unknown.append(f"{name} {list(shape)}")
            continue
        for path, fn in plan:
            view = np.broadcast_to(np.zeros((), np.bool_), shape)  # shape only, no memory
            got = tuple(view.shape if fn is None else fn(view).shape)
            if got != target[path]:
                misshaped.append(
                    f"{name} {list(shape)} -> {'/'.join(path)}: expected {list(target[path])}, got {list(got)}"
                )
            if path in filled:
                unknown.append(f"{name} (duplicates {filled[path]} for {'/'.join(path)})")
            filled[path] = name
        plans[name] = plan
    missing = sorted("/".join(p) for p in set(target) - set(filled))
    if unknown or missing or misshaped:
        msg = [f"cannot convert {ckpt_dir} into the hirt_jax VLM:"]
        if unknown:
            msg.append(f"{len(unknown)} unknown checkpoint tensor(s):" + _fmt(unknown))
        if missing:
            msg.append(f"{len(missing)} parameter(s) of our VLM missing from the checkpoint:" + _fmt(missing))
        if misshaped:
            msg.append(f"{len(misshaped)} mis-shaped tensor(s):" + _fmt(misshaped))
        raise WeightConversionError("\n".join(msg))

    flat: dict[tuple[str, ...], np.ndarray] = {}
    for name, x in iter_tensors(files):
        if name in SKIPPED_TENSORS:
            continue
        if _is_constant_buffer(name):
            bad = _check_buffer(name, x, hf)
            if bad:
                raise WeightConversionError(f"{ckpt_dir}: buffer {name} {bad}")
            continue
        for path, fn in plans[name]:
            y = x if fn is None else fn(x)
            flat[path] = np.ascontiguousarray(y).astype(out_dtype, copy=False)
        del x
    params = traverse_util.unflatten_dict(flat)
    if save_to is not None:
        save_orbax(save_to, overrides, params, source=str(ckpt_dir))
    return overrides, params


def merge_pretrained(vlm_params, pretrained) -> dict:
    """Returns ``vlm_params`` (freshly initialised ``params["vlm"]``) with every leaf present in
    ``pretrained`` replaced (cast to the init leaf's dtype). Raises if a pretrained leaf has
    no counterpart or another shape (e.g. a preset override that contradicts the checkpoint),
    or if a base (non-LoRA) leaf of the pretrained subtrees is left uncovered."""
    import jax.numpy as jnp
    from flax import traverse_util

    base = traverse_util.flatten_dict(vlm_params)
    new = traverse_util.flatten_dict(pretrained)
    extra = sorted("/".join(k) for k in new if k not in base)
    bad = sorted(
        f"{'/'.join(k)}: model {list(base[k].shape)}, weights {list(np.shape(v))}"
        for k, v in new.items()
        if k in base and tuple(base[k].shape) != tuple(np.shape(v))
    )
    uncovered = sorted(
        "/".join(k) for k in base if k not in new and k[0] in PRETRAINED_SUBTREES and k[-1] not in ("lora_a", "lora_b")
    )
    if extra or bad or uncovered:
        msg = [
            "pretrained VLM weights do not fit the model (build the config with the "
            "overrides load_vlm_weights returned):"
        ]
        if extra:
            msg.append("not in the model:" + _fmt(extra))
        if bad:
            msg.append("shape mismatch:" + _fmt(bad))
        if uncovered:
            msg.append("model parameters without pretrained values:" + _fmt(uncovered))
        raise WeightConversionError("\n".join(msg))
    out = dict(base)
    for k, v in new.items():
        out[k] = jnp.asarray(v, dtype=base[k].dtype)
    return traverse_util.unflatten_dict(out)


# --------------------------------------------------------------------------------------
# Orbax
# --------------------------------------------------------------------------------------


def save_orbax(path: str | os.PathLike, overrides: dict, params: dict, source: str = "") -> Path:
    """Writes ``path/params`` (Orbax PyTree checkpoint) and ``path/hirt_vlm_weights.json``."""
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    path.mkdir(parents=True, exist_ok=True)
    ckptr = ocp.PyTreeCheckpointer()
    ckptr.save(path / "params", params, force=True)
    meta = {"format": _META_FORMAT, "kind": "hirt_jax.vlm_pretrained", "source": source, "overrides": overrides}
    (path / _META_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True))
    return path


def _load_orbax(path: Path) -> tuple[dict, dict]:
    import orbax.checkpoint as ocp

    meta = json.loads((path / _META_FILE).read_text())
    if meta.get("format") != _META_FORMAT:
        raise WeightConversionError(f"{path}: unsupported {_META_FILE} format {meta.get('format')}")
    ckptr = ocp.PyTreeCheckpointer()
    meta_tree = ckptr.metadata(path / "params")
    tree = getattr(meta_tree, "item_metadata", None) or getattr(meta_tree, "tree", None) or meta_tree
    import jax

    restore_args = jax.tree_util.tree_map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), dict(tree))
    params = ckptr.restore(path / "params", restore_args=restore_args)
    return dict(meta["overrides"]), params


def read_vlm_config(path: str | os.PathLike) -> tuple[dict, None]:
    """``(vlm_config_overrides, None)`` of a weights directory without reading any tensor
    (what ``train.py --vlm-weights`` needs before it builds the model config)."""
    p = Path(path)
    if (p / _META_FILE).is_file():
        return dict(json.loads((p / _META_FILE).read_text())["overrides"]), None
    if (p / "config.json").is_file():
        return vlm_config_from_hf(read_hf_config(p)), None
    raise WeightConversionError(
        f"{p}: neither a Hugging Face InstructBLIP checkpoint (config.json + *.safetensors) nor an "
        f"Orbax checkpoint written by hirt_jax.weights.convert_instructblip (with {_META_FILE})"
    )


def load_vlm_weights(path: str | os.PathLike, dtype: str = "float32") -> tuple[dict, dict]:
    """``(vlm_config_overrides, vlm_params)`` from a HF InstructBLIP checkpoint directory
    (converted on the fly) or an Orbax directory written by ``convert_instructblip(save_to=)``.

    Use (what ``train.py --vlm-weights PATH`` does)::

        overrides, pre = load_vlm_weights(path)
        cfg = get_config(preset, variant, **{**user_overrides, **overrides})
        params = init_params(cfg, key)
        params["vlm"] = merge_pretrained(params["vlm"], pre)
    """
    p = Path(path)
    if (p / _META_FILE).is_file():
        return _load_orbax(p.absolute())
    if (p / "config.json").is_file():
        return convert_instructblip(p, dtype=dtype)
    raise WeightConversionError(
        f"{p}: neither a Hugging Face InstructBLIP checkpoint (config.json + *.safetensors) nor an "
        f"Orbax checkpoint written by hirt_jax.weights.convert_instructblip (with {_META_FILE})"
    )
