"""Process set-up (envs_mjx/runtime.py): the XLA CPU flag is in force before jax initialises,
every entry point sets its process up before it imports jax, and the compilation cache keeps
its size."""

import ast
import glob
import os
import tomllib

import conftest
import jax
import jax.numpy as jnp
import pytest

from envs_mjx.runtime import CPU_FLAG, configure_xla_flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
with open(os.path.join(ROOT, "pyproject.toml"), "rb") as _f:
    _SCRIPTS = tomllib.load(_f)["project"]["scripts"].values()
# Every program a user runs: the top-level scripts, `python -m` modules, the modules of the
# installed commands, the benchmarks.
ENTRY_POINTS = sorted(
    {
        "train.py",
        "eval.py",
        "hirt_jax/eval_worker.py",
        "hirt_jax/weights/__main__.py",
        "hirt_jax/models/summary.py",
        "envs_mjx/tasks/__main__.py",
    }
    | {t.partition(":")[0].replace(".", "/") + ".py" for t in _SCRIPTS}
    | {os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "bench", "[!_]*.py"))}
)
# Modules whose import may touch XLA (or import what does) before the set-up.
_AFTER_SETUP = ("jax", "flax", "optax", "orbax", "mujoco", "hirt_jax", "envs_mjx")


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


def _is_setup_call(node) -> bool:
    return (
        isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Call)
        and ast.unparse(node.value.func) == "runtime.setup"
    )


def _imported(node) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module != "__future__":
        return [node.module] + [f"{node.module}.{a.name}" for a in node.names]
    return []


@pytest.mark.parametrize("path", ENTRY_POINTS)
def test_entry_point_sets_up_before_jax(path):
    """`runtime.setup()` runs at the top of the module, before any module-level import that
    may reach jax (`from envs_mjx import runtime` alone comes first)."""
    with open(os.path.join(ROOT, path), encoding="utf-8") as f:
        body = ast.parse(f.read()).body
    setup = next((i for i, n in enumerate(body) if _is_setup_call(n)), None)
    assert setup is not None, f"{path}: no module-level runtime.setup()"
    early = [
        name
        for n in body[:setup]
        for name in _imported(n)
        if name.split(".")[0] in _AFTER_SETUP and name not in ("envs_mjx", "envs_mjx.runtime")
    ]
    assert not early, f"{path}: imported before runtime.setup(): {early}"


def test_cache_is_pruned_oldest_first(tmp_path):
    """The size of the compilation cache is kept without jax's file lock: the least recently
    written entries (and their -atime files) go first."""
    from envs_mjx.runtime import prune

    for i, name in enumerate(("jit_a-1", "jit_b-2", "jit_c-3")):
        (tmp_path / f"{name}-cache").write_bytes(b"x" * 100)
        (tmp_path / f"{name}-atime").write_bytes(b"12345678")
        os.utime(tmp_path / f"{name}-cache", ns=(10**18 + i, 10**18 + i))
    assert prune(tmp_path, 250) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "jit_b-2-atime",
        "jit_b-2-cache",
        "jit_c-3-atime",
        "jit_c-3-cache",
    ]
    assert prune(tmp_path, 1000) == 0


def test_compile_workers_bounds_threads_by_jobs_cpus_and_cap(monkeypatch):
    from envs_mjx import runtime

    monkeypatch.setattr(runtime, "cpu_count", lambda: 16)
    assert runtime.compile_workers(3) == 3  # no more threads than jobs
    assert runtime.compile_workers(20) == runtime.MAX_COMPILE_WORKERS  # the cap on a big host
    assert runtime.compile_workers(20, workers=12) == 12  # an explicit count wins over the cap
    assert runtime.compile_workers(0) == 1
    monkeypatch.setattr(runtime, "cpu_count", lambda: 2)
    assert runtime.compile_workers(8) == 2  # the host's CPUs
