"""What the command-line tools print: one `-q` / `-v` convention, and progress bars only on
a terminal. (The third-party noise filters that `-v` turns off are process set-up:
`envs_mjx.runtime`.)

Verbosity of the CLIs (train.py, eval.py, `python -m envs_mjx.record`): by default phase
lines, progress, warnings and results; `-q/--quiet` keeps warnings, errors and the results
(tables, summaries) and drops progress and phase lines; `-v/--verbose` adds the third-party
output that `runtime.install_filters` hides and lets absl (Orbax) log at INFO.

Progress (`progress_bar`): a tqdm bar when stderr is a terminal; otherwise (a log file, CI,
a pipe) one plain line every `every_s` seconds and one at the end, on stdout.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Callable

from envs_mjx.runtime import VERBOSE_ENV


# ----------------------------------------------------------------------------- -q / -v


def add_verbosity_args(parser) -> None:
    """-q/--quiet and -v/--verbose (mutually exclusive) on an argparse parser."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="print only warnings, errors and the results (no progress or phase lines)",
    )
    g.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="also show third-party notices that are hidden by default (absl/Orbax INFO, "
        "MJX's optional-Warp import lines)",
    )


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

    def __init__(
        self, total: int, initial: int, desc: str, unit: str, every_s: float, log: Callable[[str], None] | None
    ):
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
            if self.n != self._shown:  # the final count, unless just shown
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


def progress_bar(
    total: int,
    desc: str,
    unit: str = "it",
    initial: int = 0,
    enabled: bool = True,
    every_s: float = 30.0,
    log: Callable[[str], None] | None = print,
    stream=None,
):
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

        return _Bar(
            tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True, leave=True, file=stream)
        )
    return _PlainProgress(total, initial, desc, unit, every_s, log)
