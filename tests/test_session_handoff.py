"""The turns between a training run's loop side and its worker (daisyd.daemon.jobs.handoff)."""

from __future__ import annotations

import threading
import time
from typing import Any

from daisyd.control import CycleRequest
from daisyd.daemon.jobs import SessionHandoff
from daisyd.gaits import tripod_forward


class FakeSession:
    """Hands out ``cycles`` requests, then None (an update due); records what it was called with."""

    def __init__(self, cycles: int):
        self.left = cycles
        self.ticks: list[Any] = []

    def next_request(self) -> CycleRequest | None:
        if self.left == 0:
            return None
        self.left -= 1
        return CycleRequest("forward", tripod_forward(), 1.0, tag=f"train-{self.left}")

    def on_tick(self, telemetry: Any) -> None:
        self.ticks.append(telemetry)


def test_the_loop_side_hands_out_and_passes_ticks_only_on_its_turn() -> None:
    turn = SessionHandoff()
    assert turn.next_request() is None and not turn.workers_turn  # no session yet: nothing, still the loop's turn
    session = FakeSession(cycles=1)
    turn.session = session
    request = turn.next_request()
    assert request is not None and not turn.workers_turn
    turn.on_tick("tick 1")
    record: Any = object()
    turn.cycle_ended(record)  # the cycle's end gives the worker the turn, with the record
    assert turn.workers_turn
    turn.on_tick("tick 2")  # not passed on: the worker is inside the session
    assert turn.next_request() is None and session.left == 0  # not even asked
    assert session.ticks == ["tick 1"]
    assert turn.ended_cycles(timeout=0.0) == [record] and turn.ended_cycles(timeout=0.0) == []
    turn.release()
    assert not turn.workers_turn
    # A session with nothing to hand out (an update due) gives the turn to the worker.
    assert turn.next_request() is None and turn.workers_turn
    turn.release()
    turn.claim()  # a fault, mid-cycle
    assert turn.workers_turn and turn.next_request() is None


def test_the_worker_waits_for_an_ended_cycle_without_holding_the_loop_side() -> None:
    turn = SessionHandoff(FakeSession(cycles=3))
    got: list[Any] = []
    worker = threading.Thread(target=lambda: got.extend(turn.ended_cycles(timeout=5.0)))
    worker.start()
    time.sleep(0.05)
    started = time.perf_counter()
    assert turn.next_request() is not None  # the loop's side is not held by the waiting worker
    turn.cycle_ended("a")
    turn.cycle_ended("b")
    assert time.perf_counter() - started < 0.5
    worker.join(5.0)
    assert got[0] == "a" and got + turn.ended_cycles(timeout=0.0) == ["a", "b"]
