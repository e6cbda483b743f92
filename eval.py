"""Evaluate trained HiRT checkpoints in batched MJX envs: `python eval.py --help`.

The command itself is hirt_jax/cli/eval.py (installed as `hirt-eval` too).
"""

import sys

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
from hirt_jax.cli.eval import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
