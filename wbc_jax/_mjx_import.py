"""Import ``mujoco.mjx`` without its two lines of noise where MuJoCo Warp is not installed.

``mujoco.mjx`` tries to import ``warp`` and prints ``Failed to import warp: ...`` and
``Failed to import mujoco_warp: ...`` on standard output when the package is absent, at every
start of every program. Where ``warp`` is not installed those two lines say nothing (the JAX
implementation is used; asking for the Warp plant gives its own error), so they are dropped;
anything else printed is passed on. Where ``warp`` is installed, the import is not touched: a
failing import of an installed Warp is a real error and its message shows.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import sys

_NOISE = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_mjx():
    """Import ``mujoco.mjx`` (once per process; later imports are free)."""
    try:
        warp_installed = importlib.util.find_spec("warp") is not None
    except ValueError:  # sys.modules["warp"] is None: imports of it are blocked
        warp_installed = False
    if "mujoco.mjx" in sys.modules or warp_installed:
        importlib.import_module("mujoco.mjx")
        return
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        importlib.import_module("mujoco.mjx")
    for line in buf.getvalue().splitlines():
        if not line.startswith(_NOISE):
            print(line)
