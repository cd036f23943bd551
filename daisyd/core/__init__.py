"""The control core: the robot's control loop in a process of its own (``[daemon] control_process``, the default).

The core process (:mod:`daisyd.core.process`, ``python -m daisyd.core``) owns the backend (the simulator,
or the hardware with its bus, tracker and safety layer) and runs :class:`daisyd.control.ControlLoop` at
the loop rate through :class:`daisyd.daemon.loop.LoopRunner`, its thread under ``SCHED_FIFO`` where
permitted; the daemon process (API, jobs, planner, learning, storage, telemetry) stays at normal
priority. The daemon talks to it through :class:`CoreClient`, which offers the daemon what the
in-process :class:`~daisyd.daemon.loop.LoopRunner` does, so the jobs, the API and the telemetry use it
unchanged.

The two talk over one Unix socket (``DATA_DIR/core.sock``; ``multiprocessing.connection``, the daemon's
token as its key), in order, both ways:

* daemon -> core: a heartbeat every :data:`HEARTBEAT_S`; commands (enable, disable, e-stop, reset the
  e-stop, start or abort a cycle, hold here, the simulator's resets and placements), each answered;
  the next cycle, queued ahead (one slot: the core starts it at the boundary without waiting).
* core -> daemon: every tick's :class:`~daisyd.control.Telemetry`, every finished
  :class:`~daisyd.control.CycleRecord`, the loop's statistics four times a second, its events and faults.
  A learning sample is pickled once, at the tick that took it: its tick's message carries those bytes,
  and so does its cycle's record (the record pickled whole at its end, 100 samples, took 5-13 ms of the
  loop's thread).

The daemon's side asks the job's scheduler for the next cycle the moment a cycle's record arrives
(within a tick of the cycle's end), and every tick while the robot stands, as the in-process loop does.
If no cycle is queued when one ends, the core holds the joints (stands).

If the daemon's process is seen dying (its main thread's ``/proc`` stat, read by the loop's thread after
every tick: a SIGKILL pending or the kernel's exit under way, within a millisecond of the kill, where the
connection of a killed daemon that imported torch closes only 50-70 ms later, once the kernel has torn
the process down), its connection closes, or no message came for ``[daemon] core_timeout_ms``
(500 ms), the core cuts the cycle short and holds the joints where they are (the robot stands), refuses
cycles until a daemon is attached and fed again, and reports once, to the daemon that attaches next (or
to the same one when its feed comes back), when and why it stood and how the body's height went
(``core_held`` event). A restarted daemon attaches to the running core: the robot never stopped being
controlled. A core no daemon attached to for :data:`ORPHAN_EXIT_S` stops the motors and exits.
"""

from __future__ import annotations

from daisyd.core.client import CoreClient
from daisyd.core.wire import HEARTBEAT_S, ORPHAN_EXIT_S

__all__ = ["HEARTBEAT_S", "ORPHAN_EXIT_S", "CoreClient"]
