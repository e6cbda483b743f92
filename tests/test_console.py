"""CLI output: third-party start-up noise filtered at its source, real warnings kept,
-q / -v, progress bars only on a terminal."""
import importlib.util
import io
import logging
import os
import subprocess
import sys

import pytest

from hirt_jax import console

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
    assert len(lines) == 4 and lines[-1].startswith("train: 4/4 steps (100%)")    # close adds no repeat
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
    assert "record" in s.getvalue() and "3/3" in s.getvalue()      # tqdm drew on the terminal stream


def test_warp_notice_filter(monkeypatch, capsys):
    class Loader:
        def create_module(self, spec):
            return None

        def exec_module(self, module):
            print("Failed to import warp: No module named 'warp'")
            print("Failed to import mujoco_warp: No module named 'warp'")
            print("Failed to import warp: CUDA driver too old")      # a real problem: kept
            print("something else")

    monkeypatch.setenv(console.VERBOSE_ENV, "0")
    console._FilteredLoader(Loader()).exec_module(None)
    assert capsys.readouterr().out == "Failed to import warp: CUDA driver too old\nsomething else\n"
    monkeypatch.setenv(console.VERBOSE_ENV, "1")
    console._FilteredLoader(Loader()).exec_module(None)
    assert capsys.readouterr().out.count("Failed to import") == 3


def test_orbax_read_only_manager_is_quiet(tmp_path, monkeypatch):
    from absl import logging as absl_logging

    from hirt_jax import checkpoint as C

    monkeypatch.setenv(console.VERBOSE_ENV, "0")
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
def test_mjx_import_prints_nothing():
    code = "import envs_mjx, mujoco.mjx, sys; sys.stdout.write('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout == "ok" and "warp" not in out.stderr


def test_verbosity_flags(monkeypatch):
    import argparse

    monkeypatch.setenv(console.VERBOSE_ENV, "0")
    p = argparse.ArgumentParser()
    console.add_verbosity_args(p)
    assert console.apply_verbosity(p.parse_args([])) is print
    assert console.apply_verbosity(p.parse_args(["-q"])) is not print
    with pytest.raises(SystemExit):
        p.parse_args(["-q", "-v"])
    console.apply_verbosity(p.parse_args(["-v"]))
    assert console.verbose()
    from absl import logging as absl_logging
    absl_logging.set_verbosity(absl_logging.WARNING)
