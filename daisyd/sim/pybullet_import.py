"""Import PyBullet without its build-time banner on standard output (it would corrupt JSON output)."""

from __future__ import annotations

import os
import sys
from types import ModuleType


def import_pybullet() -> ModuleType:
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)  # the banner is written by C code straight to file descriptor 1
        import pybullet
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    return pybullet


pybullet = import_pybullet()
