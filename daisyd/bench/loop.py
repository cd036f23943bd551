"""``daisyd bench loop``: how steadily the control loop keeps its rate on a backend.

The loop plays the reference tripod gait through :class:`daisyd.control.ControlLoop`, paced by
:class:`daisyd.clock.Pacer`, for ``--seconds``; the figure is the error of each tick's period
against ``1 / rate`` (p50, p99, max, in ms), plus how long a tick's own work takes.

``--backend emulated``: the hardware backend over the emulated Daisy on in-process ``virtual``
buses (both sides in this process: the emulator's threads and PyBullet compete with the loop for
the interpreter and the CPUs, which a real robot's motors do not). ``--backend sim``: the PyBullet
backend. ``--realtime-priority N``: SCHED_FIFO for the loop and the backend's threads, as the
daemon's ``realtime_priority`` gives its loop; on a shared machine this is what keeps the period.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace

import numpy as np

from daisyd.backend import Backend


def _emulated(rate_hz: float) -> Backend:
    from daisyd.drivers.config import CONFIG_DIR, load_config, with_channels
    from daisyd.drivers.hardware import emulated_backend

    cfg = with_channels(load_config(CONFIG_DIR / "emulated.toml"), f"-bench-loop-{time.monotonic_ns()}")
    # The reply deadline stays inside one tick whatever the rate.
    reply = min(cfg.watchdog.reply_timeout_s, 0.8 / rate_hz)
    return emulated_backend(replace(cfg, rate_hz=rate_hz, watchdog=replace(cfg.watchdog, reply_timeout_s=reply)))


def realtime_scheduling(priority: int) -> str:
    """Put the calling (loop) thread on SCHED_FIFO, as ``daisyd serve`` does with ``realtime_priority``."""
    if priority <= 0:
        return "other"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as e:
        return f"other (SCHED_FIFO refused: {e})"
    return f"fifo {priority}"


def run(backend_kind: str = "emulated", rate_hz: float = 200.0, seconds: float = 10.0,
        switch_interval_s: float | None = None, realtime_priority: int = 0) -> dict[str, float]:
    from daisyd.clock import Pacer
    from daisyd.control import ControlLoop, CycleRequest
    from daisyd.defaults import TEST_PERIOD_S
    from daisyd.gaits import tripod_forward

    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    # Set before the backend exists, so that its threads inherit it: with the emulated backend those are
    # the emulator's, which stand in for the motors' own processors, and the hardware backend's keeper.
    scheduling = realtime_scheduling(realtime_priority)
    if backend_kind == "emulated":
        backend = _emulated(rate_hz)
    elif backend_kind == "sim":
        from daisyd.sim.backend import PyBulletBackend

        substeps = max(1, int(np.ceil(240.0 / rate_hz - 1e-9)))
        backend = PyBulletBackend(rate_hz=rate_hz, physics_hz=rate_hz * substeps)
    else:
        raise ValueError(f"unknown backend {backend_kind!r}: emulated or sim")
    try:
        backend.enable()
        loop = ControlLoop(backend)
        pacer = Pacer(rate_hz, window=int(seconds * rate_hz) + 10)
        work: list[float] = []
        start_pose = backend.read().pose
        for _ in range(int(seconds * rate_hz)):
            if loop.active_name in ("idle", "hold"):
                loop.start(CycleRequest("forward", tripod_forward(), TEST_PERIOD_S))
            pacer.wait()
            t0 = time.perf_counter()
            loop.tick()
            work.append(time.perf_counter() - t0)
        end_pose = backend.read().pose
        motors = getattr(backend, "motors", None)
        missed = int(motors.stats.missed.sum()) if motors is not None else 0
        faults = list(backend.read().faults)
    finally:
        if realtime_priority > 0:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        backend.close()
    stats = pacer.stats()
    w = np.array(work) * 1e3
    return {"p99_period_error_ms": round(stats["p99_error_ms"], 3), "p50_period_error_ms": round(stats["p50_error_ms"], 3),
            "max_period_error_ms": round(stats["max_error_ms"], 3), "mean_period_ms": round(stats["mean_period_ms"], 3),
            "overruns": int(stats["overruns"]), "ticks": int(stats["ticks"]), "rate_hz": rate_hz,
            "p50_tick_work_ms": round(float(np.percentile(w, 50)), 3),
            "p99_tick_work_ms": round(float(np.percentile(w, 99)), 3),
            "distance_m": round(float(np.hypot(end_pose.x - start_pose.x, end_pose.y - start_pose.y)), 3),
            "missed_replies": missed, "faults": faults, "scheduling": scheduling}  # type: ignore[dict-item]


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("loop", help="control-loop period error at a fixed rate (emulated hardware or sim)")
    parser.add_argument("--backend", choices=("emulated", "sim"), default="emulated",
                        help="emulated: hardware backend over the emulated Daisy (default); sim: PyBullet")
    parser.add_argument("--rate", type=float, default=200.0, help="loop rate in Hz (default 200)")
    parser.add_argument("--seconds", type=float, default=10.0, help="how long to run (default 10)")
    parser.add_argument("--switch-interval", type=float, default=None, metavar="S",
                        help="set the interpreter's thread switch interval (s) first (default: leave it, 0.005)")
    parser.add_argument("--realtime-priority", type=int, default=10, metavar="N",
                        help="run the loop SCHED_FIFO at priority N, as daisyd serve does by default, and the "
                             "backend's threads (the emulator's too) with it; needs root, else it runs as usual "
                             "and says so (default 10; 0: off)")
    parser.add_argument("--json", action="store_true", help="print only the JSON figures")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if not args.rate > 0 or not args.seconds > 0:
        raise ValueError("--rate and --seconds must be > 0")
    if args.switch_interval is not None and not args.switch_interval > 0:
        raise ValueError("--switch-interval must be > 0")
    if not 0 <= args.realtime_priority <= 99:
        raise ValueError("--realtime-priority must be in 0..99")
    figures = run(args.backend, args.rate, args.seconds, args.switch_interval, args.realtime_priority)
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"{args.backend} backend at {args.rate:g} Hz: period error p50 {figures['p50_period_error_ms']:.3f} ms, "
              f"p99 {figures['p99_period_error_ms']:.3f} ms, max {figures['max_period_error_ms']:.3f} ms; tick work "
              f"p50 {figures['p50_tick_work_ms']:.2f} ms, p99 {figures['p99_tick_work_ms']:.2f} ms; "
              f"walked {figures['distance_m']:.2f} m")
    return 0
