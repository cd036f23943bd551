"""The turns between a training run's loop side and its worker (daisyd.daemon.jobs.handoff), and the
session's cycles handed out ahead (daisyd.learning.train.TrainingSession.next_request(ahead=True)),
on the real simulator, in lockstep: the test plays the worker between the loop's ticks."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from daisyd.control import ControlLoop, CycleRecord, Telemetry
from daisyd.daemon.jobs import SessionHandoff
from daisyd.learning.sac import SACConfig
from daisyd.learning.train import TrainingConfig, TrainingSession
from daisyd.sim.backend import PyBulletBackend

torch.set_num_threads(1)

#: Four cycles of 20 samples an iteration, two an episode, 0.25 s each at 100 Hz.
CONFIG = TrainingConfig(iterations=1, cycles_per_iteration=4, samples_per_cycle=20, train_period_s=0.25,
                        episode_cycles=2, updates_per_iteration=5, validation_cycles=0,
                        sac=SACConfig(q_hidden=16, batch_size=16, kl_weight=1.0))


@pytest.fixture
def backend() -> Iterator[PyBulletBackend]:
    b = PyBulletBackend(rate_hz=100.0, physics_hz=200.0)
    b.enable()
    try:
        yield b
    finally:
        b.close()


def test_a_second_cycle_is_handed_out_while_one_plays_never_past_a_boundary(tmp_path: Path,
                                                                             backend: PyBulletBackend) -> None:
    session = TrainingSession(tmp_path / "run", CONFIG)
    try:
        loop = ControlLoop(backend)
        session.attach(loop)
        session.start_episode()
        first = session.next_request(ahead=True)
        second = session.next_request(ahead=True)
        assert first is not None and second is not None and first.tag != second.tag
        # The two end the episode (two cycles each): nothing after them, ahead or not.
        assert session.next_request(ahead=True) is None and session.next_request() is None
        loop.play(first)
        assert session.next_request(ahead=True) is None and not session.episode_over
        loop.play(second)
        assert session.episode_over and not session.busy and session.overrun() == []
        session.start_episode()
        # The next episode's first is cut short (a stop, a fault): the episode ends early, and the one
        # handed out ahead of it is overrun.
        cut = session.next_request(ahead=True)
        ahead = session.next_request(ahead=True)
        assert cut is not None and ahead is not None
        loop.start(cut)
        for _ in range(5):
            loop.tick()
        record = loop.abort()
        assert record is not None and not record.complete
        assert session.episode_over and session.overrun() == [ahead.tag]
        # Played all the same (too late to cut), it is stored, and counted nowhere.
        counted = session.cycles_in_iteration
        stored = session.samples
        loop.play(ahead)
        assert session.samples == stored + CONFIG.samples_per_cycle
        assert session.cycles_in_iteration == counted and not session.busy
        # Not played: taken back, nothing of it stored.
        session.start_episode()
        last = session.next_request(ahead=True)
        spare = session.next_request(ahead=True)
        assert last is not None and spare is not None
        loop.start(last)
        loop.tick()
        loop.abort()
        assert session.overrun() == [spare.tag] and session.forget_unstarted() == 1
        assert not session.busy and session.overrun() == []
        # A cycle whose end never comes (its record lost): closed on the samples it has, none lost.
        session.start_episode()
        lost = session.next_request(ahead=True)
        assert lost is not None
        stored = session.samples
        loop.start(lost)
        for _ in range(6):
            loop.tick()
        loop.tick_listeners.remove(session.on_tick)  # the driver loses the rest of it
        loop.cycle_listeners.remove(session.on_cycle)
        loop.abort()
        taken = session.samples - stored
        assert taken >= 3 and session.in_flight and session.close_unended() == 1
        assert not session.busy and session.episode_over and session.samples == stored + taken
    finally:
        session.close()


def test_the_next_cycle_plays_at_the_boundary_while_the_worker_stores_the_last(tmp_path: Path,
                                                                               backend: PyBulletBackend) -> None:
    session = TrainingSession(tmp_path / "run", CONFIG)
    turn = SessionHandoff(session)
    ticks: list[Telemetry] = []
    loop = ControlLoop(backend, scheduler=lambda _last: turn.next_request())
    loop.tick_listeners.extend([turn.on_tick, ticks.append])
    loop.cycle_listeners.append(turn.cycle_ended)
    try:
        session.start_episode()
        while not turn.workers_turn:
            loop.tick()  # the first cycle plays; the loop's side asks the session for the next meanwhile
        tags = [t.cycle_tag for t in ticks]
        first = tags[0]
        assert first and set(tags) == {first} and session.busy
        # The worker has not stored the first cycle yet; the second plays from the next tick all the same,
        # its samples committed as they come while the worker is not inside the session.
        for _ in range(10):
            loop.tick()
        second = ticks[-1].cycle_tag
        assert second not in ("", first) and ticks[-11].cycle_tag == first
        assert session.samples > CONFIG.samples_per_cycle
        # The worker inside the session (its lock held): the loop's side does not wait for it, the samples
        # wait on the queue, and are committed at the first tick after the worker is out.
        inside, out = threading.Event(), threading.Event()

        def worker_inside() -> None:
            with session._lock:
                inside.set()
                out.wait(10.0)

        worker = threading.Thread(target=worker_inside)
        worker.start()
        inside.wait(5.0)
        stored = session.samples
        started = time.perf_counter()
        for _ in range(6):
            loop.tick()
        assert time.perf_counter() - started < 1.0
        waiting = sum(t.sample is not None for t in ticks[-6:])
        assert waiting >= 3 and session.samples == stored
        out.set()
        worker.join(5.0)
        loop.tick()
        assert session.samples == stored + waiting + (ticks[-1].sample is not None)  # the tick's own, if it took one
        # The worker: stores the first cycle and the second's samples so far, and gives the turn back.
        records = turn.ended_cycles(timeout=0.0)
        assert [r.tag for r in records] == [first]
        turn.store_ticks()
        for r in records:
            session.on_cycle(r)
        assert session.samples > CONFIG.samples_per_cycle
        assert turn.release() and not turn.workers_turn
        # The second ends the episode: nothing was asked for after it, so the robot holds at its end.
        while not turn.workers_turn:
            loop.tick()
        loop.tick()
        assert ticks[-1].cycle_tag == "" and ticks[-1].primitive == "hold"
        assert not session.episode_over  # the worker has not stored the second yet
        records = turn.ended_cycles(timeout=0.0)
        turn.store_ticks()
        for r in records:
            session.on_cycle(r)
        assert session.episode_over and session.samples == 2 * CONFIG.samples_per_cycle
        # Not a tick was held inside the episode.
        inside = [t.cycle_tag for t in ticks[:ticks.index(ticks[-1]) - 1]]
        assert "" not in inside[:inside.index(second) + 1]
    finally:
        session.close()


def test_release_keeps_the_turn_while_a_cycle_s_end_waits(tmp_path: Path) -> None:
    session = TrainingSession(tmp_path / "run", CONFIG)
    try:
        turn = SessionHandoff(session)
        record = CycleRecord("x", 1.0, None)  # type: ignore[arg-type]
        turn.cycle_ended(record)
        assert turn.workers_turn and not turn.release()  # the worker stores it first
        assert turn.ended_cycles(timeout=0.0) == [record] and turn.release() and not turn.workers_turn
        # A session with nothing to hand out and nothing out (here: its first episode is not started: the
        # worker starts it) gives the turn to the worker.
        assert turn.next_request() is None and turn.workers_turn
        turn.release()
        turn.claim()  # a fault, mid-cycle
        assert turn.workers_turn and turn.next_request() is None
    finally:
        session.close()


def test_the_worker_waits_for_an_ended_cycle_without_holding_the_loop_side(tmp_path: Path) -> None:
    session = TrainingSession(tmp_path / "run", CONFIG)
    try:
        session.start_episode()
        turn = SessionHandoff(session)
        got: list[CycleRecord] = []
        worker = threading.Thread(target=lambda: got.extend(turn.ended_cycles(timeout=5.0)))
        worker.start()
        time.sleep(0.05)
        started = time.perf_counter()
        assert turn.next_request() is not None  # the loop's side is not held by the waiting worker
        a, b = CycleRecord("a", 1.0, None), CycleRecord("b", 1.0, None)  # type: ignore[arg-type]
        turn.cycle_ended(a)
        turn.cycle_ended(b)
        assert time.perf_counter() - started < 0.5
        worker.join(5.0)
        assert got[0] is a and got + turn.ended_cycles(timeout=0.0) == [a, b]
    finally:
        session.close()
