"""A stand-in daemon for the control-core tests (not a test module): attaches a CoreClient to the core at
DATA_DIR (starting it), enables the robot and walks the hand-written tripod gait until SIGTERM. It prints
one JSON line when walking (``{"core_pid": ...}``) and one per stand the core reports (``{"held": ...}``)."""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from pathlib import Path

from daisyd.control import CycleRequest
from daisyd.core import CoreClient
from daisyd.daemon.config import load_config
from daisyd.daemon.loop import freeze_heap
from daisyd.gaits import tripod_forward

KEY = b"core-test-key"


def main(data_dir: str) -> None:
    # As the daemon does before it attaches (daisyd.daemon.service.preload_heavy_modules): what it runs with
    # imported (the client's simulator proxy imports the simulator's module) and out of the cyclic
    # collector's reach, so that no import or full collection (100 ms and more: the library imports torch)
    # silences its feed for the 100 ms the core is given below.
    import daisyd.sim.backend  # noqa: F401

    freeze_heap()
    client = CoreClient(load_config(None, data_dir=data_dir, control_process=True, camera_hz=0.0,
                                    core_timeout_ms=100.0), None, KEY)
    client.start()
    client.enable()
    gait = tripod_forward()
    client.scheduler = lambda last: CycleRequest("forward", gait, 1.0)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: done.set())
    while client.control.active_name != "forward":
        time.sleep(0.01)
    print(json.dumps({"core_pid": client.core_pid}), flush=True)
    reported = 0
    while not done.wait(0.02):
        for report in client.held_reports[reported:]:
            print(json.dumps({"held": dataclasses.asdict(report)}), flush=True)
            reported += 1
    client.stop()
    client.close()


if __name__ == "__main__":
    main(str(Path(sys.argv[1])))
