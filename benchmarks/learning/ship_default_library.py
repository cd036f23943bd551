"""Copy the current version of a trained library into the shipped library as its only version:
``daisyd/default_library`` (sinusoid primitives) or, with ``--nn``, ``daisyd/default_library_nn``.

    .venv/bin/python benchmarks/learning/ship_default_library.py /tmp/daisyd_default_library
    .venv/bin/python benchmarks/learning/ship_default_library.py --nn /tmp/daisyd_default_library_nn
"""

from __future__ import annotations

import shutil
import sys

from daisyd.library import FORWARD, SHIPPED_LIBRARY, SHIPPED_NN_LIBRARY, TURN_RIGHT, PrimitiveLibrary


def main() -> None:
    args = [a for a in sys.argv[1:] if a != "--nn"]
    if len(args) != 1:
        raise SystemExit("usage: ship_default_library.py [--nn] TRAINED_LIBRARY_DIR")
    controller, dest = ("nn", SHIPPED_NN_LIBRARY) if "--nn" in sys.argv else ("sinusoid", SHIPPED_LIBRARY)
    lib = PrimitiveLibrary.load(args[0])
    for name in (FORWARD, TURN_RIGHT):
        prov = lib.provenance.get(name, {})
        if name not in lib or "command" not in prov:
            raise SystemExit(f"{args[0]} has no trained {name!r} primitive with provenance")
        if prov.get("controller") != controller:
            raise SystemExit(f"{args[0]}'s {name!r} is a {prov.get('controller')} primitive, not {controller}")
    for old in ("versions", "CURRENT"):
        target = dest / old
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
    dest.mkdir(parents=True, exist_ok=True)
    version = lib.save(dest)
    print(f"shipped {lib.names} as version {version} in {dest}")


if __name__ == "__main__":
    main()
