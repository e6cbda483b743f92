import os
import sys

# Must run before anything imports jax: see hirt_jax/_xla.py.
JAX_WAS_IMPORTED_FIRST = "jax" in sys.modules
from hirt_jax._xla import configure_xla_flags  # noqa: E402

configure_xla_flags()

# Persistent compilation cache for the whole test session, through environment variables so
# that subprocesses (CLI tests) inherit it and jax is not imported here. An identical
# program compiled twice (in this process, a subprocess or a later run) is then loaded from
# disk instead of recompiled. HIRT_JAX_CACHE_DIR=off disables it (see envs_mjx/_cache.py).
from envs_mjx._cache import MAX_SIZE_BYTES as _MAX_SIZE  # noqa: E402  (imports no jax)
from envs_mjx._cache import cache_dir as _cache_dir  # noqa: E402
from envs_mjx._cache import prune as _prune  # noqa: E402

_CACHE = _cache_dir()
if _CACHE is not None and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    try:
        _CACHE.mkdir(parents=True, exist_ok=True)
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_CACHE)
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
        _prune(_CACHE, _MAX_SIZE)
    except OSError:
        pass

import pytest  # noqa: E402


# -- shared compiled env work (session scope: compiled once, reused by several test files) --

@pytest.fixture(scope="session")
def reach_env():
    """make_env("reach/red", "seen", EnvConfig(render=False))."""
    from envs_mjx.env import EnvConfig, make_env
    return make_env("reach/red", "seen", EnvConfig(render=False))


@pytest.fixture(scope="session")
def reach_fns(reach_env):
    """(jit(vmap(reset)), jit(vmap(step))) of `reach_env`."""
    import jax
    return jax.jit(jax.vmap(reach_env.reset)), jax.jit(jax.vmap(reach_env.step))
