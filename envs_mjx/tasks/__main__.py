import sys

import envs_mjx  # noqa: F401  (XLA flag before jax)
from envs_mjx.tasks import main

sys.exit(main())
