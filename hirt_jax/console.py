"""What the command-line tools print: third-party start-up noise silenced where it starts,
one `-q` / `-v` convention, and progress bars only on a terminal.

Silenced by `install_filters()` (run by `import hirt_jax` and `import envs_mjx`, before
MJX or Orbax load), nothing else:
- MJX's `Failed to import warp: No module named 'warp'` and `Failed to import mujoco_warp:
  No module named 'warp'`, which `mujoco.mjx` prints (print, not logging) at import when the
  optional NVIDIA Warp backend is not installed; this project never uses that backend. The
  import's other output, and the same lines with another cause (Warp installed but broken),
  still reach stdout.
- Orbax's absl warning `Given directory is read only=...`, logged for every read-only
  CheckpointManager (`checkpoint.load_policy` opens one per checkpoint it reads). Orbax's
  other read-only notices are avoided at the source: `checkpoint._manager` passes options
  that `read_only=True` has nothing to override.
`-v` on a CLI, or HIRT_JAX_VERBOSE=1 in the environment, turns both filters off and lets
absl (Orbax) log at INFO.

Verbosity of the CLIs (train.py, eval.py, `python -m envs_mjx.record`): default as before;
`-q/--quiet` keeps warnings, errors and the results (tables, summaries) and drops progress
and phase lines; `-v/--verbose` adds the third-party output above.

Progress (`progress_bar`): a tqdm bar when stderr is a terminal; otherwise (a log file, CI,
a pipe) one plain line every `every_s` seconds and one at the end, on stdout.
"""
from __future__ import annotations

import contextlib
import importlib.abc
import io
import logging
import os
import re
import sys
import time
from typing import Callable

VERBOSE_ENV = "HIRT_JAX_VERBOSE"
_WARP_MODULE = "mujoco.mjx.warp"
_WARP_NOISE = re.compile(r"^Failed to import (warp|mujoco_warp): No module named 'warp'$")
_ORBAX_READ_ONLY = "Given directory is read only"


def verbose() -> bool:
    """True when the noise filters are off (-v or HIRT_JAX_VERBOSE=1)."""
    return os.environ.get(VERBOSE_ENV, "").strip().lower() not in ("", "0", "false", "off", "no")


# ----------------------------------------------------------------------------- noise filters


class _FilteredLoader(importlib.abc.Loader):
    """Runs the real loader of `mujoco.mjx.warp` with stdout captured, then writes back
    every captured line except the two 'Warp is not installed' notices."""

    def __init__(self, loader):
        self._loader = loader

    def __getattr__(self, name):          # get_resource_reader, is_package, ...
        return getattr(self._loader, name)

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        if verbose():
            return self._loader.exec_module(module)
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                self._loader.exec_module(module)
        finally:
            kept = [ln for ln in buf.getvalue().splitlines(keepends=True)
                    if not _WARP_NOISE.match(ln.rstrip("\r\n"))]
            if kept:
                sys.stdout.write("".join(kept))


class _WarpNoticeFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != _WARP_MODULE:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                if spec.loader is not None:
                    spec.loader = _FilteredLoader(spec.loader)
                return spec
        return None


class _OrbaxReadOnlyFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return verbose() or not (isinstance(record.msg, str) and record.msg.startswith(_ORBAX_READ_ONLY))


_installed = False


def install_filters() -> None:
    """Install the two filters above (idempotent; cheap: imports neither jax nor MJX)."""
    global _installed
    if _installed:
        return
    _installed = True
    if _WARP_MODULE not in sys.modules:
        sys.meta_path.insert(0, _WarpNoticeFinder())
    try:   # the absl logger itself (created by absl, so it keeps absl's logger class)
        from absl import logging as absl_logging
        absl_logging.get_absl_logger().addFilter(_OrbaxReadOnlyFilter())
    except ImportError:  # pragma: no cover - absl comes with orbax and mjx
        pass


# ----------------------------------------------------------------------------- -q / -v


def add_verbosity_args(parser) -> None:
    """-q/--quiet and -v/--verbose (mutually exclusive) on an argparse parser."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true",
                   help="print only warnings, errors and the results (no progress or phase lines)")
    g.add_argument("-v", "--verbose", action="store_true",
                   help="also show third-party notices that are hidden by default (absl/Orbax INFO, "
                        "MJX's optional-Warp import lines)")


def apply_verbosity(args) -> Callable[..., None]:
    """Act on parsed -q/-v flags; returns the function for informational lines (print, or a
    no-op under --quiet). -v sets HIRT_JAX_VERBOSE=1, so worker processes inherit it."""
    if getattr(args, "verbose", False):
        os.environ[VERBOSE_ENV] = "1"
        try:
            from absl import logging as absl_logging
            absl_logging.set_verbosity(absl_logging.INFO)
        except ImportError:  # pragma: no cover
            pass
    return _silent if getattr(args, "quiet", False) else print


def _silent(*_args, **_kw) -> None:
    return None


# ----------------------------------------------------------------------------- progress


def is_terminal(stream=None) -> bool:
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class _PlainProgress:
    """tqdm's update / set_postfix / write / close, as plain periodic lines."""

    def __init__(self, total: int, initial: int, desc: str, unit: str, every_s: float,
                 log: Callable[[str], None] | None):
        self.total, self.n, self.desc, self.unit = total, initial, desc, unit
        self.every_s, self.log = every_s, log
        self._n0, self._t0 = initial, time.perf_counter()
        self._last, self._shown = self._t0, initial
        self._postfix: dict = {}
        self._closed = False

    def _line(self) -> str:
        dt = time.perf_counter() - self._t0
        done = self.n - self._n0
        rate = done / dt if dt > 0 else 0.0
        pct = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        eta = ""
        if rate > 0 and self.total and self.n < self.total:
            s = int((self.total - self.n) / rate)
            eta = f", eta {s // 60}m{s % 60:02d}s"
        post = "".join(f", {k} {v}" for k, v in self._postfix.items())
        return f"{self.desc}: {self.n}/{self.total} {self.unit}s{pct}, {rate:.3g} {self.unit}/s{eta}{post}"

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        if now - self._last >= self.every_s:
            self._last, self._shown = now, self.n
            self.write(self._line())

    def set_postfix(self, **kw) -> None:
        self._postfix = {k: v for k, v in kw.items()}

    def write(self, msg: str) -> None:
        if self.log is not None:
            self.log(msg)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self.n != self._shown:       # the final count, unless just shown
                self.write(self._line())


class _Silent(_PlainProgress):
    """Progress off: no bar, no periodic lines; write() still goes to `log`."""

    def update(self, n: int = 1) -> None:
        self.n += n

    def close(self) -> None:
        self._closed = True


class _Bar:
    def __init__(self, bar):
        self._bar = bar

    def update(self, n: int = 1) -> None:
        self._bar.update(n)

    def set_postfix(self, **kw) -> None:
        self._bar.set_postfix(**kw)

    def write(self, msg: str) -> None:
        self._bar.write(msg)

    def close(self) -> None:
        self._bar.close()


def progress_bar(total: int, desc: str, unit: str = "it", initial: int = 0, enabled: bool = True,
                 every_s: float = 30.0, log: Callable[[str], None] | None = print, stream=None):
    """A progress reporter with tqdm's update / set_postfix / write / close.

    enabled and stderr (or `stream`) is a terminal: a tqdm bar. enabled otherwise: a plain line
    every `every_s` seconds and one at close. Disabled: nothing but `write`. `write(msg)` and the
    plain lines go to `log` (default print; None: dropped)."""
    if log is print:
        log = lambda m: print(m, flush=True)  # noqa: E731
    if not enabled:
        return _Silent(total, initial, desc, unit, every_s, log)
    if is_terminal(stream):
        from tqdm import tqdm
        return _Bar(tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True,
                         leave=True, file=stream))
    return _PlainProgress(total, initial, desc, unit, every_s, log)
