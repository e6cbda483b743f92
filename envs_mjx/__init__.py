"""Batched MuJoCo MJX Franka Panda environments with a pure-JAX camera renderer."""
from hirt_jax._xla import configure_xla_flags as _configure_xla_flags

_configure_xla_flags()
