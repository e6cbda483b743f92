"""The model flags the latency and sweep benchmarks share: a preset with random weights
(and its config overrides) or a trained checkpoint."""

from __future__ import annotations


def add_model_args(p) -> None:
    """--preset, --variant, --ckpt and --set KEY=VALUE on an argparse parser."""
    p.add_argument("--preset", default="tiny")
    p.add_argument("--variant", default="hirt")
    p.add_argument("--ckpt", default=None, help="use a trained checkpoint instead of random weights")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="model config overrides of the random-weight preset, e.g. compute_dtype=bfloat16",
    )


def random_weights(a) -> dict | None:
    """`evaluate(random_weights=...)` of the parsed flags (None with --ckpt)."""
    from hirt_jax.models import parse_sets

    return None if a.ckpt else dict(preset=a.preset, variant=a.variant, overrides=parse_sets(a.set))


def agent(a):
    """The Agent of the parsed flags: the checkpoint's, or the preset's with random weights."""
    from hirt_jax.evaluate import load_agent, random_agent

    rw = random_weights(a)
    return load_agent(a.ckpt) if rw is None else random_agent(**rw)
