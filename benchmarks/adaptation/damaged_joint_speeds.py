"""How fast the shipped library's primitives drive each joint on a damaged robot (simulator), against the
hardware's overspeed trip (``limits.overspeed_factor``, 2 times the rating).

For each dead joint of the adaptation scenarios (limp and locked) and each primitive: the robot put down standing,
one settling cycle, then ``--cycles`` measured ones at the library's planning period (as recovery's re-fit runs
them); per measured tick every joint's speed over its rating. Prints, per case, the fastest healthy joint and its
ratio, and the dead joint's own::

    .venv/bin/python benchmarks/adaptation/damaged_joint_speeds.py [--library DIR] [--cycles 3] [--json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from daisyd import defaults, robot
from daisyd.control import ControlLoop, CycleRequest
from daisyd.library import SHIPPED_LIBRARY, PrimitiveLibrary
from daisyd.planner.coarse import planning_period_of
from daisyd.planner.recovery import damaged_backend
from daisyd.sim.damage import DeadJoint

JOINTS = ("middle_right_base", "front_left_shoulder", "back_right_elbow")


def peaks(library: PrimitiveLibrary, name: str, dead: DeadJoint, cycles: int) -> np.ndarray:
    """Per joint, the largest speed over its rating in ``cycles`` measured cycles of ``name``."""
    backend = damaged_backend(dead, 0, 0.85)
    try:
        loop = ControlLoop(backend)
        backend.enable()
        backend.reset()
        loop.hold_here()
        request = CycleRequest(name, library[name], planning_period_of(library), defaults.SAMPLES_PER_CYCLE)
        loop.play(request)  # settling
        peak = np.zeros(robot.N_JOINTS)
        loop.tick_listeners.append(lambda t: np.fmax(peak, np.abs(t.state.qd) / robot.MAX_SPEED, out=peak))
        for _ in range(cycles):
            loop.play(request)
        return peak
    finally:
        backend.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--library", default=str(SHIPPED_LIBRARY))
    ap.add_argument("--cycles", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    library = PrimitiveLibrary.load(args.library)
    rows = []
    for joint in JOINTS:
        for mode in ("limp", "locked"):
            dead = DeadJoint(joint, mode)
            for name in ("forward", "turn_right", "turn_left"):
                peak = peaks(library, name, dead, args.cycles)
                healthy = [i for i in range(robot.N_JOINTS) if i != dead.index]
                top = max(healthy, key=lambda i: peak[i])
                rows.append({"dead_joint": dead.to_text(), "primitive": name, "fastest_healthy": robot.JOINT_NAMES[top],
                             "healthy_ratio": round(float(peak[top]), 2), "dead_ratio": round(float(peak[dead.index]), 2)})
                if not args.json:
                    r = rows[-1]
                    print(f"{r['dead_joint']:26s} {name:10s} fastest healthy {r['fastest_healthy']:20s} "
                          f"{r['healthy_ratio']:5.2f} x rating; the dead joint {r['dead_ratio']:5.2f}")
    if args.json:
        print(json.dumps({"library": args.library, "cycles": args.cycles, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
