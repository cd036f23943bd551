"""Either side of ``daisyd bench can --emulator process`` with whatever daisyd is on the path, so that an
older commit's motor array can be measured the same way (``compare.sh``); only the motor array's and the
emulator's public constructors are used.

    python round_trip.py emulator CONFIG SECONDS   # the emulated motors, no physics, no pose stream
    python round_trip.py host CONFIG SECONDS       # the array, as fast as it goes; prints JSON figures
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace

import numpy as np


def emulator(config: str, seconds: float) -> None:
    from daisyd.drivers.config import load_config
    from daisyd.drivers.emulator import EmulatedDaisy

    emu = EmulatedDaisy(load_config(config), physics=False, tracker_port=None)
    time.sleep(seconds)
    emu.close()


def host(config: str, seconds: float) -> None:
    from daisyd.drivers.config import load_config
    from daisyd.drivers.motors import MotorArray

    cfg = load_config(config)
    cfg = replace(cfg, rate_hz=50.0, watchdog=replace(cfg.watchdog, reply_timeout_s=0.01))
    arr = MotorArray(cfg)
    deadline = time.monotonic() + 20.0
    while not arr.query().fresh.all():
        if time.monotonic() > deadline:
            raise SystemExit("the emulator did not answer")
        time.sleep(0.1)
    arr.enable()
    qd = np.zeros(18)
    for _ in range(50):
        arr.command(qd)
    n0, m0 = arr.stats.exchanges, int(arr.stats.missed.sum())
    t0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        arr.command(qd)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = arr.stats.exchanges - n0
    arr.close()
    print(json.dumps({"exchanges_per_s": round(n / wall, 1), "missed_replies": int(arr.stats.missed.sum()) - m0,
                      "cpu_ms_per_exchange": round(cpu / n * 1e3, 3)}))


if __name__ == "__main__":
    role, config, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    {"emulator": emulator, "host": host}[role](config, seconds)
