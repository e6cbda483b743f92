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


def prune(d: pathlib.Path, max_size_bytes: int = MAX_SIZE_BYTES) -> int:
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
