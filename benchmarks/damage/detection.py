"""Dead-joint detection on the simulated robot: false alarms on a healthy robot, and every joint found.

Healthy: ``--runs`` random sequences of 12 cycles (forward 40 %, each turn 20 %, stand 20 %) played
through a :class:`daisyd.control.ControlLoop` with a :class:`daisyd.planner.damage.DeadJointDetector`
listening; a run with any event is a false alarm. Damaged: each of the 18 joints in turn, limp and
locked from the start, three random moving cycles; found when the first event names that joint and
mode, with the ticks it took.

    .venv/bin/python benchmarks/damage/detection.py --rate 200 --physics 400 [--library DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from daisyd import defaults, robot
from daisyd.control import ControlLoop, CycleRequest
from daisyd.library import SHIPPED_LIBRARY, PrimitiveLibrary
from daisyd.planner.damage import DamageEvent, DeadJointDetector
from daisyd.sim.backend import PyBulletBackend
from daisyd.sim.damage import DEAD_JOINT_MODES, DeadJoint

PRIMITIVES = ("forward", "turn_right", "turn_left", "stand")


def play(library: PrimitiveLibrary, names: list[str], rate: float, physics: float,
         dead: DeadJoint | None = None) -> list[DamageEvent]:
    backend = PyBulletBackend(rate_hz=rate, physics_hz=physics, dead_joint=dead)
    detector = DeadJointDetector(int(round(defaults.TEST_PERIOD_S * rate)))
    loop = ControlLoop(backend)
    loop.tick_listeners.append(detector.on_tick)
    backend.enable()
    try:
        for name in names:
            loop.play(CycleRequest(name, library[name], defaults.TEST_PERIOD_S))
    finally:
        backend.disable()
        backend.close()
    return detector.events


def measure(library: PrimitiveLibrary, rate: float, physics: float, runs: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    alarms: list[dict[str, Any]] = []
    for seed in range(runs):
        names = [str(n) for n in np.random.default_rng(seed).choice(PRIMITIVES, size=12, p=[0.4, 0.2, 0.2, 0.2])]
        events = play(library, names, rate, physics)
        if events:
            alarms.append({"seed": seed, "sequence": names, "events": [e.to_json() for e in events]})
    out: dict[str, Any] = {"rate_hz": rate, "physics_hz": physics, "healthy_runs": runs, "healthy_cycles": 12 * runs,
                           "false_alarm_runs": len(alarms), "false_alarms": alarms}
    for mode in DEAD_JOINT_MODES:
        missed, ticks = [], []
        for j, joint in enumerate(robot.JOINT_NAMES):
            names = [str(n) for n in np.random.default_rng(100 + j).choice(PRIMITIVES[:3], size=3)]
            events = play(library, names, rate, physics, DeadJoint(joint, mode))
            if [(e.joint, e.cause) for e in events[:1]] != [(joint, mode)]:
                missed.append({"joint": joint, "events": [e.to_json() for e in events]})
            else:
                ticks.append(events[0].tick)
        out[mode] = {"joints": robot.N_JOINTS, "missed": missed,
                     "ticks_to_report": {"min": min(ticks, default=None), "max": max(ticks, default=None)}}
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--library", default=str(SHIPPED_LIBRARY))
    ap.add_argument("--rate", type=float, default=200.0, help="control ticks per second (the daemon's: 200)")
    ap.add_argument("--physics", type=float, default=400.0, help="physics steps per second (the daemon's: 400)")
    ap.add_argument("--runs", type=int, default=10, help="healthy runs of 12 cycles")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = {"library": args.library, **measure(PrimitiveLibrary.load(args.library), args.rate, args.physics, args.runs)}
    if args.json:
        print(json.dumps(out))
        return
    print(f"{args.library} at {args.rate:g} Hz (physics {args.physics:g} Hz): false alarms in "
          f"{out['false_alarm_runs']} of {args.runs} healthy runs ({out['healthy_cycles']} cycles)")
    for mode in DEAD_JOINT_MODES:
        m = out[mode]
        print(f"  {mode}: {m['joints'] - len(m['missed'])} of {m['joints']} joints found, after "
              f"{m['ticks_to_report']['min']}-{m['ticks_to_report']['max']} ticks")
    print(f"  {out['wall_s']} s")


if __name__ == "__main__":
    main()
