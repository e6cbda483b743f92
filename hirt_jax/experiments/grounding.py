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

A second question, asked of the same run: is the colour in what the policy is given? A ridge
classifier of the instruction's colour from the VLM latent of each episode's first frame,
fitted on the run's training episodes and scored on its validation episodes
(`latent_colour_probe`). A latent that carries the colour with a policy insensitive to it
points at the policy's use of the latent, not at the VLM.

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
        t = TL.bc_terms(api, cfg, stats, params, batch)
        return t.mse[:, 0] + t.bce[:, 0]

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


def first_colour(instruction: str) -> int:
    """Index in COLOUR_NAMES of the instruction's first colour word (-1: none)."""
    return next((COLOUR_NAMES.index(w) for w in instruction.split(" ") if w in COLOUR_NAMES), -1)


def latent_colour_probe(api, cfg, params, demos, train_eps, val_eps, ridge: float = 1.0) -> dict:
    """Is the colour in the latent? A ridge classifier (one-hot targets, standardised latents)
    of each episode's first colour word from the VLM latent of its first front frame, fitted
    on `train_eps` and scored on `val_eps`: {'accuracy', 'chance' (the most frequent val
    colour's share), 'episodes'}. Episodes without a colour word are left out."""
    first = np.asarray(demos.ep_offset, np.int64)
    texts = [str(s) for s in demos.ep_instruction]
    y = np.asarray([first_colour(t) for t in texts])
    tr = np.asarray([e for e in train_eps if y[e] >= 0], np.int64)
    va = np.asarray([e for e in val_eps if y[e] >= 0], np.int64)
    if len(tr) == 0 or len(va) == 0:
        raise GroundingError("no episodes with a colour word on one side of the split")
    tokens = np.asarray(api.tokenize(texts, cfg.max_text_len), np.int32)
    fn = jax.jit(lambda img, tok: api.vlm_latent(cfg, params, img, tok))
    eps = np.concatenate([tr, va])
    z = np.concatenate(
        [
            np.asarray(fn(jnp.asarray(demos.front[first[c]]), jnp.asarray(tokens[c])))
            for c in np.array_split(eps, -(-len(eps) // 256))
        ]
    ).astype(np.float64)
    ztr, zva = z[: len(tr)], z[len(tr) :]
    mu, sd = ztr.mean(0), ztr.std(0) + 1e-6
    a, b = (ztr - mu) / sd, (zva - mu) / sd
    w = np.linalg.solve(a.T @ a + ridge * np.eye(a.shape[1]), a.T @ np.eye(len(COLOUR_NAMES))[y[tr]])
    acc = float((np.argmax(b @ w, 1) == y[va]).mean())
    return {"accuracy": acc, "chance": float(np.bincount(y[va]).max() / len(va)), "episodes": [len(tr), len(va)]}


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
        res["latent_colour_probe"] = latent_colour_probe(api, cfg, params, demos, meta.get("train_episodes") or [], val)
    except (GroundingError, checkpoint.CheckpointError, train_config.TrainError, TL.TrainError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res.update(run=args.run, step=int(meta["step"]))
    print(f"{'episode steps':>14} {'n':>5} {'loss':>7} {'swapped':>8}")
    for b in res["bins"]:
        span = f"{b['from']}-{b['to'] - 1}" if b["to"] is not None else f"{b['from']}-end"
        print(f"{span:>14} {b['steps']:>5} {b['loss']:>7.3f} {b['swapped_loss']:>8.3f}")
    print(f"{'all':>14} {sum(b['steps'] for b in res['bins']):>5} {res['loss']:>7.3f} {res['swapped_loss']:>8.3f}")
    pr = res["latent_colour_probe"]
    print(
        f"the instruction's colour read from the latent (ridge probe, {pr['episodes'][0]} train / "
        f"{pr['episodes'][1]} val episodes): {pr['accuracy']:.2f} (chance {pr['chance']:.2f})"
    )
    line = json.dumps({"grounding": res})
    print(line)
    if args.out:
        with open(args.out, "w") as f:
            f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
