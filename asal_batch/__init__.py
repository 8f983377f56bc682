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
#: Environment variable that asks for several CPU host devices: a number, or "all"
#: (one per core this process may use).
HOST_DEVICES_ENV = "ASAL_BATCH_HOST_DEVICES"


def host_device_count() -> int:
    """CPU cores this process may run on (its affinity mask, e.g. under SLURM or taskset;
    all cores where there is none), at least 1."""
    try:
        return max(1, len(_os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, _os.cpu_count() or 1)


def _set_host_devices() -> None:
    """Split the CPU into several XLA host devices when ``ASAL_BATCH_HOST_DEVICES`` asks for it.

    Every batch function is split across all local devices
    (:func:`asal_batch.runner.batch_mesh`): on a GPU machine, its GPUs; on a CPU,
    the host devices XLA is told to make. Two host devices on two cores ran a
    1024-episode MJX batch 1.22x faster than one (``docs/performance.md``), but
    with jax/jaxlib 0.9.2 a long process with two host devices crashed (SIGSEGV,
    then SIGABRT, in two full test-suite runs, both inside JAX's persistent-cache
    write of a compiled executable), which one device never did. So one CPU
    device stays the default, and ``ASAL_BATCH_HOST_DEVICES=2`` (or ``all``) opts
    in. XLA reads ``XLA_FLAGS`` when JAX starts its CPU backend, so this runs on
    import of the package; an ``XLA_FLAGS`` the user set, or a backend already
    started, is left alone.
    """
    want = _os.environ.get(HOST_DEVICES_ENV, "").strip().lower()
    if not want or _os.environ.get("XLA_FLAGS") or _os.environ.get("JAX_NUM_CPU_DEVICES"):
        return
    jax_bridge = _sys.modules.get("jax._src.xla_bridge")
    if jax_bridge is not None and getattr(jax_bridge, "_backends", None):
        return  # too late: the devices are fixed for this process
    if want == "all":
        n = host_device_count()
    elif want.isdigit() and int(want) >= 1:
        n = int(want)
    else:
        raise ValueError(f"{HOST_DEVICES_ENV}={want!r}: give a number of CPU host devices (>= 1) or 'all'")
    _os.environ["XLA_FLAGS"] = f"{HOST_DEVICE_FLAG}={n}"


_set_host_devices()

__version__ = "0.1.0"
