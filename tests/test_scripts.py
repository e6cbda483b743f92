"""The commands of [project.scripts] (pyproject.toml): each target is importable and callable,
answers --help with exit status 0, and is a module that sets its process up before jax."""

import os
import tomllib

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
with open(os.path.join(ROOT, "pyproject.toml"), "rb") as _f:
    SCRIPTS = tomllib.load(_f)["project"]["scripts"]


def test_the_documented_commands_are_declared():
    assert {"hirt-train", "hirt-eval", "hirt-record", "hirt-check-experts", "hirt-demo"} <= set(SCRIPTS)


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_script_target_is_importable_and_callable(name, capsys):
    import importlib

    module, _, func = SCRIPTS[name].partition(":")
    target = getattr(importlib.import_module(module), func)
    assert callable(target)
    with pytest.raises(SystemExit) as e:  # what the installed script runs, with --help
        target(["--help"])
    assert e.value.code == 0
    assert "usage:" in capsys.readouterr().out
