"""``python -m hirt_jax.weights HF_DIR OUT_DIR [--dtype bfloat16|float32]``: convert a HF
InstructBLIP-Vicuna checkpoint into an Orbax checkpoint of the hirt_jax VLM."""

from envs_mjx import runtime
runtime.setup()   # before jax: XLA flags, third-party noise filters
from hirt_jax.weights.instructblip import main

main()
