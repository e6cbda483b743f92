import os

import conftest
import jax
import jax.numpy as jnp

from hirt_jax._xla import CPU_FLAG, configure_xla_flags


def test_cpu_flag_in_force_for_this_process():
    assert not conftest.JAX_WAS_IMPORTED_FIRST, "jax was imported before the flag was set"
    assert CPU_FLAG in os.environ["XLA_FLAGS"].split()
    # The backend was created after the flag was set, so XLA parsed it: a jitted op runs.
    assert float(jax.jit(lambda x: x * 2)(jnp.float32(3))) == 6.0


def test_flag_is_appended_not_replacing(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    configure_xla_flags()
    assert os.environ["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2", CPU_FLAG]
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    configure_xla_flags()
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"


def test_cache_is_pruned_oldest_first(tmp_path):
    """The size of the compilation cache is kept without jax's file lock: the least recently
    written entries (and their -atime files) go first."""
    from envs_mjx._cache import prune
    for i, name in enumerate(("jit_a-1", "jit_b-2", "jit_c-3")):
        (tmp_path / f"{name}-cache").write_bytes(b"x" * 100)
        (tmp_path / f"{name}-atime").write_bytes(b"12345678")
        os.utime(tmp_path / f"{name}-cache", ns=(10**18 + i, 10**18 + i))
    assert prune(tmp_path, 250) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "jit_b-2-atime", "jit_b-2-cache", "jit_c-3-atime", "jit_c-3-cache"]
    assert prune(tmp_path, 1000) == 0
