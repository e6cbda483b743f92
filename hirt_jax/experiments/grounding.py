"""Does a trained policy read its instruction? Validation loss with the colour words swapped.

    python -m hirt_jax.experiments.grounding --run RUN [--data DEMOS] [--which best]

On the run's own validation episodes (`meta["val_episodes"]`, never trained on), every step's
behaviour-cloning loss (the training loss: squared error of the normalised Δxyz summed over
the axes, plus the gripper's binary cross-entropy) is computed twice: with the recorded
instruction, and with each of its colour words replaced by the colour three places on in
`COLOUR_NAMES` (a swap without fixed points: "red" -> "yellow"). The VLM sees the step's
own third-view frame (interval 1). A policy that grounds the instruction in the image
imitates the expert worse when told to go elsewhere; one that ignores the instruction (it
moves to *an* object) has the same loss either way. The losses are reported per episode
step, binned (`BINS`), since the choice of object is made in the first steps, before the
gripper's heading gives the target away.

Prints a table and one JSON line; `--out FILE` also writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys

from envs_mjx import runtime

runtime.setup()
import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs_mjx import dataset
from envs_mjx.tasks import COLOUR_NAMES
from hirt_jax import checkpoint, train_config
from hirt_jax import data as D
from hirt_jax import train_lib as TL

# Episode-step bins: [0, 4), [4, 8), [8, 12), [12, end).
BINS = (0, 4, 8, 12)


class GroundingError(ValueError):
    """A run or dataset this diagnostic cannot use (message is one line)."""


def swap_colours(instruction: str, shift: int = 3) -> str:
    """Every colour word of `instruction` replaced by the one `shift` places on in COLOUR_NAMES."""
    if shift % len(COLOUR_NAMES) == 0:
        raise ValueError(f"shift {shift} maps every colour to itself")
    words = instruction.split(" ")
    return " ".join(
        COLOUR_NAMES[(COLOUR_NAMES.index(w) + shift) % len(COLOUR_NAMES)] if w in COLOUR_NAMES else w for w in words
    )


def step_losses(api, cfg, params, stats: dict, arrays: dict, tables: dict, steps: np.ndarray, chunk: int = 256):
    """Behaviour-cloning loss f32 [M] of each global step id in `steps` [M].

    arrays: `D.gather`'s inputs (camera views, action, tokens [E, L]); tables: ep_start and
    step_ep int32 [N] (`D.Tables`). Frames are the step's context window, the VLM image the
    step's own front frame."""

    @jax.jit
    def losses(batch):
        latent = api.vlm_latent(cfg, params, batch["image"], batch["tokens"])
        dxyz, logit = api.policy_action(cfg, params, batch["frames"], batch["frame_mask"], latent)
        target = D.normalise_action(batch["action"], stats)
        mse = jnp.sum((dxyz.astype(jnp.float32) - target) ** 2, -1)
        grip = (batch["action"][:, 3] > 0.5).astype(jnp.float32)
        return mse + optax.sigmoid_binary_cross_entropy(logit.astype(jnp.float32), grip)

    out = []
    for i in range(0, len(steps), chunk):
        t = np.asarray(steps[i : i + chunk], np.int32)
        n = len(t)
        t = np.pad(t, (0, chunk - n), mode="edge")  # one compiled shape
        idx = D.window_indices(
            jnp.asarray(t), jnp.asarray(tables["ep_start"][t]), jnp.zeros(chunk), cfg.context_len, False
        )
        idx = {k: np.asarray(v) for k, v in idx.items()}
        idx.update(step_idx=t, ep=tables["step_ep"][t])
        batch = D.gather(arrays, idx, xp=np, views=cfg.policy_inputs)
        out.append(np.asarray(losses({k: jnp.asarray(v) for k, v in batch.items()}))[:n])
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def instruction_sensitivity(api, cfg, params, stats: dict, demos, episodes, shift: int = 3) -> dict:
    """{'bins': [{from, to, steps, loss, swapped_loss}], 'loss', 'swapped_loss', 'episodes'}
    over the episodes `episodes` of `demos` (`to` None: the episodes' ends)."""
    episodes = np.asarray(episodes, np.int64)
    if len(episodes) == 0:
        raise GroundingError("no validation episodes (train with val_fraction > 0)")
    off, ln = np.asarray(demos.ep_offset), np.asarray(demos.ep_length)
    tab = D.build_tables(demos, 0.0)
    tables = {"ep_start": tab.ep_start, "step_ep": tab.step_ep}
    steps = np.concatenate([np.arange(off[e], off[e] + ln[e]) for e in episodes])
    rel = steps - tab.ep_start[steps]
    arrays = {v: np.asarray(getattr(demos, v)) for v in ("wrist", "front")}
    arrays["action"] = np.asarray(demos.action, np.float32)
    res = {}
    for name, texts in (
        ("loss", [str(s) for s in demos.ep_instruction]),
        ("swapped_loss", [swap_colours(str(s), shift) for s in demos.ep_instruction]),
    ):
        arrays["tokens"] = np.asarray(api.tokenize(texts, cfg.max_text_len), np.int32)
        res[name] = step_losses(api, cfg, params, stats, arrays, tables, steps)
    bins = []
    for lo, hi in zip(BINS, (*BINS[1:], None)):
        sel = (rel >= lo) & (rel < hi if hi is not None else True)
        if sel.any():
            bins.append(
                {
                    "from": lo,
                    "to": hi,
                    "steps": int(sel.sum()),
                    "loss": float(res["loss"][sel].mean()),
                    "swapped_loss": float(res["swapped_loss"][sel].mean()),
                }
            )
    return {
        "episodes": len(episodes),
        "bins": bins,
        "loss": float(res["loss"].mean()),
        "swapped_loss": float(res["swapped_loss"].mean()),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="training run directory, its checkpoints dir, or one step dir")
    p.add_argument("--data", default=None, help="the run's demos (default: the path its checkpoint names)")
    p.add_argument("--which", default="best", choices=("best", "latest"))
    p.add_argument("--out", default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    try:
        cfg, params, stats, meta = checkpoint.load_policy(args.run, args.which)
        if meta.get("variant") in ("state", "vanilla-vla") or "wrist" not in cfg.policy_inputs:
            raise GroundingError(f"variant {meta.get('variant')!r}: this diagnostic needs a camera policy")
        path = args.data or meta.get("data")
        if not path:
            raise GroundingError("the checkpoint names no demos; pass --data DEMOS")
        try:
            demos = dataset.load(path, expected_hash=meta.get("data_config_hash"))
        except dataset.DatasetError as e:
            raise GroundingError(f"{path}: {e} (pass --data with the run's demos)") from None
        api = train_config.model_api(meta.get("model_api", "hirt_jax.models"))
        val = meta.get("val_episodes") or []
        if val and max(val) >= len(demos.ep_length):
            raise GroundingError(
                f"{path} has {len(demos.ep_length)} episodes, the run's validation ids go to {max(val)}"
            )
        res = instruction_sensitivity(api, cfg, params, stats, demos, val)
    except (GroundingError, checkpoint.CheckpointError, train_config.TrainError, TL.TrainError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res.update(run=args.run, step=int(meta["step"]))
    print(f"{'episode steps':>14} {'n':>5} {'loss':>7} {'swapped':>8}")
    for b in res["bins"]:
        span = f"{b['from']}-{b['to'] - 1}" if b["to"] is not None else f"{b['from']}-end"
        print(f"{span:>14} {b['steps']:>5} {b['loss']:>7.3f} {b['swapped_loss']:>8.3f}")
    print(f"{'all':>14} {sum(b['steps'] for b in res['bins']):>5} {res['loss']:>7.3f} {res['swapped_loss']:>8.3f}")
    line = json.dumps({"grounding": res})
    print(line)
    if args.out:
        with open(args.out, "w") as f:
            f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
