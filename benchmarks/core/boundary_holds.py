"""Ticks the robot stands between two cycles of a play run on the control core (simulated Daisy, 200 Hz).

Runs the daemon in this process with ``control_process = true``, plays ``--cycles`` cycles of the forward
primitive and counts, over every tick the daemon was sent, the boundaries at which the core held the joints
before the next cycle came, and for how many ticks. Prints one JSON line.

    .venv/bin/python benchmarks/core/boundary_holds.py [--cycles 20] [--period 0.5]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from fastapi.testclient import TestClient

from daisyd.bench.ws import _walking_library
from daisyd.daemon.app import create_app
from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20)
    parser.add_argument("--period", type=float, default=0.5, help="cycle period (s)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="daisyd-holds-"))
    _walking_library(tmp / "library")
    daemon = Daemon(load_config(None, data_dir=str(tmp), camera_hz=0.0, allowed_hosts=["testserver"],
                                control_process=True, rate_hz=200.0))
    names: list[str] = []
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        daemon.runner.add_listeners(tick=lambda tel: names.append(tel.primitive))
        c.post("/api/enable").raise_for_status()
        run = c.post("/api/play", json={"primitive": "forward", "cycles": args.cycles, "period_s": args.period}).json()
        while c.get(f"/api/runs/{run['run_id']}").json()["status"] in ("running", "starting"):
            time.sleep(0.2)
    first = names.index("forward")
    last = len(names) - 1 - names[::-1].index("forward")
    holds: list[int] = []
    run_length = 0
    for name in names[first:last + 1]:
        if name == "forward":
            if run_length:
                holds.append(run_length)
            run_length = 0
        else:
            run_length += 1
    print(json.dumps({"cycles": args.cycles, "period_s": args.period, "boundaries": args.cycles - 1,
                      "boundaries_held": len(holds), "hold_ticks": holds,
                      "load": [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]}))


if __name__ == "__main__":
    main()
