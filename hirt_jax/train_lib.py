"""Training library: loss, data-parallel jitted step, the training loop.

    api = train_config.model_api("hirt_jax.models")
    mcfg, tcfg = train_config.make_configs(api, "tiny", "hirt", ["lr_policy=1e-3"], steps=...)
    result = train(run_dir, api, mcfg, tcfg, demos, resume=False)

Loss (paper, "Training Objective"): mean over the batch of ||â_pos − a_pos||² (on Δxyz
normalised with the training set's mean / std) + BCE(grip logit, grip) with
`optax.sigmoid_binary_cross_entropy`.

Determinism: all randomness of step s comes from fold_in(PRNGKey(seed), s) (windows,
VLM frame, augmentation), so a resumed run reproduces an uninterrupted one exactly and the
device-resident and host-loader paths draw the same windows.

Data parallel: Mesh over all devices with one axis "data"; the batch is sharded on it,
params / optimiser state / device-resident dataset are replicated. Works on one device.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from hirt_jax import data as D
from hirt_jax import optim
from hirt_jax.train_config import TrainConfig, TrainError, check_aux_target, config_to_dict


class NonFiniteLoss(TrainError):
    """Training hit a non-finite loss or update; the last good checkpoint is kept."""


# ----------------------------------------------------------------------------- loss / step


def all_finite(tree) -> jax.Array:
    """bool []: every floating leaf of `tree` is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


def truncate_metrics(path: str, step: int) -> None:
    """Keep the records of steps <= `step` in a metrics.jsonl (a resumed run writes the rest
    again); torn or foreign lines are dropped. Written to a temporary file, then renamed."""
    if not os.path.exists(path):
        return
    keep = []
    with open(path, errors="replace") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("step"), int) and rec["step"] <= step:
                keep.append(json.dumps(rec) + "\n")
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        f.writelines(keep)
    os.replace(tmp, path)


def cast_floating(tree, dtype):
    return jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def freeze(params, trainable):
    """params with `jax.lax.stop_gradient` on the leaves whose `trainable` mask is False."""
    return jax.tree_util.tree_map(lambda p, t: p if t else jax.lax.stop_gradient(p), params, trainable)


def loss_fn(api, mcfg, dtype: str, stats: dict, params, batch: dict, aux_weight: float = 0.0):
    """Returns (loss scalar f32, {'mse', 'bce'} (+ 'aux', 'chunk', 'ce')). batch: frames uint8
    [B,T,H,W,3], frame_mask bool [B,T], image uint8 [B,H,W,3], tokens int32 [B,L], action f32
    [B,4]; with aux_weight > 0 also aux_target f32 [B,3] (normalised target position), and the
    loss adds aux_weight * its squared error summed over the axes. With action_chunk f32
    [B,C,4] and chunk_mask bool [B,C] (a model predicting C actions), the behaviour-cloning
    loss is the mean over the chunk's steps inside their episodes ('chunk' in the metrics).
    A binned head (`policy.action_bins`) fits Δxyz by the bins' cross-entropy ('ce', the current
    tick's) instead of the squared error. The reported mse + bce is the behaviour-cloning loss
    of the current tick's action alone (for a binned head, of its most likely bins), comparable
    across runs."""
    p = params if dtype == "float32" else cast_floating(params, jnp.dtype(dtype))
    t = bc_terms(api, mcfg, stats, p, batch, with_aux=aux_weight > 0)
    metrics = {"mse": jnp.mean(t.mse[:, 0]), "bce": jnp.mean(t.bce[:, 0])}
    if t.ce is not None:
        metrics["ce"] = jnp.mean(t.ce[:, 0])
    fit = t.mse if t.ce is None else t.ce
    if "chunk_mask" in batch:
        w = batch["chunk_mask"].astype(jnp.float32)
        loss = metrics["chunk"] = jnp.sum((fit + t.bce) * w) / jnp.maximum(jnp.sum(w), 1.0)
    else:
        loss = jnp.mean(fit + t.bce)
    if aux_weight > 0:
        metrics["aux"] = jnp.mean(jnp.sum((t.aux - batch["aux_target"]) ** 2, -1))
        loss = loss + aux_weight * metrics["aux"]
    return loss, metrics


class BCTerms(NamedTuple):
    """Per sample and predicted tick, f32 [B, C]: the squared error of the normalised Δxyz
    summed over the axes (`mse`), the gripper's binary cross-entropy (`bce`), the binned
    head's cross-entropy summed over the axes (`ce`, None for a regression head); and the aux
    target prediction f32 [B, 3] (`aux`, None unless asked for)."""

    mse: jax.Array
    bce: jax.Array
    ce: jax.Array | None = None
    aux: jax.Array | None = None


def bc_terms(api, mcfg, stats: dict, params, batch: dict, with_aux: bool = False) -> BCTerms:
    """The behaviour-cloning terms of `batch` (see `loss_fn`) per sample and per predicted
    tick (C = 1, or the chunk's C with `action_chunk` in the batch)."""
    if "vlm_h" in batch:  # the VLM's features cached per frame (TrainConfig.vlm_cache)
        latent = api.vlm_pool(mcfg, params, batch["vlm_h"], batch["vlm_valid"])
    else:
        latent = api.vlm_latent(mcfg, params, batch["image"], batch["tokens"])
    aux = ce = None
    frames, mask = batch["frames"], batch["frame_mask"]
    chunked = "action_chunk" in batch
    action = batch["action_chunk"] if chunked else batch["action"][:, None]
    target = D.normalise_action(action, stats)
    if getattr(mcfg, "action_bins", 0):
        logits, logit, centres = api.policy_logits(mcfg, params, frames, mask, latent)
        if not chunked:
            logits, logit = logits[:, :1], logit[:, :1]
        labels = jnp.argmin(jnp.abs(target[..., None] - centres), -1)  # the nearest bin; the end bins beyond
        ce = jnp.sum(optax.softmax_cross_entropy_with_integer_labels(logits.astype(jnp.float32), labels), -1)
        dxyz = centres[jnp.argmax(logits, -1)]
    elif chunked:
        dxyz, logit = api.policy_chunk(mcfg, params, frames, mask, latent)
    else:
        if with_aux:
            dxyz, logit, aux = api.policy_action_aux(mcfg, params, frames, mask, latent)
        else:
            dxyz, logit = api.policy_action(mcfg, params, frames, mask, latent)
        dxyz, logit = dxyz[:, None], logit[:, None]
    mse = jnp.sum((dxyz.astype(jnp.float32) - target) ** 2, -1)
    grip = (action[..., 3] > 0.5).astype(jnp.float32)
    return BCTerms(mse, optax.sigmoid_binary_cross_entropy(logit.astype(jnp.float32), grip), ce, aux)


def _bc_loss(out):
    """(loss, metrics) -> (behaviour-cloning loss mse + bce, metrics): validation losses (and the
    best checkpoint) compare runs with and without auxiliary terms on the same scale."""
    _, m = out
    return m["mse"] + m["bce"], m


@dataclasses.dataclass
class Setup:
    """Everything a run needs, built by `build`."""

    api: Any
    mcfg: Any
    tcfg: TrainConfig
    mesh: Mesh
    tables: D.Tables
    stats: dict
    on_device: bool
    arrays_host: dict  # numpy: wrist, front, action, tokens (+ vlm_h, vlm_valid with vlm_cache)
    arrays_dev: dict | None  # replicated device arrays (+ index tables) when on_device
    tx: optax.GradientTransformation
    step_fn: Any  # (state, data_or_batch, step) -> (state, metrics)
    eval_fn: Any  # (params, batch) -> (loss, aux)
    val_batches: list
    key: jax.Array  # PRNGKey(seed), uint32 [2]
    data_bytes: int
    init_fn: Any  # key -> {'params', 'opt_state'} (replicated)
    state_fn: Any  # params -> the same state around given weights (replicated)
    # step_fn is step_jit(state, data_or_batch, step, stats_dev): the jitted step itself, for
    # ahead-of-time lowering (its FLOPs; a jit of step_fn would nest its compiler options)
    step_jit: Any = None
    stats_dev: dict | None = None


def make_mesh() -> Mesh:
    return Mesh(np.array(jax.devices()), ("data",))


def _put_global(x: np.ndarray, sharding) -> jax.Array:
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def device_fits(nbytes: int, frac: float) -> bool:
    try:
        stats = jax.local_devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001
        stats = {}
    limit = stats.get("bytes_limit")
    if limit is None:  # CPU: "device" memory is host memory; be modest
        limit = 8 * 2**30
    return nbytes < frac * limit


def tokenize_episodes(api, mcfg, demos) -> np.ndarray:
    """int32 [E, L]: every episode's instruction, whole (TrainError otherwise), L the longest
    one's length (<= max_text_len). The pad columns beyond it are left out: a Models API's
    latent does not depend on trailing pads (they are masked; tests/test_text_lengths.py), and each
    costs the VLM's transformers a position at every train step (the `cpu` recipe's
    instructions need at most 42 of its 64)."""
    from hirt_jax.text import TextTooLong

    try:
        tokens = np.asarray(api.tokenize([str(s) for s in demos.ep_instruction], mcfg.max_text_len), np.int32)
    except TextTooLong as e:
        raise TrainError(f"{e} (--set max_text_len=...)") from None
    last = np.flatnonzero((tokens != 0).any(0)).max(initial=1)  # BOS + EOS: at least 2 columns
    return tokens[:, : last + 1]


def train_batch(key, data: dict, step, mcfg, tcfg: TrainConfig, on_device: bool, shard=None) -> dict:
    """The batch the train step learns from at `step` (inside jit): windows drawn from the
    on-device dataset `data` (or `data` itself, a host loader's batch), laid out by `shard`
    when given, then augmented (camera inputs only). key: the run's PRNGKey(tcfg.seed)."""
    if on_device:
        T, asyn = int(mcfg.context_len), bool(mcfg.async_sampling)
        idx = D.sample_indices(
            D.step_key(key, step, 0), data["targets"], data["ep_start"], data["step_ep"], tcfg.batch_size, T, asyn
        )
        data = D.gather(data, idx, views=mcfg.policy_inputs)
    if shard is not None:
        data = jax.lax.with_sharding_constraint(data, shard)
    if "state" not in mcfg.policy_inputs:
        data = D.augment(D.step_key(key, step, 1), data, tcfg.aug_shift, tcfg.aug_jitter)
    return data


_FN_CACHE: dict = {}
# XLA options for run-once programs (init): compile time matters, run time does not.
_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
# envs_mjx.runtime turns XLA:CPU's fusion emitters off process-wide, for MJX's sake; the train
# and validation steps hold no MJX and compile faster and run a little faster with them on
# (the `cpu` recipe's step on 2 cores, jax 0.10.2: compile 42 -> 26 s, 117 -> 109 ms a step).
_CPU_MODEL_OPTIONS = {"xla_cpu_use_fusion_emitters": True}


def model_compiler_options() -> dict | None:
    """Per-program XLA options of the train and validation steps on this process's default
    backend (XLA:CPU's fusion emitters on; None elsewhere): pass to `jax.jit(...,
    compiler_options=...)` or `Lowered.compile(compiler_options=...)`."""
    return dict(_CPU_MODEL_OPTIONS) if jax.default_backend() == "cpu" else None


def _compiled(api, mcfg, tcfg: TrainConfig, on_device: bool, mesh: Mesh) -> dict:
    """Optimiser and jitted init / step / eval functions, cached per (model api, configs,
    data placement, devices) so repeated runs in one process (resume, tests) compile once."""
    ck = (api.name, mcfg, tcfg, on_device, tuple(d.id for d in mesh.devices.flat))
    if ck in _FN_CACHE:
        return _FN_CACHE[ck]
    repl, shard = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    abstract = jax.eval_shape(functools.partial(api.init_params, mcfg), jax.random.PRNGKey(0))
    trainable = api.trainable_mask(mcfg, abstract)
    tx = optim.make_optimizer(
        abstract,
        trainable,
        lr_policy=tcfg.lr_policy,
        lr_vlm=tcfg.lr_vlm,
        warmup_steps=tcfg.warmup_steps,
        total_steps=tcfg.steps,
        weight_decay=tcfg.weight_decay,
        clip_norm=tcfg.clip_norm,
        end_lr_frac=tcfg.end_lr_frac,
        grad_accum=tcfg.grad_accum,
    )
    dtype = mcfg.compute_dtype
    key = jax.random.PRNGKey(tcfg.seed)

    def step_fn(state, data, step, stats):
        batch = train_batch(key, data, step, mcfg, tcfg, on_device, shard)
        lf = functools.partial(loss_fn, api, mcfg, dtype, stats, aux_weight=tcfg.aux_target_weight)
        # Frozen leaves (the base VLM under LoRA) are cut off the graph inside the differentiated
        # function, so their gradients are zeros XLA never computes (stop_gradient applied to
        # the argument outside would not: jax differentiates with respect to the argument).
        (loss, aux), grads = jax.value_and_grad(lambda p, b: lf(freeze(p, trainable), b), has_aux=True)(
            state["params"], batch
        )
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        new = {"params": params, "opt_state": opt_state}
        if "ema" in state:
            d = jnp.minimum(tcfg.ema_decay, (1.0 + step) / (10.0 + step)).astype(jnp.float32)
            new["ema"] = jax.tree_util.tree_map(lambda e, p: d * e + (1.0 - d) * p, state["ema"], params)
        # The loss is computed before the update, so the updated state is checked too. A
        # non-finite one leaves the state untouched (the loop then stops, nothing is saved).
        ok = jnp.isfinite(loss) & all_finite(new)
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, state)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "finite": ok, **aux}
        return new, metrics

    def state_of(params):
        state = {"params": params, "opt_state": tx.init(params)}
        if tcfg.ema_decay > 0:
            state["ema"] = jax.tree_util.tree_map(jnp.copy, params)
        return state

    def init_raw(pkey):
        return state_of(api.init_params(mcfg, pkey))

    def init_fn(pkey):
        # The init runs once, so it is compiled with XLA's backend optimisations off: on a
        # loaded 2-core CPU the tiny preset's init compiles in ~27 s instead of ~97 s (eager,
        # op-by-op init was slower still, ~210 s: one small compile per distinct op).
        # Same program, same PRNG ops: the values equal the optimised build's.
        lowered = jax.jit(init_raw, out_shardings=repl).lower(pkey)
        try:
            compiled = lowered.compile(compiler_options=_FAST_COMPILE)
        except Exception:  # noqa: BLE001  (backend without these options)
            compiled = lowered.compile()
        return compiled(pkey)

    opts = model_compiler_options()
    fns = {
        "tx": tx,
        "step": jax.jit(step_fn, donate_argnums=(0,), out_shardings=(repl, repl), compiler_options=opts),
        "eval": jax.jit(
            lambda params, batch, stats: _bc_loss(
                loss_fn(api, mcfg, dtype, stats, params, batch, tcfg.aux_target_weight)
            ),
            out_shardings=repl,
            compiler_options=opts,
        ),
        "init": init_fn,
        "state": jax.jit(state_of, out_shardings=repl),
    }
    if len(_FN_CACHE) > 8:
        _FN_CACHE.clear()
    _FN_CACHE[ck] = fns
    return fns


def build(api, mcfg, tcfg: TrainConfig, demos, stats: dict | None = None) -> Setup:
    """Validate the demos against the config, compute tables / normalisation, place data,
    build the optimiser and the jitted steps. Raises TrainError / D.DataError."""
    tcfg = tcfg.validate()
    n_dev = jax.device_count()
    if tcfg.batch_size % n_dev:
        raise TrainError(
            f"batch size {tcfg.batch_size} is not divisible by the {n_dev} devices (use a multiple of {n_dev})"
        )
    D.validate_demos(demos, tcfg.image_size or None)
    if tcfg.vlm_cache:
        check_vlm_cache(api, mcfg)
    tables = D.build_tables(demos, tcfg.val_fraction, tcfg.seed)
    stats = stats or D.norm_stats(demos, tables.train_steps)
    mesh = make_mesh()
    repl, shard = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    arrays = {
        "wrist": np.asarray(demos.wrist),
        "front": np.asarray(demos.front),
        "action": np.asarray(demos.action, np.float32),
        "tokens": tokenize_episodes(api, mcfg, demos),
    }
    if "state" in mcfg.policy_inputs:
        if (tcfg.aug_shift, tcfg.aug_jitter) != (0, 0.0):
            raise TrainError(
                "image augmentation (aug_shift, aug_jitter) does not apply to a state policy; set both to 0"
            )
        arrays["state"] = D.policy_state(demos)
        width, want = arrays["state"].shape[1], getattr(mcfg, "state_dim", None)
        if want is not None and width != want:
            raise TrainError(
                f"the demos' state-policy features are {width} wide but the model's state_dim is {want}; "
                f"pass --set state_dim={width}"
            )
    chunk = int(getattr(mcfg, "action_chunk", 1))
    if getattr(mcfg, "action_bins", 0) and api.policy_logits is None:
        raise TrainError(f"model API {api.name} has no binned action head; drop policy.action_bins")
    if chunk > 1:
        if api.policy_chunk is None:
            raise TrainError(f"model API {api.name} predicts one action a tick; drop policy.action_chunk={chunk}")
        arrays["action_chunk"], arrays["chunk_mask"] = D.action_chunks(demos, chunk)
    if tcfg.aux_target_weight > 0:
        check_aux_target(mcfg, tcfg)
        if api.policy_action_aux is None:
            raise TrainError(f"model API {api.name} has no auxiliary target head; set aux_target_weight=0")
        try:
            arrays["aux_target"] = D.aux_targets(demos, tables.train_steps)
        except D.DataError as e:
            raise D.DataError(
                f"the auxiliary target loss: {e}; or train without it (--set aux_target_weight=0)"
            ) from None
    tab = tables.sampler_tables()
    nbytes = sum(a.nbytes for a in arrays.values()) + sum(a.nbytes for a in tab.values())
    if tcfg.vlm_cache:
        abstract = jax.eval_shape(functools.partial(api.init_params, mcfg), jax.random.PRNGKey(0))
        h, valid = _vlm_features_spec(api, mcfg, abstract, arrays["front"], arrays["tokens"])
        nbytes += len(arrays["front"]) * (h.size * h.dtype.itemsize + valid.size)
        if "front" not in mcfg.policy_inputs:
            nbytes -= arrays["front"].nbytes  # the cache replaces the VLM's images
    if tcfg.data_on_device == "auto":
        on_device = device_fits(nbytes, tcfg.device_data_max_frac)
    else:
        on_device = tcfg.data_on_device == "device"
    arrays_dev = None
    if on_device and not tcfg.vlm_cache:  # with the cache: `with_vlm_cache` places them
        arrays_dev = {k: _put_global(v, repl) for k, v in {**arrays, **tab}.items()}

    fns = _compiled(api, mcfg, tcfg, on_device, mesh)
    key = jax.random.PRNGKey(tcfg.seed)
    stats_dev = {k: jnp.asarray(v, jnp.float32) for k, v in stats.items()}
    step_jit, eval_jit = fns["step"], fns["eval"]
    step_fn = lambda state, data, step: step_jit(state, data, step, stats_dev)  # noqa: E731
    eval_fn = lambda params, batch: eval_jit(params, batch, stats_dev)  # noqa: E731
    val_batches = [] if tcfg.vlm_cache else validation_batches(arrays, tables, mcfg, tcfg, shard)
    return Setup(
        api,
        mcfg,
        tcfg,
        mesh,
        tables,
        stats,
        on_device,
        arrays,
        arrays_dev,
        fns["tx"],
        step_fn,
        eval_fn,
        val_batches,
        key,
        nbytes,
        fns["init"],
        fns["state"],
        step_jit,
        stats_dev,
    )


def validation_batches(arrays: dict, tables: D.Tables, mcfg, tcfg: TrainConfig, shard) -> list:
    """The fixed validation windows (no augmentation), gathered once on the host and laid out
    by `shard`; [] without validation episodes."""
    if not len(tables.val_steps):
        return []
    T, asyn, out = int(mcfg.context_len), bool(mcfg.async_sampling), []
    vkey = jax.random.fold_in(jax.random.PRNGKey(tcfg.seed), 2**31 - 1)
    for i in range(max(tcfg.val_batches, 1)):
        idx = jax.device_get(
            D.sample_indices(
                jax.random.fold_in(vkey, i), tables.val_steps, tables.ep_start, tables.step_ep, tcfg.batch_size, T, asyn
            )
        )
        hb = D.gather(arrays, {k: np.asarray(v) for k, v in idx.items()}, xp=np, views=mcfg.policy_inputs)
        out.append(jax.tree_util.tree_map(lambda x: _put_global(x, shard), hb))
    return out


def check_vlm_cache(api, mcfg) -> None:
    """TrainError unless the model's VLM features train nothing (TrainConfig.vlm_cache)."""
    frozen = api.vlm_features_frozen
    if api.vlm_features is None or frozen is None:
        raise TrainError(f"model API {api.name} has no cacheable VLM features; set vlm_cache=false")
    if not frozen(mcfg):
        raise TrainError(
            f"vlm_cache=true needs a VLM whose features train nothing (variant {mcfg.variant!r}, "
            f"lora.rank={getattr(getattr(mcfg, 'lora', None), 'rank', None)}): "
            "--set lora.rank=0 with a VLM variant, or vlm_cache=false"
        )


def _vlm_features_spec(api, mcfg, params, front: np.ndarray, tokens: np.ndarray):
    """Shapes of one frame's (h, valid) (batch axis 1); params real or abstract."""
    img = jax.ShapeDtypeStruct((1,) + tuple(front.shape[1:]), jnp.uint8)
    tok = jax.ShapeDtypeStruct((1, tokens.shape[1]), jnp.int32)
    return jax.eval_shape(functools.partial(api.vlm_features, mcfg), {"vlm": params["vlm"]}, img, tok)


def vlm_feature_arrays(
    api, mcfg, params, front: np.ndarray, tokens: np.ndarray, step_ep: np.ndarray, chunk: int = 512
) -> dict:
    """The VLM's features of every recorded frame with its episode's instruction (host numpy):
    {"vlm_h": [N, Nt, W] compute dtype, "vlm_valid": bool [N, Nt]}. front uint8 [N,H,W,3],
    tokens int32 [E, L], step_ep int [N] (each frame's episode). Runs in chunks of `chunk`
    frames through one compiled program (the last chunk padded)."""
    n = len(front)
    h_spec, v_spec = _vlm_features_spec(api, mcfg, params, front, tokens)
    out_h = np.empty((n,) + h_spec.shape[1:], h_spec.dtype)
    out_v = np.empty((n,) + v_spec.shape[1:], bool)
    fn = jax.jit(functools.partial(api.vlm_features, mcfg))
    vlm = {"vlm": params["vlm"]}
    ep = np.maximum(np.asarray(step_ep), 0)
    chunk = max(1, min(chunk, n))
    for a in range(0, n, chunk):
        b = min(a + chunk, n)
        pad = chunk - (b - a)
        img = np.asarray(front[a:b])
        tok = np.asarray(tokens[ep[a:b]])
        if pad:
            img = np.concatenate([img, np.repeat(img[-1:], pad, 0)])
            tok = np.concatenate([tok, np.repeat(tok[-1:], pad, 0)])
        h, v = jax.device_get(fn(vlm, img, tok))
        out_h[a:b], out_v[a:b] = h[: b - a], v[: b - a]
    return {"vlm_h": out_h, "vlm_valid": out_v}


def with_vlm_cache(setup: Setup, params) -> Setup:
    """`setup` with the VLM's features of every frame computed from `params` (whose VLM
    features are frozen: the run's initial, restored or pretrained weights give the same ones)
    in place of the VLM's images: host arrays, device arrays and the validation windows.
    A setup without `vlm_cache` is returned unchanged."""
    if not setup.tcfg.vlm_cache:
        return setup
    arrays = dict(setup.arrays_host)
    feats = vlm_feature_arrays(setup.api, setup.mcfg, params, arrays["front"], arrays["tokens"], setup.tables.step_ep)
    arrays.update(feats)
    arrays.pop("tokens")
    if "front" not in setup.mcfg.policy_inputs:
        arrays.pop("front")
    repl, shard = NamedSharding(setup.mesh, P()), NamedSharding(setup.mesh, P("data"))
    tab = setup.tables.sampler_tables()
    arrays_dev = {k: _put_global(v, repl) for k, v in {**arrays, **tab}.items()} if setup.on_device else None
    return dataclasses.replace(
        setup,
        arrays_host=arrays,
        arrays_dev=arrays_dev,
        val_batches=validation_batches(arrays, setup.tables, setup.mcfg, setup.tcfg, shard),
        data_bytes=sum(a.nbytes for a in arrays.values()) + sum(a.nbytes for a in tab.values()),
    )


def init_state(setup: Setup, params=None) -> dict:
    """{'params', 'opt_state'} (+ 'ema', a copy of params, with ema_decay > 0) replicated over
    the mesh. params: the weights to start from (a tree like `api.init_params`'s, e.g.
    `models.random_params` for timing); None runs the model's init from PRNGKey(seed) folded."""
    if params is None:
        return setup.init_fn(jax.random.fold_in(setup.key, 2**31 - 2))
    return setup.state_fn(params)


def abstract_state(setup: Setup) -> dict:
    repl = NamedSharding(setup.mesh, P())
    params = jax.eval_shape(functools.partial(setup.api.init_params, setup.mcfg), jax.random.PRNGKey(0))
    opt = jax.eval_shape(setup.tx.init, params)
    f = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=repl)  # noqa: E731
    state = {"params": jax.tree_util.tree_map(f, params), "opt_state": jax.tree_util.tree_map(f, opt)}
    if setup.tcfg.ema_decay > 0:
        state["ema"] = state["params"]
    return state


def inference_params(state: dict):
    """The weights validation and inference use: the moving average when the run keeps one."""
    return state.get("ema", state["params"])


def host_loader(setup: Setup, start_step: int) -> D.HostLoader:
    shard = NamedSharding(setup.mesh, P("data"))
    tab = setup.tables.sampler_tables()
    return D.HostLoader(
        setup.arrays_host,
        tab,
        setup.key,
        setup.tcfg.batch_size,
        int(setup.mcfg.context_len),
        bool(setup.mcfg.async_sampling),
        start_step,
        put=lambda b: jax.tree_util.tree_map(lambda x: _put_global(x, shard), b),
        prefetch=setup.tcfg.prefetch,
        views=setup.mcfg.policy_inputs,
    )


def validate(setup: Setup, params) -> float | None:
    if not setup.val_batches:
        return None
    losses = [float(setup.eval_fn(params, b)[0]) for b in setup.val_batches]
    return float(np.mean(losses))


# ----------------------------------------------------------------------------- loop


def run_meta(setup: Setup, demos, extra: dict | None = None) -> dict:
    dm = dict(getattr(demos, "meta", {}) or {})
    tasks = dm.get("tasks") or sorted({str(t) for t in demos.ep_task})
    meta = {
        "model_api": setup.api.name,
        "preset": setup.mcfg.preset,
        "variant": setup.mcfg.variant,
        "tasks": list(tasks),
        "env_config": dm.get("env_config", {}),
        "image_size": D.demos_image_size(demos),
        "split": dm.get("split"),
        "data_config_hash": dm.get("config_hash"),
        "n_episodes": int(len(demos.ep_offset)),
        "train_episodes": setup.tables.train_eps.tolist(),
        "val_episodes": setup.tables.val_eps.tolist(),
        "jax_version": jax.__version__,
        "devices": f"{jax.device_count()} x {jax.devices()[0].device_kind}",
    }
    meta.update(extra or {})
    return meta


def load_pretrained_vlm(state: dict, path: str) -> dict:
    """Replace the freshly initialised base VLM weights in `state` by converted pretrained
    ones (hirt_jax.weights); LoRA leaves keep their init (B = 0), so step 0 equals the
    pretrained model. The optimiser state depends only on shapes and stays valid."""
    from hirt_jax.weights import instructblip as W

    try:
        _, pre = W.load_vlm_weights(path)
        vlm = W.merge_pretrained(jax.device_get(state["params"]["vlm"]), pre)
    except (OSError, ValueError, W.WeightConversionError) as e:
        raise TrainError(f"--vlm-weights {path}: {str(e).splitlines()[0]}") from e
    repl = NamedSharding(make_mesh(), P())
    params = dict(state["params"], vlm=jax.device_put(vlm, repl))
    return dict(state, params=params)


def train(
    run_dir: str,
    api,
    mcfg,
    tcfg: TrainConfig,
    demos,
    *,
    resume: bool = False,
    stop_after: int | None = None,
    meta_extra: dict | None = None,
    progress: bool = True,
    log=print,
) -> dict:
    """Train (or resume) into run_dir. `stop_after` ends this invocation after that global
    step (a simulated kill; the last step is checkpointed). Returns {'params' (the inference
    weights: `inference_params`), 'state', 'step',
    'val_loss', 'history', 'setup'}. Raises TrainError (incl. NonFiniteLoss) / D.DataError."""
    from hirt_jax import checkpoint as C

    ckpt = C.RunCheckpointer(run_dir, keep_last=tcfg.keep_last)
    latest = ckpt.latest_step()
    config = {"model": config_to_dict(mcfg), "train": config_to_dict(tcfg), "model_api": api.name}
    stats = None
    if latest is not None and not resume:
        ckpt.close()
        raise TrainError(
            f"{run_dir} already holds checkpoints (step {latest}); pass --resume to continue it or choose another --out"
        )
    if latest is not None:
        saved = ckpt.restore_json(latest)
        C.check_compatible(saved["config"], config, saved["meta"], demos)
        stats = saved["norm_stats"]
    t_build = time.perf_counter()
    setup = build(api, mcfg, tcfg, demos, stats)
    meta = run_meta(setup, demos, meta_extra)
    timing = {"build_s": time.perf_counter() - t_build}
    t_init = time.perf_counter()
    if latest is not None:
        restored = ckpt.restore_train(latest, abstract_state(setup))
        state, step = restored["state"], restored["step"]
        log(f"resumed {run_dir} at step {step}")
    else:
        state, step = init_state(setup), 0
        if tcfg.vlm_weights:
            state = load_pretrained_vlm(state, tcfg.vlm_weights)
            log(f"VLM initialised from {tcfg.vlm_weights} (LoRA, MAP and the policy train on top)")
    jax.block_until_ready(state)
    timing["init_s"] = time.perf_counter() - t_init
    if tcfg.vlm_cache:
        t_cache = time.perf_counter()
        setup = with_vlm_cache(setup, state["params"])
        timing["vlm_cache_s"] = time.perf_counter() - t_cache
        log(f"VLM features of {len(setup.tables.step_ep):,} frames cached in {timing['vlm_cache_s']:.1f} s")
    first_step = step
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=1)

    from tensorboardX import SummaryWriter

    tb = SummaryWriter(os.path.join(run_dir, "tb"))
    truncate_metrics(os.path.join(run_dir, "metrics.jsonl"), step)
    mfile = open(os.path.join(run_dir, "metrics.jsonl"), "a")
    end = tcfg.steps if stop_after is None else min(tcfg.steps, stop_after)
    loader = None if setup.on_device or step >= end else host_loader(setup, step)
    bar = None
    if progress:  # a tqdm bar on a terminal, plain periodic lines otherwise
        from envs_mjx.console import progress_bar

        bar = progress_bar(total=tcfg.steps, initial=step, desc="train", unit="step", log=log)
    history, val_loss, pending = [], None, []
    last_t, last_s = time.perf_counter(), step
    best = ckpt.best_val()

    def save(s, params_state, v):
        ckpt.save(
            s,
            params_state,
            rng=np.asarray(jax.device_get(setup.key)),
            config=config,
            norm_stats=setup.stats,
            meta={**meta, "step": s, "val_loss": v, "sampler": {"seed": tcfg.seed, "step": s}},
            val_loss=v,
        )

    def emit(rec):
        mfile.write(json.dumps(rec) + "\n")
        mfile.flush()
        for k, v in rec.items():
            if k != "step" and v is not None:
                tb.add_scalar(f"train/{k}" if k != "val_loss" else "val/loss", v, rec["step"])

    try:
        while step < end:
            if setup.on_device:
                new_state, m = setup.step_fn(state, setup.arrays_dev, jnp.int32(step))
            else:
                s_loader, batch = next(loader)
                assert s_loader == step, (s_loader, step)
                new_state, m = setup.step_fn(state, batch, jnp.int32(step))
            state = new_state
            step += 1
            if step == first_step + 1:  # the first step of this invocation includes its compile
                jax.block_until_ready(m)
                timing["first_step_s"] = time.perf_counter() - last_t
                t_steady, s_steady = time.perf_counter(), step
            pending.append((step, m))
            boundary = step % tcfg.val_every == 0 or step == end
            if step % tcfg.log_every == 0 or boundary:
                recs = jax.device_get(pending)
                pending = []
                for s, mm in recs:
                    mm = {k: float(v) for k, v in mm.items()}
                    finite = mm.pop("finite")
                    if not (math.isfinite(mm["loss"]) and finite):
                        last = ckpt.latest_step()
                        what = (
                            f"non-finite loss ({mm['loss']})"
                            if not math.isfinite(mm["loss"])
                            else "non-finite update (parameters or optimiser state)"
                        )
                        raise NonFiniteLoss(
                            f"{what} at step {s}; training stopped, last good "
                            f"checkpoint: {'step ' + str(last) if last is not None else 'none'} in "
                            f"{ckpt.directory} (lower the learning rate or check the data)"
                        )
                    history.append((s, mm["loss"]))
                now = time.perf_counter()
                sps = (step - last_s) * tcfg.batch_size / max(now - last_t, 1e-9)
                last_t, last_s = now, step
                rec = {
                    "step": step,
                    **mm,
                    "samples_per_s": sps,
                    "lr_policy": float(
                        optim.schedule(
                            tcfg.lr_policy,
                            tcfg.warmup_steps // tcfg.grad_accum,
                            max(tcfg.steps // tcfg.grad_accum, 1),
                            tcfg.end_lr_frac,
                        )(step // tcfg.grad_accum)
                    ),
                }
                if boundary:
                    val_loss = validate(setup, inference_params(state))
                    rec["val_loss"] = val_loss
                emit(rec)  # before the checkpoint: a resume truncates to the restored step
                if boundary:
                    save(step, state, val_loss)
                    if val_loss is not None:
                        best = val_loss if best is None else min(best, val_loss)
                if bar is not None:
                    bar.set_postfix(
                        loss=f"{mm['loss']:.4f}",
                        sps=f"{sps:.0f}",
                        **({"val": f"{val_loss:.4f}"} if val_loss is not None else {}),
                    )
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        if loader is not None:
            loader.close()
        ckpt.close()
        mfile.close()
        tb.close()
    if step > first_step + 1:
        timing["steady_s_per_step"] = (time.perf_counter() - t_steady) / (step - s_steady)
    return {
        "params": inference_params(state),
        "state": state,
        "step": step,
        "val_loss": val_loss,
        "best_val_loss": best,
        "history": history,
        "setup": setup,
        "timing": timing,
    }
