"""Two instruction streams in vlm_latent: LM ids (``tokens``) and Q-Former ids (``qformer_tokens``)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hirt_jax import text
from hirt_jax.models import get_config, init_params, vlm_latent


@functools.lru_cache(maxsize=None)
def _model(variant="hirt"):
    cfg = get_config("tiny", variant)
    return cfg, init_params(cfg, jax.random.PRNGKey(0))


def _inputs():
    img = jnp.asarray(np.random.RandomState(0).randint(0, 256, (2, 32, 32, 3)), jnp.uint8)
    lm = jnp.asarray(text.tokenize(["pick up the red block", "reach"], 16, truncate=True))
    qf = jnp.asarray(text.tokenize(["red block", "reach the ball"], 8, truncate=True))  # other ids, other length
    return img, lm, qf


def test_vlm_two_streams_default_and_masks():
    cfg, params = _model()
    img, lm, qf = _inputs()
    f = jax.jit(functools.partial(vlm_latent, cfg))
    z_default = f(params, img, lm)
    # None -> the LM ids feed the Q-Former too (two programs: equal to float rounding)
    np.testing.assert_allclose(z_default, f(params, img, lm, lm), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(z_default, f(params, img, lm, None), rtol=1e-5, atol=1e-6)
    z = f(params, img, lm, qf)
    assert z.shape == (2, cfg.latent_dim) and np.isfinite(z).all()
    assert not np.allclose(z, z_default, atol=1e-6)  # the Q-Former stream is used
    # padding (id 0) is masked in each stream independently
    np.testing.assert_allclose(f(params, img, lm, jnp.pad(qf, ((0, 0), (0, 5)))), z, atol=1e-5)
    np.testing.assert_allclose(f(params, img, jnp.pad(lm, ((0, 0), (0, 4))), qf), z, atol=1e-5)
    # the Q-Former stream changes the latent only through the Q-Former: a row's latent
    # depends on its own Q-Former ids only
    qf2 = qf.at[1].set(qf[0])
    z2 = f(params, img, lm, qf2)
    np.testing.assert_allclose(z2[0], z[0], atol=1e-5)
    assert not np.allclose(z2[1], z[1], atol=1e-6)
    with pytest.raises(ValueError, match="batch"):
        vlm_latent(cfg, params, img, lm, qf[:1])


def test_rt1_ignores_qformer_tokens():
    cfg, params = _model("rt1")
    img, lm, qf = _inputs()
    np.testing.assert_array_equal(vlm_latent(cfg, params, img, lm), vlm_latent(cfg, params, img, lm, qf))
