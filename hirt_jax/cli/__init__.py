"""The command-line tools of hirt_jax: `train.py` / `hirt-train` (cli/train.py) and `eval.py` /
`hirt-eval` (cli/eval.py). The top-level train.py and eval.py run these."""
