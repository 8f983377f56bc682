"""asal_batch: batched simulation of ASAL vision-guided strut installation."""

import os as _os
import sys as _sys

# Headless offscreen rendering goes through EGL unless the user picked a backend.
# MuJoCo reads MUJOCO_GL when it is first imported, and every module that imports
# it is inside this package, so this is the one place the default is set.
if _sys.platform.startswith("linux") and not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")

#: The XLA flag that splits the CPU into this many JAX devices.
HOST_DEVICE_FLAG = "--xla_force_host_platform_device_count"


def host_device_count() -> int:
    """CPU cores this process may run on (its affinity mask; all cores where there is none)."""
    try:
        return len(_os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return _os.cpu_count() or 1


def _set_host_devices() -> None:
    """One XLA CPU device per core this process may use, so that a batch is split across them.

    One XLA CPU device keeps about 1.5 of 2 cores busy on the batch functions; two host
    devices, each running half of the batch (:func:`asal_batch.runner.batch_mesh`), keep
    both busy. XLA reads ``XLA_FLAGS`` when JAX first starts its CPU backend, so this
    runs on import of the package, before any JAX computation. Left alone: an
    ``XLA_FLAGS`` (or ``JAX_NUM_CPU_DEVICES``) the user set, and a process whose JAX
    backend already started. Only the CPU platform reads the flag: on a GPU the
    batch is split across the GPUs.
    """
    if _os.environ.get("XLA_FLAGS") or _os.environ.get("JAX_NUM_CPU_DEVICES"):
        return
    jax_bridge = _sys.modules.get("jax._src.xla_bridge")
    if jax_bridge is not None and getattr(jax_bridge, "_backends", None):
        return  # too late: the devices are fixed for this process
    _os.environ["XLA_FLAGS"] = f"{HOST_DEVICE_FLAG}={host_device_count()}"


_set_host_devices()

__version__ = "0.1.0"
