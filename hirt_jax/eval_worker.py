"""One worker process of a multi-process evaluation (`hirt_jax.evaluate.evaluate`,
processes > 1): evaluates its share of the tasks and writes their records.

    python -m hirt_jax.eval_worker SPEC.json OUT.json

SPEC.json is written by `evaluate.evaluate_in_processes` (`evaluate.worker_spec`: agent
source, env factory, settings, speed timings; and the worker's tasks) and run by
`evaluate.evaluate_spec`; OUT.json gets {"records": [...]}, written atomically. Log lines go
to stdout; the parent relays them.
"""

from __future__ import annotations

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters

import json
import os
import sys


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m hirt_jax.eval_worker SPEC.json OUT.json", file=sys.stderr)
        return 2
    spec_path, out_path = argv
    with open(spec_path) as f:
        spec = json.load(f)
    from envs_mjx.runtime import enable_compilation_cache

    enable_compilation_cache()  # the parent passes its cache dir (or "off") in the env
    from hirt_jax import evaluate as E

    try:
        records = E.evaluate_spec(spec, log=lambda msg: print(msg, flush=True))
    except E.EvalError as e:
        print(f"eval worker: error: {e}", flush=True)
        return 2
    with open(out_path + ".tmp", "w") as f:
        json.dump({"records": records}, f)
    os.replace(out_path + ".tmp", out_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
