import sys

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
from envs_mjx.tasks import main

sys.exit(main())
