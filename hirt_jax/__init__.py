"""hirt-jax: HiRT (Hierarchical Robot Transformers) in JAX/Flax."""
from hirt_jax._xla import configure_xla_flags as _configure_xla_flags

_configure_xla_flags()

__version__ = "0.1.0"
