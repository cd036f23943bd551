"""``daisyd walk``: the simulated robot walks the hand-written tripod gait and reports how far it went."""

from __future__ import annotations

import argparse
import json
import math

from daisyd import defaults
from daisyd.control import ControlLoop, CycleRequest
from daisyd.gaits import tripod_forward


def walk(seconds: float, period_s: float, friction: float, paced: bool) -> dict[str, float | int]:
    from daisyd.sim.backend import PyBulletBackend

    backend = PyBulletBackend(rate_hz=defaults.SIM_RATE_HZ, friction=friction, paced=paced)
    try:
        backend.enable()
        loop = ControlLoop(backend)
        start = backend.true_pose()
        max_tilt, cycles = 0.0, max(1, int(round(seconds / period_s)))
        gait = tripod_forward()
        for _ in range(cycles):
            loop.play(CycleRequest("tripod_forward", gait, period_s))
            max_tilt = max(max_tilt, backend.true_pose().tilt)
        end = backend.true_pose()
    finally:
        backend.close()
    dist = math.hypot(end.x - start.x, end.y - start.y)
    return {"seconds": cycles * period_s, "cycles": cycles, "distance_m": round(dist, 3),
            "forward_m": round(end.x - start.x, 3), "lateral_m": round(end.y - start.y, 3),
            "speed_m_s": round(dist / (cycles * period_s), 3), "max_tilt_rad": round(max_tilt, 4),
            "final_height_m": round(end.z, 3)}


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("walk", help="walk the simulated robot on the hand-written tripod gait")
    parser.add_argument("--seconds", type=float, default=20.0, help="how long to walk (default 20)")
    parser.add_argument("--period", type=float, default=defaults.TEST_PERIOD_S, help="cycle period, s (default 1)")
    parser.add_argument("--friction", type=float, default=0.85, help="foot friction (default 0.85)")
    parser.add_argument("--realtime", action="store_true", help="pace the simulation to the wall clock")
    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.seconds) and args.seconds > 0 and math.isfinite(args.period) and args.period > 0):
        raise ValueError("--seconds and --period must be positive numbers")
    result = walk(args.seconds, args.period, args.friction, args.realtime)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"walked {result['distance_m']} m in {result['seconds']} s ({result['speed_m_s']} m/s), "
              f"max tilt {result['max_tilt_rad']} rad")
    return 0
