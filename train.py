"""Train a HiRT policy on recorded demos, following a named recipe: `python train.py --help`.

The command itself is hirt_jax/cli/train.py (installed as `hirt-train` too).
"""

import sys

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
from hirt_jax.cli.train import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
