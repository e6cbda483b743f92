"""``python -m hirt_jax.weights HF_DIR OUT_DIR [--dtype bfloat16|float32]``: convert a HF
InstructBLIP-Vicuna checkpoint into an Orbax checkpoint of the hirt_jax VLM."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import numpy as np

from envs_mjx._paths import dir_problem
from hirt_jax.weights.instructblip import WeightConversionError, convert_instructblip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(
        description="Convert a HF InstructBLIP-Vicuna checkpoint to an Orbax checkpoint of the hirt_jax VLM"
    )
    p.add_argument("hf_dir")
    p.add_argument("out_dir")
    p.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    a = p.parse_args(argv)
    if problem := dir_problem(a.out_dir):
        raise SystemExit(f"error: OUT_DIR {a.out_dir}: {problem}")
    try:
        overrides, params = convert_instructblip(a.hf_dir, dtype=a.dtype, save_to=a.out_dir)
    except WeightConversionError as e:
        raise SystemExit(f"error: {e}")
    import jax

    n = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))
    print(json.dumps({"out": str(Path(a.out_dir).absolute()), "params": n, "dtype": a.dtype, "overrides": overrides}))


if __name__ == "__main__":
    main()
