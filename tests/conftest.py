import sys

# Must run before anything imports jax: see hirt_jax/_xla.py.
JAX_WAS_IMPORTED_FIRST = "jax" in sys.modules
from hirt_jax._xla import configure_xla_flags  # noqa: E402

configure_xla_flags()
