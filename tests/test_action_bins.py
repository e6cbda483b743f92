"""The binned Δxyz head (policy.action_bins): parameters, decoding, loss, learning, refusals."""

import functools
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from hirt_jax import data as D
from hirt_jax import models as M
from hirt_jax import train_config as TC
from hirt_jax import train_lib as TL
from hirt_jax.models import policy as P

API = TC.model_api()
SMALL = [
    "policy.context_len=2",
    "policy.stages=[[1,3,2,8,1],[2,3,2,16,1]]",
    "policy.head_channels=0",
    "vit.image_size=16",
    "vit.depth=1",
    "lm.depth=1",
    "qformer.num_layers=1",
]
K = 9


def _inputs(b=3):
    frames = jax.random.randint(jax.random.PRNGKey(1), (b, 2, 16, 16, 3), 0, 256).astype(jnp.uint8)
    return frames, jnp.ones((b, 2), bool)


def test_bins_change_only_the_head_and_the_action_is_a_bin_centre():
    plain = M.get_config("tiny", "hirt", **M.parse_sets(SMALL))
    cfg = M.get_config("tiny", "hirt", **M.parse_sets([*SMALL, f"policy.action_bins={K}"]))
    p0 = jax.eval_shape(functools.partial(M.init_params, plain), jax.random.PRNGKey(0))
    p = M.init_params(cfg, jax.random.PRNGKey(0))
    assert p0["policy"]["head_out"]["kernel"].shape[-1] == 4  # the paper's regression head
    assert p["policy"]["head_out"]["kernel"].shape[-1] == 3 * K + 1
    frames, mask = _inputs()
    z = jax.random.normal(jax.random.PRNGKey(2), (3, cfg.latent_dim))
    logits, grip, centres = jax.jit(functools.partial(M.policy_logits, cfg))(p, frames, mask, z)
    assert logits.shape == (3, 1, 3, K) and grip.shape == (3, 1) and centres.shape == (K,)
    np.testing.assert_allclose(centres, np.linspace(-3.0, 3.0, K), atol=1e-6)
    dxyz, g = jax.jit(functools.partial(M.policy_action, cfg))(p, frames, mask, z)
    np.testing.assert_array_equal(dxyz, np.asarray(centres)[np.argmax(np.asarray(logits[:, 0]), -1)])
    np.testing.assert_allclose(g, grip[:, 0], rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="action_bins"):
        M.policy_logits(plain, p0, frames, mask, z)


def test_binned_loss_is_the_cross_entropy_at_the_nearest_bin():
    """A stand-in model with known logits: ce = -log softmax at each axis's nearest bin (the end
    bin beyond the range), summed over axes; mse is that of the most likely bins' centres."""
    centres = jnp.array([-1.0, 0.0, 1.0])
    logits = jnp.log(jnp.array([[[[0.2, 0.5, 0.3], [0.6, 0.3, 0.1], [0.1, 0.1, 0.8]]]]))  # [1, 1, 3, 3]
    api = types.SimpleNamespace(
        vlm_latent=lambda cfg, p, image, tokens: jnp.zeros((1, 1)),
        policy_logits=lambda cfg, p, f, m, z: (logits, jnp.zeros((1, 1)), centres),
    )
    mcfg = types.SimpleNamespace(action_bins=3)
    stats = {"mean": jnp.zeros(3), "std": jnp.ones(3)}
    batch = {
        "image": None,
        "tokens": None,
        "frames": None,
        "frame_mask": None,
        "action": jnp.array([[0.9, -0.4, 5.0, 0.0]]),  # nearest bins: 2, 1, 2 (5.0 beyond the range)
    }
    loss, m = TL.loss_fn(api, mcfg, "float32", stats, {}, batch)
    ce = -(np.log(0.3) + np.log(0.3) + np.log(0.8))
    np.testing.assert_allclose(m["ce"], ce, rtol=1e-5)
    decoded = np.array([0.0, -1.0, 1.0])  # the most likely bins: 1, 0, 2
    np.testing.assert_allclose(m["mse"], np.sum((decoded - [0.9, -0.4, 5.0]) ** 2), rtol=1e-5)
    np.testing.assert_allclose(loss, ce + m["bce"], rtol=1e-5)  # the fit term is ce, not mse


def test_binned_head_fits_a_batch():
    """A few Adam steps on one batch of synthetic demos: the bins' cross-entropy falls well below
    its value at initialisation (about 3 log K)."""
    cfg, tcfg = TC.make_configs(API, "tiny", "hirt", [*SMALL, f"policy.action_bins={K}"], steps=2, batch_size=8)
    demos = D.synthetic_demos(6, 8, 16)
    setup = TL.build(API, cfg, tcfg, demos)
    batch = next(iter(setup.val_batches))
    params = M.init_params(cfg, jax.random.PRNGKey(0))
    stats = {k: jnp.asarray(v) for k, v in setup.stats.items()}
    tx = optax.adam(3e-3)
    lf = functools.partial(TL.loss_fn, API, cfg, "float32", stats)

    @jax.jit
    def step(p, o):
        (loss, m), g = jax.value_and_grad(lf, has_aux=True)(p, batch)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, m

    opt = tx.init(params)
    first = None
    for _ in range(30):
        params, opt, m = step(params, opt)
        first = float(m["ce"]) if first is None else first
    assert first > 2.0 * np.log(K)
    assert float(m["ce"]) < 0.5 * first


def test_bin_settings_are_refused_with_the_fix():
    with pytest.raises(ValueError, match="action_bins=1"):
        M.get_config("tiny", "hirt", **M.parse_sets([*SMALL, "policy.action_bins=1"]))
    with pytest.raises(ValueError, match="aux_target"):
        M.get_config("tiny", "hirt", **M.parse_sets([*SMALL, "policy.action_bins=8", "policy.aux_target=true"]))
    with pytest.raises(ValueError, match="action_bin_range"):
        M.get_config("tiny", "hirt", **M.parse_sets([*SMALL, "policy.action_bins=8", "policy.action_bin_range=0"]))
    cfg, tcfg = TC.make_configs(API, "tiny", "hirt", [*SMALL, "policy.action_bins=8"], steps=2, batch_size=4)
    no_bins = types.SimpleNamespace(**{**vars(API), "policy_logits": None})
    with pytest.raises(TC.TrainError, match="no binned action head"):
        TL.build(no_bins, cfg, tcfg, D.synthetic_demos(4, 6, 16))
    decoded = P.decode_bins(cfg.policy, jnp.eye(8)[None, [0, 7, 3]])  # axes at bins 0, 7 and 3 of 8
    np.testing.assert_allclose(decoded, [[-3.0, 3.0, -3.0 + 6.0 * 3 / 7]], rtol=1e-6)
