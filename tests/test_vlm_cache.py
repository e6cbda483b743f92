"""TrainConfig.vlm_cache: the VLM's frozen features computed once per frame train the same
model as the VLM run inside every step (augmentation off), on both data paths and across a
resume; HiRT's two VLM stages compose to its latent exactly; a VLM whose features train is
refused before any work."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hirt_jax import data as D
from hirt_jax import models as M
from hirt_jax import train_config as TC
from hirt_jax import train_lib as TL

API = TC.model_api("toy")
DEMOS = D.synthetic_demos(3, 5, 16, seed=4)
RUN = dict(steps=12, batch_size=8, lr_policy=3e-3, lr_vlm=3e-3, warmup_steps=2, val_every=6, log_every=1)


def _train(path, stop_after=None, resume=False, **kw):
    mcfg, tcfg = TC.make_configs(API, "toy", "hirt", **{**RUN, **kw})
    return TL.train(str(path), API, mcfg, tcfg, DEMOS, progress=False, stop_after=stop_after, resume=resume)


def _leaves(t):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]


@pytest.mark.parametrize("placement", ["device", "host"])
def test_cached_features_train_what_the_vlm_in_the_step_trains(tmp_path, placement):
    ref = _train(tmp_path / "ref", data_on_device=placement)
    got = _train(tmp_path / "cache", data_on_device=placement, vlm_cache=True)
    np.testing.assert_allclose([l for _, l in got["history"]], [l for _, l in ref["history"]], rtol=1e-5)
    np.testing.assert_allclose(got["val_loss"], ref["val_loss"], rtol=1e-5)
    for a, b in zip(_leaves(got["params"]), _leaves(ref["params"])):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    arrays = got["setup"].arrays_host
    assert {"vlm_h", "vlm_valid"} <= set(arrays) and not {"front", "tokens"} & set(arrays)  # toy: wrist only
    assert len(arrays["vlm_h"]) == len(DEMOS.action)
    assert "vlm_cache_s" in got["timing"]


def test_a_cached_run_resumes_exactly(tmp_path):
    whole = _train(tmp_path / "whole", vlm_cache=True, aug_shift=2)
    _train(tmp_path / "split", stop_after=6, vlm_cache=True, aug_shift=2)
    resumed = _train(tmp_path / "split", resume=True, vlm_cache=True, aug_shift=2)
    for a, b in zip(_leaves(resumed["params"]), _leaves(whole["params"])):
        np.testing.assert_array_equal(a, b)


def test_augmentation_shifts_the_frames_and_leaves_the_features():
    batch = {
        "frames": jnp.arange(2 * 1 * 8 * 8 * 3, dtype=jnp.uint8).reshape(2, 1, 8, 8, 3),
        "vlm_h": jnp.ones((2, 1, 4)),
    }
    keys = [jax.random.PRNGKey(i) for i in range(8)]
    outs = [D.augment(k, batch, 2, 0.0) for k in keys]
    assert any(not np.array_equal(o["frames"], batch["frames"]) for o in outs)
    assert all(o["vlm_h"] is batch["vlm_h"] and "image" not in o for o in outs)


def test_hirt_latent_is_its_pooled_features():
    cfg = M.get_config("tiny", "hirt", lora__rank=0)
    p = M.init_params(cfg, jax.random.PRNGKey(1))
    rng = np.random.default_rng(0)
    img = jnp.asarray(rng.integers(0, 255, (2, 40, 40, 3)), jnp.uint8)
    tok = jnp.asarray(rng.integers(1, 200, (2, 12)), jnp.int32).at[1, 7:].set(0)
    h, valid = M.vlm_features(cfg, p, img, tok)
    assert h.shape == (2, cfg.qformer.num_queries + 12, cfg.lm.width) and valid.shape == h.shape[:2]
    assert valid[0].all() and not valid[1, cfg.qformer.num_queries + 7 :].any()
    np.testing.assert_array_equal(M.vlm_pool(cfg, p, h, valid), M.vlm_latent(cfg, p, img, tok))
    assert M.vlm_features_frozen(cfg)
    assert not M.vlm_features_frozen(M.get_config("tiny", "hirt"))  # LoRA trains the features
    assert not M.vlm_features_frozen(M.get_config("tiny", "rt1"))  # no VLM


def test_features_that_train_are_refused_before_any_work():
    api = TC.model_api("hirt_jax.models")
    mcfg, tcfg = TC.make_configs(api, "tiny", "hirt", steps=2, batch_size=2, vlm_cache=True)
    with pytest.raises(TC.TrainError, match=r"vlm_cache=true needs a VLM whose features train nothing.*lora\.rank=0"):
        TL.build(api, mcfg, tcfg, D.synthetic_demos(2, 3, 16))
