"""The motor array: 18 motors on 1-8 CAN buses, one batched exchange per control tick.

An exchange sends one command frame to every motor on every bus, then waits until each motor has
replied or the reply deadline (``watchdog.reply_timeout_s``) has passed. The buses are served side by
side, as they run in parallel on the wire: each bus past the first has a thread of its own that sends
its frames and collects its replies against the exchange's one deadline, while the calling thread
serves the first; so a bus that is slow to take frames (a full transmit queue) or whose motors do not
answer costs the others nothing, and the exchange ends at the deadline whatever one bus does. Each
send waits at most until the deadline. A bus whose thread has still not reported a while after the
deadline (an interface that ignores send timeouts) is left out of the exchanges until it does: its
motors miss their replies and are faulted as below (the first bus, served by the calling thread, relies on
its interface keeping to the send timeout, as SocketCAN's and udp_multicast's do). The bookkeeping (counters, faults, events) is
done by the calling thread once every bus has reported. On python-can ``virtual`` buses alone (an
emulator in this process) the calling thread serves every bus, all frames out before it waits for any
reply (``MotorArray(bus_threads=...)``).

Each bus delivers only what its motors send back: the protocol's reply ids are set as python-can
``can_filters`` (in the kernel on SocketCAN, in python-can on other interfaces), and error frames
(SocketCAN delivers them whatever the filters say; see :data:`ERROR_FILTERS` for the others). A frame that passes the filters and is still no reply of this bus's
motors (a reply id shared with another device, a motor id not configured on this bus) is counted in
``stats.foreign``.

A reply that arrives after its deadline is counted
*late* when the next exchange finds it; one that never comes is *missing*; both count as a *missed* reply, and a motor
with ``watchdog.max_missed_replies`` consecutive misses is *faulted* (it latches until the next
:meth:`MotorArray.enable`). MIT replies carry no sequence number, so a reply delayed past the start
of the next exchange is taken for that exchange's own: lateness is seen for replies that come after
their deadline and before the next exchange (one tick), not beyond. A motor that reports a non-zero error code is faulted at once.

Bus errors: a failed send is counted; three in a row, or a bus-off error frame from the interface
(SocketCAN's ``CAN_ERR_BUSOFF`` class), mark the bus *off* and fault every motor on it. ``enable``
re-opens an off bus before it tries its motors again.

Enable sequencing: motors are enabled one at a time in joint order; each must answer its enable
frame and then a zero-velocity command within ``watchdog.enable_timeout_s`` (two tries each), or everything enabled
so far is disabled again and :class:`MotorError` names the motors that did not answer.

Frames come from a :class:`~daisyd.drivers.protocol.MotorProtocol`, so the array does not know MIT
mode's bytes. Values are joint-side: ``q = sign * p + offset`` (see :mod:`daisyd.drivers.config`).
Every bus is any python-can interface (``socketcan`` on the robot, ``virtual`` in tests,
``udp_multicast`` to an emulator in another process).
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import can
import numpy as np

from daisyd import robot
from daisyd.drivers.config import HardwareConfig
from daisyd.drivers.protocol import Frame, MotorFeedback, MotorProtocol, MotorSpec, ReplyFilter, make_protocol
from daisyd.drivers.safety import EventHub

#: SocketCAN error-class bits (linux/can/error.h) as python-can reports them in an error frame's id.
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100
#: Shortest time between two ``reply_missed`` events, or two ``bus_error`` events of one bus (s).
MISSED_EVENT_INTERVAL_S = 1.0
#: Attempts at each enable step before a motor counts as not answering.
ENABLE_TRIES = 2
#: Consecutive failed sends after which a bus counts as off.
SEND_FAILURES_TO_BUS_OFF = 3
#: What a bus lets through besides its motors' replies: error frames. SocketCAN delivers them whatever
#: the filters say; the interfaces that filter in python-can (virtual, udp_multicast) filter them as
#: frames whose id is their error class, so those are sent with 29-bit ids (python-can's default, and the
#: emulator's) and every class (below 0x200) passes as one; the protocols' own frames all have 11-bit ids.
ERROR_FILTERS = (ReplyFilter(0, 0x1FFFFE00, extended=True),)


class MotorError(RuntimeError):
    """The motors cannot do what was asked (enable failed, bus cannot be opened)."""


@dataclass(frozen=True)
class ArrayReading:
    """What one exchange learned, joint side, (18,) arrays in :data:`daisyd.robot.JOINT_NAMES` order.

    ``t``: ``time.monotonic()`` at the end of the exchange (s). ``q`` (rad), ``qd`` (rad/s), ``tau``
    (N m): the latest value each motor reported (NaN before its first reply). ``fresh``: the motor
    replied in this exchange. ``temperature``: deg C, NaN when the model does not report it.
    ``faulted``: joint names whose motor is faulted. ``new_faults``: those faulted by this exchange.
    ``sent``: the joint velocities actually commanded (rad/s), zeros for a query.
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    fresh: np.ndarray
    temperature: np.ndarray
    faulted: tuple[str, ...]
    new_faults: tuple[str, ...]
    sent: np.ndarray


@dataclass(frozen=True)
class SentExchange:
    """What one exchange sent: its number (0-based), ``time.monotonic()`` when it went out, its kind
    (command, stop, query, enable, disable) and the joint velocities commanded (rad/s, (18,))."""

    n: int
    t: float
    kind: str
    velocities: np.ndarray


@dataclass
class ArrayStats:
    """Counters since the array was opened, per joint or per bus where it says so."""

    exchanges: int = 0
    replies: int = 0
    missed: np.ndarray = field(default_factory=lambda: np.zeros(robot.N_JOINTS, int))
    late: np.ndarray = field(default_factory=lambda: np.zeros(robot.N_JOINTS, int))
    bus_errors: dict[str, int] = field(default_factory=dict)
    bus_off: dict[str, int] = field(default_factory=dict)
    #: Per bus: frames that passed its filters and were no reply of its motors.
    foreign: dict[str, int] = field(default_factory=dict)


@dataclass
class _Motor:
    index: int
    joint: str
    bus: str
    spec: MotorSpec
    sign: float
    offset: float
    consecutive_missed: int = 0
    faulted: bool = False


@dataclass
class _Round:
    """What serving one bus for one exchange (number ``n``) brought back, in the order it came."""

    n: int
    waiting: set[int]
    replies: list[MotorFeedback] = field(default_factory=list)
    late: list[int] = field(default_factory=list)
    error_classes: list[int] = field(default_factory=list)
    send_errors: list[str] = field(default_factory=list)
    foreign: int = 0
    bus_off: str = ""
    failure: BaseException | None = None


class _BusServer:
    """Sends one exchange's frames on one bus and collects its motors' replies until each has answered
    or the deadline has passed: on the caller's thread (:meth:`serve`) or on a thread of its own
    (:meth:`submit`, the :class:`_Round` then put on ``results``). Touches nothing of the array's:
    the array reads the round afterwards."""

    def __init__(self, name: str, protocol: MotorProtocol, specs: dict[int, MotorSpec],
                 results: queue.SimpleQueue[tuple[str, _Round]] | None = None):
        self.name = name
        self.protocol = protocol
        self.specs = specs
        self.send_failures = 0
        #: A round was submitted and has not been collected yet.
        self.busy = False
        self._results = results
        self._jobs: queue.SimpleQueue[tuple[can.BusABC, int, list[Frame], set[int], float, float] | None] = (
            queue.SimpleQueue())
        self._thread: threading.Thread | None = None
        if results is not None:
            self._thread = threading.Thread(target=self._run, name=f"daisyd-can-{name}", daemon=True)
            self._thread.start()

    def submit(self, handle: can.BusABC, n: int, frames: list[Frame], asked: set[int], deadline: float,
               send_timeout_s: float) -> None:
        self.busy = True
        self._jobs.put((handle, n, frames, asked, deadline, send_timeout_s))

    def close(self) -> None:
        if self._thread is not None:
            self._jobs.put(None)
            self._thread.join(timeout=1.0)

    def _run(self) -> None:
        assert self._results is not None
        while True:
            job = self._jobs.get()
            if job is None:
                return
            handle, n, frames, asked, deadline, send_timeout_s = job
            try:
                r = self.serve(handle, n, frames, asked, deadline, send_timeout_s)
            except BaseException as e:  # handed to the array's thread, which raises it
                r = _Round(n, set(asked), failure=e)
            self._results.put((self.name, r))

    def serve(self, handle: can.BusABC, n: int, frames: list[Frame], asked: set[int], deadline: float,
              send_timeout_s: float) -> _Round:
        r = self.send(handle, n, frames, asked, deadline, send_timeout_s)
        self.collect(handle, r, deadline)
        return r

    def send(self, handle: can.BusABC, n: int, frames: list[Frame], asked: set[int], deadline: float,
             send_timeout_s: float) -> _Round:
        """Send the frames (each waiting at most ``send_timeout_s``, none past the deadline); the round
        to collect the replies into."""
        r = _Round(n, set(asked))
        timeout = send_timeout_s
        for f in frames:
            try:
                handle.send(can.Message(arbitration_id=f.arbitration_id, data=None if f.remote else f.data,
                                        is_extended_id=f.extended, is_remote_frame=f.remote,
                                        dlc=8 if f.remote else len(f.data)), timeout=timeout)
                self.send_failures = 0
            except can.CanError as e:
                r.send_errors.append(str(e))
                self.send_failures += 1
                if self.send_failures >= SEND_FAILURES_TO_BUS_OFF:
                    r.bus_off = f"{SEND_FAILURES_TO_BUS_OFF} sends in a row failed"
                    return r
                if time.monotonic() >= deadline:
                    timeout = 0.0  # past the deadline the others are tried without waiting
        return r

    def collect(self, handle: can.BusABC, r: _Round, deadline: float) -> None:
        """Take the replies until every motor asked has answered, the bus went off or the deadline passed."""
        while r.waiting and not r.bus_off:
            remaining = deadline - time.monotonic()
            msg = handle.recv(timeout=max(remaining, 0.0))
            if msg is None:
                if remaining <= 0:
                    break
                continue
            self.take(msg, r)

    def drain(self, handle: can.BusABC, r: _Round) -> None:
        """Take what has arrived since the last exchange, without waiting. On an interface that filters in
        python-can (virtual, udp_multicast) a receive without waiting gives up at the first frame the
        filters drop; what lies behind it is taken by the exchange's own collection."""
        while True:
            msg = handle.recv(timeout=0.0)
            if msg is None:
                return
            self.take(msg, r)

    def take(self, msg: can.Message, r: _Round) -> None:
        if msg.is_error_frame:
            r.error_classes.append(msg.arbitration_id)
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                r.bus_off = "the interface reported bus-off"
            return
        fb = self.protocol.parse(Frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame),
                                 self.specs)
        if fb is None:
            r.foreign += 1
        elif fb.motor_id in r.waiting:
            r.waiting.discard(fb.motor_id)
            r.replies.append(fb)
        else:
            r.late.append(fb.motor_id)


class MotorArray:
    """The 18 motors of the configuration. Thread-safe: one exchange at a time.

    ``events`` receives ``reply_missed`` (first miss of a streak), ``motor_fault``, ``bus_error``
    and ``bus_off`` events. ``buses`` lets a caller hand in already-open python-can buses by name
    (otherwise each is opened from the configuration); the array sets its filters on them too.

    ``bus_threads``: serve each bus past the first on a thread of its own (True), or every bus from the
    calling thread, all frames sent before any reply is waited for (False). By default a thread each
    unless every bus is python-can's ``virtual`` one: that bus takes a frame into memory and never
    blocks, and its other end (an emulator) runs in this same interpreter, so threads there would only
    add hand-overs of the interpreter's lock to every exchange (0.3-0.5 ms here).
    """

    def __init__(self, config: HardwareConfig, events: EventHub | None = None,
                 protocol: MotorProtocol | None = None, buses: dict[str, can.BusABC] | None = None,
                 bus_threads: bool | None = None):
        self.config = config
        self.events = events or EventHub()
        self.protocol = protocol or make_protocol(config.protocol, config.reply_id)
        self.stats = ArrayStats()
        self._lock = threading.RLock()
        self.motors: list[_Motor] = []
        for i, jm in enumerate(config.joints):
            model = config.model_of(jm)
            self.motors.append(_Motor(i, jm.joint, jm.bus, MotorSpec(jm.motor_id, model.ranges, model.velocity_kd),
                                      jm.sign, jm.offset_rad))
        self.bus_names = [b.name for b in config.buses]
        self._by_bus: dict[str, list[_Motor]] = {n: [m for m in self.motors if m.bus == n] for n in self.bus_names}
        self._specs: dict[str, dict[int, MotorSpec]] = {
            n: {m.spec.motor_id: m.spec for m in ms} for n, ms in self._by_bus.items()}
        self._index: dict[str, dict[int, _Motor]] = {
            n: {m.spec.motor_id: m for m in ms} for n, ms in self._by_bus.items()}
        #: Per bus, what its filters let through (python-can ``can_filters``).
        self.filters: dict[str, list[dict[str, int | bool]]] = {
            n: [f.as_python_can() for f in self.protocol.reply_filters([m.spec for m in ms]) + list(ERROR_FILTERS)]
            for n, ms in self._by_bus.items()}
        self._results: queue.SimpleQueue[tuple[str, _Round]] = queue.SimpleQueue()
        if bus_threads is None:
            bus_threads = any(b.interface != "virtual" for b in config.buses)
        #: Whether the buses past the first have a thread each (see the class's docstring).
        self.bus_threads = bus_threads
        self._servers = {n: _BusServer(n, self.protocol, self._specs[n],
                                       self._results if bus_threads and k > 0 else None)
                         for k, n in enumerate(self.bus_names)}
        self.off_buses: set[str] = set()
        #: The last exchanges sent, newest last (for audits and tests of the safety timing).
        self.sent_log: deque[SentExchange] = deque(maxlen=256)
        self._missed_reported_at = -np.inf
        self._missed_unreported = 0
        self._bus_error_reported_at: dict[str, float] = {}
        for n in self.bus_names:
            self.stats.bus_errors[n] = 0
            self.stats.bus_off[n] = 0
            self.stats.foreign[n] = 0
        self._q = np.full(robot.N_JOINTS, np.nan)
        self._qd = np.full(robot.N_JOINTS, np.nan)
        self._tau = np.full(robot.N_JOINTS, np.nan)
        self._temp = np.full(robot.N_JOINTS, np.nan)
        self.enabled = False
        self._buses: dict[str, can.BusABC] = {}
        self._owned: set[str] = set()
        given = buses or {}
        try:
            for b in config.buses:
                if b.name in given:
                    self._buses[b.name] = given[b.name]
                    self._buses[b.name].set_filters(self.filters[b.name])  # type: ignore[arg-type]
                else:
                    self._buses[b.name] = self._open(b.name)
                    self._owned.add(b.name)
        except BaseException:
            self.close()
            raise

    # -- buses --------------------------------------------------------------------------------------
    def _open(self, name: str) -> can.BusABC:
        b = self.config.bus(name)
        try:
            return can.Bus(**b.can_kwargs(), can_filters=self.filters[name])  # type: ignore[arg-type]
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise MotorError(f"cannot open CAN bus {name!r} ({b.interface} {b.channel}): {e}") from e

    def _reopen(self, name: str) -> None:
        if name not in self._owned:
            return  # a bus handed in by the caller is the caller's to restart
        with contextlib.suppress(can.CanError, OSError):
            self._buses[name].shutdown()
        self._buses[name] = self._open(name)

    def _bus_error(self, bus: str, what: str) -> None:
        """A ``bus_error`` event, at most one a second per bus (a noisy bus sends error frames by the
        thousand; the counter has them all)."""
        now = time.monotonic()
        if now - self._bus_error_reported_at.get(bus, -np.inf) >= MISSED_EVENT_INTERVAL_S:
            self._bus_error_reported_at[bus] = now
            self.events.publish("bus_error", f"bus {bus}: {what} ({self.stats.bus_errors[bus]} errors so far)",
                                bus=bus)

    def _bus_off(self, bus: str, why: str) -> list[str]:
        if bus in self.off_buses:
            return []
        self.off_buses.add(bus)
        self.stats.bus_off[bus] += 1
        self.events.publish("bus_off", f"bus {bus} is off: {why}", bus=bus)
        return [m.joint for m in self._by_bus[bus] if self._fault(m, f"its bus {bus} is off")]

    def _fault(self, m: _Motor, why: str) -> bool:
        if m.faulted:
            return False
        m.faulted = True
        self.events.publish("motor_fault", f"motor {m.joint} (bus {m.bus}, id {m.spec.motor_id}) faulted: {why}",
                            joint=m.joint, bus=m.bus)
        return True

    def _apply(self, bus: str, r: _Round, new_faults: list[str], current: bool = True) -> None:
        """Count and act on what one bus brought back. Replies of an earlier exchange (``current``
        False: the drain, or a round collected after its exchange ended) count as late."""
        self.stats.foreign[bus] += r.foreign
        if r.failure is not None:
            self.stats.bus_errors[bus] += 1
            self._bus_error(bus, f"failed: {r.failure}")
        for code in r.error_classes:
            self.stats.bus_errors[bus] += 1
            if not code & CAN_ERR_BUSOFF:
                self._bus_error(bus, f"error frame, class 0x{code:x}")
        for what in r.send_errors:
            self.stats.bus_errors[bus] += 1
            self._bus_error(bus, f"send failed: {what}")
        for mid in r.late:
            self.stats.late[self._index[bus][mid].index] += 1
        for fb in r.replies:
            m = self._index[bus][fb.motor_id]
            if current:
                self._accept(m, fb, new_faults)
            else:
                self.stats.late[m.index] += 1
        if r.bus_off:
            new_faults += self._bus_off(bus, r.bus_off)

    def _accept(self, m: _Motor, fb: MotorFeedback, new_faults: list[str]) -> None:
        i = m.index
        self.stats.replies += 1
        self._q[i] = m.sign * fb.position + m.offset
        self._qd[i] = m.sign * fb.velocity
        self._tau[i] = m.sign * fb.torque
        self._temp[i] = np.nan if fb.temperature is None else fb.temperature
        m.consecutive_missed = 0
        if fb.error and self._fault(m, f"it reported error code {fb.error}"):
            new_faults.append(m.joint)

    def _drain(self, new_faults: list[str]) -> None:
        for name, handle in self._buses.items():
            server = self._servers[name]
            if not server.busy:
                r = _Round(-1, set())
                server.drain(handle, r)
                self._apply(name, r, new_faults)

    # -- exchanges ----------------------------------------------------------------------------------
    def _exchange(self, frames_of: dict[int, list[Frame]], timeout_s: float, sent_qd: np.ndarray,
                  kind: str) -> ArrayReading:
        new_faults: list[str] = []
        self._collect_stale(new_faults)
        self._drain(new_faults)
        if new_faults and kind == "command":
            # Something failed since the last exchange (bus-off, an error report): this one stops instead.
            frames_of = {m.index: self.protocol.velocity_frames(m.spec, 0.0) for m in self.motors}
            sent_qd, kind = np.zeros(robot.N_JOINTS), "stop"
        n = self.stats.exchanges
        self.sent_log.append(SentExchange(n, time.monotonic(), kind, sent_qd))
        asked: dict[str, set[int]] = {}
        jobs: dict[str, list[Frame]] = {}
        for bus, motors in self._by_bus.items():
            asked[bus] = {m.spec.motor_id for m in motors if m.index in frames_of}
            if bus in self.off_buses or self._servers[bus].busy:
                continue  # an off bus, or one still stuck in an earlier exchange: its motors miss this one
            frames = [f for m in motors for f in frames_of.get(m.index, [])]
            if frames:  # (while enabling, one motor at a time: the other buses have nothing to do)
                jobs[bus] = frames
        deadline = time.monotonic() + timeout_s
        rounds: dict[str, _Round] = {}
        inline: list[str] = []
        for bus, frames in jobs.items():
            server = self._servers[bus]
            if server._thread is None:
                inline.append(bus)
            else:
                server.submit(self._buses[bus], n, frames, asked[bus], deadline, timeout_s)
        # The buses served here: every frame out on all of them before waiting for any reply.
        for bus in inline:
            rounds[bus] = self._servers[bus].send(self._buses[bus], n, jobs[bus], asked[bus], deadline, timeout_s)
        for bus in inline:
            self._servers[bus].collect(self._buses[bus], rounds[bus], deadline)
        self._collect(n, set(jobs) - set(inline), rounds, deadline + timeout_s, new_faults)
        failure: BaseException | None = None
        for bus in self.bus_names:  # in configuration order, whatever order the buses finished in
            if bus in rounds:
                failure = failure or rounds[bus].failure
                self._apply(bus, rounds[bus], new_faults)
        fresh = np.zeros(robot.N_JOINTS, bool)
        streaks: list[_Motor] = []
        for bus, wanted in asked.items():
            waiting = rounds[bus].waiting if bus in rounds else wanted
            for mid in wanted - waiting:
                fresh[self._index[bus][mid].index] = True
            for mid in waiting:
                m = self._index[bus][mid]
                self.stats.missed[m.index] += 1
                m.consecutive_missed += 1
                if m.consecutive_missed == 1 and not m.faulted:
                    streaks.append(m)
                if m.consecutive_missed >= self.config.watchdog.max_missed_replies and self._fault(
                        m, f"{m.consecutive_missed} replies missed in a row"):
                    new_faults.append(m.joint)
        if streaks:
            self._report_missed(streaks, timeout_s)
        self.stats.exchanges += 1
        if failure is not None:
            raise failure
        return ArrayReading(time.monotonic(), self._q.copy(), self._qd.copy(), self._tau.copy(), fresh,
                            self._temp.copy(), self.faulted, tuple(new_faults), sent_qd)

    def _collect(self, n: int, expected: set[str], rounds: dict[str, _Round], give_up_at: float,
                 new_faults: list[str]) -> None:
        """Wait for the buses' threads to report exchange ``n``, until ``give_up_at`` at most; a bus that
        has not reported by then stays busy and misses this exchange."""
        while expected - set(rounds):
            try:
                bus, r = self._results.get(timeout=max(give_up_at - time.monotonic(), 0.0))
            except queue.Empty:
                return
            self._servers[bus].busy = False
            if r.n == n:
                rounds[bus] = r
            else:
                self._apply(bus, r, new_faults, current=False)

    def _collect_stale(self, new_faults: list[str]) -> None:
        """Rounds of earlier exchanges that came in after their exchange gave up on them."""
        while any(s.busy for s in self._servers.values()):
            try:
                bus, r = self._results.get_nowait()
            except queue.Empty:
                return
            self._servers[bus].busy = False
            self._apply(bus, r, new_faults, current=False)

    def _report_missed(self, streaks: list[_Motor], timeout_s: float) -> None:
        """One ``reply_missed`` event per exchange, at most one per second (the counters have it all)."""
        now = time.monotonic()
        self._missed_unreported += len(streaks)
        if now - self._missed_reported_at < MISSED_EVENT_INTERVAL_S:
            return
        names = ", ".join(m.joint for m in streaks)
        extra = self._missed_unreported - len(streaks)
        more = f" (and {extra} more since the last report)" if extra else ""
        self.events.publish("reply_missed", f"no reply within {timeout_s * 1e3:.1f} ms from {names}{more}",
                            joint=streaks[0].joint if len(streaks) == 1 else "",
                            bus=streaks[0].bus if len({m.bus for m in streaks}) == 1 else "")
        self._missed_reported_at, self._missed_unreported = now, 0

    def command(self, qd: np.ndarray) -> ArrayReading:
        """One exchange commanding joint velocities ``qd`` (rad/s, (18,)). Faulted motors get zero.

        The caller owns safety: pass only what :func:`daisyd.drivers.safety.safe_velocities` allows.
        """
        cmd = np.asarray(qd, dtype=float)
        if cmd.shape != (robot.N_JOINTS,) or not np.all(np.isfinite(cmd)):
            raise ValueError("motor command must be 18 finite joint velocities")
        with self._lock:
            if not self.enabled:
                raise MotorError("the motors are not enabled")
            sent = np.array([0.0 if m.faulted else cmd[m.index] for m in self.motors])
            frames = {m.index: self.protocol.velocity_frames(m.spec, m.sign * sent[m.index]) for m in self.motors}
            return self._exchange(frames, self.config.watchdog.reply_timeout_s, sent, "command")

    def stop(self, q_hold: np.ndarray | None = None, kp: float = 0.0, kd: float = 0.0) -> ArrayReading:
        """One exchange that stops every motor (faulted ones too). Without ``q_hold``: zero velocity (each
        motor's velocity loop). With ``q_hold`` (joint angles, rad, (18,)): each motor holds its angle with
        stiffness ``kp`` (N m / rad) and damping ``kd`` (N m s / rad); a NaN angle (a motor never read) gets
        zero velocity."""
        with self._lock:
            frames: dict[int, list[Frame]] = {}
            for m in self.motors:
                q = np.nan if q_hold is None else float(q_hold[m.index])
                frames[m.index] = (self.protocol.velocity_frames(m.spec, 0.0) if not np.isfinite(q) else
                                   self.protocol.hold_frames(m.spec, m.sign * (q - m.offset), kp, kd))
            return self._exchange(frames, self.config.watchdog.reply_timeout_s, np.zeros(robot.N_JOINTS), "stop")

    def exit_motor_mode(self) -> ArrayReading:
        """One exchange taking every motor out of closed-loop control at once (zero torque from then on:
        the robot is left to its gearboxes' back-drive friction). :meth:`disable` first stops."""
        with self._lock:
            frames = {m.index: self.protocol.disable_frames(m.spec) for m in self.motors}
            reading = self._exchange(frames, self.config.watchdog.reply_timeout_s, np.zeros(robot.N_JOINTS),
                                     "disable")
            self.enabled = False
            return reading

    def query(self) -> ArrayReading:
        """One exchange that only reads (no torque asked of any motor)."""
        with self._lock:
            frames = {m.index: self.protocol.query_frames(m.spec) for m in self.motors}
            return self._exchange(frames, self.config.watchdog.reply_timeout_s, np.zeros(robot.N_JOINTS), "query")

    @property
    def faulted(self) -> tuple[str, ...]:
        return tuple(m.joint for m in self.motors if m.faulted)

    # -- lifecycle ----------------------------------------------------------------------------------
    def enable(self) -> ArrayReading:
        """Enable every motor, one at a time, each then told zero velocity. Clears earlier faults."""
        timeout = self.config.watchdog.enable_timeout_s
        with self._lock:
            for bus in sorted(self.off_buses):
                self._reopen(bus)
                self._servers[bus].send_failures = 0
            self.off_buses.clear()
            for m in self.motors:
                m.faulted, m.consecutive_missed = False, 0
            done: list[_Motor] = []
            failed: list[str] = []
            for m in self.motors:
                ok = True
                for frames in (self.protocol.enable_frames(m.spec), self.protocol.velocity_frames(m.spec, 0.0)):
                    # Two tries each: one lost frame on a busy bus is no reason to give up.
                    for _ in range(ENABLE_TRIES):
                        reading = self._exchange({m.index: frames}, timeout, np.zeros(robot.N_JOINTS), "enable")
                        if reading.fresh[m.index]:
                            break
                    if not reading.fresh[m.index] or m.faulted:
                        ok = False
                        break
                if ok:
                    done.append(m)
                else:
                    failed.append(m.joint)
                    break
            if failed:
                self._exchange({m.index: self.protocol.disable_frames(m.spec) for m in done + [
                    self.motors[robot.JOINT_NAMES.index(failed[0])]]}, timeout, np.zeros(robot.N_JOINTS), "disable")
                self.enabled = False
                raise MotorError(f"enable failed: no answer from {', '.join(failed)}; "
                                 f"{len(done)} motor(s) enabled before it were disabled again")
            self.enabled = True
            return self.stop()

    def disable(self) -> ArrayReading:
        """Zero velocity, then take every motor out of closed-loop control at once. Always attempted. A robot
        standing on backdrivable motors falls: the hardware backend stops it first (see
        :mod:`daisyd.drivers.hardware`)."""
        with self._lock:
            self.stop()
            return self.exit_motor_mode()

    def close(self) -> None:
        """Disable (if enabled) and shut down the buses this array opened."""
        with self._lock:
            if self.enabled and self._buses:
                with contextlib.suppress(can.CanError, OSError):
                    self.disable()
            for name in list(self._owned):
                with contextlib.suppress(can.CanError, OSError, KeyError):
                    self._buses[name].shutdown()
            self._owned.clear()
            self._buses.clear()
            for server in self._servers.values():
                server.close()
