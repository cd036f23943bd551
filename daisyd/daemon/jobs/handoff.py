"""Whose turn it is with a training session: the loop's side or the training job's worker.

A :class:`daisyd.learning.train.TrainingSession` is meant for one thread at a time, and a training run
has two: the *loop's side* (the job's scheduler and its tick and cycle listeners: the loop's thread in
process, the control core client's receiver thread with the core), which must never wait, and the
job's *worker*, which does everything slow (closing each cycle with its rewards and an fsync, the SAC
updates, the episode resets, the walk back, the motors' rests). :class:`SessionHandoff` is the one
place that says which of the two may call into the session now; :class:`~.train.TrainJob` talks to its
session only through it.

Two turns, and who moves between them::

    LOOP    the loop's side hands out the session's cycles (SessionHandoff.next_request), asks the
            session for the one after the cycle playing (the spare), and commits samples
            (SessionHandoff.on_tick); the worker does not call into the session.
      |  the loop's side: the session has no cycle to give and none is out (an update, an episode
      |  reset, the end is due: the worker sees to it), or one of its cycles ended (cycle_ended: the
      v  record goes to the worker); the worker: a fault stopped the motors (claim)
    WORKER  the worker is inside the session (ended_cycles, store_ticks, then whatever is due); the
            loop's side hands out the spare if there is one (asked for before: the next cycle plays at
            the boundary), else nothing (the robot stands: the core, or the loop, holds the joints). It
            calls into the session only to commit a sample, and only while the worker is not inside it
            at that instant (its lock taken without waiting); otherwise the sample waits on a queue for
            whoever is inside next.
      |  the worker, only: nothing is due any more and no cycle's end waits (release)
      v
    LOOP

The loop's side never waits for a lock the worker holds for longer than a few bytecodes: it reads one
flag, puts records and ticks on queues, and tries the session's lock without waiting. A sample that
waits on the queue is in memory only until then (the worker stores a cycle's transitions with the lock
held, a few milliseconds, and fsyncs them after letting go of it); it is in its cycle's record too.
"""

from __future__ import annotations

import collections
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
        #: Guards the turn's moves against a record arriving at the same time (held for a few bytecodes).
        self._moves = threading.Lock()
        self._cycles: queue.SimpleQueue[CycleRecord] = queue.SimpleQueue()
        #: Ticks with a sample of the session's, taken on the worker's turn, oldest first.
        self._ticks: queue.SimpleQueue[Telemetry] = queue.SimpleQueue()
        #: The session's next cycle, asked for on the loop's turn while one plays (at most one).
        self._spare: collections.deque[CycleRequest] = collections.deque(maxlen=1)

    @property
    def workers_turn(self) -> bool:
        return self._worker.is_set()

    # -- the loop's side (never waits) ---------------------------------------------------------------
    def next_request(self) -> CycleRequest | None:
        """The session's next cycle: the spare, whoever's turn it is; else, on the loop's turn, one
        the session hands out now (a second while one plays), else None. A session with nothing to hand
        out and nothing out gives the turn to the worker, which sees to what is due."""
        spare = self.take_spare()
        if spare is not None:
            return spare
        session = self.session
        if session is None or self._worker.is_set():
            return None
        self._store_ticks(session)
        request: CycleRequest | None = session.next_request(ahead=True)
        if request is None and not session.busy:
            self._worker.set()
        return request

    def on_tick(self, telemetry: Telemetry) -> None:
        """Commit the tick's sample (on the worker's turn: unless the worker is inside the session, see
        the module docstring), and while a cycle plays, have the next one ready (the spare)."""
        session = self.session
        if session is None:
            return
        if self._worker.is_set():
            if telemetry.sample is not None and session.holds(telemetry.cycle_tag):
                self._ticks.put(telemetry)
            self._store_ticks(session, wait=False)  # now, unless the worker is inside the session
            return
        self._store_ticks(session)
        session.on_tick(telemetry)
        if not self._spare and session.busy:
            request = session.next_request(ahead=True)
            if request is not None:
                self._spare.append(request)

    def cycle_ended(self, record: CycleRecord) -> None:
        """One of the session's cycles ended (or was cut short): the turn and the record go to the worker."""
        with self._moves:
            self._worker.set()
            self._cycles.put(record)

    def keeps(self, request: CycleRequest) -> bool:
        """``request``, handed out and dropped unplayed (a stand, a stop), is still the session's to play."""
        session = self.session
        return session is not None and session.holds(request.tag)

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

    def store_ticks(self) -> None:
        """Commit the samples queued on the worker's turn (the worker, on its turn)."""
        if self.session is not None:
            self._store_ticks(self.session)

    def take_spare(self) -> CycleRequest | None:
        """The spare, taken (the loop's side: to hand it out; the worker: to take it back before it is
        handed out). None: there is none, or the other side took it."""
        try:
            return self._spare.popleft()
        except IndexError:
            return None

    def release(self) -> bool:
        """Give the turn back to the loop's side (the worker: only once nothing is due). False, the turn
        kept, when a cycle's end came in meanwhile: the worker stores it first."""
        with self._moves:
            if not self._cycles.empty():
                return False
            self._worker.clear()
            return True

    # -- either side, on its turn --------------------------------------------------------------------
    def _store_ticks(self, session: Any, wait: bool = True) -> None:
        if not self._ticks.empty():
            session.on_ticks(self._ticks, wait=wait)
