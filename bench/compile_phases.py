"""Where a program's compile time goes, and what an XLA option trades against run time.

Builds one task's program and times `lower(...)`, `.compile()` and `--runs` calls apart:
- `--program rollout` (default): the closed-loop episode as `hirt_jax.evaluate` builds it
  (ideal schedule k = 1), for random weights of a preset or a checkpoint's (`--ckpt`, its
  env settings too);
- `--program expert`: the recording's batch of scripted-expert episodes
  (`envs_mjx.recording.make_batch_fn`, `--image-size`).
Tracing and lowering hold the GIL, so programs compiled in threads pay them one after another;
XLA compiles run in parallel. `--option KEY=VALUE` passes XLA options to this compile only
(`compiler_options`), e.g. `--option xla_backend_optimization_level=0`. Run with
HIRT_JAX_CACHE_DIR unset or off: nothing is cached here.

    python bench/compile_phases.py --preset base --task reach --batch 4
    python bench/compile_phases.py --ckpt runs/cpu-hirt --batch 32 --runs 2 \
        --option xla_backend_optimization_level=0 --option xla_llvm_disable_expensive_passes=true
    python bench/compile_phases.py --program expert --image-size 32 --batch 64 --runs 2

Prints one JSON line and a table.
"""

from __future__ import annotations

import argparse
import json
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import jax.numpy as jnp
import numpy as np

from hirt_jax import rollout as R
from hirt_jax import speed
from hirt_jax.models.config import parse_value


def _option(s: str) -> tuple[str, object]:
    """KEY=VALUE -> (KEY, the value as `--set` parses it: JSON, else True/False, else the string)."""
    k, sep, v = s.partition("=")
    if not sep or not k:
        raise argparse.ArgumentTypeError(f"--option takes KEY=VALUE, got {s!r}")
    return k, parse_value(v)


def _program(a):
    """(jitted function, its arguments, episode steps)."""
    from envs_mjx import dataset as ds
    from envs_mjx.env import EnvConfig, make_env
    from hirt_jax import evaluate as E

    if a.program == "expert":
        from envs_mjx import recording

        env = make_env(a.task, "seen", EnvConfig(image_size=a.image_size))
        dim = sum(n for _, n in recording.state_layout(env))
        keys = ds.episode_keys(np.arange(a.batch))
        return recording.make_batch_fn(env, dim), (keys,), int(env.episode_length)
    ag = E.load_agent(a.ckpt) if a.ckpt else E.random_agent(a.preset, a.variant)
    env = E._default_env_factory(ag.env_config)(a.task, "seen")  # noqa: SLF001  (the checkpoint's env settings)
    sch = R.Schedule.ideal(int(env.episode_length), 1)
    run = R.make_rollout(env, ag.vlm_fn, ag.policy, sch, ag.context, views=ag.views)
    keys = jax.random.split(jax.random.PRNGKey(0), a.batch)
    tokens = jnp.ones((a.batch, ag.max_text_len), jnp.int32)
    return run.jitted, run.args(keys, tokens), int(env.episode_length)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--program", choices=("rollout", "expert"), default="rollout")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--variant", default="hirt")
    p.add_argument("--ckpt", default=None, help="a run directory: its best checkpoint's model and env settings")
    p.add_argument("--task", default="reach")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--image-size", type=int, default=32, help="--program expert: the recorded image size")
    p.add_argument("--runs", type=int, default=0, help="timed calls after the compile (the first included)")
    p.add_argument("--option", type=_option, action="append", default=[], metavar="KEY=VALUE")
    a = p.parse_args(argv)
    if a.runs < 0 or a.batch < 1:
        p.error("--runs must be >= 0 and --batch >= 1")
    options = dict(a.option)

    fn, args, steps = _program(a)
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    exe = lowered.compile(compiler_options=options or None)
    t2 = time.perf_counter()
    run_s = []
    for _ in range(a.runs):
        t = time.perf_counter()
        jax.block_until_ready(exe(*args))
        run_s.append(time.perf_counter() - t)
    row = {
        "program": a.program,
        "model": a.ckpt or (f"{a.preset}/{a.variant}" if a.program == "rollout" else None),
        "task": a.task,
        "batch": a.batch,
        "steps": steps,
        "options": options,
        "trace_lower_s": round(t1 - t0, 2),
        "xla_compile_s": round(t2 - t1, 2),
        "run_s": [round(s, 3) for s in run_s],
        **speed.hardware_info(),
    }
    print(json.dumps(row))
    run = f"{np.median(run_s):.2f}" if run_s else "-"
    head = ("program", "task", "batch", "trace+lower s", "XLA compile s", "run s (median)")
    cells = (a.program, a.task, a.batch, f"{t1 - t0:.1f}", f"{t2 - t1:.1f}", run)
    widths = (8, 8, 6, 14, 14, 15)
    for line in (head, cells):
        print(" ".join(f"{c!s:>{w}s}" for c, w in zip(line, widths)))
    if options:
        print("options: " + " ".join(f"{k}={v}" for k, v in options.items()))


if __name__ == "__main__":
    main()
