"""Unit tests of hirt_jax.models (tiny preset, batch 2, 32x32 images; big presets abstractly)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import flax.linen as nn
from flax import traverse_util

from hirt_jax import text
from hirt_jax.models import (
    VARIANTS,
    MAPHead,
    count_params,
    get_config,
    init_params,
    policy_action,
    random_params,
    trainable_mask,
    vlm_latent,
)
from hirt_jax.models.film_cnn import DepthwiseConv, FiLM, FiLMEfficientNet, GroupNorm, PointwiseConv
from hirt_jax.models.layers import LORA_LEAVES
from hirt_jax.models.llm import LlamaModel
from hirt_jax.models.policy import SpatialSoftmax

B, S = 2, 32


def _inputs(cfg, seed=0, T=None):
    r = np.random.RandomState(seed)
    T = T or cfg.context_len
    img = jnp.asarray(r.randint(0, 256, (B, S, S, 3)), jnp.uint8)
    tok = jnp.asarray(text.tokenize(["pick up the red block", "reach"], 24))
    fr = jnp.asarray(r.randint(0, 256, (B, T, S, S, 3 * cfg.num_views)), jnp.uint8)
    fm = jnp.ones((B, T), bool).at[1, 0].set(False)
    return img, tok, fr, fm


@functools.lru_cache(maxsize=None)
def _model(variant="hirt", **kw):
    cfg = get_config("tiny", variant, **kw)
    params = init_params(cfg, jax.random.PRNGKey(0))
    return cfg, params


@functools.lru_cache(maxsize=None)
def _abstract(variant="hirt", **kw):
    """(config, init_params' tree of ShapeDtypeStructs): for tests of structure, no compile."""
    cfg = get_config("tiny", variant, **kw)
    return cfg, jax.eval_shape(functools.partial(init_params, cfg), jax.random.PRNGKey(0))


@functools.lru_cache(maxsize=None)
def _fns(cfg):
    return jax.jit(functools.partial(vlm_latent, cfg)), jax.jit(functools.partial(policy_action, cfg))


def _perturb(tree, key, scale=0.1):
    leaves, td = jax.tree_util.tree_flatten(tree)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(
        td, [x + scale * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)]
    )


def test_random_params_match_the_init_tree_and_run():
    # The host-filled timing weights: init_params' tree, shapes and dtypes; deterministic in
    # the seed; a forward pass gives finite outputs.
    cfg, params = _model()
    r0, r0b, r1 = random_params(cfg, 0), random_params(cfg, 0), random_params(cfg, 1)
    assert jax.tree_util.tree_structure(r0) == jax.tree_util.tree_structure(params)
    for a, b in zip(jax.tree_util.tree_leaves(r0), jax.tree_util.tree_leaves(params)):
        assert a.shape == b.shape and a.dtype == b.dtype
    same = [bool((a == b).all()) for a, b in zip(jax.tree_util.tree_leaves(r0), jax.tree_util.tree_leaves(r0b))]
    assert all(same)
    differ = [
        bool((a != b).any())
        for a, b in zip(jax.tree_util.tree_leaves(r0), jax.tree_util.tree_leaves(r1))
        if a.ndim >= 2
    ]
    assert differ and all(differ)
    scales = [x for p, x in traverse_util.flatten_dict(r0).items() if p[-1] == "scale"]
    assert scales and all(bool((x == 1).all()) for x in scales)
    img, tok, fr, fm = _inputs(cfg)
    vlm, pol = _fns(cfg)
    z = vlm(r0, img, tok)
    dxyz, grip = pol(r0, fr, fm, z)
    assert np.isfinite(np.asarray(z)).all() and np.isfinite(np.asarray(dxyz)).all()


# ---------------------------------------------------------------- text / config
def test_tokenizer():
    t = text.tokenize(["ab", "a" * 50], 8, truncate=True)
    assert t.dtype == np.int32 and t.shape == (2, 8)
    assert list(t[0]) == [text.BOS_ID, ord("a") + 3, ord("b") + 3, text.EOS_ID, 0, 0, 0, 0]
    assert t[1, -1] == text.EOS_ID and (t[1] != 0).all()
    assert text.detokenize(t[:1]) == ["ab"]
    with pytest.raises(text.TextTooLong, match="needs 52 tokens .* max_text_len >= 52"):
        text.tokenize(["ab", "a" * 50], 8)


def test_get_config_overrides_and_errors():
    cfg = get_config("tiny", "hirt", latent_dim=32, vit__depth=1, lora={"rank": 2})
    assert (cfg.latent_dim, cfg.vit.depth, cfg.lora.rank) == (32, 1, 2)
    hash(cfg)
    assert get_config("tiny", "hirt-ic").context_len == 1
    assert get_config("tiny", "hirt").context_len == 6
    assert get_config("tiny", "hirt-as").async_sampling is False
    assert get_config("tiny", "hirt").async_sampling is True
    assert get_config("tiny", "rt1").uses_vlm is False
    assert get_config("tiny", "vanilla-vla").vlm_every_step is True
    for bad, msg in [
        (dict(nope=1), "unknown config field"),
        (dict(vit__nope=1), "unknown config field"),
        (dict(foo__x=1), "unknown config section"),
        (dict(latent_dim="a"), "want int"),
        (dict(compute_dtype="f8"), "compute_dtype"),
        (dict(vit__num_heads=3), "divisible"),
    ]:
        with pytest.raises(ValueError, match=msg):
            get_config("tiny", "hirt", **bad)
    with pytest.raises(ValueError, match="unknown variant"):
        get_config("tiny", "hirt-x")
    # the benches' --set KEY=VALUE strings
    from hirt_jax.models import parse_sets

    sets = parse_sets(["compute_dtype=bfloat16", "vit.depth=1", "lora__rank=2"])
    assert sets == {"compute_dtype": "bfloat16", "vit__depth": 1, "lora__rank": 2}
    assert get_config("tiny", "hirt", **sets).vit.depth == 1
    with pytest.raises(ValueError, match="key=value"):
        parse_sets(["compute_dtype"])
    with pytest.raises(ValueError, match="unknown preset"):
        get_config("huge")


# ---------------------------------------------------------------- shapes, every variant
@pytest.mark.parametrize("variant", VARIANTS)
def test_shapes_dtypes_abstract_every_variant(variant):
    """Every variant traces under jit with the right shapes/dtypes (jax.eval_shape: no XLA
    compile, so all six stay cheap; the concrete run of each is the `slow` test below)."""
    cfg = get_config("tiny", variant)
    params = jax.eval_shape(functools.partial(init_params, cfg), jax.random.PRNGKey(0))
    assert set(params) == {"vlm", "policy"}
    img, tok, fr, fm = _inputs(cfg)
    lat = jax.eval_shape(jax.jit(functools.partial(vlm_latent, cfg)), params, img, tok)
    assert lat.shape == (B, cfg.latent_dim) and lat.dtype == jnp.float32
    dxyz, grip = jax.eval_shape(jax.jit(functools.partial(policy_action, cfg)), params, fr, fm, lat)
    assert dxyz.shape == (B, 3) and grip.shape == (B,)
    assert dxyz.dtype == jnp.float32 and grip.dtype == jnp.float32
    m = trainable_mask(cfg, params)
    assert jax.tree_util.tree_structure(m) == jax.tree_util.tree_structure(params)


@pytest.mark.parametrize("variant", [pytest.param(v, marks=() if v == "hirt" else pytest.mark.slow) for v in VARIANTS])
def test_shapes_dtypes_under_jit(variant):
    cfg, params = _model(variant)
    assert set(params) == {"vlm", "policy"}
    img, tok, fr, fm = _inputs(cfg)
    fv, fp = _fns(cfg)
    lat = fv(params, img, tok)
    assert lat.shape == (B, cfg.latent_dim) and lat.dtype == jnp.float32
    dxyz, grip = fp(params, fr, fm, lat)
    assert dxyz.shape == (B, 3) and grip.shape == (B,)
    assert dxyz.dtype == jnp.float32 and grip.dtype == jnp.float32
    assert np.isfinite(np.asarray(dxyz)).all() and np.isfinite(np.asarray(grip)).all()
    # each function only needs its own subtree
    lat2 = fv({"vlm": params["vlm"]}, img, tok)
    np.testing.assert_allclose(lat, lat2, rtol=1e-6, atol=1e-6)
    m = trainable_mask(cfg, params)
    assert jax.tree_util.tree_structure(m) == jax.tree_util.tree_structure(params)


@pytest.mark.parametrize("preset", ["base", "instructblip-7b"])
def test_large_presets_abstract(preset):
    cfg = get_config(preset, "hirt")
    params = jax.eval_shape(functools.partial(init_params, cfg), jax.random.PRNGKey(0))
    n_vlm, n_pol = count_params(params["vlm"]), count_params(params["policy"])
    assert n_vlm > 10 * n_pol
    if preset == "instructblip-7b":
        assert 7.5e9 < n_vlm < 8.5e9, n_vlm
        assert params["vlm"]["language_model"]["embed_tokens"]["embedding"].shape == (32001, 4096)
        assert params["vlm"]["query_tokens"].shape == (1, 32, 768)
        assert "crossattention" in params["vlm"]["qformer"]["encoder"]["layer_0"]
        assert "crossattention" not in params["vlm"]["qformer"]["encoder"]["layer_1"]
    else:
        assert 2e8 < n_vlm < 9e8 and 25e6 < n_pol < 45e6, (n_vlm, n_pol)
    img = jax.ShapeDtypeStruct((1, 224, 224, 3), jnp.uint8)
    tok = jax.ShapeDtypeStruct((1, cfg.max_text_len), jnp.int32)
    lat = jax.eval_shape(functools.partial(vlm_latent, cfg), params, img, tok)
    assert lat.shape == (1, cfg.latent_dim)
    fr = jax.ShapeDtypeStruct((1, 6, 64, 64, 3), jnp.uint8)
    a, g = jax.eval_shape(
        functools.partial(policy_action, cfg), params, fr, jax.ShapeDtypeStruct((1, 6), jnp.bool_), lat
    )
    assert a.shape == (1, 3) and g.shape == (1,)


# ---------------------------------------------------------------- tracing
def test_no_retrace_on_same_shapes():
    cfg, params = _model("hirt")
    img, tok, fr, fm = _inputs(cfg)
    n = {"v": 0, "p": 0}

    def fv(p, i, t):
        n["v"] += 1
        return vlm_latent(cfg, p, i, t)

    def fp(p, f, m, z):
        n["p"] += 1
        return policy_action(cfg, p, f, m, z)

    fv, fp = jax.jit(fv), jax.jit(fp)
    for s in range(3):
        img, tok, fr, fm = _inputs(cfg, seed=s)
        z = fv(params, img, tok)
        fp(params, fr, fm, z)
    # same config rebuilt from scratch is the same static arg
    cfg2 = get_config("tiny", "hirt")
    assert cfg2 == cfg and hash(cfg2) == hash(cfg)
    assert n == {"v": 1, "p": 1}


# ---------------------------------------------------------------- invariances
def test_film_identity_at_init():
    h = jax.random.normal(jax.random.PRNGKey(1), (2, 4, 4, 8))
    z = jax.random.normal(jax.random.PRNGKey(2), (2, 16))
    film = FiLM()
    p = film.init(jax.random.PRNGKey(0), h, z)
    np.testing.assert_array_equal(film.apply(p, h, z), h)
    cfg, _ = _model("hirt")
    cnn = FiLMEfficientNet(cfg.policy)
    imgs = jnp.asarray(np.random.RandomState(0).randint(0, 256, (2, S, S, 3)), jnp.uint8)
    pc = cnn.init(jax.random.PRNGKey(0), imgs, z)
    np.testing.assert_allclose(cnn.apply(pc, imgs, z), cnn.apply(pc, imgs, 3 * z), atol=1e-6)


@pytest.mark.parametrize("size,kernel,stride", [(16, 3, 1), (16, 3, 2), (9, 3, 2), (8, 5, 2), (7, 5, 1)])
def test_depthwise_shifted_equals_grouped_convolution(size, kernel, stride):
    x = jax.random.normal(jax.random.PRNGKey(0), (3, size, size, 6))
    mods = {impl: DepthwiseConv(kernel, stride, impl=impl) for impl in ("shifted", "grouped")}
    params = mods["grouped"].init(jax.random.PRNGKey(1), x)
    ref = nn.Conv(6, (kernel, kernel), (stride, stride), padding="SAME", feature_group_count=6, use_bias=False)
    # the parameter nn.Conv's grouped convolution has, drawn the same
    np.testing.assert_array_equal(params["params"]["kernel"], ref.init(jax.random.PRNGKey(1), x)["params"]["kernel"])
    want = ref.apply(params, x)
    assert want.shape == (3, -(-size // stride), -(-size // stride), 6)
    outs, grads = {}, {}
    for impl, m in mods.items():
        outs[impl], vjp = jax.vjp(lambda p, x: m.apply(p, x), params, x)
        grads[impl] = vjp(jnp.cos(outs[impl]))
    np.testing.assert_allclose(outs["shifted"], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(outs["grouped"], want, rtol=1e-5, atol=1e-5)
    for g1, g2 in zip(jax.tree_util.tree_leaves(grads["shifted"]), jax.tree_util.tree_leaves(grads["grouped"])):
        np.testing.assert_allclose(g1, g2, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="impl='fft'"):
        DepthwiseConv(kernel, stride, impl="fft").init(jax.random.PRNGKey(1), x)


def test_policy_cnn_depthwise_setting_changes_speed_only():
    """policy.depthwise picks DepthwiseConv's impl in every block: one parameter tree, the
    same feature map; an unknown name is refused by the config."""
    cfg, _ = _model("hirt")
    imgs = jnp.asarray(np.random.RandomState(0).randint(0, 256, (2, S, S, 3)), jnp.uint8)
    z = jax.random.normal(jax.random.PRNGKey(2), (2, 16))
    cnns = {d: FiLMEfficientNet(dataclasses.replace(cfg.policy, depthwise=d)) for d in ("shifted", "grouped")}
    p = cnns["grouped"].init(jax.random.PRNGKey(0), imgs, z)
    assert jax.tree.structure(p) == jax.tree.structure(cnns["shifted"].init(jax.random.PRNGKey(0), imgs, z))
    outs = {}
    for d, cnn in cnns.items():
        impls = []

        def record(f, args, kwargs, ctx):
            if isinstance(ctx.module, DepthwiseConv):
                impls.append(ctx.module.impl)
            return f(*args, **kwargs)

        with nn.intercept_methods(record):
            outs[d] = cnn.apply(p, imgs, z)
        assert impls and set(impls) == {d}
    np.testing.assert_allclose(outs["shifted"], outs["grouped"], rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="policy.depthwise='fft'"):
        dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, depthwise="fft")).validate()


@pytest.mark.parametrize("groups", [8, 3, 1, 24])
def test_group_norm_and_pointwise_conv_are_the_flax_layers(groups):
    """Same parameters (names, shapes, initial values) and the same values and gradients as
    nn.GroupNorm and nn.Conv(features, (1, 1)): checkpoints of either load into the other."""
    x = 3.0 * jax.random.normal(jax.random.PRNGKey(0), (3, 5, 4, 24)) + 1.0
    pairs = [
        (GroupNorm(groups), nn.GroupNorm(num_groups=groups)),
        (PointwiseConv(16), nn.Conv(16, (1, 1))),
        (PointwiseConv(16, use_bias=False), nn.Conv(16, (1, 1), use_bias=False)),
    ]
    for ours, ref in pairs:
        p_ours, p_ref = ours.init(jax.random.PRNGKey(1), x), ref.init(jax.random.PRNGKey(1), x)
        jax.tree_util.tree_map(np.testing.assert_array_equal, p_ours, p_ref)
        p = _perturb(p_ref, jax.random.PRNGKey(2), scale=0.5)
        want, vjp_ref = jax.vjp(lambda p, x: ref.apply(p, x), p, x)
        got, vjp_ours = jax.vjp(lambda p, x: ours.apply(p, x), p, x)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
        ct = jnp.cos(want)
        for g1, g2 in zip(jax.tree_util.tree_leaves(vjp_ours(ct)), jax.tree_util.tree_leaves(vjp_ref(ct))):
            np.testing.assert_allclose(g1, g2, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="5 groups do not divide 24 channels"):
        GroupNorm(5).init(jax.random.PRNGKey(1), x)


def test_stem_stride_sets_the_feature_map_size():
    cfg, _ = _model("hirt")
    z = jnp.zeros((1, 16))
    imgs = jnp.zeros((1, 32, 32, 3), jnp.uint8)
    for stem, side in ((2, 32 // (2 * 8)), (1, 32 // 8)):
        pc = dataclasses.replace(
            cfg.policy, stem_stride=stem, stages=((1, 3, 2, 8, 1), (2, 3, 2, 8, 1), (2, 3, 2, 8, 1))
        )
        cnn = FiLMEfficientNet(pc)
        shape = jax.eval_shape(lambda: cnn.init_with_output(jax.random.PRNGKey(0), imgs, z)[0]).shape
        assert shape[1:3] == (side, side)


def test_more_cells_than_the_spatial_table_names_the_setting_that_fits():
    cfg, params = _abstract("hirt", policy__max_spatial_tokens=2)  # 32 px frames give a 2 x 2 map
    img, tok, fr, fm = _inputs(cfg)
    z = jnp.zeros((B, cfg.latent_dim))
    with pytest.raises(ValueError, match=r"4 tokens per frame .* set policy.max_spatial_tokens=4"):
        jax.eval_shape(functools.partial(policy_action, cfg), params, fr, fm, z)


def test_spatial_softmax_finds_the_peak_and_keypoint_tokens_run():
    # A map with one hot cell: a keypoint whose channel reads it lands on that cell's (x, y).
    fmap = np.zeros((1, 5, 7, 2), np.float32)
    fmap[0, 1, 5, 0] = 60.0
    kp = SpatialSoftmax(1)
    p = kp.init(jax.random.PRNGKey(0), jnp.asarray(fmap))
    p = {"params": {**p["params"], "conv": {"kernel": jnp.array([[[[1.0], [0.0]]]]), "bias": jnp.zeros(1)}}}
    np.testing.assert_allclose(kp.apply(p, jnp.asarray(fmap)), [[[5 / 6 * 2 - 1, 1 / 4 * 2 - 1]]], atol=1e-4)
    # The policy with keypoints: K tokens per view instead of h*w, and the action moves with them.
    cfg, params = _model("hirt", policy__keypoints=4)
    img, tok, fr, fm = _inputs(cfg)
    assert "keypoints" in params["policy"]
    fv, fp = _fns(cfg)
    z = fv(params, img, tok)
    a1, _ = fp(params, fr, fm, z)
    a2, _ = fp(params, jnp.roll(fr, 8, axis=3), fm, z)
    assert a1.shape == (B, 3) and np.isfinite(a1).all() and not np.allclose(a1, a2, atol=1e-5)


def test_latent_query_adds_a_latent_projection_to_the_map_probe():
    # With the query projection zeroed the policy is the plain one; with it, the latent moves
    # the pooling. Variants without the prefix (hirt-cd, rt1) get no query.
    cfg, params = _model("hirt", policy__latent_query=True)
    cfg0, _ = _model("hirt")
    img, tok, fr, fm = _inputs(cfg)
    pol = params["policy"]
    assert "query_proj" in pol
    zeroed = {**params, "policy": {**pol, "query_proj": jax.tree.map(jnp.zeros_like, pol["query_proj"])}}
    plain = {**params, "policy": {k: v for k, v in pol.items() if k != "query_proj"}}
    z = _fns(cfg)[0](params, img, tok)
    np.testing.assert_allclose(_fns(cfg)[1](zeroed, fr, fm, z)[0], _fns(cfg0)[1](plain, fr, fm, z)[0], atol=1e-5)
    assert not np.allclose(_fns(cfg)[1](params, fr, fm, z)[0], _fns(cfg0)[1](plain, fr, fm, z)[0], atol=1e-5)
    for variant in ("hirt-cd", "rt1"):
        assert "query_proj" not in _abstract(variant, policy__latent_query=True)[1]["policy"]


def test_lora_at_init_equals_base():
    cfg, params = _model("hirt")
    cfg0 = dataclasses.replace(cfg, lora=dataclasses.replace(cfg.lora, rank=0))
    flat = traverse_util.flatten_dict(params["vlm"])
    n_lora = sum(1 for k in flat if k[-1] in LORA_LEAVES)
    assert n_lora > 0
    base = traverse_util.unflatten_dict({k: v for k, v in flat.items() if k[-1] not in LORA_LEAVES})
    ref_tree = jax.eval_shape(functools.partial(init_params, cfg0), jax.random.PRNGKey(0))["vlm"]
    assert jax.tree_util.tree_structure(ref_tree) == jax.tree_util.tree_structure(base)
    img, tok, _, _ = _inputs(cfg)
    np.testing.assert_allclose(
        _fns(cfg)[0](params, img, tok),
        jax.jit(functools.partial(vlm_latent, cfg0))({"vlm": base}, img, tok),
        rtol=1e-5,
        atol=1e-5,
    )


def test_map_masked_tokens_cannot_change_output():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 7, 16))
    mask = jnp.array([[1, 1, 1, 0, 0, 1, 0], [1, 0, 0, 0, 0, 0, 0]], bool)
    m = MAPHead(num_heads=2, mlp_dim=32)
    p = m.init(jax.random.PRNGKey(1), x, mask)
    y = m.apply(p, x, mask)
    x2 = jnp.where(mask[..., None], x, 100.0 * jax.random.normal(jax.random.PRNGKey(3), x.shape))
    np.testing.assert_allclose(y, m.apply(p, x2, mask), atol=1e-5)
    assert y.shape == (2, 16)
    assert not np.allclose(y, m.apply(p, x2, None), atol=1e-3)


def test_lm_is_causal():
    cfg, _ = _model("hirt")
    lm = LlamaModel(cfg.lm, cfg.lora)
    pre = jax.random.normal(jax.random.PRNGKey(0), (1, 3, cfg.lm.width))
    tok = jnp.asarray(text.tokenize(["abcdef"], 8))
    p = lm.init(jax.random.PRNGKey(1), pre, tok)
    h1, _ = lm.apply(p, pre, tok)
    tok2 = tok.at[0, 5].set(100)
    h2, _ = lm.apply(p, pre, tok2)
    k = 3 + 5
    np.testing.assert_allclose(h1[:, :k], h2[:, :k], atol=1e-5)
    assert not np.allclose(h1[:, k:], h2[:, k:], atol=1e-4)


def test_padding_and_frame_masks_honoured():
    cfg, params = _model("hirt")
    img, _, fr, fm = _inputs(cfg)
    fv, fp = _fns(cfg)
    t16 = jnp.asarray(text.tokenize(["pick", "reach it"], 16))
    t24 = jnp.asarray(text.tokenize(["pick", "reach it"], 24))
    np.testing.assert_allclose(fv(params, img, t16), fv(params, img, t24), atol=1e-5)
    z = fv(params, img, t16)
    noise = jnp.asarray(np.random.RandomState(9).randint(0, 256, fr.shape), jnp.uint8)
    fr2 = jnp.where(fm[:, :, None, None, None], fr, noise)
    a1, g1 = fp(params, fr, fm, z)
    a2, g2 = fp(params, fr2, fm, z)
    np.testing.assert_allclose(a1, a2, atol=1e-5)
    np.testing.assert_allclose(g1, g2, atol=1e-5)


# ---------------------------------------------------------------- training-related
def test_gradients_only_where_mask_allows():
    cfg, params = _model("hirt")
    img, tok, fr, fm = _inputs(cfg)
    mask = trainable_mask(cfg, params)
    fm_flat = traverse_util.flatten_dict(mask)
    assert not fm_flat[("vlm", "vision_model", "encoder", "layers_0", "self_attn", "qkv", "kernel")]
    assert fm_flat[("vlm", "vision_model", "encoder", "layers_0", "self_attn", "qkv", "lora_b")]
    assert fm_flat[("vlm", "map", "probe")] and all(v for k, v in fm_flat.items() if k[0] == "policy")

    def loss(p):
        z = vlm_latent(cfg, p, img, tok)
        a, g = policy_action(cfg, p, fr, fm, z)
        return jnp.sum(a**2) + jnp.sum(g**2)

    labels = jax.tree_util.tree_map(lambda t: "train" if t else "freeze", mask)
    tx = optax.multi_transform({"train": optax.adam(1e-2), "freeze": optax.set_to_zero()}, labels)
    state = tx.init(params)

    @jax.jit
    def step(p, s):
        g = jax.grad(loss)(p)
        u, s = tx.update(g, s, p)
        return optax.apply_updates(p, u), g

    new, grads = step(params, state)
    fg = traverse_util.flatten_dict(grads)
    # LoRA B gets gradient at init (A does not, as B == 0): the adapters can learn.
    assert any(np.abs(np.asarray(v)).max() > 0 for k, v in fg.items() if k[-1] == "lora_b" and k[1] == "language_model")
    f0, f1 = traverse_util.flatten_dict(params), traverse_util.flatten_dict(new)
    for k in f0:
        changed = not np.array_equal(np.asarray(f0[k]), np.asarray(f1[k]))
        if not fm_flat[k]:
            assert not changed, k
    assert not np.array_equal(f0[("vlm", "map", "probe")], f1[("vlm", "map", "probe")])
    assert not np.array_equal(f0[("policy", "head_out", "kernel")], f1[("policy", "head_out", "kernel")])
    # rt1's text encoder is fully trainable
    cfg_rt1, p_rt1 = _abstract("rt1")
    assert all(jax.tree_util.tree_leaves(trainable_mask(cfg_rt1, p_rt1)))


def test_bf16_compute_matches_f32():
    cfg, params = _model("hirt")
    # non-trivial FiLM / LoRA so bf16 paths are exercised
    params = {"vlm": _perturb(params["vlm"], jax.random.PRNGKey(5), 0.02), "policy": params["policy"]}
    cfg16 = dataclasses.replace(cfg, compute_dtype="bfloat16")
    img, tok, fr, fm = _inputs(cfg)
    z32 = jax.jit(functools.partial(vlm_latent, cfg))(params, img, tok)
    z16 = jax.jit(functools.partial(vlm_latent, cfg16))(params, img, tok)
    assert z16.dtype == jnp.float32
    scale = float(jnp.abs(z32).max())
    np.testing.assert_allclose(z16, z32, atol=0.05 * scale + 1e-3)
    a32, g32 = _fns(cfg)[1](params, fr, fm, z32)
    a16, g16 = jax.jit(functools.partial(policy_action, cfg16))(params, fr, fm, z32)
    sa = float(jnp.abs(a32).max()) + float(jnp.abs(g32).max())
    np.testing.assert_allclose(a16, a32, atol=0.05 * sa + 1e-3)
    np.testing.assert_allclose(g16, g32, atol=0.05 * sa + 1e-3)


def test_stem_film_is_the_identity_at_init_and_conditions_the_stem_once_trained():
    # film_stem's zero-initialised gamma/beta leave the plain CNN's output; a non-zero gamma
    # makes the stem's features (and so the action) depend on the latent.
    cfg, params = _model("hirt", policy__stem_film=True)
    cfg0, _ = _model("hirt")
    img, tok, fr, fm = _inputs(cfg)
    cnn = params["policy"]["cnn"]
    assert "film_stem" in cnn
    plain = {**params, "policy": {**params["policy"], "cnn": {k: v for k, v in cnn.items() if k != "film_stem"}}}
    z = _fns(cfg)[0](params, img, tok)
    np.testing.assert_allclose(_fns(cfg)[1](params, fr, fm, z)[0], _fns(cfg0)[1](plain, fr, fm, z)[0], atol=1e-5)
    film = cnn["film_stem"]
    gamma = {**film["gamma"], "kernel": jax.random.normal(jax.random.PRNGKey(1), film["gamma"]["kernel"].shape)}
    moved = {**params, "policy": {**params["policy"], "cnn": {**cnn, "film_stem": {**film, "gamma": gamma}}}}
    a1, _ = _fns(cfg)[1](moved, fr, fm, z)
    a2, _ = _fns(cfg)[1](moved, fr, fm, 2.0 * z)
    a0, _ = _fns(cfg)[1](params, fr, fm, 2.0 * z)
    assert not np.allclose(a1, a2, atol=1e-5) and not np.allclose(a2, a0, atol=1e-5)
