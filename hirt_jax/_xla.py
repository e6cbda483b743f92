"""Process-wide XLA flags that must be set before JAX initialises its backends.

On CPU, jax >= 0.7.1 runs MJX about 20x slower with XLA:CPU's fusion emitters on
(`mjx.step` of a 9-dof Panda: 12 ms instead of 0.5 ms). Turning them off restores the
speed and barely changes convolution speed, so every entry point imports this first.
The flag is appended to whatever the user already set, never replacing it.
"""
import importlib.util
import os
import sys

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
_ACCELERATOR_PLUGINS = ("jax_cuda13_plugin", "jax_cuda12_plugin", "jax_rocm60_plugin", "jax_rocm7_plugin", "libtpu")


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
                print("hirt_jax: warning: JAX was initialised before XLA_FLAGS was set; "
                      "import hirt_jax or envs_mjx before using jax", file=sys.stderr)
        except Exception:  # pragma: no cover - private API moved
            pass
