"""asal_batch: batched simulation of ASAL vision-guided strut installation."""

import os as _os
import sys as _sys

# Headless offscreen rendering goes through EGL unless the user picked a backend.
# MuJoCo reads MUJOCO_GL when it is first imported, and every module that imports
# it is inside this package, so this is the one place the default is set.
if _sys.platform.startswith("linux") and not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")


def _usable_cores() -> int:
    try:
        return len(_os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return _os.cpu_count() or 1


# One XLA CPU device keeps about 1.5 cores busy; the runner splits each batch
# across all local devices, so on a CPU there is one host device per usable core.
# XLA reads the flag when JAX first starts, so it is set here, before any JAX
# import, and only when the user set no XLA_FLAGS of their own (or set
# ASAL_BATCH_HOST_DEVICES to choose the count; 1 keeps one device).
if "jax" not in _sys.modules and not _os.environ.get("XLA_FLAGS"):
    _n = _os.environ.get("ASAL_BATCH_HOST_DEVICES") or str(_usable_cores())
    if _n.isdigit() and int(_n) > 1:
        _os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={int(_n)}"

__version__ = "0.1.0"
