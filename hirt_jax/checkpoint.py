"""Orbax checkpoints of a run: RUN_DIR/checkpoints/<step>/{params, opt_state, train_state,
config, norm_stats, meta}.

- params, opt_state: StandardSave pytrees (f32 master weights, optimiser moments);
- train_state: {'step', 'rng'} (the sampler state is (seed, step): windows are a pure
  function of them, see hirt_jax.data), + 'ema' (the weights' moving average, a pytree like
  params) when the run keeps one (`ema_decay` > 0): inference then loads it;
- config (JSON): {'model': HiRTConfig fields, 'train': TrainConfig fields, 'model_api'};
- norm_stats (JSON): {'mean': [3], 'std': [3]} of the training set's Δxyz;
- meta (JSON): tasks, env_config, image_size, preset, variant, step, val_loss, ...

Retention: the last `keep_last` checkpoints and the best by validation loss (orbax
preservation policies). Orbax writes to a temporary directory and renames: saves are atomic.
Deletions are atomic too: a step leaving the retention window is renamed into
`checkpoints/.trash/` (orbax `todelete_subdir`) and only then removed, so a kill never
leaves a half-deleted step under a step name. A step is offered (`committed_steps`) only
when its directory holds orbax's commit marker and every item; anything else is an
interrupted save or deletion, ignored by readers and moved to the trash by the next writer.
Every failure to read a checkpoint is a `CheckpointError` with a one-line message.

`load_policy(path)` restores a self-describing policy from a run dir, its checkpoints dir or
one step dir: (cfg, params, norm_stats, meta). `pack_run(run_dir, out)` writes one step of a
run (its best, by default) with the run's config.json and metrics.jsonl into a .tgz small
enough to copy off a machine (a tiny-preset step is a few MB), which `unpack_run` turns back
into a run dir that `load_policy` and `eval.py --ckpt` read.
"""

from __future__ import annotations

import functools
import os
import shutil
import tarfile
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as cm

from hirt_jax import train_config

ITEMS = ("params", "opt_state", "train_state", "config", "norm_stats", "meta")
JSON_ITEMS = ("config", "norm_stats", "meta")
COMMIT_MARKER = "commit_success.txt"  # written by orbax into a step just before its final rename
TRASH = ".trash"
_TMP_SUFFIX = ".orbax-checkpoint-tmp"


class CheckpointError(RuntimeError):
    """Unusable checkpoint (message is one line)."""


def _first_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{e.__class__.__name__}: {msg[0]}" if msg else e.__class__.__name__


def is_committed(step_dir: str) -> bool:
    """A finished, undamaged-looking step: its commit marker and every item are present."""
    return os.path.isfile(os.path.join(step_dir, COMMIT_MARKER)) and all(
        os.path.isdir(os.path.join(step_dir, k)) for k in ITEMS
    )


def _is_step_name(name: str) -> bool:
    return name.isdigit() and str(int(name)) == name


def committed_steps(directory: str) -> list[int]:
    """Sorted steps under a checkpoints directory that may be offered as checkpoints."""
    names = os.listdir(directory) if os.path.isdir(directory) else []
    return sorted(int(n) for n in names if _is_step_name(n) and is_committed(os.path.join(directory, n)))


def tidy(directory: str) -> None:
    """Move uncommitted steps and unfinished orbax temporaries into the trash, then empty it.
    Only a writer calls this (it owns the directory); readers just skip such steps."""
    trash = os.path.join(directory, TRASH)
    for i, n in enumerate(sorted(os.listdir(directory))):
        if (_is_step_name(n) and not is_committed(os.path.join(directory, n))) or _TMP_SUFFIX in n:
            os.makedirs(trash, exist_ok=True)
            os.replace(os.path.join(directory, n), os.path.join(trash, f"{n}.{os.getpid()}.{i}"))
    shutil.rmtree(trash, ignore_errors=True)


def _manager(directory: str, keep_last: int = 3, read_only: bool = False) -> ocp.CheckpointManager:
    policy = cm.AnyPreservationPolicy(
        [
            cm.LatestN(n=max(int(keep_last), 1)),
            cm.BestN(get_metric_fn=lambda m: m["val_loss"], reverse=True, n=1, keep_checkpoints_without_metrics=False),
        ]
    )
    # best_fn makes orbax write / read the metrics item; retention is the policy above.
    # read_only: save_interval_steps=0 and create=False, the values Orbax would force (with a
    # warning per manager) anyway.
    opts = ocp.CheckpointManagerOptions(
        preservation_policy=None if read_only else policy,
        save_interval_steps=0 if read_only else 1,
        best_fn=lambda m: m["val_loss"],
        best_mode="min",
        create=not read_only,
        read_only=read_only,
        enable_async_checkpointing=False,
        todelete_subdir=None if read_only else TRASH,
    )
    return ocp.CheckpointManager(os.path.abspath(directory), item_names=ITEMS, options=opts)


class RunCheckpointer:
    """Thin wrapper over ocp.CheckpointManager for RUN_DIR/checkpoints. `latest_step` and
    `restore_json` touch nothing; the other methods open the writing manager, which first
    tidies the directory (`tidy`)."""

    def __init__(self, run_dir: str, keep_last: int = 3):
        self.directory = os.path.join(os.path.abspath(run_dir), "checkpoints")
        self._keep = keep_last
        self._mngr = None

    @property
    def mngr(self) -> ocp.CheckpointManager:
        if self._mngr is None:
            os.makedirs(self.directory, exist_ok=True)
            tidy(self.directory)
            self._mngr = _manager(self.directory, self._keep)
        return self._mngr

    def latest_step(self) -> int | None:
        steps = committed_steps(self.directory)
        return max(steps) if steps else None

    def best_val(self) -> float | None:
        vals = []
        for s in committed_steps(self.directory):
            m = _metrics(self.mngr, s)
            if m and isinstance(m.get("val_loss"), (int, float)):
                vals.append(m["val_loss"])
        return min(vals) if vals else None

    def save(
        self, step: int, state: dict, *, rng, config: dict, norm_stats: dict, meta: dict, val_loss: float | None
    ) -> None:
        args = ocp.args.Composite(
            params=ocp.args.StandardSave(state["params"]),
            opt_state=ocp.args.StandardSave(state["opt_state"]),
            train_state=ocp.args.StandardSave(
                {"step": np.int64(step), "rng": np.asarray(rng), **({"ema": state["ema"]} if "ema" in state else {})}
            ),
            config=ocp.args.JsonSave(config),
            norm_stats=ocp.args.JsonSave(norm_stats),
            meta=ocp.args.JsonSave(meta),
        )
        metrics = {"val_loss": float(val_loss)} if val_loss is not None else None
        self.mngr.save(step, args=args, metrics=metrics, force=True)
        self.mngr.wait_until_finished()
        shutil.rmtree(os.path.join(self.directory, TRASH), ignore_errors=True)

    def restore_json(self, step: int) -> dict:
        mngr = _manager(self.directory, read_only=True)  # a refused resume changes nothing
        try:
            r = _restore(
                mngr, self.directory, step, ocp.args.Composite(**{k: ocp.args.JsonRestore() for k in JSON_ITEMS})
            )
        finally:
            mngr.close()
        return _check_json(r, os.path.join(self.directory, str(step)))

    def restore_train(self, step: int, abstract: dict) -> dict:
        """abstract: {'params', 'opt_state'} (+ 'ema') of jax.ShapeDtypeStruct (with shardings)."""
        ts_abstract = _train_state_abstract(abstract["ema"]) if "ema" in abstract else None
        r = _restore(
            self.mngr,
            self.directory,
            step,
            ocp.args.Composite(
                params=ocp.args.StandardRestore(abstract["params"]),
                opt_state=ocp.args.StandardRestore(abstract["opt_state"]),
                train_state=ocp.args.StandardRestore(ts_abstract),
            ),
        )
        ts = r["train_state"]
        try:
            saved_step = int(ts["step"])
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(
                f"{self.directory}/{step}: bad train_state ({_first_line(e)}); "
                "delete this step to resume from an earlier one"
            ) from None
        state = {"params": r["params"], "opt_state": r["opt_state"]}
        if "ema" in abstract:
            state["ema"] = ts["ema"]
        return {
            "state": state,
            "step": saved_step,
            "rng": np.asarray(ts["rng"]),
        }

    def close(self):
        if self._mngr is not None:
            self._mngr.wait_until_finished()
            self._mngr.close()
            self._mngr = None


def _train_state_abstract(ema: Any) -> dict:
    """The train_state item of a run that keeps a weight average (step, rng as numpy)."""
    return {"step": np.zeros((), np.int64), "rng": np.zeros((2,), np.uint32), "ema": ema}


def _metrics(mngr, step: int) -> dict | None:
    try:
        return mngr.metrics(step)
    except Exception:  # noqa: BLE001  (an unreadable metrics item only loses the score)
        return None


def _restore(mngr, directory: str, step: int, args):
    try:
        return mngr.restore(step, args=args)
    except Exception as e:  # noqa: BLE001  (orbax / tensorstore raise many types; all mean "unreadable")
        raise CheckpointError(
            f"{directory}/{step}: unreadable checkpoint ({_first_line(e)}); delete this step or choose another"
        ) from None


def _check_json(r, where: str) -> dict:
    """The JSON items with the shapes readers rely on, else CheckpointError."""
    js = {k: r[k] for k in JSON_ITEMS}
    cfg, stats = js["config"], js["norm_stats"]
    ok = (
        isinstance(cfg, dict)
        and isinstance(cfg.get("model"), dict)
        and isinstance(cfg.get("train"), dict)
        and isinstance(js["meta"], dict)
        and isinstance(stats, dict)
        and all(isinstance(stats.get(k), list) and len(stats[k]) == 3 for k in ("mean", "std"))
    )
    if not ok:
        raise CheckpointError(
            f"{where}: config, norm_stats or meta lacks required fields (not written by hirt_jax.train_lib?)"
        )
    return js


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def _with_defaults(config: dict) -> dict:
    """A run config with the fields added to the model config and TrainConfig since it was
    written filled in at their defaults (each part as it is where it does not load)."""
    out = dict(config)
    try:
        api = train_config.model_api(config.get("model_api"))
        out["model"] = train_config.config_to_dict(api.config_from_dict(config["model"]))
    except (KeyError, TypeError, ValueError, train_config.TrainError):  # compared as written
        pass
    try:
        out["train"] = train_config.config_to_dict(train_config.TrainConfig(**config["train"]))
    except (KeyError, TypeError, ValueError, train_config.TrainError):
        pass
    return out


def config_differences(saved_config: dict, config: dict, ignore=train_config.RESUME_MAY_CHANGE) -> list[str]:
    """The fields ("model.policy.aux_target", "train.lr_policy", "model_api") in which two
    run configs ({"model", "train", "model_api"}, as in a run's config.json) differ, leaving
    out the training fields in `ignore` (by default those a resumed run may change). A field
    added since a config was written counts at its default."""
    saved_config, config = _with_defaults(saved_config), _with_defaults(config)
    diffs = _diff(saved_config.get("model"), config.get("model"), "model.")
    st = {k: v for k, v in (saved_config.get("train") or {}).items() if k not in ignore}
    ct = {k: v for k, v in (config.get("train") or {}).items() if k not in ignore}
    diffs += _diff(st, ct, "train.")
    if saved_config.get("model_api") != config.get("model_api"):
        diffs.append("model_api")
    return diffs


def check_compatible(saved_config: dict, config: dict, saved_meta: dict, demos) -> None:
    """Raise CheckpointError unless a run with `config` may resume from `saved_config`."""
    diffs = config_differences(saved_config, config)
    if diffs:
        shown = ", ".join(diffs[:6]) + (" ..." if len(diffs) > 6 else "")
        raise CheckpointError(
            f"checkpoint was written by another config (differs in {shown}); "
            "resume with the settings of its config.json (--set those that differ; a recipe's may have changed since) "
            "or choose another --out"
        )
    size = int(np.shape(demos.wrist)[1])
    if saved_meta.get("image_size") not in (None, size):
        raise CheckpointError(f"checkpoint was trained on {saved_meta['image_size']}px images, the data has {size}px")


def _resolve(path: str) -> tuple[str, int | None]:
    """-> (checkpoints dir, step or None)."""
    path = os.path.abspath(path)
    if os.path.isdir(os.path.join(path, "checkpoints")):
        return os.path.join(path, "checkpoints"), None
    base = os.path.basename(path.rstrip("/"))
    if base.isdigit() and os.path.isdir(path):
        if not is_committed(path):
            raise CheckpointError(
                f"{path} is not a complete checkpoint (an interrupted save or "
                "deletion); choose another step or the run dir"
            )
        return os.path.dirname(path), int(base)
    if os.path.isdir(path):
        return path, None
    raise CheckpointError(f"no checkpoint at {path!r}")


def _pick_step(mngr, steps: list[int], which: str) -> int:
    if which == "best":
        scored = [
            (m["val_loss"], s)
            for s in steps
            if (m := _metrics(mngr, s)) and isinstance(m.get("val_loss"), (int, float))
        ]
        return min(scored)[1] if scored else max(steps)
    return max(steps)


def load_policy(path: str, which: str = "best", model_api: Any = None):
    """Restore a trained policy from a run dir, RUN_DIR/checkpoints or one step dir.

    which: 'best' (lowest validation loss; falls back to latest) or 'latest'; ignored when
    `path` names a step. Returns (cfg, params, norm_stats, meta): the model config, the
    params pytree (f32, on the default device; the weight average for a run with
    `ema_decay` > 0, then meta['weights'] == 'ema'), {'mean': [3], 'std': [3]} and the meta
    dict (tasks, env_config, image_size, preset, variant, step, val_loss, train config...).
    The model API comes from `model_api` or the checkpoint's registered name
    (`train_config.MODEL_APIS`); a checkpoint never names code to import. Raises
    CheckpointError (one line).
    """
    if which not in ("best", "latest"):
        raise CheckpointError(f"which={which!r}; choose best or latest")
    directory, step = _resolve(path)
    steps = committed_steps(directory)
    if not steps:
        raise CheckpointError(f"no checkpoints in {directory!r}")
    if step is not None and step not in steps:
        raise CheckpointError(f"step {step} not in {directory!r} (have {steps})")
    try:
        mngr = _manager(directory, read_only=True)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{directory}: cannot open checkpoints ({_first_line(e)})") from None
    try:
        step = _pick_step(mngr, steps, which) if step is None else step
        where = os.path.join(directory, str(step))
        js = _check_json(
            _restore(mngr, directory, step, ocp.args.Composite(**{k: ocp.args.JsonRestore() for k in JSON_ITEMS})),
            where,
        )
        config, stats, meta = js["config"], js["norm_stats"], dict(js["meta"])
        if model_api is None:
            try:
                model_api = train_config.model_api(config.get("model_api", "hirt_jax.models"))
            except train_config.TrainError as e:
                raise CheckpointError(f"{where}: {e}") from None
        try:
            cfg = model_api.config_from_dict(config["model"])
            abstract = jax.eval_shape(functools.partial(model_api.init_params, cfg), jax.random.PRNGKey(0))
        except Exception as e:  # noqa: BLE001  (a hand-edited model config)
            raise CheckpointError(f"{where}: unusable model config ({_first_line(e)})") from None
        dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev), abstract)
        if config["train"].get("ema_decay", 0.0) > 0:  # the weight average is the inference weights
            args = ocp.args.Composite(train_state=ocp.args.StandardRestore(_train_state_abstract(abstract)))
            params = _restore(mngr, directory, step, args)["train_state"]["ema"]
            meta["weights"] = "ema"
        else:
            params = _restore(mngr, directory, step, ocp.args.Composite(params=ocp.args.StandardRestore(abstract)))[
                "params"
            ]
        meta.update(step=step, checkpoint=where, train_config=config["train"])
        return cfg, params, stats, meta
    finally:
        mngr.close()


RUN_FILES = ("config.json", "metrics.jsonl")  # a run's files packed beside its checkpoint


def pack_run(run_dir: str, out_path: str, which: str | int = "best") -> int:
    """Writes RUN_DIR's `which` step ('best' or 'latest', as in `load_policy`, or a committed
    step number, also as a decimal string) and its `RUN_FILES` into the gzipped tar
    `out_path`, under the run's directory name, atomically (a temporary file renamed).
    Returns the step packed. Raises CheckpointError (one line)."""
    step = int(which) if isinstance(which, int) or str(which).isdigit() else None
    if step is None and which not in ("best", "latest"):
        raise CheckpointError(f"which={which!r}; choose best, latest or a step number")
    run_dir = os.path.abspath(run_dir)
    directory = os.path.join(run_dir, "checkpoints")
    steps = committed_steps(directory)
    if not steps:
        raise CheckpointError(f"no checkpoints in {directory!r}; pack a run dir that training has written")
    if step is None:
        mngr = _manager(directory, read_only=True)
        try:
            step = _pick_step(mngr, steps, which)
        finally:
            mngr.close()
    elif step not in steps:
        raise CheckpointError(f"step {step} is not among the checkpoints of {directory!r} ({steps}); pack one of them")
    name = os.path.basename(run_dir)
    tmp = out_path + ".tmp"
    with tarfile.open(tmp, "w:gz") as t:
        for f in RUN_FILES:
            if os.path.isfile(os.path.join(run_dir, f)):
                t.add(os.path.join(run_dir, f), arcname=f"{name}/{f}")
        t.add(os.path.join(directory, str(step)), arcname=f"{name}/checkpoints/{step}")
    os.replace(tmp, out_path)
    return step


def unpack_run(archive: str, parent_dir: str) -> str:
    """Extracts a `pack_run` archive under `parent_dir` and returns the run dir. Refuses
    (CheckpointError) an archive with anything but one run's files and checkpoint steps, and
    a run dir that exists already (nothing is overwritten)."""
    try:
        t = tarfile.open(archive, "r:gz")
    except (OSError, tarfile.TarError) as e:
        raise CheckpointError(f"{archive}: not a packed run ({_first_line(e)})") from None
    with t:
        members = t.getmembers()
        names = {m.name.split("/", 1)[0] for m in members}
        if len(names) != 1:
            raise CheckpointError(f"{archive}: holds {len(names)} top-level entries; a packed run holds one run dir")
        (name,) = names
        for m in members:
            parts = m.name.split("/")
            ok_path = (
                ".." not in parts
                and not m.name.startswith("/")
                and (len(parts) == 1 or parts[1] in RUN_FILES or (parts[1] == "checkpoints" and len(parts) > 2))
            )
            if not ok_path or not (m.isfile() or m.isdir()):
                raise CheckpointError(f"{archive}: unexpected entry {m.name!r}; pack runs with checkpoint.pack_run")
        run_dir = os.path.join(os.path.abspath(parent_dir), name)
        if os.path.exists(run_dir):
            raise CheckpointError(f"{run_dir} exists; unpack into another directory or remove it first")
        os.makedirs(parent_dir, exist_ok=True)
        # Every member was checked above; the "data" filter (Python >= 3.11.4) checks again.
        t.extractall(parent_dir, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    return run_dir
