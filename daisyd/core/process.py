"""The control core's process (``python -m daisyd.core ADDRESS REALTIME_PRIORITY``; the key comes on stdin).

Threads, all under ``SCHED_FIFO`` at the loop's priority where permitted: a thread of this process that
holds the interpreter lock and is preempted by another process, a real-time one among them, would hold
the loop up (a lower priority for them invites exactly that). Besides the loop's (``LoopRunner``): the receiver of the attached
daemon's messages, the executor of its commands, and a watchdog (statistics, the exit of a core left
alone), each brief and rare. The main thread accepts connections; one daemon is attached at a time.

The loop's thread does the sending itself, after each tick: it pickles what waits in the outbox (a
deque other threads append to) and writes it to the socket without waiting (what the kernel does not
take now waits for the next tick), so no other thread of the core needs the interpreter lock per tick;
it reads the queued cycle (one slot) and checks the daemon's feed and its process (:class:`_Peer`). It
never waits for the daemon, a socket or a lock the daemon side can hold. Once the backend is built and
before the loop starts, the core's objects are frozen out of the cyclic collector's reach
(:func:`daisyd.daemon.loop.freeze_heap`): a full collection of them took 125 ms.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import os
import pickle
import queue
import select
import signal
import socket
import struct
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection, Listener
from typing import Any

from daisyd.control import CycleRecord, CycleRequest, Sample, Telemetry
from daisyd.core.wire import (
    FEED_LATE_S,
    HELD_WATCH_S,
    ORPHAN_EXIT_S,
    OUTBOX_MAX,
    STATS_EVERY_S,
    HeldReport,
)
from daisyd.daemon.loop import LoopRunner, freeze_heap, set_thread_scheduling

#: The watchdog thread's period (s): statistics and the exit of a core left alone (the feed is checked
#: every tick, on the loop's thread).
WATCH_S = 0.05
#: Bytes written but not yet taken by the kernel past which ticks are no longer queued (the daemon is
#: not reading: a stall); past 64 times it, the daemon counts as gone.
PENDING_MAX = 1 << 20
#: The simulator's keep-out solids (:class:`daisyd.daemon.obstacles.ObstacleStore`), built by the core
#: between two ticks.
_OBSTACLE_CALLS = ("add_obstacle", "remove_obstacle", "clear_obstacles")
#: The commands still taken from a daemon whose process is dying.
_STOPS = ("estop", "disable", "stop_motors")


class _Peer:
    """The attached daemon's process, as the kernel sees it: its main thread's ``/proc`` stat, read by
    the loop's thread after each tick (one ``pread``, about 6 us).

    A daemon killed with SIGKILL (or dying of any fatal signal) has the signal pending in every thread
    at once and its main thread flagged as exiting within a millisecond, but its socket closes only
    once the kernel has torn the process down: 50-70 ms for a daemon that imported torch, at normal
    priority on a loaded machine (measured here). :meth:`dying` sees the first, so the core stands
    within a tick or two of the kill, not when the connection closes. The descriptor is opened when
    the daemon attaches (its pid from the socket's ``SO_PEERCRED``), so a pid used again later cannot
    be mistaken for it. Where ``/proc`` cannot be read, :meth:`dying` is always None and the closed
    connection and the feed's timeout stand the robot as before.
    """

    #: ``PF_EXITING`` in the stat's flags: the thread is in the kernel's exit path.
    PF_EXITING = 0x4
    _KILL_BIT = 1 << (signal.SIGKILL - 1)

    def __init__(self, sock: socket.socket):
        self.pid: int | None = None
        self.fd: int | None = None
        with contextlib.suppress(OSError, struct.error, AttributeError):
            creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
            pid = struct.unpack("3i", creds)[0]
            if pid > 0 and pid != os.getpid():
                self.fd = os.open(f"/proc/{pid}/task/{pid}/stat", os.O_RDONLY | os.O_CLOEXEC)
                self.pid = pid

    def dying(self) -> str | None:
        """Why the daemon's process is ending (killed, exiting, gone), or None while it lives."""
        if self.fd is None:
            return None
        try:
            data = os.pread(self.fd, 1024, 0)
        except ProcessLookupError:
            return f"the daemon's process ({self.pid}) is gone"
        except OSError:
            return None
        try:
            fields = data[data.rindex(b")") + 2:].split()
            state, flags, pending = fields[0], int(fields[6]), int(fields[28])
        except (ValueError, IndexError):
            return None
        if pending & self._KILL_BIT:
            return f"the daemon's process ({self.pid}) was killed (SIGKILL)"
        if flags & self.PF_EXITING or state in (b"Z", b"X", b"x"):
            return f"the daemon's process ({self.pid}) is exiting"
        return None

    def close(self) -> None:
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = None


class _Wire:
    """The sending half of the daemon's connection, used by the loop's thread only: frames as
    :mod:`multiprocessing.connection` writes them (4-byte big-endian length, then the pickle), sent
    without waiting; and the daemon's process (:class:`_Peer`), watched after each tick."""

    def __init__(self, conn: Connection):
        self.conn = conn
        # A socket object of its own over a copy of the descriptor: sends with MSG_DONTWAIT, while the
        # receiver thread reads the connection in blocking mode.
        self.sock = socket.socket(fileno=os.dup(conn.fileno()))
        self.pending = bytearray()
        self.peer = _Peer(self.sock)

    def put(self, message: tuple[Any, ...]) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        self.pending += struct.pack("!i", len(data))
        self.pending += data

    def flush(self) -> None:
        """Write what the kernel takes now (OSError: the connection is broken)."""
        if not self.pending:
            return
        try:
            n = self.sock.send(self.pending, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return
        del self.pending[:n]

    def drain(self, timeout_s: float) -> None:
        """Write everything, waiting up to ``timeout_s`` (once the loop has stopped)."""
        deadline = time.monotonic() + timeout_s
        while self.pending and time.monotonic() < deadline:
            self.flush()
            if self.pending:
                select.select([], [self.sock], [], 0.05)

    def close(self) -> None:
        self.peer.close()
        with contextlib.suppress(OSError):
            self.sock.close()


class _Events:
    """The loop's event sink: events go to the daemon (kept for the next one while none is attached)."""

    def __init__(self, core: Core):
        self.core = core

    def post(self, kind: str, message: str, level: str = "info", **data: Any) -> None:
        self.core.publish(("event", kind, message, level, data), keep=True)


class Core:
    """The control core: a backend, its loop, and the daemon attached to it."""

    def __init__(self, address: str, authkey: bytes, realtime_priority: int = 0):
        self.address = address
        self.realtime_priority = int(realtime_priority)
        if not address.startswith("\0"):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(address)
        self.listener = Listener(address, family="AF_UNIX", authkey=authkey)
        self.runner: LoopRunner | None = None
        self.settings: dict[str, Any] | None = None
        self.timeout_s = 0.1
        self._lock = threading.Lock()
        self._conn: Connection | None = None
        self._wire: _Wire | None = None
        #: Wires of connections gone, closed by the loop's thread (the only one writing to them).
        self._retired: list[_Wire] = []
        self._outbox: collections.deque[tuple[Any, ...]] = collections.deque(maxlen=OUTBOX_MAX)
        #: Events and reports for a daemon that is not attached yet.
        self._kept: collections.deque[tuple[Any, ...]] = collections.deque(maxlen=200)
        self._commands: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._last_feed = time.monotonic()
        self._detached_at = time.monotonic()
        #: Set while the robot stands because the daemon is gone or silent; reported once.
        self.held: HeldReport | None = None
        self._held_reported = True
        #: The queued next cycle: (generation, seq, request); the generation drops a stale one.
        self._slot: tuple[int, int, CycleRequest] | None = None
        self._generation = 0
        #: The seq of each cycle request handed over (the queued one and the one playing), by identity.
        self._seqs: dict[int, tuple[CycleRequest, int]] = {}
        self._record_id = 0
        #: The samples of the cycle playing, pickled (by id, with the sample itself: ids are used again).
        self._blobs: dict[int, tuple[Sample, bytes]] = {}
        #: The connection of a daemon whose process was seen dying (:class:`_Peer`): what it sent before
        #: neither resumes the loop nor commands it, but to stop the motors.
        self._dying: Connection | None = None
        self._exit = threading.Event()

    # -- publishing (any thread; never blocks) --------------------------------------------------------
    def publish(self, message: tuple[Any, ...], keep: bool = False) -> None:
        """Send ``message`` to the attached daemon; with none attached, drop it, or with ``keep`` keep it
        for the next one."""
        if self._conn is not None:
            self._outbox.append(message)
        elif keep:
            self._kept.append(message)

    def _reply(self, conn: Connection, message: tuple[Any, ...]) -> None:
        # Replies go through the outbox too, so a record reaches the daemon before the reply naming it.
        if self._conn is conn:
            self._outbox.append(message)

    def _flush(self) -> None:
        """The loop's thread, after each tick: what waits for the daemon, written without waiting."""
        for old in self._retired[:]:
            old.close()
            self._retired.remove(old)
        wire = self._wire
        if wire is None:
            return
        while self._outbox:
            wire.put(self._outbox.popleft())
        try:
            if len(wire.pending) > 64 * PENDING_MAX:
                raise OSError(f"{len(wire.pending)} bytes not read")
            wire.flush()
        except OSError as e:
            self._detach(wire.conn, f"the daemon's connection broke ({e})", on_loop=True)

    # -- the loop's side ------------------------------------------------------------------------------
    def _schedule(self, last: CycleRecord | None) -> CycleRequest | None:
        if self.held is not None:
            return None
        slot = self._slot
        if slot is None or slot[0] != self._generation:
            return None
        self._slot = None
        return slot[2]

    def _seq(self, request: CycleRequest, seq: int) -> None:
        keep = {id(r) for r in (self.runner.control.playing if self.runner is not None else None,
                                self._slot[2] if self._slot is not None else None) if r is not None}
        self._seqs = {k: v for k, v in self._seqs.items() if k in keep}
        self._seqs[id(request)] = (request, seq)

    def _sample_blob(self, sample: Sample) -> bytes:
        """``sample`` pickled, once: at the tick that took it, for its tick's message, and again from
        here for its cycle's record."""
        kept = self._blobs.get(id(sample))
        if kept is None or kept[0] is not sample:
            kept = (sample, pickle.dumps(sample, protocol=pickle.HIGHEST_PROTOCOL))
            self._blobs[id(sample)] = kept
        return kept[1]

    def _on_cycle(self, record: CycleRecord) -> None:
        self._record_id += 1
        if self._conn is None:
            # Kept for no one: a daemon that died mid-cycle lost that cycle.
            self._blobs.clear()
            return
        # The samples go as the bytes their ticks were sent with: pickling a record's 100 samples (600
        # small arrays) at its end took 5-13 ms of the loop's thread here, a late tick at every boundary.
        blobs = [self._sample_blob(s) for s in record.samples]
        self._blobs.clear()
        self.publish(("cycle", self._record_id, dataclasses.replace(record, samples=[]), blobs))

    def _on_tick(self, telemetry: Telemetry) -> None:
        held = self.held
        wire = self._wire
        if held is None and self._conn is not None:
            silent = time.monotonic() - self._last_feed
            dying = wire.peer.dying() if wire is not None else None
            if dying is not None and wire is not None:
                # For good: what that daemon sent before it died no longer counts as a feed.
                self._dying = wire.conn
                self._stand(dying, on_loop=True)
                held = self.held
            elif silent > self.timeout_s:
                self._stand(f"no message from the daemon for {1e3 * silent:.0f} ms (limit "
                            f"{1e3 * self.timeout_s:.0f} ms)", on_loop=True)
                held = self.held
        if held is not None:
            self._watch(held, telemetry)
        else:
            assert self.runner is not None
            playing = self.runner.control.playing
            # The seq of the cycle playing after this tick (-1: one the daemon did not hand over), or None.
            seq = None if playing is None else self._seqs.get(id(playing), (None, -1))[1]
            sample = telemetry.sample
            blob = self._sample_blob(sample) if sample is not None and wire is not None else None
            if wire is not None and len(wire.pending) < PENDING_MAX:
                self.publish(("tick", dataclasses.replace(telemetry, sample=None) if blob is not None else telemetry,
                              seq, blob))
        self._flush()

    def _watch(self, held: HeldReport, telemetry: Telemetry) -> None:
        now = time.time()
        if held.held_at is None and (telemetry.primitive == "hold" or not telemetry.enabled):
            held.held_at = now
        if now - held.at <= HELD_WATCH_S:
            held.ticks_watched += 1
            if telemetry.state.pose_valid:
                z = float(telemetry.state.pose.z)
                held.z_min = z if not math.isfinite(held.z_min) else min(held.z_min, z)

    # -- standing on its own --------------------------------------------------------------------------
    def _stand(self, reason: str, on_loop: bool = False) -> None:
        """The daemon is gone or silent: cut the cycle short and hold the joints (the robot stands).
        ``on_loop``: called on the loop's thread, inside a tick."""
        runner = self.runner
        if runner is None:
            return
        with self._lock:
            if self.held is not None:
                return
            tel = runner.latest
            z = float(tel.state.pose.z) if tel is not None and tel.state.pose_valid else float("nan")
            self.held = HeldReport(reason, time.time(), time.monotonic() - self._last_feed, runner.enabled,
                                   runner.control.active_name, z)
            self._held_reported = False
            dropped = self._slot
            self._slot = None
        conn = self._conn
        if dropped is not None and conn is not None:
            self._reply(conn, ("dropped", dropped[1]))
        if on_loop:
            runner.control.abort()  # the tick holds the runner's lock already
        else:
            runner.abort_cycle()

    def _resume(self, conn: Connection, fed_again: float | None = None) -> None:
        """A daemon is attached and fed again: report the stand once; cycles are taken again.
        ``fed_again``: the time (wall s) of the message that ended the silence of an attached daemon."""
        with self._lock:
            held = self.held
            if held is None:
                return
            self.held = None
        if fed_again is not None:
            held.silent_s = fed_again - (held.at - held.fed_before_s)
        if not self._held_reported:
            self._held_reported = True
            self._reply(conn, ("held", held))

    def _watchdog(self) -> None:
        set_thread_scheduling(self._priority())
        next_stats = time.monotonic()
        while not self._exit.wait(WATCH_S):
            now = time.monotonic()
            conn = self._conn
            if conn is None and now - self._detached_at > ORPHAN_EXIT_S:
                print(f"daisyd core: no daemon for {ORPHAN_EXIT_S:g} s: stopping the motors and exiting",
                      file=sys.stderr, flush=True)
                self._shutdown()
                os.kill(os.getpid(), signal.SIGTERM)
                return
            if now >= next_stats and self.runner is not None and conn is not None:
                next_stats = now + STATS_EVERY_S
                self.publish(("stats", self._stats()))

    def _stats(self) -> dict[str, Any]:
        r = self.runner
        assert r is not None
        return {"stats": dict(r.stats), "scheduling": r.scheduling, "histogram": r.error_histogram.copy(),
                "max_error_ms": r.max_error_ms, "stalls": list(r.stalls), "estopped": r.estopped,
                "consecutive_failures": r.consecutive_failures, "last_error": r.last_error}

    # -- connections ----------------------------------------------------------------------------------
    def serve(self) -> None:
        # The main thread too (it takes the interpreter lock to accept and authenticate a daemon): one of
        # the core's threads preempted by other work while it holds the lock would hold the loop up.
        set_thread_scheduling(self._priority())
        threading.Thread(target=self._watchdog, name="core-watchdog", daemon=True).start()
        threading.Thread(target=self._executor, name="core-commands", daemon=True).start()
        while not self._exit.is_set():
            try:
                conn = self.listener.accept()
            except (OSError, EOFError):
                if self._exit.is_set():
                    return
                continue
            except Exception:  # noqa: BLE001 - a bad handshake (wrong key) must not end the core
                traceback.print_exc()
                continue
            if self._conn is not None:
                threading.Thread(target=self._refuse, args=(conn,), name="core-refuse", daemon=True).start()
                continue
            threading.Thread(target=self._receive, args=(conn,), name="core-receiver", daemon=True).start()

    def _refuse(self, conn: Connection) -> None:
        """A second daemon while one is attached: told why not, after its hello."""
        reason = "another daemon is attached to this control core"
        with contextlib.suppress(Exception):
            if conn.poll(5.0):
                hello = conn.recv()
                if hello[0] == "hello" and hello[1] != self.settings:
                    reason = self._other_settings()
        with contextlib.suppress(OSError, ValueError):
            conn.send(("refused", reason))
        conn.close()

    def _other_settings(self) -> str:
        return (f"a control core with other settings runs at this data directory (pid {os.getpid()}): stop it or "
                "use the settings it was started with")

    def _attach(self, conn: Connection, settings: dict[str, Any], config: Any) -> None:
        if self.runner is None:
            self._configure(settings, config)
        elif settings != self.settings:
            raise RuntimeError(self._other_settings())
        runner = self.runner
        assert runner is not None
        held = self.held
        info = {"pid": os.getpid(), "rate_hz": runner.rate_hz, "scheduling": runner.scheduling,
                "enabled": runner.enabled, "estopped": runner.estopped, "backend": self._backend_info(),
                "stats": self._stats()}
        # Before the loop's thread writes to it.
        conn.send(("welcome", info))
        with self._lock:
            self._outbox.clear()
            self._last_feed = time.monotonic()
            # A new daemon counts its schedulers from 0.
            self._generation = 0
            self._slot = None
            self._wire = _Wire(conn)
            self._conn = conn
        kept = list(self._kept)
        self._kept.clear()
        for message in kept:
            self._reply(conn, message)
        if held is not None:
            self._resume(conn)

    def _configure(self, settings: dict[str, Any], config: Any) -> None:
        # The daemon's backend factory, so that every backend it knows the core knows.
        from daisyd.daemon.service import make_backend

        backend = make_backend(config)
        hub = getattr(backend, "events", None)
        if hub is not None and hasattr(hub, "subscribe"):
            hub.subscribe(lambda e: self.publish(("hw_event", e.kind, e.message, e.joint, e.bus), keep=True))
        rate = config.rate_hz if config.rate_hz > 0 else float(backend.rate_hz)
        self.timeout_s = float(config.core_timeout_ms) / 1e3
        runner = LoopRunner(backend, rate, _Events(self), realtime_priority=config.realtime_priority)
        runner.scheduler = self._schedule
        runner.add_listeners(tick=self._on_tick, cycle=self._on_cycle)
        runner.fault_listeners.append(lambda message: self.publish(("fault", message), keep=True))
        self.runner = runner
        self.settings = settings
        # Everything the core runs with is built: out of the cyclic collector's reach, so that no full
        # collection (125 ms here) stops the loop (daisyd.daemon.loop.freeze_heap).
        freeze_heap()
        runner.start()

    def _backend_info(self) -> dict[str, Any]:
        assert self.runner is not None
        b = self.runner.backend
        hw = getattr(b, "config", None)
        return {"type": type(b).__name__, "rate_hz": float(b.rate_hz), "teleport": getattr(b, "teleport", None),
                "hardware_config": hw, "has_events": hasattr(getattr(b, "events", None), "subscribe")}

    def _detach(self, conn: Connection, reason: str, on_loop: bool = False) -> None:
        with self._lock:
            if self._conn is not conn:
                return
            self._conn = None
            wire, self._wire = self._wire, None
            if wire is not None:
                self._retired.append(wire)
            self._detached_at = time.monotonic()
        with contextlib.suppress(OSError):
            conn.close()
        self._stand(reason, on_loop=on_loop)

    def _receive(self, conn: Connection) -> None:
        set_thread_scheduling(self._priority())
        try:
            hello = conn.recv()
            if hello[0] != "hello":
                raise RuntimeError(f"expected hello, got {hello[0]!r}")
            self._attach(conn, hello[1], hello[2])
        except Exception as e:  # noqa: BLE001 - told to the daemon that asked
            with contextlib.suppress(OSError, ValueError):
                conn.send(("refused", f"{type(e).__name__}: {e}"))
            conn.close()
            return
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                self._detach(conn, "the daemon's connection closed (its process ended)")
                return
            except Exception as e:  # noqa: BLE001 - a message that cannot be read ends the connection
                # Which call it carried is lost with it, so its caller could only wait: the core stands the
                # robot and lets the daemon go (it sees its connection close) rather than read on blind.
                self._detach(conn, f"a message from the daemon could not be read ({type(e).__name__}: {e})")
                return
            kind = message[0]
            if self._dying is conn and not (kind == "bye" or (kind == "call" and message[2] in _STOPS)):
                continue
            now = time.monotonic()
            silent, self._last_feed = now - self._last_feed, now
            if silent > FEED_LATE_S and self.held is None and self._conn is conn:
                self.publish(("event", "core_feed_late", f"no message from the daemon for {1e3 * silent:.0f} ms "
                              f"(the core stands it at {1e3 * self.timeout_s:.0f} ms)", "warning",
                              {"silent_ms": round(1e3 * silent, 1)}))
            if self.held is not None and self._conn is conn and kind != "bye" and self._dying is not conn:
                self._resume(conn, fed_again=time.time())
            if kind == "hb":
                continue
            if kind == "call" and message[2] == "estop":
                # Never behind a slow command.
                self._run(conn, message)
            elif kind == "bye":
                self._detach(conn, "the daemon detached")
                return
            else:
                self._commands.put((conn, message))

    def _executor(self) -> None:
        set_thread_scheduling(self._priority())
        while True:
            conn, message = self._commands.get()
            self._run(conn, message)

    def _run(self, conn: Connection, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "queue":
            _, generation, seq, request = message
            with self._lock:
                if generation == self._generation and self.held is None:
                    self._slot = (generation, seq, request)
                    self._seq(request, seq)
                else:
                    self._reply(conn, ("dropped", seq))
            return
        if kind == "generation":
            with self._lock:
                self._generation = message[1]
                dropped = self._slot
                self._slot = None
            if dropped is not None:
                self._reply(conn, ("dropped", dropped[1]))
            return
        if kind == "fault":
            assert self.runner is not None
            self.runner.stop_motors(message[1])
            return
        _, call_id, name, args = message
        try:
            value = self._command(conn, name, args)
            ok = True
        except BaseException as e:  # noqa: BLE001 - handed back to the caller
            value, ok = e, False
        runner = self.runner
        state = {"enabled": runner.enabled, "estopped": runner.estopped} if runner is not None else {}
        if name == "shutdown":
            # The last word (the loop has stopped: this thread writes now), then the process ends (the main
            # thread's SIGTERM handler).
            wire = self._wire
            if wire is not None and wire.conn is conn:
                with contextlib.suppress(OSError):
                    while self._outbox:
                        wire.put(self._outbox.popleft())
                    wire.put(("reply", call_id, ok, value, state))
                    wire.drain(5.0)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        self._reply(conn, ("reply", call_id, ok, value, state))

    def _command(self, conn: Connection, name: str, args: tuple[Any, ...]) -> Any:
        runner = self.runner
        assert runner is not None
        if name in ("disable", "stop_motors", "estop", "abort_cycle"):
            self._drop_slot(conn)
        if name == "enable":
            return runner.enable()
        if name == "disable":
            return runner.disable()
        if name == "stop_motors":
            return runner.stop_motors(*args)
        if name == "estop":
            return runner.estop(*args)
        if name == "reset_estop":
            return runner.reset_estop()
        if name == "start_cycle":
            request, seq = args
            self._seq(request, seq)
            return runner.start_cycle(request)
        if name == "abort_cycle":
            record = runner.abort_cycle()
            return self._record_id if record is not None else None
        if name == "hold_here":
            return runner.control.hold_here()
        if name == "backend":
            method, margs, kwargs = args
            return runner.call_on_loop(lambda: self._backend_call(method, margs, kwargs)).result(timeout=60.0)
        if name == "shutdown":
            self._shutdown()
            return None
        raise ValueError(f"unknown command {name!r}")

    def _backend_call(self, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        assert self.runner is not None
        if method in _OBSTACLE_CALLS:
            # Solids built beside the robot: the joints stay where they are.
            return getattr(self.runner.backend, method)(*args, **kwargs)
        if method not in ("reset", "operator_place", "set_friction"):
            raise ValueError(f"the control core does not forward {method!r} to the backend")
        value = getattr(self.runner.backend, method)(*args, **kwargs)
        # The joints were put somewhere else under the loop: hold them where they are now.
        self.runner.control.hold_here()
        return value

    def _drop_slot(self, conn: Connection) -> None:
        with self._lock:
            dropped = self._slot
            self._slot = None
        if dropped is not None:
            self._reply(conn, ("dropped", dropped[1]))

    def _priority(self) -> int:
        return max(0, self.realtime_priority)

    def _shutdown(self) -> None:
        """Stop the motors and the loop, close the backend; the process then exits."""
        runner = self.runner
        if runner is not None:
            runner.stop()
            runner.backend.close()
            self.runner = None
        self._exit.set()

    def close(self) -> None:
        self._exit.set()
        with contextlib.suppress(OSError):
            self.listener.close()
        if not self.address.startswith("\0"):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.address)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m daisyd.core ADDRESS REALTIME_PRIORITY (the key on stdin)", file=sys.stderr)
        return 2
    authkey = sys.stdin.buffer.read().strip()
    if not authkey:
        print("daisyd core: no key on stdin", file=sys.stderr)
        return 2
    # The daemon orchestrates a stop (Ctrl-C reaches it, not us); SIGTERM stops the motors and exits.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    core = Core(args[0], authkey, int(args[1]))

    def terminate(sig: int, frame: Any) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, terminate)
    sys.setswitchinterval(0.0005)
    try:
        core.serve()
    except SystemExit:
        pass
    finally:
        core._shutdown()
        core.close()
    return 0
