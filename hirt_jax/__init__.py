"""hirt-jax: HiRT (Hierarchical Robot Transformers) in JAX/Flax."""
from hirt_jax._xla import configure_xla_flags as _configure_xla_flags
from hirt_jax.console import install_filters as _install_filters

_configure_xla_flags()
_install_filters()   # third-party start-up noise (hirt_jax/console.py)

__version__ = "0.1.0"
