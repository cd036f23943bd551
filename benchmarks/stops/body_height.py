"""The body's height through each kind of stop, on the emulated Daisy over python-can virtual buses.

    .venv/bin/python benchmarks/stops/body_height.py            # one JSON line per stop
    .venv/bin/python benchmarks/stops/body_height.py --seconds 6

Each run starts a fresh emulated robot (its motors out of motor mode give no torque, only their
gearboxes' back-drive friction), enables it, stands it for one second on zero velocity, then stops it:

* ``estop``: the configured stop (``emulated.toml``'s ``[hardware.stop]``: hold, stand-down, motors off);
* ``estop_held``: the same without ``exit_motor_mode`` (the hold kept);
* ``damping_only``: the hold with ``kp = 0`` (the Mini Cheetah's damping mode), kept;
* ``exit_at_once``: the stop the hardware backend made before: zero velocity, then out of motor mode at once.

It prints, per stop, the true body height (m) before the first enable, standing, and at emulated times
after the stop; the fastest the body went down (m/s, over 20 ms); and the phases the stop went through.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import replace
from functools import partial

import numpy as np

from daisyd import robot
from daisyd.drivers.config import CONFIG_DIR, HardwareConfig, load_config, with_channels
from daisyd.drivers.emulator import EmulatedDaisy
from daisyd.drivers.hardware import HardwareBackend
from daisyd.drivers.motors import MotorArray
from daisyd.drivers.tracker import UdpPoseTracker

STOPS = ("estop", "estop_held", "damping_only", "exit_at_once")
AT_S = (0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0)


def _config(kind: str) -> HardwareConfig:
    cfg = with_channels(load_config(CONFIG_DIR / "emulated.toml"), f"-bench-stops-{kind}")
    cfg = replace(cfg, rate_hz=100.0, watchdog=replace(cfg.watchdog, reply_timeout_s=0.008))
    if kind == "estop_held":
        cfg = replace(cfg, stop=replace(cfg.stop, exit_motor_mode=False))
    if kind == "damping_only":
        cfg = replace(cfg, stop=replace(cfg.stop, kp=0.0, exit_motor_mode=False))
    return cfg


def measure(kind: str, seconds: float) -> dict[str, object]:
    cfg = _config(kind)
    emu = EmulatedDaisy(cfg, tracker_port=None)
    out: dict[str, object] = {"stop": kind, "before_enable_m": round(emu.true_pose().z, 4)}
    samples: list[tuple[float, float]] = []
    phases: list[str] = []
    # The same protocol for both: stand a second, then the stop, then read on (emulated time passes
    # only as the host exchanges frames) for ``seconds``.
    zero = np.zeros(robot.N_JOINTS)
    device: MotorArray | HardwareBackend
    hold: Callable[[], object]
    stop: Callable[[], object]
    poll: Callable[[], object]
    phase: Callable[[], str] | None = None
    try:
        if kind == "exit_at_once":
            arr = MotorArray(cfg)
            device, hold, stop, poll = arr, partial(arr.command, zero), arr.disable, arr.query
        else:
            backend = HardwareBackend(cfg, tracker=UdpPoseTracker("127.0.0.1", 0, cfg.tracker.stale_s))
            device, hold, stop = backend, partial(backend.write, zero), partial(backend.estop, "benchmark")
            poll = backend.read  # the keeper commands the stop every tick; reading samples it
            phase = partial(getattr, backend, "stop_phase")
        try:
            device.enable()
            for _ in range(int(cfg.rate_hz)):
                hold()
            out["standing_m"] = round(emu.true_pose().z, 4)
            t0 = emu.t
            samples.append((0.0, emu.true_pose().z))
            stop()
            while emu.t - t0 < seconds:
                poll()
                samples.append((emu.t - t0, emu.true_pose().z))
                if phase is not None and (not phases or phases[-1] != phase()):
                    phases.append(phase())
        finally:
            device.close()
    finally:
        emu.close()
    for at in AT_S:
        if at <= seconds:
            out[f"z_at_{at:g}s_m"] = round(next(z for t, z in samples if t >= at - 1e-9), 4)
    fastest, (ta, za) = 0.0, samples[0]
    for t, z in samples[1:]:
        if t - ta >= 0.02:
            fastest, ta, za = max(fastest, (za - z) / (t - ta)), t, z
    out["fastest_fall_m_s"] = round(fastest, 3)
    if phases:
        out["phases"] = phases
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0, help="emulated seconds after the stop (default 5)")
    ap.add_argument("--stops", nargs="*", choices=STOPS, default=list(STOPS))
    args = ap.parse_args()
    for kind in args.stops:
        print(json.dumps(measure(kind, args.seconds)), flush=True)


if __name__ == "__main__":
    main()
