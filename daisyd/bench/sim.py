"""``daisyd bench sim``: PyBullet backend throughput at 240 Hz, all 18 joints commanded and the state
read every step.

Prints ``steps_per_s`` and ``realtime_factor`` (wall clock), and ``cpu_steps_per_s`` (per second of the
process's CPU time); with ``--record``, also the recording process's CPU per step
(``recording_process_cpu_us_per_step``, not in ``cpu_steps_per_s``)."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from daisyd.gaits import tripod_forward
from daisyd.safety import command_law


def run(seconds: float = 20.0, rate_hz: float = 240.0, period_s: float = 1.0,
        record: str | None = None) -> dict[str, Any]:
    """Step the simulated robot for ``seconds`` of simulated time, reading the state and commanding all
    18 joints through the command law every step while it walks the tripod gait (so that contacts
    change as they do in use). Returns steps per wall-clock second and the real-time factor.

    ``record``: an MCAP file each step's state goes to (:meth:`daisyd.recording.Recorder.on_step`, what the
    control loop's listener sends, without the loop's Telemetry object, which this loop has no other use
    for), its writing included in the time: the file is finished before the clock stops."""
    import resource

    from daisyd.sim.backend import PyBulletBackend

    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    backend = PyBulletBackend(rate_hz=rate_hz, physics_hz=rate_hz)
    recorder = None
    if record is not None:
        from daisyd.recording import Recorder

        recorder = Recorder()
        recorder.open_file(record, {"kind": "bench sim"})
    try:
        backend.enable()
        ticks_per_cycle = int(round(period_s * rate_hz))
        q_table, dq_table = tripod_forward().evaluate(np.arange(ticks_per_cycle) / ticks_per_cycle, backend.read().q)
        qd_ff = dq_table / period_s
        steps = int(seconds * rate_hz)
        start, cpu_start = time.perf_counter(), time.process_time()
        for i in range(steps):
            state = backend.read()
            k = i % ticks_per_cycle
            command = command_law(q_table[k], state.q, state.qd, qd_ff[k])
            backend.write(command)
            if recorder is not None:
                recorder.on_step(i, state, command, q_table[k], "tripod", k / ticks_per_cycle)
        messages = recorder.close_file(record) if recorder is not None and record is not None else 0
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    finally:
        backend.close()
        if recorder is not None:
            recorder.close()
    sps = steps / wall
    # Per second of this process's own CPU time too: on a shared machine that one moves less with the load.
    figures: dict[str, Any] = {"steps_per_s": round(sps, 1), "realtime_factor": round(sps / rate_hz, 2),
                               "cpu_steps_per_s": round(steps / cpu, 1)}
    if record is not None:
        # The recording process's CPU (reaped by the recorder's close), beside this process's.
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        writer_cpu = after.ru_utime + after.ru_stime - children.ru_utime - children.ru_stime
        figures.update({"recorded_messages": messages, "recording": record,
                        "recording_process_cpu_us_per_step": round(1e6 * writer_cpu / steps, 1)})
    return figures


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("sim", help="simulated Daisy steps per second at 240 Hz")
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds to run (default 20)")
    parser.add_argument("--record", metavar="FILE.mcap", default=None,
                        help="record every step's state into an MCAP file meanwhile (the record extra)")
    parser.add_argument("--json", action="store_true", help="print only the JSON figures")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    figures = run(args.seconds, record=args.record)
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"PyBullet backend at 240 Hz: {figures['steps_per_s']:.0f} steps/s "
              f"({figures['realtime_factor']:.1f}x real time)")
    return 0
