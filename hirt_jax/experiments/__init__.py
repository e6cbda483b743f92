"""Experiments built on training and evaluation: `python -m hirt_jax.experiments.<name>`."""
