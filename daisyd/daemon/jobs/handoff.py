"""Whose turn it is with a training session: the loop's side or the training job's worker.

A :class:`daisyd.learning.train.TrainingSession` is meant for one thread at a time, and a training run
has two: the *loop's side* (the job's scheduler and its tick and cycle listeners: the loop's thread in
process, the control core client's receiver thread with the core), which must never wait, and the
job's *worker*, which does everything slow (closing each cycle with its rewards and an fsync, the SAC
updates, the episode resets, the walk back, the motors' rests). :class:`SessionHandoff` is the one
place that says which of the two may call into the session now; :class:`~.train.TrainJob` talks to its
session only through it.

Two turns, and who moves between them::

    LOOP    the loop's side hands out the session's cycles (SessionHandoff.next_request) and commits its
            samples (SessionHandoff.on_tick); the worker does not call into the session.
      |  the loop's side: the session has no cycle to give (an update, an episode reset, the end is due:
      |  next_request returned None), or one of its cycles ended (cycle_ended: the record goes to the
      v  worker); the worker: a fault stopped the motors (claim)
    WORKER  the worker is inside the session (ended_cycles, then whatever is due); the loop's side
            hands out no cycle of it and passes it no tick (the robot stands: the core, or the loop,
            holds the joints while no cycle is queued).
      |  the worker, only: nothing is due any more (release)
      v
    LOOP

The loop's side never takes a lock the worker holds: it reads one flag (a :class:`threading.Event`) and
puts records on a queue. A sample taken on a cycle's last tick while the turn is already the worker's is
not lost: it is in the cycle's record, which the worker stores.
"""

from __future__ import annotations

import queue
import threading
from typing import Any

from daisyd.control import CycleRecord, CycleRequest, Telemetry


class SessionHandoff:
    """The turn (see the module docstring) over ``session``, set later (``session`` None: no session
    yet, the loop's side hands out nothing). Starts on the loop's turn."""

    def __init__(self, session: Any = None):
        self.session = session
        self._worker = threading.Event()
        self._cycles: queue.SimpleQueue[CycleRecord] = queue.SimpleQueue()

    @property
    def workers_turn(self) -> bool:
        return self._worker.is_set()

    # -- the loop's side (never waits) ---------------------------------------------------------------
    def next_request(self) -> CycleRequest | None:
        """The session's next cycle on the loop's turn, else None. A session with nothing to hand out
        gives the turn to the worker, which sees to what is due."""
        session = self.session
        if session is None or self._worker.is_set():
            return None
        request: CycleRequest | None = session.next_request()
        if request is None:
            self._worker.set()
        return request

    def on_tick(self, telemetry: Telemetry) -> None:
        """Commit the tick's sample, on the loop's turn (on the worker's no sample is pending)."""
        session = self.session
        if session is not None and not self._worker.is_set():
            session.on_tick(telemetry)

    def cycle_ended(self, record: CycleRecord) -> None:
        """One of the session's cycles ended (or was cut short): the turn and the record go to the worker."""
        self._worker.set()
        self._cycles.put(record)

    # -- the worker ----------------------------------------------------------------------------------
    def claim(self) -> None:
        """Take the turn without a cycle's end (a fault stopped the motors mid-cycle)."""
        self._worker.set()

    def ended_cycles(self, timeout: float = 0.05) -> list[CycleRecord]:
        """The session's cycles that ended since the last call, oldest first (waits up to ``timeout``
        s for the first; 0: does not wait)."""
        out: list[CycleRecord] = []
        try:
            out.append(self._cycles.get(timeout=timeout) if timeout > 0 else self._cycles.get_nowait())
            while True:
                out.append(self._cycles.get_nowait())
        except queue.Empty:
            pass
        return out

    def release(self) -> None:
        """Give the turn back to the loop's side (the worker: only once nothing is due)."""
        self._worker.clear()
