"""``python -m hirt_jax.weights HF_DIR OUT_DIR [--dtype bfloat16|float32]``: convert a HF
InstructBLIP-Vicuna checkpoint into an Orbax checkpoint of the hirt_jax VLM."""
import hirt_jax  # noqa: F401  (XLA flags before jax)

from hirt_jax.weights.instructblip import main

main()
