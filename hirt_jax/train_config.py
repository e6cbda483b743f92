"""What a training run is configured with, and what its checkpoints record of it: the
`TrainConfig`, the registry of Models APIs, and the `--set key=value` overrides of both.

    api = model_api("hirt_jax.models")            # or "toy" (hirt_jax.testing: tests/benches)
    mcfg, tcfg = make_configs(api, "tiny", "hirt", ["lr_policy=1e-3"], steps=...)

No training code: `hirt_jax.checkpoint` (loading a policy for inference) and
`hirt_jax.train_lib` (training) both build on it.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import numbers
import types

from hirt_jax.models.config import coerce, parse_value, split_sets


class TrainError(RuntimeError):
    """A configuration / input problem (message is one line)."""


def check_int(name: str, v, lo: int, hi: int | None = None) -> None:
    """TrainError unless v is an integer (not a bool) in [lo, hi]."""
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < lo or (hi is not None and v > hi):
        want = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
        raise TrainError(f"{name}={v!r}: want {want}")


def check_float(name: str, v, lo: float, hi: float = math.inf, *, hi_open: bool = False) -> None:
    """TrainError unless v is a finite real number (not a bool) in [lo, hi] ([lo, hi) if hi_open)."""
    ok = (
        not isinstance(v, bool)
        and isinstance(v, numbers.Real)
        and math.isfinite(v)
        and v >= lo
        and (v < hi if hi_open else v <= hi)
    )
    if not ok:
        rng = f">= {lo}" if hi == math.inf else f"in [{lo}, {hi}{')' if hi_open else ']'}"
        raise TrainError(f"{name}={v!r}: want a finite number {rng}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000  # train (micro-)steps
    batch_size: int = 32  # global batch, divisible by the device count
    lr_policy: float = 3e-4
    lr_vlm: float = 1e-4  # LoRA / heads of the VLM
    warmup_steps: int = 100
    end_lr_frac: float = 0.1
    weight_decay: float = 1e-4
    clip_norm: float = 1.0
    grad_accum: int = 1  # optax.MultiSteps(k) when > 1
    seed: int = 0
    val_fraction: float = 0.1  # held-out episodes
    val_batches: int = 2  # fixed validation windows = val_batches * batch_size
    val_every: int = 250  # validation + checkpoint every M steps (and at the end)
    log_every: int = 25
    keep_last: int = 3  # checkpoints kept besides the best-by-val
    aug_shift: int = 0  # random shift in pixels (0 = off)
    aug_jitter: float = 0.0  # colour jitter strength (0 = off)
    # Weight of the auxiliary target loss: MSE of the policy's aux head (policy.aux_target)
    # against the demos' privileged target position (`data.aux_target_key` per task: push's
    # goal, pick_place's plate, ...), normalised per axis (0 = off).
    aux_target_weight: float = 0.0
    # Exponential moving average of the weights (decay per step, 0 = off): validation, the
    # best checkpoint and inference use the average; training steps the raw weights. The
    # decay ramps as min(ema_decay, (1 + step) / (10 + step)) so early averages are not
    # dominated by the initialisation.
    ema_decay: float = 0.0
    # Compute the VLM's features (`vlm_features`: ViT -> Q-Former -> LM) once per recorded
    # frame before the first step, and train the MAP pooling, projection and policy on them.
    # Needs a VLM whose features train nothing (base frozen, lora.rank=0); the VLM's image is
    # then the recorded frame unaugmented (aug_shift / aug_jitter still apply to the
    # policy's frames). The same training otherwise: with augmentation off it equals
    # vlm_cache=false up to float rounding (tests/test_vlm_cache.py).
    vlm_cache: bool = False
    data_on_device: str = "auto"  # auto | device | host
    device_data_max_frac: float = 0.5  # 'auto' keeps data on device if it uses < this share
    prefetch: int = 2  # host loader queue depth
    image_size: int = 0  # expected demo image size (0 = take the data's)
    vlm_weights: str = ""  # pretrained VLM (HF InstructBLIP dir or converted Orbax dir), merged at init
    # bf16 compute: the model config's `compute_dtype` (params stay f32 master weights; the
    # loss casts a bf16 copy, so the gradient flows back to the f32 leaves).

    def __post_init__(self):
        self.validate()

    def validate(self) -> "TrainConfig":
        """Every field in its range (raises TrainError naming the field and the range)."""
        for name in (
            "steps",
            "batch_size",
            "grad_accum",
            "val_batches",
            "val_every",
            "log_every",
            "keep_last",
            "prefetch",
        ):
            check_int(name, getattr(self, name), 1)
        for name in ("warmup_steps", "aug_shift", "image_size"):
            check_int(name, getattr(self, name), 0)
        check_int("seed", self.seed, 0, 2**31 - 1)
        for name in ("lr_policy", "lr_vlm", "weight_decay", "clip_norm", "aux_target_weight"):  # 0 = off
            check_float(name, getattr(self, name), 0.0)
        for name in ("end_lr_frac", "aug_jitter", "device_data_max_frac"):
            check_float(name, getattr(self, name), 0.0, 1.0)
        check_float("val_fraction", self.val_fraction, 0.0, 1.0, hi_open=True)
        check_float("ema_decay", self.ema_decay, 0.0, 1.0, hi_open=True)
        if self.data_on_device not in ("auto", "device", "host"):
            raise TrainError(f"data_on_device={self.data_on_device!r}; choose auto, device or host")
        if not isinstance(self.vlm_weights, str):
            raise TrainError(f"vlm_weights={self.vlm_weights!r}: want a path string")
        return self


# Train fields that may change between a run and its --resume (checkpoint.check_compatible).
RESUME_MAY_CHANGE = (
    "steps",
    "log_every",
    "data_on_device",
    "prefetch",
    "device_data_max_frac",
    "val_every",
    "keep_last",
)
# Train fields that change neither the weights a run trains nor the checkpoint it selects.
RUNTIME_ONLY = ("log_every", "data_on_device", "prefetch", "device_data_max_frac", "keep_last")


# ----------------------------------------------------------------------------- model API


# Registered Models APIs, name -> module: a name from the command line or a checkpoint must be
# one of these; no module is ever imported from a free string (a checkpoint is data, not code).
_API_MODULES = {
    "hirt_jax.models": "hirt_jax.models",
    "hirt_jax.models.state_policy": "hirt_jax.models.state_policy",
    "toy": "hirt_jax.testing",
}
MODEL_APIS = tuple(_API_MODULES)


def model_api(name: str = "hirt_jax.models") -> types.SimpleNamespace:
    """The Models API of docs/ARCHITECTURE.md as a namespace: name, get_config(preset,
    variant, **overrides), config_from_dict(d), init_params, vlm_latent, policy_action,
    trainable_mask, tokenize, policy_action_aux (None where the module has no auxiliary
    target head), policy_chunk (None where its policies predict one action a tick) and
    policy_logits (None where no policy has a binned head), vlm_features / vlm_pool /
    vlm_features_frozen (None where the module's latent has no such two stages). "toy"
    is a tiny pure-jnp stand-in with the same contract (hirt_jax.testing). A name outside
    MODEL_APIS raises TrainError."""
    if not isinstance(name, str) or name not in MODEL_APIS:
        raise TrainError(f"unknown model API {name!r}; registered: {', '.join(MODEL_APIS)}")
    from hirt_jax.text import tokenize

    m = importlib.import_module(_API_MODULES[name])

    def from_dict(d):
        d = dict(d)
        return m.get_config(d.pop("preset"), d.pop("variant"), **d)

    return types.SimpleNamespace(
        name=name,
        get_config=m.get_config,
        config_from_dict=from_dict,
        init_params=m.init_params,
        vlm_latent=m.vlm_latent,
        policy_action=m.policy_action,
        trainable_mask=m.trainable_mask,
        tokenize=tokenize,
        policy_action_aux=getattr(m, "policy_action_aux", None),
        policy_chunk=getattr(m, "policy_chunk", None),
        policy_logits=getattr(m, "policy_logits", None),
        vlm_features=getattr(m, "vlm_features", None),
        vlm_pool=getattr(m, "vlm_pool", None),
        vlm_features_frozen=getattr(m, "vlm_features_frozen", None),
    )


def config_to_dict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def make_configs(api, preset: str, variant: str, sets: list[str] = (), **train_kwargs):
    """Build (model cfg, TrainConfig). `sets`: "key=value" strings; a key naming a
    TrainConfig field sets it, otherwise it goes to the model config ("latent_dim=32",
    "policy.context_len=3" or "policy__context_len=3"). Values are parsed as JSON when
    possible ("1e-3", "true", "[1, 2]"), else taken as strings. Raises TrainError."""
    tnames = {f.name for f in dataclasses.fields(TrainConfig)}
    tupd, mupd = dict(train_kwargs), {}
    try:
        for k, raw in split_sets(sets):
            val = parse_value(raw)
            if k in tnames:
                cur = getattr(TrainConfig(), k)
                if isinstance(cur, str) and not isinstance(val, str):
                    val = raw  # a path or a name, whatever JSON makes of it
                tupd[k] = coerce(k, cur, val, what="--set")
            else:
                mupd[k.replace(".", "__")] = val
        mcfg = api.get_config(preset, variant, **mupd)
    except (ValueError, TypeError) as e:
        raise TrainError(str(e).splitlines()[0]) from None
    tcfg = dataclasses.replace(TrainConfig(), **tupd).validate()
    check_aux_target(mcfg, tcfg)
    return mcfg, tcfg


def check_aux_target(mcfg, tcfg: TrainConfig) -> None:
    """The auxiliary target loss (aux_target_weight > 0) needs the model's aux head
    (`mcfg.aux_target`) and a single regressed action: raises TrainError naming the setting
    to change otherwise."""
    if tcfg.aux_target_weight <= 0:
        return
    if not getattr(mcfg, "aux_target", False):
        raise TrainError(
            "aux_target_weight > 0 needs a model with an auxiliary target head: "
            "add --set policy.aux_target=true, or --set aux_target_weight=0"
        )
    chunk = int(getattr(mcfg, "action_chunk", 1))
    if chunk > 1:
        raise TrainError(
            f"the auxiliary target loss does not combine with action chunks (policy.action_chunk={chunk}); "
            "add --set aux_target_weight=0 --set policy.aux_target=false"
        )
