"""Toy training that SIGKILLs itself at its N-th file-system event of a kind (used by
tests/test_faults.py; run as `python -u tests/_kill_child.py SPEC_JSON`).

Events come from Python audit hooks: opens for writing, renames, mkdirs and removals under
the run directory, plus shutil.rmtree's directory-relative removals. Kinds: "save" (inside
an orbax temporary step, its final rename included), "delete" (renames into the trash and
removals) and "any" (every counted event), so a kill can be placed inside a checkpoint
write, a commit, a deletion or the metrics / TensorBoard files.
"""

import json
import os
import signal
import sys

EVENTS = ("open", "os.rename", "os.mkdir", "os.remove", "os.rmdir", "shutil.rmtree")
# Training config of the kill tests (toy model); tests/test_faults.py uses the same one.
CFG = dict(
    steps=8,
    batch_size=4,
    val_every=2,
    log_every=1,
    warmup_steps=2,
    val_fraction=0.2,
    val_batches=1,
    lr_policy=3e-3,
    lr_vlm=1e-3,
    keep_last=1,
)


def kind(event: str, args: tuple, run: str) -> str | None:
    """The kind of a counted event ("save", "delete" or "any"), or None if not counted."""
    if event not in EVENTS:
        return None
    if event in ("os.remove", "os.rmdir") and args[1] not in (None, -1):
        return "delete"  # shutil.rmtree's fd-relative removals
    path = os.fsdecode(args[0]) if isinstance(args[0], (str, bytes)) else ""
    if not os.path.isabs(path) or not path.startswith(run):
        return None
    if event == "open":
        mode, flags = args[1], args[2]
        if not ((mode and any(c in mode for c in "wax+")) or flags & (os.O_WRONLY | os.O_RDWR)):
            return None
    elif event == "os.rename" and ".trash" in os.fsdecode(args[1]):
        return "delete"
    elif event in ("os.remove", "os.rmdir", "shutil.rmtree"):
        return "delete"
    return "save" if ".orbax-checkpoint-tmp" in path else "any"


def counter(run: str, counts: dict, kill: tuple | None = None):
    """An audit hook counting events under `run` into `counts`; with kill = (kind, n) it
    SIGKILLs the process at the n-th event of that kind."""

    def hook(event, args):
        k = kind(event, args, run)
        if k is None:
            return
        counts["any"] += 1
        if k != "any":
            counts[k] += 1
        if kill and counts[kill[0]] == kill[1]:
            os.kill(os.getpid(), signal.SIGKILL)

    return hook


def main(spec: dict) -> None:
    from envs_mjx import runtime

    runtime.setup()  # before jax: XLA flags, third-party noise filters
    from hirt_jax import data as D
    from hirt_jax import train_config as TC
    from hirt_jax import train_lib as TL

    run = os.path.abspath(spec["run"])
    api = TC.model_api("toy")
    mcfg, tcfg = TC.make_configs(api, "toy", "hirt", **CFG)
    demos = D.synthetic_demos(6, (6, 10), 16, seed=1)
    counts = {"any": 0, "save": 0, "delete": 0}
    sys.addaudithook(counter(run, counts, tuple(spec["kill"])))
    TL.train(run, api, mcfg, tcfg, demos, resume=True, progress=False)
    print("COUNTS " + json.dumps(counts))


if __name__ == "__main__":
    main(json.loads(sys.argv[1]))
