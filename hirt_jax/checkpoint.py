"""Orbax checkpoints of a run: RUN_DIR/checkpoints/<step>/{params, opt_state, train_state,
config, norm_stats, meta}.

- params, opt_state: StandardSave pytrees (f32 master weights, optimiser moments);
- train_state: {'step', 'rng'} (the sampler state is (seed, step): windows are a pure
  function of them, see hirt_jax.data);
- config (JSON): {'model': HiRTConfig fields, 'train': TrainConfig fields, 'model_api'};
- norm_stats (JSON): {'mean': [3], 'std': [3]} of the training set's Δxyz;
- meta (JSON): tasks, env_config, image_size, preset, variant, step, val_loss, ...

Retention: the last `keep_last` checkpoints and the best by validation loss (orbax
preservation policies). Orbax writes to a temporary directory and renames: saves are atomic.

`load_policy(path)` restores a self-describing policy from a run dir, its checkpoints dir or
one step dir: (cfg, params, norm_stats, meta).
"""
from __future__ import annotations

import functools
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as cm

ITEMS = ("params", "opt_state", "train_state", "config", "norm_stats", "meta")
JSON_ITEMS = ("config", "norm_stats", "meta")


class CheckpointError(RuntimeError):
    """Unusable checkpoint (message is one line)."""


def _manager(directory: str, keep_last: int = 3, read_only: bool = False) -> ocp.CheckpointManager:
    policy = cm.AnyPreservationPolicy([
        cm.LatestN(n=max(int(keep_last), 1)),
        cm.BestN(get_metric_fn=lambda m: m["val_loss"], reverse=True, n=1,
                 keep_checkpoints_without_metrics=False),
    ])
    # best_fn makes orbax write / read the metrics item; retention is the policy above.
    # read_only: save_interval_steps=0 and create=False, the values Orbax would force (with a
    # warning per manager) anyway.
    opts = ocp.CheckpointManagerOptions(preservation_policy=None if read_only else policy,
                                        save_interval_steps=0 if read_only else 1,
                                        best_fn=lambda m: m["val_loss"], best_mode="min",
                                        create=not read_only, read_only=read_only,
                                        enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(directory), item_names=ITEMS, options=opts)


class RunCheckpointer:
    """Thin wrapper over ocp.CheckpointManager for RUN_DIR/checkpoints."""

    def __init__(self, run_dir: str, keep_last: int = 3):
        self.directory = os.path.join(os.path.abspath(run_dir), "checkpoints")
        self._keep = keep_last
        self._mngr = None
        if os.path.isdir(self.directory):
            self._mngr = _manager(self.directory, keep_last)

    @property
    def mngr(self) -> ocp.CheckpointManager:
        if self._mngr is None:
            os.makedirs(self.directory, exist_ok=True)
            self._mngr = _manager(self.directory, self._keep)
        return self._mngr

    def latest_step(self) -> int | None:
        return None if self._mngr is None else self._mngr.latest_step()

    def best_val(self) -> float | None:
        if self._mngr is None:
            return None
        vals = []
        for s in self._mngr.all_steps():
            m = self._mngr.metrics(s)
            if m and m.get("val_loss") is not None:
                vals.append(m["val_loss"])
        return min(vals) if vals else None

    def save(self, step: int, state: dict, *, rng, config: dict, norm_stats: dict, meta: dict,
             val_loss: float | None) -> None:
        args = ocp.args.Composite(
            params=ocp.args.StandardSave(state["params"]),
            opt_state=ocp.args.StandardSave(state["opt_state"]),
            train_state=ocp.args.StandardSave({"step": np.int64(step), "rng": np.asarray(rng)}),
            config=ocp.args.JsonSave(config), norm_stats=ocp.args.JsonSave(norm_stats),
            meta=ocp.args.JsonSave(meta))
        metrics = {"val_loss": float(val_loss)} if val_loss is not None else None
        self.mngr.save(step, args=args, metrics=metrics, force=True)
        self.mngr.wait_until_finished()

    def restore_json(self, step: int) -> dict:
        r = self.mngr.restore(step, args=ocp.args.Composite(
            **{k: ocp.args.JsonRestore() for k in JSON_ITEMS}))
        return {k: r[k] for k in JSON_ITEMS}

    def restore_train(self, step: int, abstract: dict) -> dict:
        """abstract: {'params', 'opt_state'} of jax.ShapeDtypeStruct (with shardings)."""
        r = self.mngr.restore(step, args=ocp.args.Composite(
            params=ocp.args.StandardRestore(abstract["params"]),
            opt_state=ocp.args.StandardRestore(abstract["opt_state"]),
            train_state=ocp.args.StandardRestore()))
        ts = r["train_state"]
        return {"state": {"params": r["params"], "opt_state": r["opt_state"]},
                "step": int(ts["step"]), "rng": np.asarray(ts["rng"])}

    def close(self):
        if self._mngr is not None:
            self._mngr.wait_until_finished()
            self._mngr.close()
            self._mngr = None


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def check_compatible(saved_config: dict, config: dict, saved_meta: dict, demos) -> None:
    """Raise CheckpointError unless a run with `config` may resume from `saved_config`."""
    from hirt_jax.train_lib import RESUME_MAY_CHANGE

    diffs = _diff(saved_config.get("model"), config.get("model"), "model.")
    st = {k: v for k, v in (saved_config.get("train") or {}).items() if k not in RESUME_MAY_CHANGE}
    ct = {k: v for k, v in (config.get("train") or {}).items() if k not in RESUME_MAY_CHANGE}
    diffs += _diff(st, ct, "train.")
    if saved_config.get("model_api") != config.get("model_api"):
        diffs.append("model_api")
    if diffs:
        shown = ", ".join(diffs[:6]) + (" ..." if len(diffs) > 6 else "")
        raise CheckpointError(f"checkpoint was written by another config (differs in {shown}); "
                              "resume with the same flags or choose another --out")
    size = int(np.shape(demos.wrist)[1])
    if saved_meta.get("image_size") not in (None, size):
        raise CheckpointError(f"checkpoint was trained on {saved_meta['image_size']}px images, the "
                              f"data has {size}px")


def _resolve(path: str) -> tuple[str, int | None]:
    """-> (checkpoints dir, step or None)."""
    path = os.path.abspath(path)
    if os.path.isdir(os.path.join(path, "checkpoints")):
        return os.path.join(path, "checkpoints"), None
    base = os.path.basename(path.rstrip("/"))
    if base.isdigit() and os.path.isdir(path):
        return os.path.dirname(path), int(base)
    if os.path.isdir(path):
        return path, None
    raise CheckpointError(f"no checkpoint at {path!r}")


def load_policy(path: str, which: str = "best", model_api: Any = None):
    """Restore a trained policy from a run dir, RUN_DIR/checkpoints or one step dir.

    which: 'best' (lowest validation loss; falls back to latest) or 'latest'; ignored when
    `path` names a step. Returns (cfg, params, norm_stats, meta): the model config, the
    params pytree (f32, on the default device), {'mean': [3], 'std': [3]} and the meta dict
    (tasks, env_config, image_size, preset, variant, step, val_loss, train config...).
    """
    from hirt_jax import train_lib

    directory, step = _resolve(path)
    mngr = _manager(directory, read_only=True)
    try:
        steps = mngr.all_steps()
        if not steps:
            raise CheckpointError(f"no checkpoints in {directory!r}")
        if step is None:
            if which == "best":
                scored = [(m["val_loss"], s) for s in steps
                          if (m := mngr.metrics(s)) and m.get("val_loss") is not None]
                step = min(scored)[1] if scored else max(steps)
            else:
                step = max(steps)
        elif step not in steps:
            raise CheckpointError(f"step {step} not in {directory!r} (have {sorted(steps)})")
        js = mngr.restore(step, args=ocp.args.Composite(**{k: ocp.args.JsonRestore() for k in JSON_ITEMS}))
        config, stats, meta = js["config"], js["norm_stats"], dict(js["meta"])
        api = model_api or train_lib.model_api(config.get("model_api", "hirt_jax.models"))
        cfg = api.config_from_dict(config["model"])
        abstract = jax.eval_shape(functools.partial(api.init_params, cfg), jax.random.PRNGKey(0))
        dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev),
                                          abstract)
        r = mngr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(abstract)))
        meta.update(step=step, checkpoint=os.path.join(directory, str(step)), train_config=config["train"])
        return cfg, r["params"], stats, meta
    finally:
        mngr.close()
