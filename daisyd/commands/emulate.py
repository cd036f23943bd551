"""``daisyd emulate``: an emulated Daisy on the CAN bus (PyBullet physics behind the MIT protocol, the
tracker as a UDP pose stream).

Between processes (the buses of the configuration, e.g. ``udp_multicast``)::

    daisyd emulate --config daisyd/drivers/configs/emulated-multicast.toml [--fault dead:front_left_elbow@5]

serves until interrupted (or for ``--seconds``); a daemon in another process drives it with
``daisyd serve --backend hardware --config`` the same file.

In one process (``--drive``): the emulator on in-process ``virtual`` buses and the hardware backend
on top, walking the reference tripod gait for ``--seconds`` at the configuration's rate, paced by
:class:`daisyd.clock.Pacer`; prints distance, exchange and fault figures (``--json`` for JSON only).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from dataclasses import replace
from types import FrameType

from daisyd.cliargs import parsed_by
from daisyd.drivers.config import CONFIG_DIR, HardwareConfig, load_config, with_channels
from daisyd.drivers.emulator import parse_fault


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("emulate", help="an emulated Daisy on the CAN bus (protocol + PyBullet + tracker)",
                            description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--config", default=None,
                        help="hardware configuration (TOML with a [hardware] table; default: emulated.toml with "
                             "--drive, emulated-multicast.toml without)")
    parser.add_argument("--fault", action="append", default=[], metavar="SPEC", type=parsed_by(parse_fault),
                        help="inject a fault: KIND[:TARGET][=VALUE][@AT_S][+DURATION_S]; kinds: drop, late, dead, "
                             "bus_off, tracking_loss, noise, pose_noise (repeatable)")
    parser.add_argument("--seconds", type=float, default=math.inf,
                        help="stop after this many seconds (default: until interrupted; 10 with --drive)")
    parser.add_argument("--drive", action="store_true",
                        help="drive it in this process with the hardware backend (virtual buses only)")
    parser.add_argument("--tracker-port", type=int, default=None,
                        help="UDP port the pose stream goes to (default: the configuration's tracker port)")
    parser.add_argument("--kinematic", action="store_true",
                        help="no physics: each joint follows its velocity command exactly (for protocol benchmarks)")
    parser.add_argument("--json", action="store_true", help="print only JSON figures")
    parser.set_defaults(func=_main)




def _main(args: argparse.Namespace) -> int:
    if not (args.seconds > 0):
        raise ValueError(f"--seconds must be > 0, got {args.seconds}")
    if args.tracker_port is not None and not 0 < args.tracker_port < 65536:
        raise ValueError(f"--tracker-port out of range: {args.tracker_port}")
    if args.config is None:
        args.config = str(CONFIG_DIR / ("emulated.toml" if args.drive else "emulated-multicast.toml"))
    cfg = load_config(args.config)
    if args.drive:
        return _drive(args, cfg)
    if any(b.interface == "virtual" for b in cfg.buses):
        raise ValueError("virtual buses exist inside one process only: use --drive, or a configuration with "
                         "udp_multicast or socketcan buses (e.g. daisyd/drivers/configs/emulated-multicast.toml)")
    from daisyd.drivers.emulator import EmulatedDaisy

    port = cfg.tracker.port if args.tracker_port is None else args.tracker_port
    stop = {"now": False}

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, _stop)
    emu = EmulatedDaisy(cfg, faults=tuple(args.fault), tracker_port=port, physics=not args.kinematic)
    cpu0 = time.process_time()
    buses = ", ".join(f"{b.name}={b.interface}:{b.channel}" for b in cfg.buses)
    if not args.json:
        print(f"daisyd emulate: {len(emu.motors)} motors on {buses}; poses to "
              f"{cfg.tracker.host}:{port}; {len(args.fault)} fault(s)", flush=True)
    start = time.monotonic()
    try:
        while not stop["now"] and time.monotonic() - start < args.seconds:
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        figures = {"frames_received": emu.frames_received, "replies_sent": emu.replies_sent,
                   "replies_dropped": emu.replies_dropped, "ticks": emu.steps, "emulated_s": round(emu.t, 3),
                   "distance_m": round(math.hypot(emu.true_pose().x, emu.true_pose().y), 3),
                   "cpu_s": round(time.process_time() - cpu0, 3)}
        emu.close()
    print(json.dumps(figures) if args.json else f"daisyd emulate: {figures}")
    return 0


def _drive(args: argparse.Namespace, cfg: HardwareConfig) -> int:
    import numpy as np

    from daisyd.backend import BackendInactive
    from daisyd.clock import Pacer
    from daisyd.control import ControlLoop, CycleRequest
    from daisyd.defaults import TEST_PERIOD_S
    from daisyd.drivers.emulator import EmulatedDaisy
    from daisyd.drivers.hardware import HardwareBackend
    from daisyd.drivers.tracker import UdpPoseTracker
    from daisyd.gaits import tripod_forward

    if any(b.interface != "virtual" for b in cfg.buses):
        raise ValueError("--drive runs both sides in this process: every bus must be on the 'virtual' interface")
    seconds = 10.0 if math.isinf(args.seconds) else args.seconds
    cfg = replace(with_channels(cfg, f"-drive-{time.monotonic_ns()}"), emulator=None)
    tracker = UdpPoseTracker(cfg.tracker.host, 0 if args.tracker_port is None else args.tracker_port,
                             cfg.tracker.stale_s)
    emu = EmulatedDaisy(cfg, load_config(args.config).emulator, faults=tuple(args.fault),
                        tracker_port=tracker.address[1])
    backend = HardwareBackend(cfg, tracker=tracker, owned=(emu,))
    stopped_by = ""
    try:
        deadline = time.monotonic() + 2.0
        while not backend.read().pose_valid and time.monotonic() < deadline:
            time.sleep(0.01)
        backend.enable()
        start_pose = emu.true_pose()
        loop = ControlLoop(backend)
        pacer = Pacer(cfg.rate_hz)
        ticks = int(seconds * cfg.rate_hz)
        for _ in range(ticks):
            if loop.active_name in ("idle", "hold"):
                loop.start(CycleRequest("forward", tripod_forward(), TEST_PERIOD_S))
            pacer.wait()
            try:
                if not backend.enabled:
                    raise BackendInactive("tripped")
                loop.tick()
            except BackendInactive:
                stopped_by = "trip: " + ", ".join(backend.read().faults or ("see events",))
                break
        end_pose = emu.true_pose()
        stats = backend.motors.stats
        figures = {
            "seconds": round(seconds, 2), "rate_hz": cfg.rate_hz,
            "distance_m": round(math.hypot(end_pose.x - start_pose.x, end_pose.y - start_pose.y), 3),
            "exchanges": stats.exchanges, "missed_replies": int(stats.missed.sum()),
            "late_replies": int(stats.late.sum()), "faults": list(backend.read().faults),
            "events": sorted(set(backend.events.kinds())), "stopped_by": stopped_by,
            "p99_period_error_ms": round(pacer.stats()["p99_error_ms"], 3),
            "max_joint_speed_sent": round(float(np.abs(backend.last_sent).max()), 3),
        }
    finally:
        backend.close()
    if args.json:
        print(json.dumps(figures))
    else:
        for k, v in figures.items():
            print(f"{k}: {v}")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":  # python -m daisyd.commands.emulate: the command without the whole CLI's imports
    _parser = argparse.ArgumentParser(prog="daisyd")
    register(_parser.add_subparsers())
    _args = _parser.parse_args(["emulate", *sys.argv[1:]])
    sys.exit(_args.func(_args))
