"""``daisyd bench can``: full 18-motor exchanges per second through the motor array, the emulated motors
answering (no physics, so only the protocol, the buses and the array's bookkeeping are measured).

One *exchange* is one round of the whole robot: 18 MIT commands out, 18 replies in, the array's
bookkeeping done (``exchanges_per_s``). ``motor_exchanges_per_s`` counts the same per motor (a command
frame to one motor and its reply: 18 per exchange).

``--emulator process`` (the default): the emulated motors (``daisyd emulate --kinematic``) run in a
process of their own, on python-can ``udp_multicast`` buses (one multicast group and port per bus) inside
a private network namespace (``unshare -n``, loopback up with a multicast route: the only place
multicast works on a machine without a network). ``cpu_ms_per_exchange`` is the host's process alone,
all its threads; ``emulator_cpu_ms_per_exchange`` the emulator's, from its start (an upper bound).
``--emulator thread``: both sides in this one process on ``virtual`` buses, as before; the interpreter's
lock is then shared by the array and the emulator and the CPU time is both sides'.

For scale: one 1 Mbit/s CAN bus carries about 220 exchanges per second, three buses about 660; at
>= 1,000 the software is not what limits the robot.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

#: Set in the environment of the bench's own run inside the network namespace it made.
_INSIDE = "DAISYD_BENCH_CAN_NETNS"


def _measure(arr: Any, seconds: float) -> dict[str, Any]:
    """Command sinusoidal velocities as fast as the array allows for ``seconds``; the host's figures."""
    arr.enable()
    qd = np.zeros(18)
    for _ in range(50):  # warm-up
        arr.command(qd)
    before = arr.stats.exchanges
    missed0 = int(arr.stats.missed.sum())
    foreign0 = sum(arr.stats.foreign.values())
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
    d = np.array(durations) * 1e3
    return {"exchanges_per_s": round(n / wall, 1), "motor_exchanges_per_s": round(18 * n / wall, 1),
            "exchanges": n, "missed_replies": int(arr.stats.missed.sum()) - missed0,
            "p50_exchange_ms": round(float(np.percentile(d, 50)), 3),
            "p99_exchange_ms": round(float(np.percentile(d, 99)), 3),
            "cpu_ms_per_exchange": round(cpu / n * 1e3, 3),
            "foreign_frames": sum(arr.stats.foreign.values()) - foreign0}


def _fast(cfg: Any) -> Any:
    # Not paced, so no tick to fit in: give a reply the time a loaded machine may need.
    return replace(cfg, rate_hz=50.0, watchdog=replace(cfg.watchdog, reply_timeout_s=0.01))


def run_thread(seconds: float = 3.0, config_path: str | None = None, realtime_priority: int = 0) -> dict[str, Any]:
    """Both sides in this process on virtual buses."""
    from daisyd.bench.loop import realtime_scheduling
    from daisyd.drivers.config import CONFIG_DIR, load_config, with_channels
    from daisyd.drivers.emulator import EmulatedDaisy
    from daisyd.drivers.motors import MotorArray

    cfg = load_config(config_path or CONFIG_DIR / "emulated.toml")
    if any(b.interface != "virtual" for b in cfg.buses):
        raise ValueError("--emulator thread runs both sides in this process: every bus must be 'virtual'")
    cfg = _fast(with_channels(cfg, f"-bench-{time.monotonic_ns()}"))
    # Before the emulator's threads start, so that they inherit it (they stand in for the motors' CPUs).
    scheduling = realtime_scheduling(realtime_priority)
    emu = EmulatedDaisy(cfg, physics=False, tracker_port=None)
    arr = MotorArray(cfg)
    try:
        figures = _measure(arr, seconds)
    finally:
        arr.close()
        emu.close()
        if realtime_priority > 0:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return {**figures, "buses": len(cfg.buses), "scheduling": scheduling, "emulator": "thread",
            "interface": "virtual"}


def run_process(seconds: float = 3.0, config_path: str | None = None, realtime_priority: int = 0) -> dict[str, Any]:
    """The emulator in another process over udp_multicast, in a private network namespace (made here
    with ``unshare -n`` unless this process already runs in the one the bench made)."""
    from daisyd.drivers.config import CONFIG_DIR

    config = Path(config_path or CONFIG_DIR / "emulated-multicast.toml").resolve()
    if os.environ.get(_INSIDE) == "1":
        return _inside(seconds, config, realtime_priority)
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            raise RuntimeError(f"--emulator process needs {tool}(8) for a private network namespace "
                               "(or run --emulator thread)")
    # (this module and the emulator's command as modules: without the whole command line's imports)
    inner = [sys.executable, "-m", "daisyd.bench.can", "--json", "--emulator", "process",
             "--seconds", str(seconds), "--config", str(config), "--realtime-priority", str(realtime_priority)]
    script = "ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec " + shlex.join(inner)
    r = subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True,
                       env=dict(os.environ, **{_INSIDE: "1"}), timeout=seconds + 60)
    if r.returncode != 0:
        raise RuntimeError(f"bench can in a network namespace failed (rc {r.returncode}; unshare -n needs "
                           f"CAP_SYS_ADMIN, or run --emulator thread): {r.stderr.strip()[-2000:]}")
    figures: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return figures


def _inside(seconds: float, config: Path, realtime_priority: int) -> dict[str, Any]:
    from daisyd.bench.loop import realtime_scheduling
    from daisyd.drivers.config import load_config
    from daisyd.drivers.motors import MotorArray

    cfg = _fast(load_config(config))
    if any(b.interface == "virtual" for b in cfg.buses):
        raise ValueError("--emulator process needs buses that reach another process (udp_multicast)")
    # Inherited by the emulator's process and by the array's bus threads.
    scheduling = realtime_scheduling(realtime_priority)
    emu = subprocess.Popen([sys.executable, "-m", "daisyd.commands.emulate", "--config", str(config), "--kinematic",
                            "--json", "--seconds", str(seconds + 30)], stdout=subprocess.PIPE, text=True)
    arr = None
    try:
        arr = MotorArray(cfg)
        deadline = time.monotonic() + 20.0
        while not arr.query().fresh.all():  # the emulator is up once every motor answers
            if time.monotonic() > deadline or emu.poll() is not None:
                raise RuntimeError("the emulator in the other process did not answer")
            time.sleep(0.1)
        figures = _measure(arr, seconds)
    finally:
        if arr is not None:
            arr.close()
        emu.send_signal(signal.SIGTERM)
        out, _ = emu.communicate(timeout=10)
    emulated = json.loads(out.strip().splitlines()[-1])
    frames = max(int(emulated["frames_received"]), 1)
    return {**figures, "buses": len(cfg.buses), "scheduling": scheduling, "emulator": "process",
            "interface": "udp_multicast",
            "emulator_cpu_ms_per_exchange": round(float(emulated["cpu_s"]) / (frames / 18) * 1e3, 3)}


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("can", help="18-motor CAN exchanges per second, the emulated motors in another process")
    parser.add_argument("--seconds", type=float, default=3.0, help="how long to measure (default 3)")
    parser.add_argument("--emulator", choices=("process", "thread"), default="process",
                        help="process: the emulator in another process over udp_multicast in a private network "
                             "namespace (default); thread: in this process over virtual buses")
    parser.add_argument("--config", default=None,
                        help="hardware configuration (default: emulated-multicast.toml, or emulated.toml with "
                             "--emulator thread)")
    parser.add_argument("--realtime-priority", type=int, default=10, metavar="N",
                        help="SCHED_FIFO priority for the host's threads (and the emulator's), as daisyd serve's "
                             "loop runs; needs root, else it runs as usual and says so (default 10; 0: off)")
    parser.add_argument("--json", action="store_true", help="print only the JSON figures")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if not args.seconds > 0:
        raise ValueError(f"--seconds must be > 0, got {args.seconds}")
    if not 0 <= args.realtime_priority <= 99:
        raise ValueError("--realtime-priority must be in 0..99")
    run = run_process if args.emulator == "process" else run_thread
    figures = run(args.seconds, args.config, args.realtime_priority)
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"motor array on {figures['buses']} {figures['interface']} buses, emulator in a "
              f"{figures['emulator']}: {figures['exchanges_per_s']:.0f} exchanges/s of 18 motors "
              f"({figures['motor_exchanges_per_s']:.0f} per motor; p50 {figures['p50_exchange_ms']:.2f} ms, "
              f"p99 {figures['p99_exchange_ms']:.2f} ms, {figures['cpu_ms_per_exchange']:.2f} ms host CPU each, "
              f"{figures['missed_replies']} missed)")
    return 0


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="daisyd bench")
    register(_parser.add_subparsers())
    _args = _parser.parse_args(["can", *sys.argv[1:]])
    sys.exit(_args.func(_args))
