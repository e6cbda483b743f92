import os
import sys

# The test session sets its process up as every entry point does, before anything imports
# jax (envs_mjx/runtime.py).
JAX_WAS_IMPORTED_FIRST = "jax" in sys.modules
from envs_mjx import runtime  # noqa: E402

runtime.setup()

# The suite compiles far more programs than it runs for long: on the CPU, XLA's backend
# optimisations off cut its compile time by about a sixth (the programs compute the same
# functions; results may differ by float rounding, which no test depends on). A user's own
# choice in $XLA_FLAGS wins; accelerators are left as they are.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
_flags = os.environ.get("XLA_FLAGS", "")
if "--xla_backend_optimization_level" not in _flags and not runtime._accelerator_expected():
    os.environ["XLA_FLAGS"] = f"{_flags} {TEST_XLA_FLAGS}".strip()

# Persistent compilation cache for the whole test session, through environment variables so
# that subprocesses (CLI tests) inherit it and jax is not imported here. An identical
# program compiled twice (in this process, a subprocess or a later run) is then loaded from
# disk instead of recompiled. HIRT_JAX_CACHE_DIR=off disables it.
_CACHE = runtime.cache_dir()
if _CACHE is not None and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    try:
        _CACHE.mkdir(parents=True, exist_ok=True)
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_CACHE)
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
        runtime.prune(_CACHE)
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
