"""The command-line tools of hirt_jax: `train.py` / `hirt-train` (cli/train.py) and `eval.py` /
`hirt-eval` (cli/eval.py). The top-level train.py and eval.py run these."""


def add_set_argument(parser, help: str = "override a config field (repeatable)") -> None:
    """The `--set KEY=VALUE` flag (repeatable, into `args.sets`) of every command that builds
    configs with `train_config.make_configs`. Imports nothing: a command parses its flags
    before jax is imported."""
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE", help=help)
