"""Process set-up shared by every entry point: XLA flags, third-party noise filters and the
persistent compilation cache. Every command-line tool and benchmark starts with

    from envs_mjx import runtime
    runtime.setup()                     # before jax is imported

and a tool that compiles much calls `runtime.enable_compilation_cache()` once its flags are
checked. Library code never sets up the process; a program that uses the packages directly
calls `runtime.setup()` the same way before it imports jax.

XLA flags. On CPU, jax >= 0.7.1 runs MJX about 20x slower with XLA:CPU's fusion emitters on
(`mjx.step` of a 9-dof Panda: 12 ms instead of 0.5 ms). Turning them off restores the speed.
The flag is appended to whatever the user already set in $XLA_FLAGS, never replacing it, and
left out where an accelerator will be used. Programs without MJX turn the emitters back on for
themselves where that pays: the train and validation steps compile with
`hirt_jax.train_lib.model_compiler_options()` (faster to compile, a little faster to run).

Noise filters (`install_filters`, run by `setup`, before MJX or Orbax load), nothing else:
- MJX's `Failed to import warp: No module named 'warp'` and `Failed to import mujoco_warp:
  No module named 'warp'`, which `mujoco.mjx` prints (print, not logging) at import when the
  optional NVIDIA Warp backend is not installed; this project never uses that backend. The
  import's other output, and the same lines with another cause (Warp installed but broken),
  still reach stdout.
- Orbax's absl warning `Given directory is read only=...`, logged for every read-only
  CheckpointManager (`hirt_jax.checkpoint.load_policy` opens one per checkpoint it reads).
  Orbax's other read-only notices are avoided at the source: `checkpoint._manager` passes
  options that `read_only=True` has nothing to override.
`-v` on a CLI (`envs_mjx.console.apply_verbosity`), or HIRT_JAX_VERBOSE=1 in the
environment, turns both filters off.

Compilation cache (`enable_compilation_cache`). Compiling one jitted env function (reset /
step / an episode scan) costs tens of seconds of CPU on a small machine; the compiled
executables only depend on the traced program, the XLA flags and the jax/jaxlib version, so
they are reused across processes from ~/.cache/hirt_jax/jax_cache, or $HIRT_JAX_CACHE_DIR.
Set HIRT_JAX_CACHE_DIR to "" / "0" / "off" to disable it (e.g. for timing runs).
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.util
import io
import logging
import os
import pathlib
import re
import sys

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
_ACCELERATOR_PLUGINS = ("jax_cuda13_plugin", "jax_cuda12_plugin", "jax_rocm60_plugin", "jax_rocm7_plugin", "libtpu")

VERBOSE_ENV = "HIRT_JAX_VERBOSE"
_WARP_MODULE = "mujoco.mjx.warp"
_WARP_NOISE = re.compile(r"^Failed to import (warp|mujoco_warp): No module named 'warp'$")
_ORBAX_READ_ONLY = "Given directory is read only"

CACHE_DIR = pathlib.Path.home() / ".cache" / "hirt_jax" / "jax_cache"
CACHE_ENV = "HIRT_JAX_CACHE_DIR"
# A size limit turns on jax's LRU eviction, which also takes a file lock around every read and
# write: several processes (parallel test runs, train + eval) can then share the directory.
CACHE_MAX_BYTES = 4 << 30


def setup() -> None:
    """Set up this process before jax is imported: the XLA flags and the noise filters.
    Idempotent and cheap (imports neither jax nor MJX)."""
    configure_xla_flags()
    install_filters()


# ----------------------------------------------------------------------------- XLA flags


def _accelerator_expected() -> bool:
    """True when JAX will pick an accelerator: leave its XLA flags alone there (a CPU-only
    flag unknown to another jaxlib build would abort start-up)."""
    platforms = os.environ.get("JAX_PLATFORMS", "")
    if platforms:
        return platforms.split(",")[0].strip() not in ("cpu", "")
    return any(importlib.util.find_spec(p) is not None for p in _ACCELERATOR_PLUGINS)


def configure_xla_flags() -> None:
    """Append CPU_FLAG to $XLA_FLAGS unless the user chose a value or an accelerator is present."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_cpu_use_fusion_emitters" in flags or _accelerator_expected():
        return
    os.environ["XLA_FLAGS"] = f"{flags} {CPU_FLAG}".strip()
    if "jax" in sys.modules:
        try:  # too late only if a backend is already up; say so instead of failing silently
            from jax._src import xla_bridge

            if xla_bridge._backends:  # noqa: SLF001
                print(
                    "hirt_jax: warning: JAX was initialised before XLA_FLAGS was set; "
                    "call envs_mjx.runtime.setup() before using jax",
                    file=sys.stderr,
                )
        except Exception:  # pragma: no cover - private API moved
            pass


# ----------------------------------------------------------------------------- noise filters


def verbose() -> bool:
    """True when the noise filters are off (-v or HIRT_JAX_VERBOSE=1)."""
    return os.environ.get(VERBOSE_ENV, "").strip().lower() not in ("", "0", "false", "off", "no")


class _FilteredLoader(importlib.abc.Loader):
    """Runs the real loader of `mujoco.mjx.warp` with stdout captured, then writes back
    every captured line except the two 'Warp is not installed' notices."""

    def __init__(self, loader):
        self._loader = loader

    def __getattr__(self, name):  # get_resource_reader, is_package, ...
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
            kept = [ln for ln in buf.getvalue().splitlines(keepends=True) if not _WARP_NOISE.match(ln.rstrip("\r\n"))]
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
    try:  # the absl logger itself (created by absl, so it keeps absl's logger class)
        from absl import logging as absl_logging

        absl_logging.get_absl_logger().addFilter(_OrbaxReadOnlyFilter())
    except ImportError:  # pragma: no cover - absl comes with orbax and mjx
        pass


# ----------------------------------------------------------------------------- worker counts
MAX_COMPILE_WORKERS = 8  # default bound on concurrent compiles (host memory of big presets)


def cpu_count() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def compile_workers(n_jobs: int, workers: int | None = None) -> int:
    """Threads for n_jobs concurrent compiles: `workers`, by default min(CPU count,
    MAX_COMPILE_WORKERS); at most n_jobs, at least 1."""
    return max(1, min(n_jobs, workers or min(cpu_count(), MAX_COMPILE_WORKERS)))


# ----------------------------------------------------------------------------- compilation cache


def cache_dir(path: str | os.PathLike | None = None) -> pathlib.Path | None:
    """The directory `enable_compilation_cache(path)` would use (None: disabled)."""
    if path is None:
        env = os.environ.get(CACHE_ENV)
        if env is not None:
            if env.strip().lower() in ("", "0", "off", "false", "none"):
                return None
            path = env
        else:
            path = CACHE_DIR
    return pathlib.Path(path).expanduser()


def enable_compilation_cache(
    path: str | os.PathLike | None = None, min_compile_time_s: float = 0.0, max_size_bytes: int = CACHE_MAX_BYTES
) -> str | None:
    """Turn on JAX's persistent compilation cache in `path` (default ~/.cache/hirt_jax/jax_cache
    or $HIRT_JAX_CACHE_DIR). Every compile taking >= `min_compile_time_s` is stored. Call it
    once, early (before the first jit compiles; later calls are harmless). Returns the
    directory used, or None when disabled via the environment variable or on an unwritable dir."""
    d = cache_dir(path)
    if d is None:
        return None
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    # Not jax's own size limit: it passes every cache read and write through one file lock
    # with a 10 s timeout, and threads compiling at once in one process (evaluate) then time
    # out, skip the cache and warn. The size is kept here instead, once per process.
    prune(d, max_size_bytes)
    try:  # jax >= 0.4.36: the cache is otherwise only enabled lazily / on some backends
        jax.config.update("jax_enable_compilation_cache", True)
    except AttributeError:  # pragma: no cover - older jax
        pass
    try:  # the cache object is built once per process: re-point it if it already exists elsewhere
        from jax._src import compilation_cache as _cc

        cur = getattr(_cc, "_cache", None)
        if cur is not None and str(getattr(cur, "_path", d)) != str(d):
            _cc.reset_cache()
    except Exception:  # pragma: no cover - private API moved
        pass
    return str(d)


def prune(d: pathlib.Path, max_size_bytes: int = CACHE_MAX_BYTES) -> int:
    """Delete the least recently written cache entries of `d` until the rest take at most
    `max_size_bytes`; returns how many were deleted. An entry another process deletes
    meanwhile is a cache miss there, never an error."""
    try:
        entries = []
        for p in d.iterdir():
            if p.name.endswith("-cache"):
                st = p.stat()
                entries.append((st.st_mtime_ns, st.st_size, p))
    except OSError:  # unreadable dir: jax warns on its own
        return 0
    total, deleted = sum(e[1] for e in entries), 0
    for _, size, p in sorted(entries):
        if total <= max_size_bytes:
            break
        for q in (p, p.with_name(p.name.removesuffix("-cache") + "-atime")):
            try:
                q.unlink()
            except OSError:
                pass
        total, deleted = total - size, deleted + 1
    return deleted
