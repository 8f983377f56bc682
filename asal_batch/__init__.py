"""asal_batch: batched simulation of ASAL vision-guided strut installation."""

import os as _os
import sys as _sys

# Headless offscreen rendering goes through EGL unless the user picked a backend.
# MuJoCo reads MUJOCO_GL when it is first imported, and every module that imports
# it is inside this package, so this is the one place the default is set.
if _sys.platform.startswith("linux") and not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
