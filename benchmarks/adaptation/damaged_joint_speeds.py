"""How fast the shipped library's primitives drive each joint on a damaged robot (simulator), against the
hardware's overspeed trip (``limits.overspeed_factor``, 2 times the rating).

For each dead joint of the adaptation scenarios (limp and locked) and each primitive: recovery's re-fit run
(:func:`daisyd.planner.recovery.fit_on_damaged`: the robot put down standing, one settling cycle, then ``--cycles``
fitted ones at the library's planning period), and per fitted tick every joint's speed over its rating. Prints, per
case, the fastest healthy joint and its ratio at any tick, the dead joint's own, and the healthy joint that held the
highest ratio through the trip's duration (3 readings at the hardware's 200 Hz: what trips the robot;
:class:`daisyd.safety.OverspeedWatch`) with that ratio (:func:`~daisyd.planner.recovery.joint_speeds`)::

    .venv/bin/python benchmarks/adaptation/damaged_joint_speeds.py [--library DIR] [--cycles 3] [--json]
"""

from __future__ import annotations

import argparse
import json

from daisyd.library import SHIPPED_LIBRARY, PrimitiveLibrary
from daisyd.planner.adaptation_experiment import _recorded_path
from daisyd.planner.recovery import RecoveryConfig, fit_on_damaged
from daisyd.sim.damage import DeadJoint

JOINTS = ("middle_right_base", "front_left_shoulder", "back_right_elbow")
NAMES = ("forward", "turn_right", "turn_left")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--library", default=str(SHIPPED_LIBRARY))
    ap.add_argument("--cycles", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    library = PrimitiveLibrary.load(args.library)
    rows = []
    friction = RecoveryConfig().friction
    for joint in JOINTS:
        for mode in ("limp", "locked"):
            dead = DeadJoint(joint, mode)
            fit = fit_on_damaged(library, NAMES, args.cycles, dead, 0, friction, settle_cycles=1)
            speeds = fit.joint_speeds(dead)
            for name in NAMES:
                rows.append({"dead_joint": dead.to_text(), "primitive": name, **speeds[name]})
                if not args.json:
                    r = rows[-1]
                    print(f"{r['dead_joint']:26s} {name:10s} fastest healthy {r['fastest_healthy']:20s} "
                          f"{r['ratio']:5.2f} x rating; the dead joint {r['dead_joint_ratio']:5.2f}; held "
                          f"{r['held_joint']:20s} {r['held_ratio']:5.2f}{'  PAST THE TRIP' if r['past_trip'] else ''}")
    if args.json:
        print(json.dumps({"library": _recorded_path(args.library), "cycles": args.cycles, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
