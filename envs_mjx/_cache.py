"""Opt-in JAX persistent compilation cache for the CLIs and the test session.

Compiling one jitted env function (reset / step / an episode scan) costs tens of seconds of
CPU on a small machine; the compiled executables only depend on the traced program, the
XLA flags and the jax/jaxlib version, so they can be reused across processes:

    import envs_mjx                     # before jax (XLA flags)
    from envs_mjx._cache import enable_compilation_cache
    enable_compilation_cache()          # ~/.cache/hirt_jax/jax_cache, or $HIRT_JAX_CACHE_DIR

Call it once, early (before the first jit compiles; later calls are harmless). Set
HIRT_JAX_CACHE_DIR to "" / "0" / "off" to disable it (e.g. for timing runs), or pass `path`.
"""
from __future__ import annotations

import os
import pathlib

DEFAULT_DIR = pathlib.Path.home() / ".cache" / "hirt_jax" / "jax_cache"
ENV_VAR = "HIRT_JAX_CACHE_DIR"
# A size limit turns on jax's LRU eviction, which also takes a file lock around every read and
# write: several processes (parallel test runs, train + eval) can then share the directory.
MAX_SIZE_BYTES = 4 << 30


def cache_dir(path: str | os.PathLike | None = None) -> pathlib.Path | None:
    """The directory `enable_compilation_cache(path)` would use (None: disabled)."""
    if path is None:
        env = os.environ.get(ENV_VAR)
        if env is not None:
            if env.strip().lower() in ("", "0", "off", "false", "none"):
                return None
            path = env
        else:
            path = DEFAULT_DIR
    return pathlib.Path(path).expanduser()


def enable_compilation_cache(path: str | os.PathLike | None = None, min_compile_time_s: float = 0.0,
                             max_size_bytes: int = MAX_SIZE_BYTES) -> str | None:
    """Turn on JAX's persistent compilation cache in `path` (default ~/.cache/hirt_jax/jax_cache
    or $HIRT_JAX_CACHE_DIR). Every compile taking >= `min_compile_time_s` is stored. Returns the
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
    try:
        import filelock  # noqa: F401  (jax needs it for a size-limited cache)

        jax.config.update("jax_compilation_cache_max_size", int(max_size_bytes))
        _add_missing_atimes(d)
    except ImportError:  # pragma: no cover
        pass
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


def _add_missing_atimes(d: pathlib.Path) -> None:
    """jax's size-limited cache reads a `<key>-atime` file for every `<key>-cache` entry on
    each write, and one missing (an entry written by a process without the size limit) makes
    every later write fail with a FileNotFoundError warning. Give such entries an atime."""
    import time

    try:
        names = {p.name for p in d.iterdir()}
        stamp = time.time_ns().to_bytes(8, "little")
        for n in names:
            atime = n.removesuffix("-cache") + "-atime"
            if n.endswith("-cache") and atime not in names:
                (d / atime).write_bytes(stamp)
    except OSError:  # pragma: no cover - unreadable dir: jax will warn on its own
        pass
