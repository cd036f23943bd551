"""How long a training sample can wait in the daemon's memory: the time the worker spends inside the
session storing a cycle (``TrainingSession.on_cycle`` with its lock held), during which a sample of the
next cycle, played back to back, is queued instead of committed (``daisyd/daemon/jobs/handoff.py``).

Plays ``--cycles`` training cycles of the forward primitive (the simulator's defaults: 100 samples a cycle at
the training period, 1 iteration) in lockstep on the real simulator and times each cycle's storing: inside
the lock (``on_cycle`` less its fsync, which comes after the lock is let go) and the fsync alone. Prints one
JSON line: median and max ms of each, and the samples the next cycle takes in the longest time inside the lock.

    .venv/bin/python benchmarks/core/sample_window.py [--cycles 20]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from daisyd import defaults
from daisyd.learning.storage import SampleStore
from daisyd.learning.train import TrainingConfig, TrainingSession, run_lockstep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    fsyncs: list[float] = []
    fsync = SampleStore.fsync

    def timed_fsync(store: SampleStore) -> None:
        t = time.perf_counter()
        fsync(store)
        fsyncs.append(time.perf_counter() - t)

    SampleStore.fsync = timed_fsync  # type: ignore[method-assign]
    config = TrainingConfig(iterations=1, cycles_per_iteration=args.cycles, episode_cycles=args.cycles,
                            updates_per_iteration=0, validation_cycles=0)
    session = TrainingSession(Path(tempfile.mkdtemp(prefix="daisyd-window-")) / "run", replace(config))
    inside: list[float] = []
    on_cycle = session.on_cycle

    def timed_on_cycle(record: object) -> None:
        before = len(fsyncs)
        t = time.perf_counter()
        on_cycle(record)  # type: ignore[arg-type]
        total = time.perf_counter() - t
        inside.append(total - sum(fsyncs[before:]))

    session.on_cycle = timed_on_cycle  # type: ignore[method-assign]
    try:
        run_lockstep(session)
    finally:
        session.close()
    ms = np.array(inside[1:]) * 1e3  # the first includes the store's warm-up
    fs = np.array(fsyncs) * 1e3
    period = config.train_period_s
    per_sample_ms = period / config.samples_per_cycle * 1e3
    print(json.dumps({"cycles": len(inside), "rate_hz": defaults.SIM_RATE_HZ, "train_period_s": period,
                      "inside_lock_ms": {"median": round(float(np.median(ms)), 2), "max": round(float(ms.max()), 2)},
                      "fsync_ms": {"median": round(float(np.median(fs)), 2), "max": round(float(fs.max()), 2)},
                      "samples_in_longest": int(np.ceil(ms.max() / per_sample_ms)),
                      "load": [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]}))


if __name__ == "__main__":
    main()
