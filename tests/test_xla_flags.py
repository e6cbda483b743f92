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


def test_cache_entries_without_atime_are_repaired(tmp_path):
    """An entry written without jax's size limit (no -atime file) would make every later
    cache write of a size-limited process fail; enabling the cache gives it one."""
    from envs_mjx._cache import _add_missing_atimes
    (tmp_path / "jit_f-abc-cache").write_bytes(b"x")
    (tmp_path / "jit_g-def-cache").write_bytes(b"y")
    (tmp_path / "jit_g-def-atime").write_bytes(b"12345678")
    _add_missing_atimes(tmp_path)
    assert (tmp_path / "jit_f-abc-atime").exists()
    assert (tmp_path / "jit_g-def-atime").read_bytes() == b"12345678"
