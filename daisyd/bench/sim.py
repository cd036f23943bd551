"""``daisyd bench sim``: PyBullet backend throughput at 240 Hz, all 18 joints commanded and the state
read every step."""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from daisyd.control import ControlLoop, CycleRequest
from daisyd.gaits import tripod_forward


def run(seconds: float = 20.0, rate_hz: float = 240.0) -> dict[str, float]:
    from daisyd.sim.backend import PyBulletBackend

    backend = PyBulletBackend(rate_hz=rate_hz, physics_hz=rate_hz)
    try:
        backend.enable()
        # The robot walks a tripod gait meanwhile, so that contacts change as they do in use.
        loop = ControlLoop(backend)
        steps = int(seconds * rate_hz)
        loop.start(CycleRequest("forward", tripod_forward(), 1.0))
        start = time.perf_counter()
        for _ in range(steps):
            state = backend.read()
            table = loop._active
            if table is None or table.tick >= table.n_ticks:
                loop.start(CycleRequest("forward", tripod_forward(), 1.0))
                table = loop._active
            assert table is not None
            cmd = 20.0 * (table.q_table[table.tick] - state.q) + table.qd_ff_table[table.tick]
            table.tick += 1
            backend.write(np.clip(cmd, -3.0, 3.0))
        wall = time.perf_counter() - start
    finally:
        backend.close()
    sps = steps / wall
    return {"steps_per_s": round(sps, 1), "realtime_factor": round(sps / rate_hz, 2)}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = sub.add_parser("sim", help="simulated Daisy steps per second at 240 Hz")
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds to run (default 20)")
    parser.add_argument("--json", action="store_true", help="print only the JSON figures")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    figures = run(args.seconds)
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"PyBullet backend at 240 Hz: {figures['steps_per_s']:.0f} steps/s "
              f"({figures['realtime_factor']:.1f}x real time)")
    return 0
