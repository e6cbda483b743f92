"""hirt_jax.data: windows, padding, asynchronous VLM index, gather, host loader, augmentation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hirt_jax import data as D


def _arrays(demos, L=8):
    return {
        "wrist": demos.wrist,
        "front": demos.front,
        "action": demos.action,
        "tokens": np.arange(len(demos.ep_offset) * L, dtype=np.int32).reshape(-1, L),
    }


def test_window_padding_and_mask():
    T = 6
    t = jnp.array([10, 12, 15, 20], jnp.int32)  # episode starts at 10
    start = jnp.full(4, 10, jnp.int32)
    out = D.window_indices(t, start, jnp.zeros(4), T, True)
    fi, fm = np.asarray(out["frame_idx"]), np.asarray(out["frame_mask"])
    np.testing.assert_array_equal(fi[0], [10] * 6)
    np.testing.assert_array_equal(fm[0], [False] * 5 + [True])
    np.testing.assert_array_equal(fi[1], [10, 10, 10, 10, 11, 12])
    np.testing.assert_array_equal(fm[1], [False, False, False, True, True, True])
    np.testing.assert_array_equal(fi[3], np.arange(15, 21))
    assert fm[3].all()
    assert (fi[:, -1] == np.asarray(t)).all()


def _chi2(counts):
    e = counts.sum() / len(counts)
    return float(((counts - e) ** 2 / e).sum())


# 0.999 quantiles of chi-square with k-1 degrees of freedom (k bins).
CHI2_999 = {3: 13.82, 6: 20.52}


@pytest.mark.parametrize("t,start,bins", [(40, 0, 6), (2, 0, 3), (33, 31, 3)])
def test_async_vlm_index_inside_window_and_uniform(t, start, bins):
    T, n = 6, 6000
    ep_start = np.zeros(64, np.int32)
    ep_start[start:] = start
    step_ep = np.zeros(64, np.int32)
    idx = D.sample_indices(
        jax.random.PRNGKey(1),
        jnp.array([t], jnp.int32),
        jnp.asarray(ep_start),
        jnp.asarray(step_ep),
        n,
        T,
        async_sampling=True,
    )
    v = np.asarray(idx["vlm_idx"])
    lo = max(t - T + 1, start)
    assert v.min() >= lo and v.max() <= t
    counts = np.bincount(v - lo, minlength=t - lo + 1)
    assert len(counts) == bins and (counts > 0).all()
    assert _chi2(counts) < CHI2_999[bins], counts
    # inside the window: the VLM step is one of the (unpadded) frame steps
    fi, fm = np.asarray(idx["frame_idx"]), np.asarray(idx["frame_mask"])
    assert all(v[i] in set(fi[i][fm[i]]) for i in range(50))


def test_hirt_as_takes_latest_step():
    demos = D.synthetic_demos(4, (5, 9), 8)
    tab = D.build_tables(demos, 0.0)
    idx = D.sample_indices(
        jax.random.PRNGKey(0),
        jnp.asarray(tab.train_steps),
        jnp.asarray(tab.ep_start),
        jnp.asarray(tab.step_ep),
        200,
        6,
        async_sampling=False,
    )
    np.testing.assert_array_equal(idx["vlm_idx"], idx["step_idx"])


def test_gather_matches_manual_and_host_equals_device():
    demos = D.synthetic_demos(5, (4, 10), 8, seed=3)
    tab = D.build_tables(demos, 0.2)
    arrays = _arrays(demos)
    key = jax.random.PRNGKey(7)
    idx = D.sample_indices(
        key, jnp.asarray(tab.train_steps), jnp.asarray(tab.ep_start), jnp.asarray(tab.step_ep), 16, 4, True
    )
    dev = jax.jit(D.gather)({k: jnp.asarray(v) for k, v in arrays.items()}, idx)
    host = D.gather(arrays, {k: np.asarray(v) for k, v in idx.items()}, xp=np)
    for k in dev:
        np.testing.assert_array_equal(np.asarray(dev[k]), host[k])
    # manual check of one sample
    t, e = int(idx["step_idx"][0]), int(idx["ep"][0])
    o = int(demos.ep_offset[e])
    assert o <= t < o + int(demos.ep_length[e]) and e in set(tab.train_eps)
    want = [demos.wrist[max(t - 3 + j, o)] for j in range(4)]
    np.testing.assert_array_equal(host["frames"][0], np.stack(want))
    np.testing.assert_array_equal(host["action"][0], demos.action[t])
    np.testing.assert_array_equal(host["tokens"][0], arrays["tokens"][e])
    # host loader yields the same batches as the pure function of (key, step)
    loader = D.HostLoader(
        arrays,
        {"targets": tab.train_steps, "ep_start": tab.ep_start, "step_ep": tab.step_ep},
        key,
        16,
        4,
        True,
        start_step=3,
        put=lambda b: b,
    )
    try:
        s, b = next(loader)
        assert s == 3
        idx3 = D.sample_indices(
            D.step_key(key, 3, 0),
            jnp.asarray(tab.train_steps),
            jnp.asarray(tab.ep_start),
            jnp.asarray(tab.step_ep),
            16,
            4,
            True,
        )
        np.testing.assert_array_equal(
            b["frames"], np.asarray(D.gather({k: jnp.asarray(v) for k, v in arrays.items()}, idx3)["frames"])
        )
        assert next(loader)[0] == 4
    finally:
        loader.close()


def test_split_norm_and_validation():
    demos = D.synthetic_demos(10, 6, 8)
    tr, va = D.split_episodes(10, 0.2, 0)
    assert len(va) == 2 and not set(tr) & set(va) and len(tr) + len(va) == 10
    tr2, _ = D.split_episodes(10, 0.2, 0)
    np.testing.assert_array_equal(tr, tr2)
    tab = D.build_tables(demos, 0.2)
    st = D.norm_stats(demos, tab.train_steps)
    a = demos.action[tab.train_steps, :3]
    np.testing.assert_allclose(st["mean"], a.mean(0), rtol=1e-5, atol=1e-9)
    z = np.asarray(D.normalise_action(jnp.asarray(a), st))
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(z.std(0), 1, atol=1e-3)
    np.testing.assert_allclose(np.asarray(D.denormalise_dxyz(jnp.asarray(z), st)), a, atol=1e-6)
    D.validate_demos(demos, 8)
    with pytest.raises(D.DataError, match="image size 16"):
        D.validate_demos(demos, 16)
    import dataclasses

    bad = dataclasses.replace(demos, ep_length=demos.ep_length + 3)
    with pytest.raises(D.DataError, match="outside"):
        D.validate_demos(bad)


def test_augment_shapes_and_identity():
    demos = D.synthetic_demos(2, 6, 16)
    tab = D.build_tables(demos, 0.0)
    arrays = {k: jnp.asarray(v) for k, v in _arrays(demos).items()}
    idx = D.sample_indices(
        jax.random.PRNGKey(0),
        jnp.asarray(tab.train_steps),
        jnp.asarray(tab.ep_start),
        jnp.asarray(tab.step_ep),
        4,
        3,
        True,
    )
    b = D.gather(arrays, idx)
    assert D.augment(jax.random.PRNGKey(1), b, 0, 0.0) is b
    a = jax.jit(lambda k, x: D.augment(k, x, 2, 0.2))(jax.random.PRNGKey(1), b)
    assert a["frames"].shape == b["frames"].shape and a["frames"].dtype == jnp.uint8
    assert a["image"].shape == b["image"].shape and a["image"].dtype == jnp.uint8
    assert not np.array_equal(np.asarray(a["frames"]), np.asarray(b["frames"]))
    # shift only: the centre crop with zero offset reproduces the input
    s = D.augment(jax.random.PRNGKey(1), b, 1, 0.0)
    assert s["frames"].shape == b["frames"].shape


def test_gather_two_views_stacks_wrist_then_front_and_augments():
    # use_front layout: [wrist, front] on the channel axis (as rollout.policy_image).
    demos = D.synthetic_demos(4, 8, 8, seed=1)
    tab = D.build_tables(demos, 0.0)
    arrays = _arrays(demos)
    idx = D.sample_indices(
        jax.random.PRNGKey(2),
        jnp.asarray(tab.train_steps),
        jnp.asarray(tab.ep_start),
        jnp.asarray(tab.step_ep),
        6,
        3,
        True,
    )
    one = D.gather(arrays, {k: np.asarray(v) for k, v in idx.items()}, xp=np)
    two = D.gather(arrays, {k: np.asarray(v) for k, v in idx.items()}, xp=np, views=("wrist", "front"))
    assert two["frames"].shape == one["frames"].shape[:-1] + (6,)
    np.testing.assert_array_equal(two["frames"][..., :3], one["frames"])
    np.testing.assert_array_equal(two["frames"][..., 3:], arrays["front"][np.asarray(idx["frame_idx"])])
    aug = D.augment(jax.random.PRNGKey(0), {k: jnp.asarray(v) for k, v in two.items()}, 2, 0.2)
    assert aug["frames"].shape == two["frames"].shape and aug["frames"].dtype == jnp.uint8
