"""How much a primitive's cycle depends on what came before: the first cycle from standing against
the mean of the next five, played back to back, in the simulator (true pose, no tracker noise).

The coarse models assume one delta per primitive; a primitive whose repeated cycles differ from its
first (or from cycles after another primitive) makes the planner's predictions wrong.

    .venv/bin/python benchmarks/planner/primitive_consistency.py [LIBRARY_DIR] [--json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from daisyd.control import ControlLoop, CycleRequest
from daisyd.library import PrimitiveLibrary
from daisyd.planner.coarse import planning_period_of
from daisyd.planner.runner import DEFAULT_LIBRARY_DIRS
from daisyd.sim.backend import PyBulletBackend
from daisyd.types import body_frame_delta


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("library", nargs="?", default=str(DEFAULT_LIBRARY_DIRS["sinusoid"]))
    ap.add_argument("--cycles", type=int, default=6)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    lib = PrimitiveLibrary.load(args.library)
    period = planning_period_of(lib)
    out: dict[str, dict[str, list[float]]] = {}
    for name in lib.names:
        backend = PyBulletBackend()
        try:
            backend.enable()
            loop = ControlLoop(backend)
            deltas = []
            for _ in range(args.cycles):
                start = backend.true_pose()
                loop.play(CycleRequest(name, lib[name], period))
                deltas.append(body_frame_delta(start, backend.true_pose()))
        finally:
            backend.close()
        d = np.array(deltas)
        out[name] = {"first": d[0].round(3).tolist(), "repeated_mean": d[1:].mean(0).round(3).tolist()}
    if args.json:
        print(json.dumps({"library": args.library, "version": lib.version, "period_s": period, "deltas": out}))
        return
    print(f"{args.library} version {lib.version}, {period} s cycles: (dx m, dy m, dyaw rad) per cycle")
    for name, d in out.items():
        print(f"  {name:<11} first {d['first']}  repeated {d['repeated_mean']}")


if __name__ == "__main__":
    main()
