"""InstructBLIP weight conversion: streaming reader, error reporting, tokenizers, and
numerical parity of the converted Flax VLM against transformers' PyTorch reference.

No download: a tiny random InstructBlipForConditionalGeneration is built from a small config
and saved with ``save_pretrained``. torch / transformers are test-only (the ``parity`` extra);
tests that need them skip cleanly when absent.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hirt_jax.weights import instructblip as ib
from hirt_jax.weights import tokenizer as tok

# Tiny reference model (see brief): vision 32 wide / 2 layers / patch 8 / image 32;
# Q-Former 32 wide / 2 layers / cross-attention every 2 / 4 queries; LLaMA 32 / 2 / 4 heads.
VISION = dict(
    hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4, image_size=32, patch_size=8
)
QFORMER = dict(
    vocab_size=120,
    hidden_size=32,
    num_hidden_layers=2,
    num_attention_heads=4,
    intermediate_size=64,
    cross_attention_frequency=2,
    max_position_embeddings=64,
)
TEXT = dict(
    vocab_size=300,
    hidden_size=32,
    intermediate_size=64,
    num_hidden_layers=2,
    num_attention_heads=4,
    num_key_value_heads=4,
    max_position_embeddings=128,
)
NUM_QUERY = 4
IMAGE_TOKEN = 299  # LM placeholder id for the projected query tokens (HF >= 4.46 style)


def _build_reference(seed: int = 0):
    """Tiny random InstructBLIP in eval mode, every parameter randomised (no zero biases)."""
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    cfg = transformers.InstructBlipConfig(
        vision_config=VISION,
        qformer_config=QFORMER,
        text_config=dict(model_type="llama", **TEXT),
        num_query_tokens=NUM_QUERY,
        image_token_index=IMAGE_TOKEN,
    )
    torch.manual_seed(seed)
    model = transformers.InstructBlipForConditionalGeneration(cfg).eval()
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=gen)
            if (
                name.endswith("norm.weight")
                or name.endswith("LayerNorm.weight")
                or name.endswith("layernorm.weight")
                or name.endswith(("layer_norm1.weight", "layer_norm2.weight"))
            ):
                p.copy_(1.0 + 0.1 * noise)
            elif name.endswith("qkv.bias"):
                d = p.shape[0] // 3
                noise[d : 2 * d] = 0.0  # HF keeps the key bias at zero (only q_bias, v_bias exist)
                p.copy_(0.1 * noise)
            else:
                p.copy_(0.2 * noise)
    return model


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """(torch model, checkpoint dir) — saved once per module with save_pretrained (safetensors)."""
    model = _build_reference()
    d = tmp_path_factory.mktemp("tiny_instructblip")
    model.save_pretrained(d)
    return model, d


def _copy_ckpt(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# ----------------------------------------------------------------------------------------
# config + reader
# ----------------------------------------------------------------------------------------


def test_read_hf_config_fills_defaults_and_rejects_unsupported(tmp_path):
    (tmp_path / "config.json").write_text(
        json.dumps({"model_type": "instructblip", "text_config": {"model_type": "llama", "vocab_size": 32001}})
    )
    c = ib.read_hf_config(tmp_path)
    assert c.vision["hidden_size"] == 1408 and c.vision["num_hidden_layers"] == 39
    assert c.qformer["hidden_size"] == 768 and c.qformer["layer_norm_eps"] == 1e-12
    assert c.text["hidden_size"] == 4096 and c.text["vocab_size"] == 32001
    assert c.text["num_key_value_heads"] == 32 and c.num_query_tokens == 32
    (tmp_path / "config.json").write_text(
        json.dumps({"model_type": "instructblip", "text_config": {"model_type": "t5"}})
    )
    with pytest.raises(ib.WeightConversionError, match="t5"):
        ib.read_hf_config(tmp_path)


def test_bf16_shard_is_read_without_torch(tmp_path):
    ml_dtypes = pytest.importorskip("ml_dtypes")
    from safetensors.numpy import save_file

    # Write a BF16 tensor by hand (numpy cannot), plus an f16 one through the numpy API.
    a = np.arange(6, dtype=np.float32).reshape(2, 3).astype(ml_dtypes.bfloat16)
    save_file({"b": np.ones(4, np.float16)}, str(tmp_path / "x.safetensors"))
    header = {"a": {"dtype": "BF16", "shape": [2, 3], "data_offsets": [0, 12]}}
    hb = json.dumps(header).encode()
    hb += b" " * (-len(hb) % 8)
    with open(tmp_path / "y.safetensors", "wb") as f:
        f.write(len(hb).to_bytes(8, "little") + hb + a.view(np.uint16).tobytes())
    got = dict(ib.iter_tensors([tmp_path / "x.safetensors", tmp_path / "y.safetensors"]))
    assert got["a"].dtype == ml_dtypes.bfloat16
    np.testing.assert_array_equal(got["a"].astype(np.float32), np.arange(6).reshape(2, 3))
    assert got["b"].dtype == np.float16


# ----------------------------------------------------------------------------------------
# parity with the PyTorch reference
# ----------------------------------------------------------------------------------------

CLIP_MEAN = np.array([0.48145466, 0.4578275, 0.40821073], np.float32)
CLIP_STD = np.array([0.26862954, 0.26130258, 0.27577711], np.float32)


def _inputs(seed=0):
    """(image, LM ids [2, 9], Q-Former ids [2, 6]): two genuinely different id streams, as
    HF's processor gives (LLaMA ids for the LM, BERT ids for the Q-Former), of different
    lengths and padding. LM ids are drawn above the Q-Former vocabulary (so feeding them to
    the Q-Former would index out of its embedding table) and avoid IMAGE_TOKEN; each stream
    has one row right-padded with 0, at different places."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (2, VISION["image_size"], VISION["image_size"], 3), dtype=np.uint8)
    lm = rng.integers(QFORMER["vocab_size"], IMAGE_TOKEN, (2, 9)).astype(np.int32)
    lm[:, 0] = 1  # BOS, as the LLaMA tokenizer prepends
    lm[1, 5:] = 0
    qf = rng.integers(4, QFORMER["vocab_size"], (2, 6)).astype(np.int32)
    qf[:, 0] = 2  # [CLS]
    qf[0, -1] = 3  # [SEP]
    qf[1, 3], qf[1, 4:] = 3, 0
    return image, lm, qf


def _reference_outputs(model, image, lm_tokens, qformer_tokens):
    """(vision last_hidden_state, Q-Former query outputs, LM last hidden states, LM mask) from torch."""
    import torch

    pix = (image.astype(np.float32) / 255.0 - CLIP_MEAN) / CLIP_STD
    pix = torch.from_numpy(pix).permute(0, 3, 1, 2).contiguous()
    qids = torch.from_numpy(qformer_tokens.astype(np.int64))
    ids = torch.from_numpy(lm_tokens.astype(np.int64))
    lm_ids = torch.cat([torch.full((ids.shape[0], NUM_QUERY), IMAGE_TOKEN, dtype=torch.long), ids], 1)
    lm_mask = (lm_ids != 0).long()
    captured = {}
    hook = model.language_model.model.register_forward_hook(
        lambda mod, args, out: captured.__setitem__("lm", out.last_hidden_state)
    )
    try:
        with torch.no_grad():
            out = model(
                pixel_values=pix,
                qformer_input_ids=qids,
                qformer_attention_mask=(qids != 0).long(),
                input_ids=lm_ids,
                attention_mask=lm_mask,
                return_dict=True,
            )
    finally:
        hook.remove()
    return (
        out.vision_outputs.last_hidden_state.numpy(),
        out.qformer_outputs.last_hidden_state[:, :NUM_QUERY].numpy(),
        captured["lm"].numpy(),
        lm_mask.numpy().astype(bool),
    )


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _flax_outputs(overrides, pre, image, tokens, qformer_tokens, lora_rank=0):
    import jax

    from hirt_jax.models import HiRT, get_config
    from hirt_jax.weights import merge_pretrained

    cfg = get_config("tiny", "hirt", **overrides, lora__rank=lora_rank)
    # Only the VLM subtree, eagerly (jitting the whole HiRT init is slow on a shared CPU);
    # same tree as init_params(cfg, key)["vlm"].
    params = HiRT(cfg).init(jax.random.PRNGKey(0), image, tokens, qformer_tokens, method=HiRT.encode)["params"]
    vlm = merge_pretrained(params["vlm"], pre)
    latent, inter = HiRT(cfg).apply(
        {"params": {"vlm": vlm}},
        image,
        tokens,
        qformer_tokens,
        method=HiRT.encode,
        capture_intermediates=True,
        mutable=["intermediates"],
    )
    it = inter["intermediates"]["vlm"]
    lm_h, lm_valid = it["language_model"]["__call__"][0]
    return (
        np.asarray(it["vision_model"]["__call__"][0]),
        np.asarray(it["qformer"]["__call__"][0]),
        np.asarray(lm_h),
        np.asarray(lm_valid),
        np.asarray(latent),
    )


def test_parity_with_transformers_reference(reference):
    """Separate Q-Former (BERT) and LM (LLaMA) id streams, as InstructBLIP's processor gives."""
    model, ckpt = reference
    overrides, pre = ib.convert_instructblip(ckpt)
    image, lm_tokens, qf_tokens = _inputs()
    assert lm_tokens.shape != qf_tokens.shape and lm_tokens.max() >= QFORMER["vocab_size"]
    v_ref, q_ref, lm_ref, valid_ref = _reference_outputs(model, image, lm_tokens, qf_tokens)
    v, q, lm, valid, latent = _flax_outputs(overrides, pre, image, lm_tokens, qf_tokens)
    np.testing.assert_array_equal(valid, valid_ref)
    errs = {"vision": _rel(v, v_ref), "qformer": _rel(q, q_ref), "lm": _rel(lm[valid], lm_ref[valid_ref])}
    print("relative errors (f32):", errs)
    assert max(errs.values()) < 1e-4, errs
    assert np.isfinite(latent).all()
    # Q-Former padding is honoured: extra trailing pad ids change nothing
    qf_long = np.pad(qf_tokens, ((0, 0), (0, 3)))
    _, q2, lm2, _, _ = _flax_outputs(overrides, pre, image, lm_tokens, qf_long)
    assert _rel(q2, q_ref) < 1e-4 and _rel(lm2[valid], lm_ref[valid_ref]) < 1e-4


def test_parity_single_stream_when_ids_fit_both_vocabularies(reference):
    """qformer_tokens=None (the byte-level default) feeds the same ids to both modules."""
    model, ckpt = reference
    overrides, pre = ib.convert_instructblip(ckpt)
    image, _, tokens = _inputs(2)
    _, q_ref, lm_ref, valid_ref = _reference_outputs(model, image, tokens, tokens)
    _, q, lm, valid, _ = _flax_outputs(overrides, pre, image, tokens, None)
    assert _rel(q, q_ref) < 1e-4 and _rel(lm[valid], lm_ref[valid_ref]) < 1e-4


def test_parity_holds_with_lora_on_top(reference):
    """LoRA B starts at zero, so converted weights + fresh LoRA reproduce the reference."""
    model, ckpt = reference
    overrides, pre = ib.convert_instructblip(ckpt)
    image, lm_tokens, qf_tokens = _inputs(1)
    _, q_ref, lm_ref, valid_ref = _reference_outputs(model, image, lm_tokens, qf_tokens)
    _, q, lm, valid, _ = _flax_outputs(overrides, pre, image, lm_tokens, qf_tokens, lora_rank=4)
    assert _rel(q, q_ref) < 1e-4 and _rel(lm[valid], lm_ref[valid_ref]) < 1e-4


def test_bicubic_resize_matches_instructblip_image_processor():
    """The VLM's resize (for images not already cfg.vit.image_size) follows the processor's
    (BlipImageProcessor) PIL bicubic resize to within one grey level on almost every pixel."""
    transformers = pytest.importorskip("transformers")
    pytest.importorskip("PIL")
    from hirt_jax.models.vlm import resize_image_bicubic

    # InstructBLIP's processor resizes with PIL (BlipImageProcessor's PIL backend)
    cls = getattr(transformers, "BlipImageProcessorPil", None) or transformers.BlipImageProcessor
    proc = cls(size={"height": 32, "width": 32}, do_rescale=False, do_normalize=False, do_convert_rgb=False)
    rng = np.random.default_rng(0)
    for h, w in [(20, 20), (48, 48), (48, 64), (20, 30)]:
        img = rng.integers(0, 256, (1, h, w, 3), dtype=np.uint8)
        ref = proc(images=list(img), return_tensors="np")["pixel_values"].transpose(0, 2, 3, 1)
        got = np.asarray(resize_image_bicubic(img, 32)).astype(np.float32)
        d = np.abs(got - ref)
        assert d.max() <= 1 and (d > 0).mean() < 0.01, (h, w, d.max(), (d > 0).mean())
    same = rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    assert resize_image_bicubic(same, 32) is same  # already sized: untouched


# ----------------------------------------------------------------------------------------
# sharding, Orbax, errors
# ----------------------------------------------------------------------------------------


def _assert_trees_equal(a, b):
    import jax

    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_sharded_checkpoint_and_orbax_roundtrip(reference, tmp_path):
    model, ckpt = reference
    sharded = tmp_path / "sharded"
    model.save_pretrained(sharded, max_shard_size="20KB")
    assert (sharded / "model.safetensors.index.json").is_file()
    assert len(ib.checkpoint_files(sharded)) > 1
    ov1, p1 = ib.convert_instructblip(ckpt)
    ov2, p2 = ib.convert_instructblip(sharded, save_to=tmp_path / "orbax")
    assert ov1 == ov2
    _assert_trees_equal(p1, p2)
    ov3, p3 = ib.load_vlm_weights(tmp_path / "orbax")
    assert ov3 == ov1
    _assert_trees_equal(p1, p3)
    # bfloat16 output halves host memory and stays within bf16 rounding
    _, pb = ib.convert_instructblip(ckpt, dtype="bfloat16")
    x = pb["language_model"]["embed_tokens"]["embedding"]
    assert x.dtype.name == "bfloat16"
    np.testing.assert_allclose(x.astype(np.float32), p1["language_model"]["embed_tokens"]["embedding"], rtol=1e-2)


def test_unknown_missing_and_misshaped_tensors_are_all_reported(reference, tmp_path):
    from safetensors.numpy import load_file, save_file

    _, ckpt = reference
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(ckpt / "config.json", bad / "config.json")
    t = load_file(str(ckpt / "model.safetensors"))
    t["vision_model.encoder.layers.0.self_attn.mystery.weight"] = np.zeros((2, 2), np.float32)
    del t["qformer.encoder.layer.1.output_query.dense.bias"]
    t["language_projection.weight"] = np.zeros((5, 32), np.float32)
    save_file(t, str(bad / "model.safetensors"))
    with pytest.raises(ib.WeightConversionError) as e:
        ib.convert_instructblip(bad)
    msg = str(e.value)
    assert "1 unknown" in msg and "self_attn.mystery.weight" in msg
    assert "1 parameter(s) of our VLM missing" in msg and "layer_1/output_query/dense/bias" in msg
    assert "1 mis-shaped" in msg and "language_projection.weight [5, 32]" in msg
    # lm_head is the only tensor skipped, and only by name
    assert "language_model.lm_head.weight" in ib.SKIPPED_TENSORS


def test_legacy_q_bias_v_bias_layout(reference, tmp_path):
    """Older checkpoints store the ViT attention bias as separate q_bias / v_bias."""
    from safetensors.numpy import load_file, save_file

    _, ckpt = reference
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    shutil.copy(ckpt / "config.json", legacy / "config.json")
    t = load_file(str(ckpt / "model.safetensors"))
    for k in [k for k in t if k.endswith("self_attn.qkv.bias")]:
        b = t.pop(k)
        d = b.shape[0] // 3
        t[k.replace("qkv.bias", "q_bias")] = b[:d]
        t[k.replace("qkv.bias", "v_bias")] = b[2 * d :]
    t["qformer.embeddings.position_ids"] = np.arange(QFORMER["max_position_embeddings"])[None]
    save_file(t, str(legacy / "model.safetensors"))
    _, p_new = ib.convert_instructblip(ckpt)
    _, p_old = ib.convert_instructblip(legacy)
    _assert_trees_equal(p_new, p_old)


def test_load_vlm_weights_rejects_other_directories(tmp_path):
    with pytest.raises(ib.WeightConversionError, match="neither"):
        ib.load_vlm_weights(tmp_path)


# ----------------------------------------------------------------------------------------
# tokenizers
# ----------------------------------------------------------------------------------------


def _write_tokenizers(d: Path):
    """Tiny LLaMA-like (BOS-prefixed) and BERT-like ([CLS] .. [SEP]) tokenizer.json files."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors

    words = ["pick", "up", "the", "red", "block", "push", "blue", "button"]
    lm_vocab = {"<unk>": 0, "<s>": 1, "</s>": 2, **{w: i + 3 for i, w in enumerate(words)}}
    lm = Tokenizer(models.WordLevel(lm_vocab, unk_token="<unk>"))
    lm.pre_tokenizer = pre_tokenizers.Whitespace()
    lm.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    lm.save(str(d / "tokenizer.json"))
    qv = {"[PAD]": 0, "[UNK]": 1, "[CLS]": 2, "[SEP]": 3, **{w: i + 4 for i, w in enumerate(words)}}
    qf = Tokenizer(models.WordPiece(qv, unk_token="[UNK]"))
    qf.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    qf.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", special_tokens=[("[CLS]", 2), ("[SEP]", 3)]
    )
    (d / "qformer_tokenizer").mkdir()
    qf.save(str(d / "qformer_tokenizer" / "tokenizer.json"))


def test_checkpoint_tokenizers_are_used_when_present(tmp_path):
    _write_tokenizers(tmp_path)
    t = tok.load_tokenizer(tmp_path)
    assert not t.is_byte_level
    out = t(["pick up the red block", "push"], 5)
    np.testing.assert_array_equal(out["lm"], [[1, 3, 4, 5, 6], [1, 8, 0, 0, 0]])
    # truncation keeps [SEP] last; padding is 0 so mask = tokens != 0
    np.testing.assert_array_equal(out["qformer"], [[2, 4, 5, 6, 3], [2, 9, 3, 0, 0]])
    assert out["lm"].dtype == np.int32 and out["qformer"].dtype == np.int32


def test_byte_tokenizer_fallback(tmp_path):
    from hirt_jax import text

    assert tok.load_tokenizer(None).is_byte_level
    with pytest.warns(UserWarning, match="byte-level"):
        t = tok.load_tokenizer(tmp_path)
    out = t("push the button", 20)
    np.testing.assert_array_equal(out["lm"], text.tokenize("push the button", 20))
    np.testing.assert_array_equal(out["qformer"], text.tokenize("push the button", 20))
    with pytest.raises(text.TextTooLong):
        t("push the button", 8)


def test_hub_style_7b_config_reproduces_the_instructblip_7b_preset(tmp_path):
    """A sparse hub-style config.json (defaults omitted, as Salesforce/instructblip-vicuna-7b's)
    yields overrides that leave the instructblip-7b preset's VLM unchanged."""
    from hirt_jax.models import get_config

    (tmp_path / "config.json").write_text(
        json.dumps(
            {
                "model_type": "instructblip",
                "num_query_tokens": 32,
                "qformer_config": {"model_type": "instructblip_qformer", "vocab_size": 30523},
                "text_config": {
                    "model_type": "llama",
                    "vocab_size": 32001,
                    "torch_dtype": "float16",
                    "max_sequence_length": 2048,
                    "pad_token_id": 0,
                },
                "vision_config": {"model_type": "instructblip_vision_model"},
            }
        )
    )
    overrides = ib.vlm_config_from_hf(ib.read_hf_config(tmp_path))
    preset = get_config("instructblip-7b")
    cfg = get_config("instructblip-7b", **overrides)
    assert (cfg.vit, cfg.qformer, cfg.lm) == (preset.vit, preset.qformer, preset.lm)


def test_cli_converts_to_orbax(reference, tmp_path, capsys):
    from hirt_jax.weights.__main__ import main

    _, ckpt = reference
    main([str(ckpt), str(tmp_path / "out"), "--dtype", "float32"])
    assert '"params": ' in capsys.readouterr().out
    ov, p = ib.load_vlm_weights(tmp_path / "out")
    ov0, p0 = ib.convert_instructblip(ckpt)
    assert ov == ov0
    _assert_trees_equal(p, p0)


def test_train_vlm_weights_wiring(reference, tmp_path):
    """train.py --vlm-weights: the config comes from the checkpoint without reading tensors,
    and the train state's base VLM leaves become the pretrained ones (LoRA keeps B = 0)."""
    import jax
    from flax import traverse_util

    from hirt_jax import train_lib as TL
    from hirt_jax.models import HiRT, get_config

    _, ckpt = reference
    overrides, none = ib.read_vlm_config(ckpt)
    assert none is None and overrides == ib.convert_instructblip(ckpt)[0]
    with pytest.raises(ib.WeightConversionError, match="neither a Hugging Face"):
        ib.read_vlm_config(tmp_path)
    cfg = get_config("tiny", "hirt", **overrides)
    image, lm_tokens, qf_tokens = _inputs()
    vlm = HiRT(cfg).init(jax.random.PRNGKey(1), image, lm_tokens, qf_tokens, method=HiRT.encode)["params"]["vlm"]
    state = {"params": {"vlm": vlm, "policy": {}}, "opt_state": ()}
    new = TL.load_pretrained_vlm(state, str(ckpt))
    _, pre = ib.load_vlm_weights(ckpt)
    got = traverse_util.flatten_dict(jax.device_get(new["params"]["vlm"]))
    for k, v in traverse_util.flatten_dict(pre).items():
        np.testing.assert_array_equal(got[k], v)
    lora_b = [k for k in got if k[-1] == "lora_b"]
    assert lora_b and all(not np.any(got[k]) for k in lora_b)
    with pytest.raises(TL.TrainError, match="--vlm-weights"):
        TL.load_pretrained_vlm(state, str(tmp_path))
