"""Copy the current version of a trained library into ``daisyd/default_library`` as its only version.

    .venv/bin/python benchmarks/learning/ship_default_library.py /tmp/daisyd_default_library
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from daisyd.library import FORWARD, TURN_RIGHT, PrimitiveLibrary

DEST = Path(__file__).resolve().parents[2] / "daisyd" / "default_library"


def main() -> None:
    if len(sys.argv) != 2:
        raise SystemExit("usage: ship_default_library.py TRAINED_LIBRARY_DIR")
    lib = PrimitiveLibrary.load(sys.argv[1])
    for name in (FORWARD, TURN_RIGHT):
        if name not in lib or "command" not in lib.provenance.get(name, {}):
            raise SystemExit(f"{sys.argv[1]} has no trained {name!r} primitive with provenance")
    for old in ("versions", "CURRENT"):
        target = DEST / old
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
    version = lib.save(DEST)
    print(f"shipped {lib.names} as version {version} in {DEST}")


if __name__ == "__main__":
    main()
