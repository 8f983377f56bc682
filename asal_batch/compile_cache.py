"""A persistent JAX compilation cache, so that a second run of the same shapes starts warm.

Compiling the batch functions costs tens of seconds on a CPU, as much as
thousands of episodes. With the cache on, a later process that compiles the
same functions for the same shapes (a rerun, the next study of a sweep, a
Dask worker) loads them from disk instead.

Where the cache lives, in order:

* ``JAX_COMPILATION_CACHE_DIR`` (or ``jax.config.jax_compilation_cache_dir``),
  when the user set it: theirs is kept;
* otherwise ``$XDG_CACHE_HOME/asal_batch/jax``, by default
  ``~/.cache/asal_batch/jax``.

Set ``ASAL_BATCH_NO_COMPILE_CACHE=1`` to run without it.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

#: Environment variable that switches the persistent cache off (any non-empty value but "0").
DISABLE_ENV = "ASAL_BATCH_NO_COMPILE_CACHE"
#: Shortest compile worth caching [s]. choice: 1 s, JAX's default; the batch
#: functions take 3-20 s each, the many small eager ops far less.
MIN_COMPILE_TIME_S = 1.0


def default_cache_dir() -> Path:
    """The package's cache folder: ``$XDG_CACHE_HOME/asal_batch/jax`` (``~/.cache`` by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "asal_batch" / "jax"


def enable_compile_cache() -> str | None:
    """Turn on JAX's persistent compilation cache (once per process; idempotent).

    Call before the first compile. A cache folder the user configured is kept;
    one that cannot be created leaves the cache off rather than failing the run.

    Returns:
        The cache folder in use, or None when the cache is off.
    """
    if os.environ.get(DISABLE_ENV, "") not in ("", "0"):
        return None
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return str(configured)
    path = default_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return str(path)
