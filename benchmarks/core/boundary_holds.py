"""Ticks the robot stands between two cycles on the control core (simulated Daisy, 200 Hz).

``play`` (default): the daemon in this process with ``control_process = true`` plays ``--cycles`` cycles of
the forward primitive; counted, over every tick the daemon was sent: the boundaries at which the core held
the joints before the next cycle came, and for how many ticks. ``--fit``: the same over a coarse-model fit
of ``--cycles`` cycles (``POST /api/fit``); ``--goal``: over a goal run to (3, 0) at horizon 3
(``POST /api/goals``), with the shipped library and its coarse models.

``--train``: a training run of the forward primitive (``--iterations``, ``--cycles-per-iteration``,
``--episode-cycles``), on the core, or with ``--in-process`` on the daemon's own loop. Counted at every
boundary between two of the session's cycles inside one episode (same episode, iteration and purpose,
read from the run's ``samples.sqlite``): the ticks held there; the boundaries between episodes (a reset,
an update, a validation) hold by design and are counted apart. Also: the samples stored against the
samples the session's cycles took (none may be missing). ``--slow-fsync-ms N``: each cycle's fsync takes
N ms more (a slow disk: an SD card on the robot's computer), so that storing a cycle takes the worker
longer than a tick. Prints one JSON line.

    .venv/bin/python benchmarks/core/boundary_holds.py [--cycles 20] [--period 0.5] [--fit | --goal]
    .venv/bin/python benchmarks/core/boundary_holds.py --train [--in-process] [--iterations 2] [--slow-fsync-ms 80]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from daisyd.bench._boundaries import session_boundaries
from daisyd.bench.ws import _walking_library
from daisyd.control import Telemetry
from daisyd.daemon.app import create_app
from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon
from daisyd.learning.storage import SampleStore


def _load() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def _wait(c: TestClient, run_id: int, timeout_s: float = 900.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        run = c.get(f"/api/runs/{run_id}").json()
        if run["status"] not in ("running", "starting"):
            return run
        time.sleep(0.2)
    raise TimeoutError(f"run {run_id} still running after {timeout_s} s")


def play(args: argparse.Namespace) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="daisyd-holds-"))
    _walking_library(tmp / "library")
    daemon = Daemon(load_config(None, data_dir=str(tmp), camera_hz=0.0, allowed_hosts=["testserver"],
                                control_process=True, rate_hz=200.0))
    tags: list[str] = []
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        daemon.runner.add_listeners(tick=lambda tel: tags.append(tel.cycle_tag))
        c.post("/api/enable").raise_for_status()
        if args.fit:
            run = c.post("/api/fit", json={"cycles": args.cycles}).json()
        elif args.goal:
            run = c.post("/api/goals", json={"waypoints": [[3.0, 0.0]], "horizon": 3, "max_cycles": 60}).json()
        else:
            run = c.post("/api/play", json={"primitive": "forward", "cycles": args.cycles,
                                            "period_s": args.period}).json()
        finished = _wait(c, run["run_id"])
    played = [i for i, tag in enumerate(tags) if tag]
    holds: list[int] = []
    run_length = 0
    for tag in tags[played[0]:played[-1] + 1]:
        if tag:
            if run_length:
                holds.append(run_length)
            run_length = 0
        else:
            run_length += 1
    cycles = int((finished.get("progress") or {}).get("cycles", 0)) if args.goal else args.cycles
    return {"mode": "fit" if args.fit else "goal" if args.goal else "play", "status": finished["status"],
            "cycles": cycles, "period_s": args.period if not (args.fit or args.goal) else None,
            "boundaries": cycles - 1,
            "boundaries_held": len(holds), "hold_ticks": holds, "load": _load()}


def train(args: argparse.Namespace) -> dict[str, Any]:
    if args.slow_fsync_ms > 0:
        fsync = SampleStore.fsync

        def slow_fsync(store: SampleStore) -> None:
            fsync(store)
            time.sleep(args.slow_fsync_ms / 1e3)

        SampleStore.fsync = slow_fsync  # type: ignore[method-assign]
    tmp = Path(tempfile.mkdtemp(prefix="daisyd-holds-"))
    daemon = Daemon(load_config(None, data_dir=str(tmp), camera_hz=0.0, allowed_hosts=["testserver"],
                                control_process=not args.in_process, rate_hz=200.0))
    ticks: list[tuple[str, bool]] = []  # (cycle tag, took a sample)

    def on_tick(tel: Telemetry) -> None:
        ticks.append((tel.cycle_tag, tel.sample is not None))

    params = {"primitive": "forward", "iterations": args.iterations, "seed": args.seed,
              "cycles_per_iteration": args.cycles_per_iteration, "episode_cycles": args.episode_cycles,
              "updates_per_iteration": 20, "init_candidates": 1}
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        daemon.runner.add_listeners(tick=on_tick)
        c.post("/api/enable").raise_for_status()
        started = c.post("/api/train", json=params)
        started.raise_for_status()
        run = _wait(c, started.json()["run_id"])
        daemon.runner.remove_listeners(tick=on_tick)
    return {"mode": "train", "core": not args.in_process, "slow_fsync_ms": args.slow_fsync_ms, "status": run["status"],
            **session_boundaries(ticks, Path(run["run_dir"])), "load": _load()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20)
    parser.add_argument("--period", type=float, default=0.5, help="cycle period (s)")
    parser.add_argument("--train", action="store_true", help="a training run instead of a play run")
    parser.add_argument("--fit", action="store_true", help="a coarse-model fit instead of a play run")
    parser.add_argument("--goal", action="store_true", help="a goal run instead of a play run")
    parser.add_argument("--in-process", action="store_true", help="--train on the daemon's own loop")
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--cycles-per-iteration", type=int, default=6)
    parser.add_argument("--episode-cycles", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--slow-fsync-ms", type=float, default=0.0, help="--train: each cycle's fsync this much slower")
    args = parser.parse_args()
    print(json.dumps(train(args) if args.train else play(args)))


if __name__ == "__main__":
    main()
