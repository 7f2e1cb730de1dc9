"""MJX environments on the brax Env/State API, each with its expert (see ARCHITECTURE.md).

Importing this package imports ``mujoco.mjx`` first, through `import_filtering_stdout`: on
import, mujoco-mjx tries its optional Warp backend (``mujoco.mjx.warp``) and, when the
``warp`` package is not installed, prints "Failed to import warp: No module named 'warp'"
and "Failed to import mujoco_warp: No module named 'warp'" to stdout. These envs never use
that backend, so exactly those two lines are dropped; any other output of the import
(including a Warp that is installed but fails to load) passes through, and Python warnings
are not touched.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import re
import sys
from types import ModuleType

# The notices mujoco.mjx.warp prints when the optional `warp` package is absent.
MISSING_WARP_NOTICE = re.compile(r"Failed to import (warp|mujoco_warp): No module named 'warp'")


def import_filtering_stdout(name: str, drop: re.Pattern[str] = MISSING_WARP_NOTICE) -> ModuleType:
    """Import module ``name`` and drop the lines it prints to stdout that fully match ``drop``.

    Every other line is written to stdout after the import, also when the import raises.
    A module imported before prints nothing again and is returned as it is.
    """
    if name in sys.modules:
        return sys.modules[name]
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            return importlib.import_module(name)
    finally:
        kept = [line for line in captured.getvalue().splitlines(keepends=True)
                if not drop.fullmatch(line.rstrip("\r\n"))]
        if kept:
            sys.stdout.write("".join(kept))


import_filtering_stdout("mujoco.mjx")
