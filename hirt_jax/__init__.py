"""hirt-jax: HiRT (Hierarchical Robot Transformers) in JAX/Flax.

A program that uses the package sets its process up first (`envs_mjx.runtime.setup()`,
before jax is imported)."""

__version__ = "0.1.0"
