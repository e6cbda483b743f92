"""CLI output: third-party start-up noise filtered at its source (envs_mjx.runtime), real
warnings kept, -q / -v, progress bars only on a terminal (envs_mjx.console)."""

import importlib.util
import io
import logging
import os
import subprocess
import sys

import pytest

from envs_mjx import console, runtime

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _Stream(io.StringIO):
    def __init__(self, tty):
        super().__init__()
        self._tty = tty

    def isatty(self):
        return self._tty


def test_progress_plain_lines_off_terminal():
    lines = []
    bar = console.progress_bar(4, "train", unit="step", every_s=0.0, log=lines.append, stream=_Stream(False))
    for _ in range(4):
        bar.update(1)
        bar.set_postfix(loss="0.5")
    bar.close()
    bar.close()
    assert len(lines) == 4 and lines[-1].startswith("train: 4/4 steps (100%)")  # close adds no repeat
    lines = []
    bar = console.progress_bar(4, "train", unit="step", every_s=1e9, log=lines.append, stream=_Stream(False))
    bar.update(3)
    bar.set_postfix(loss="0.5")
    bar.close()
    assert lines == [lines[0]] and lines[0].startswith("train: 3/4 steps (75%)") and lines[0].endswith("loss 0.5")
    quiet = []
    bar = console.progress_bar(4, "train", enabled=False, log=quiet.append, stream=_Stream(True))
    bar.update(4)
    bar.write("task done")
    bar.close()
    assert quiet == ["task done"]


def test_progress_bar_on_terminal():
    s = _Stream(True)
    bar = console.progress_bar(3, "record", unit="ep", stream=s)
    bar.update(3)
    bar.close()
    assert "record" in s.getvalue() and "3/3" in s.getvalue()  # tqdm drew on the terminal stream


def test_warp_notice_filter(monkeypatch, capsys):
    class Loader:
        def create_module(self, spec):
            return None

        def exec_module(self, module):
            print("Failed to import warp: No module named 'warp'")
            print("Failed to import mujoco_warp: No module named 'warp'")
            print("Failed to import warp: CUDA driver too old")  # a real problem: kept
            print("something else")

    monkeypatch.setenv(runtime.VERBOSE_ENV, "0")
    runtime._FilteredLoader(Loader()).exec_module(None)
    assert capsys.readouterr().out == "Failed to import warp: CUDA driver too old\nsomething else\n"
    monkeypatch.setenv(runtime.VERBOSE_ENV, "1")
    runtime._FilteredLoader(Loader()).exec_module(None)
    assert capsys.readouterr().out.count("Failed to import") == 3


def test_orbax_read_only_manager_is_quiet(tmp_path, monkeypatch):
    from absl import logging as absl_logging

    from hirt_jax import checkpoint as C

    monkeypatch.setenv(runtime.VERBOSE_ENV, "0")
    records = []
    h = logging.Handler(logging.WARNING)
    h.emit = records.append
    logger = absl_logging.get_absl_logger()
    logger.addHandler(h)
    try:
        C._manager(str(tmp_path), read_only=True).close()
        absl_logging.warning("a real orbax warning")
    finally:
        logger.removeHandler(h)
    assert [r.getMessage() for r in records] == ["a real orbax warning"]


@pytest.mark.skipif(importlib.util.find_spec("warp") is not None, reason="NVIDIA Warp is installed")
def test_set_up_process_is_quiet_and_fast_on_cpu():
    """In a fresh process: the packages import no jax, and the packages that hold an entry
    point (`python -m envs_mjx.tasks`, `hirt_jax.models.summary`, `hirt_jax.weights`) start no
    jax backend, so the entry point's `runtime.setup()` still comes first; it sets the XLA CPU
    flag, and MJX's import then prints nothing."""
    code = (
        "import sys, os; import hirt_jax, envs_mjx, envs_mjx.console\n"
        "assert 'jax' not in sys.modules, 'a package imported jax'\n"
        "import envs_mjx.tasks, hirt_jax.models, hirt_jax.weights\n"
        "from jax._src import xla_bridge\n"
        "assert not xla_bridge._backends, 'importing a package started a jax backend'\n"
        "from envs_mjx import runtime; runtime.setup()\n"
        "assert runtime._accelerator_expected() or runtime.CPU_FLAG in os.environ['XLA_FLAGS'].split()\n"
        "import mujoco.mjx; sys.stdout.write('ok')"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**env, "PYTHONPATH": ROOT},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout == "ok" and "warp" not in out.stderr


def test_verbosity_flags(monkeypatch):
    import argparse

    monkeypatch.setenv(runtime.VERBOSE_ENV, "0")
    p = argparse.ArgumentParser()
    console.add_verbosity_args(p)
    assert console.apply_verbosity(p.parse_args([])) is print
    assert console.apply_verbosity(p.parse_args(["-q"])) is not print
    with pytest.raises(SystemExit):
        p.parse_args(["-q", "-v"])
    console.apply_verbosity(p.parse_args(["-v"]))
    assert runtime.verbose()
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.WARNING)
