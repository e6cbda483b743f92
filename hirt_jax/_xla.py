"""Process-wide XLA flags that must be set before JAX initialises its backends.

On CPU, jax >= 0.7.1 runs MJX about 20x slower with XLA:CPU's fusion emitters on
(`mjx.step` of a 9-dof Panda: 12 ms instead of 0.5 ms). Turning them off restores the
speed and barely changes convolution speed, so every entry point imports this first.
The flag is appended to whatever the user already set, never replacing it.
"""
import os
import sys

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def configure_xla_flags() -> None:
    """Append CPU_FLAG to $XLA_FLAGS unless the user already chose a value for it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_cpu_use_fusion_emitters" in flags:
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
