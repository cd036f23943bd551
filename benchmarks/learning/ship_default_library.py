"""Copy the current version of a trained library into the shipped library as its only version:
``daisyd/default_library`` (sinusoid primitives) or, with ``--nn``, ``daisyd/default_library_nn``.

Given several libraries (a pipeline's seeds, in the order they were fixed before training), it ships
the first whose kept forward and turn primitives each met every limit of their run's own validation
(:func:`daisyd.learning.validation.limits_met`, read from the run's stored validation of the kept
iteration) with every joint under the speed limit (:func:`~daisyd.learning.validation.speed_ok`): a
choice by validation cycles counted in the runs' budget, never by the test evaluation.
The choice is recorded in each primitive's provenance (``shipped_because``).

    .venv/bin/python benchmarks/learning/ship_default_library.py /tmp/daisyd_default_library
    .venv/bin/python benchmarks/learning/ship_default_library.py PIPE/seed0 PIPE/seed1 PIPE/seed2
    .venv/bin/python benchmarks/learning/ship_default_library.py --nn /tmp/daisyd_default_library_nn
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from daisyd.learning.storage import read_run
from daisyd.learning.validation import LIMITS, figures_of, limits_met, speed_ok
from daisyd.library import FORWARD, SHIPPED_LIBRARY, SHIPPED_NN_LIBRARY, TURN_RIGHT, PrimitiveLibrary

KIND = {FORWARD: "forward", TURN_RIGHT: "turn"}


def kept_limits_met(lib: PrimitiveLibrary, name: str) -> int:
    """How many limits the kept iteration of ``name``'s training run met in its own validation
    (0 when the run or that iteration's validation is not there to read, or a joint in it moved
    faster than the speed limit: such a gait stops the robot)."""
    prov = lib.provenance.get(name, {})
    run_dir = Path(str(prov.get("run_dir", "")))
    if not (run_dir / "samples.sqlite").is_file() or prov.get("selected_iteration") is None:
        return 0
    _, rows = read_run(run_dir)
    row = next((r for r in rows if r.get("iteration") == int(prov["selected_iteration"])), None)
    validation = row.get("validation") if row else None
    figures = figures_of(validation) if isinstance(validation, dict) else None
    return 0 if figures is None or not speed_ok(figures) else limits_met(KIND[name], figures)


def trained(path: str, controller: str) -> PrimitiveLibrary:
    lib = PrimitiveLibrary.load(path)
    for name in (FORWARD, TURN_RIGHT):
        prov = lib.provenance.get(name, {})
        if name not in lib or "command" not in prov:
            raise SystemExit(f"{path} has no trained {name!r} primitive with provenance")
        if prov.get("controller") != controller:
            raise SystemExit(f"{path}'s {name!r} is a {prov.get('controller')} primitive, not {controller}")
    return lib


def main() -> None:
    paths = [a for a in sys.argv[1:] if a != "--nn"]
    if not paths:
        raise SystemExit("usage: ship_default_library.py [--nn] TRAINED_LIBRARY_DIR [TRAINED_LIBRARY_DIR ...]")
    controller, dest = ("nn", SHIPPED_NN_LIBRARY) if "--nn" in sys.argv else ("sinusoid", SHIPPED_LIBRARY)
    libs = [(p, trained(p, controller)) for p in paths]
    if len(libs) == 1:
        path, lib = libs[0]
        because = "the only library given"
    else:
        met = {p: {n: kept_limits_met(lib, n) for n in (FORWARD, TURN_RIGHT)} for p, lib in libs}
        for p, m in met.items():
            print(f"{p}: kept {FORWARD} met {m[FORWARD]}, {TURN_RIGHT} {m[TURN_RIGHT]} of {LIMITS} limits in validation")
        chosen = next(((p, lib) for p, lib in libs if all(v == LIMITS for v in met[p].values())), None)
        if chosen is None:
            raise SystemExit(f"none of {len(libs)} libraries kept primitives that met every limit in validation")
        path, lib = chosen
        because = (f"the first of {', '.join(paths)} whose kept {FORWARD} and {TURN_RIGHT} met all {LIMITS} limits "
                   "in their own validation, every joint under the speed limit")
    for name in (FORWARD, TURN_RIGHT):
        lib.provenance[name] = {**lib.provenance[name], "shipped_because": because}
    for old in ("versions", "CURRENT"):
        target = dest / old
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
    dest.mkdir(parents=True, exist_ok=True)
    version = lib.save(dest)
    print(f"shipped {path}'s {lib.names} as version {version} in {dest} ({because})")


if __name__ == "__main__":
    main()
