"""``daisyd bench can``: full 18-motor exchanges per second through the motor array on python-can
``virtual`` buses, the emulated motors answering (no physics, so only the protocol and the buses are
measured). One exchange = 18 MIT commands out, 18 replies in, the array's bookkeeping done.

For scale: one 1 Mbit/s CAN bus carries about 220 such exchanges per second, three buses about 660;
at >= 1,000 the software is not what limits the robot. Both sides run in this one Python process,
so the figure is bounded by python-can's virtual bus (a deep copy and a queue hand-off per frame)
and the interpreter's lock: compare a bare echo responder on the same bus.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import numpy as np


def run(seconds: float = 3.0, config_path: str | None = None, realtime_priority: int = 0) -> dict[str, float]:
    from daisyd.bench.loop import realtime_scheduling
    from daisyd.drivers.config import CONFIG_DIR, load_config, with_channels
    from daisyd.drivers.emulator import EmulatedDaisy
    from daisyd.drivers.motors import MotorArray

    cfg = load_config(config_path or CONFIG_DIR / "emulated.toml")
    if any(b.interface != "virtual" for b in cfg.buses):
        raise ValueError("bench can runs both sides in this process: every bus must be 'virtual'")
    cfg = with_channels(cfg, f"-bench-{time.monotonic_ns()}")
    # Not paced, so no tick to fit in: give a reply the time a loaded machine may need.
    cfg = replace(cfg, rate_hz=50.0, watchdog=replace(cfg.watchdog, reply_timeout_s=0.01))
    # Before the emulator's threads start, so that they inherit it (they stand in for the motors' CPUs).
    scheduling = realtime_scheduling(realtime_priority)
    emu = EmulatedDaisy(cfg, physics=False, tracker_port=None)
    arr = MotorArray(cfg)
    try:
        arr.enable()
        qd = np.zeros(18)
        for _ in range(50):  # warm-up
            arr.command(qd)
        before = arr.stats.exchanges
        missed0 = int(arr.stats.missed.sum())
        durations: list[float] = []
        start = time.perf_counter()
        cpu0 = time.process_time()
        k = 0
        while time.perf_counter() - start < seconds:
            qd[:] = 0.5 * np.sin(0.01 * k)
            t0 = time.perf_counter()
            arr.command(qd)
            durations.append(time.perf_counter() - t0)
            k += 1
        wall = time.perf_counter() - start
        cpu = time.process_time() - cpu0
        n = arr.stats.exchanges - before
        missed = int(arr.stats.missed.sum()) - missed0
    finally:
        arr.close()
        emu.close()
        if realtime_priority > 0:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    d = np.array(durations) * 1e3
    return {"exchanges_per_s": round(n / wall, 1), "exchanges": n, "missed_replies": missed,
            "p50_exchange_ms": round(float(np.percentile(d, 50)), 3),
            "p99_exchange_ms": round(float(np.percentile(d, 99)), 3),
            "cpu_ms_per_exchange": round(cpu / n * 1e3, 3), "buses": len(cfg.buses),
            "scheduling": scheduling}  # type: ignore[dict-item]


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("can", help="18-motor CAN exchanges per second on python-can virtual buses")
    parser.add_argument("--seconds", type=float, default=3.0, help="how long to measure (default 3)")
    parser.add_argument("--config", default=None, help="hardware configuration (default: emulated.toml)")
    parser.add_argument("--realtime-priority", type=int, default=10, metavar="N",
                        help="SCHED_FIFO priority for this process's threads, as daisyd serve's loop runs; needs "
                             "root, else it runs as usual and says so (default 10; 0: off)")
    parser.add_argument("--json", action="store_true", help="print only the JSON figures")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if not args.seconds > 0:
        raise ValueError(f"--seconds must be > 0, got {args.seconds}")
    if not 0 <= args.realtime_priority <= 99:
        raise ValueError("--realtime-priority must be in 0..99")
    figures = run(args.seconds, args.config, args.realtime_priority)
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"motor array on {figures['buses']} virtual buses: {figures['exchanges_per_s']:.0f} exchanges/s "
              f"(p50 {figures['p50_exchange_ms']:.2f} ms, p99 {figures['p99_exchange_ms']:.2f} ms, "
              f"{figures['cpu_ms_per_exchange']:.2f} ms CPU each, {figures['missed_replies']} missed)")
    return 0
