"""Batched MuJoCo MJX Franka Panda environments with a pure-JAX camera renderer.

A program that uses the package sets its process up first (`envs_mjx.runtime.setup()`,
before jax is imported)."""
