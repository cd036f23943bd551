"""A training run on the emulated Daisy (CAN protocol, emulator in the backend's process), in process or on
the control core: overspeed trips, faults, missed replies, and what the joints did at the cycles' boundaries.

The daemon runs in this process, its threads' scheduling set as ``daisyd serve`` sets it; every tick the
daemon sees is kept. Prints one JSON line: ``overspeed_trips`` (the hardware's trips naming overspeed),
``faults`` (``loop_fault`` events), ``replies_missed``, ``boundary_hold_ticks`` (median and max ticks held
between two training cycles), ``cycle_start_command_step`` (largest change of a joint's velocity command
from the tick before a cycle's first, rad/s: median and max over the cycles) and
``ticks_over_twice_max_speed`` (single readings past the overspeed limit, a trip needs several in a row),
and ``session`` (:func:`daisyd.bench._boundaries.session_boundaries`: the holds inside an episode apart
from those between episodes, and the samples taken against those stored).

    .venv/bin/python benchmarks/core/emulated_training.py core|in_process [--seconds 40]
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient

from daisyd import robot
from daisyd.bench._boundaries import session_boundaries
from daisyd.daemon.app import create_app
from daisyd.daemon.config import load_config
from daisyd.daemon.loop import API_PRIORITY_BELOW, set_thread_scheduling
from daisyd.daemon.service import Daemon

EMULATED = Path(__file__).resolve().parents[2] / "daisyd" / "drivers" / "configs" / "emulated.toml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=("core", "in_process"))
    parser.add_argument("--seconds", type=float, default=40.0, help="training time (s)")
    args = parser.parse_args()
    core = args.mode == "core"
    tmp = Path(tempfile.mkdtemp(prefix="daisyd-emulated-training-"))
    text = re.sub(r"(?m)^port = \d+", f"port = {_free_port()}", EMULATED.read_text())
    (tmp / "daisyd.toml").write_text(f"[daemon]\nbackend = \"hardware\"\ncamera_hz = 0\nrecord_runs = false\n"
                                     f"control_process = {'true' if core else 'false'}\n"
                                     "allowed_hosts = [\"testserver\"]\n\n" + text)
    config = load_config(tmp / "daisyd.toml", data_dir=str(tmp))
    if config.realtime_priority > 0 and not core:  # as daisyd serve does
        set_thread_scheduling(max(1, config.realtime_priority - API_PRIORITY_BELOW))
    daemon = Daemon(config)
    ticks: list[tuple[str, str, bool, np.ndarray, np.ndarray, bool]] = []
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        daemon.runner.add_listeners(tick=lambda t: ticks.append((t.primitive, t.cycle_tag, t.enabled, t.state.qd,
                                                                 t.command, t.sample is not None)))
        c.post("/api/enable").raise_for_status()
        run = c.post("/api/train", json={"primitive": "forward", "iterations": 50, "cycles_per_iteration": 3,
                                         "updates_per_iteration": 50, "episode_cycles": 3}).json()
        started = time.monotonic()
        while time.monotonic() - started < args.seconds:
            time.sleep(0.5)
            r = c.get(f"/api/runs/{run['run_id']}").json()
            if r["status"] not in ("running", "starting") or (r["progress"] or {}).get("waiting_for", ""):
                break
        events: list[dict[str, Any]] = c.get("/api/events?limit=1000").json()
        r = c.get(f"/api/runs/{run['run_id']}").json()
        c.post("/api/disable")
    names = [t[0] for t in ticks]
    tags = [t[1] for t in ticks]
    qd = np.array([t[3] for t in ticks])
    command = np.array([t[4] for t in ticks])
    holds, i = [], 0
    while i < len(ticks):
        if names[i] == "hold" and ticks[i][2]:
            j = i
            while j < len(ticks) and names[j] == "hold":
                j += 1
            if i > 0 and j < len(ticks) and tags[i - 1] and tags[j]:
                holds.append(j - i)
            i = j
        else:
            i += 1
    starts = [k for k in range(1, len(ticks)) if tags[k] and tags[k] != tags[k - 1] and ticks[k][2]]
    steps = [float(np.abs(command[k] - command[k - 1]).max()) for k in starts]
    over = int((np.abs(qd) > robot.MAX_SPEED * 2).any(axis=1).sum()) if len(ticks) else 0
    print(json.dumps({
        "mode": args.mode, "seconds": args.seconds, "run_status": r["status"],
        "waiting_for": (r["progress"] or {}).get("waiting_for"), "samples": (r["progress"] or {}).get("samples"),
        "overspeed_trips": sum(1 for e in events if e["kind"] == "hardware_tripped" and "overspeed" in e["message"]),
        "faults": [e["message"] for e in events if e["kind"] == "loop_fault"],
        "replies_missed": sum(1 for e in events if e["kind"] == "hardware_reply_missed"),
        "boundary_hold_ticks": {"n": len(holds), "median": float(np.median(holds)) if holds else None,
                                "max": max(holds, default=None)},
        "cycle_start_command_step": {"median": round(float(np.median(steps)), 2) if steps else None,
                                     "max": round(max(steps), 2) if steps else None},
        "ticks_over_twice_max_speed": over, "ticks": len(ticks),
        "session": session_boundaries([(tag, t[5]) for tag, t in zip(tags, ticks, strict=True)], Path(r["run_dir"])),
        "load": [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]}))


if __name__ == "__main__":
    main()
