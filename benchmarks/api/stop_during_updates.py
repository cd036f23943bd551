"""How long ``POST /api/runs/stop`` takes when it comes during a training iteration's SAC updates.

An in-process daemon on the simulated robot starts a forward run of one iteration of three cycles
and ``--updates`` gradient steps (20,000: minutes here), waits until its cycles are in and the updates
have run for ``--into`` seconds, then stops it and times the answer. Prints JSON: the stop's
latency, the run's state in the answer and the samples kept.

    .venv/bin/python benchmarks/api/stop_during_updates.py [--updates 20000] [--into 2.0] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

from fastapi.testclient import TestClient  # noqa: E402
from test_daemon_support import gait_library, wait_for  # noqa: E402

from daisyd.daemon.app import create_app  # noqa: E402
from daisyd.daemon.config import load_config  # noqa: E402
from daisyd.daemon.service import Daemon  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--updates", type=int, default=20000)
    ap.add_argument("--into", type=float, default=2.0, help="seconds into the updates before the stop")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="daisyd-stop-"))
    gait_library(tmp / "library", fit_cycles=0)
    daemon = Daemon(load_config(None, data_dir=str(tmp), camera_hz=0.0, allowed_hosts=["testserver"],
                                control_process=False))
    stops = []
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        c.post("/api/enable")
        for k in range(args.repeat):
            run = c.post("/api/train", json={"primitive": "forward", "iterations": 1, "cycles_per_iteration": 3,
                                             "updates_per_iteration": args.updates, "init_candidates": 1,
                                             "seed": k}).json()
            wait_for(lambda: (c.get("/api/train").json()["progress"].get("samples") or 0) >= 300, timeout=120.0)
            time.sleep(args.into)
            t0 = time.perf_counter()
            answer = c.post("/api/runs/stop").json()
            latency = time.perf_counter() - t0
            stops.append({"run_id": run["run_id"], "stop_s": round(latency, 3), "state": answer["progress"]["state"],
                          "samples": answer["progress"]["samples"]})
    print(json.dumps({"updates_per_iteration": args.updates, "into_s": args.into, "stops": stops,
                      "max_stop_s": max(s["stop_s"] for s in stops)}))


if __name__ == "__main__":
    main()
