"""The motor array: 18 motors on 1-8 CAN buses, one batched exchange per control tick.

An exchange sends one command frame to every motor on every bus, then waits until each motor has
replied or the reply deadline (``watchdog.reply_timeout_s``) has passed. Buses run in parallel on
the wire; here the frames of all buses go out first and the replies are collected bus by bus
against one shared deadline. A reply that arrives after its deadline is counted *late* when the next
exchange finds it; one that never comes is *missing*; both count as a *missed* reply, and a motor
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
Every bus is any python-can interface (``socketcan`` on the robot, ``virtual`` in tests).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import can
import numpy as np

from daisyd import robot
from daisyd.drivers.config import HardwareConfig
from daisyd.drivers.protocol import Frame, MotorFeedback, MotorProtocol, MotorSpec, make_protocol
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
    """Counters since the array was opened, per joint where it says so."""

    exchanges: int = 0
    replies: int = 0
    missed: np.ndarray = field(default_factory=lambda: np.zeros(robot.N_JOINTS, int))
    late: np.ndarray = field(default_factory=lambda: np.zeros(robot.N_JOINTS, int))
    bus_errors: dict[str, int] = field(default_factory=dict)
    bus_off: dict[str, int] = field(default_factory=dict)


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


class MotorArray:
    """The 18 motors of the configuration. Thread-safe: one exchange at a time.

    ``events`` receives ``reply_missed`` (first miss of a streak), ``motor_fault``, ``bus_error``
    and ``bus_off`` events. ``buses`` lets a caller hand in already-open python-can buses by name
    (otherwise each is opened from the configuration).
    """

    def __init__(self, config: HardwareConfig, events: EventHub | None = None,
                 protocol: MotorProtocol | None = None, buses: dict[str, can.BusABC] | None = None):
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
        self._send_failures = dict.fromkeys(self.bus_names, 0)
        self.off_buses: set[str] = set()
        #: The last exchanges sent, newest last (for audits and tests of the safety timing).
        self.sent_log: deque[SentExchange] = deque(maxlen=256)
        self._missed_reported_at = -np.inf
        self._missed_unreported = 0
        self._bus_error_reported_at: dict[str, float] = {}
        for n in self.bus_names:
            self.stats.bus_errors[n] = 0
            self.stats.bus_off[n] = 0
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
                else:
                    self._buses[b.name] = self._open(b.name)
                    self._owned.add(b.name)
        except BaseException:
            self.close()
            raise

    # -- buses --------------------------------------------------------------------------------------
    def _open(self, name: str) -> can.BusABC:
        b = self.config.bus(name)
        kwargs: dict[str, object] = {"interface": b.interface, "channel": b.channel}
        if b.interface == "virtual":
            kwargs["receive_own_messages"] = False
        elif b.interface != "udp_multicast":
            kwargs["bitrate"] = b.bitrate
        try:
            return can.Bus(**kwargs)  # type: ignore[arg-type]
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise MotorError(f"cannot open CAN bus {name!r} ({b.interface} {b.channel}): {e}") from e

    def _reopen(self, name: str) -> None:
        if name not in self._owned:
            return  # a bus handed in by the caller is the caller's to restart
        with contextlib.suppress(can.CanError, OSError):
            self._buses[name].shutdown()
        self._buses[name] = self._open(name)

    def _send(self, bus: str, frames: list[Frame]) -> int:
        """Send frames on a bus; returns how many went out. Failures count towards bus-off."""
        handle = self._buses[bus]
        sent = 0
        for f in frames:
            try:
                handle.send(can.Message(arbitration_id=f.arbitration_id, data=None if f.remote else f.data,
                                        is_extended_id=f.extended, is_remote_frame=f.remote,
                                        dlc=8 if f.remote else len(f.data)))
                sent += 1
                self._send_failures[bus] = 0
            except can.CanError as e:
                self.stats.bus_errors[bus] += 1
                self._send_failures[bus] += 1
                self._bus_error(bus, f"send failed: {e}")
                if self._send_failures[bus] >= SEND_FAILURES_TO_BUS_OFF:
                    self._bus_off(bus, f"{SEND_FAILURES_TO_BUS_OFF} sends in a row failed")
                    break
        return sent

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

    def _handle(self, bus: str, msg: can.Message, pending: set[int] | None, new_faults: list[str]) -> None:
        """One received frame: an error frame, a reply to this exchange, or a late one."""
        if msg.is_error_frame:
            self.stats.bus_errors[bus] += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                new_faults += self._bus_off(bus, "the interface reported bus-off")
            else:
                self._bus_error(bus, f"error frame, class 0x{msg.arbitration_id:x}")
            return
        fb = self.protocol.parse(Frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame),
                                 self._specs[bus])
        if fb is None:
            return
        m = self._index[bus][fb.motor_id]
        if pending is None or fb.motor_id not in pending:
            self.stats.late[m.index] += 1
            return
        pending.discard(fb.motor_id)
        self._accept(m, fb, new_faults)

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
            while True:
                msg = handle.recv(timeout=0.0)
                if msg is None:
                    break
                self._handle(name, msg, None, new_faults)

    # -- exchanges ----------------------------------------------------------------------------------
    def _exchange(self, frames_of: dict[int, list[Frame]], timeout_s: float, sent_qd: np.ndarray,
                  kind: str) -> ArrayReading:
        new_faults: list[str] = []
        self._drain(new_faults)
        if new_faults and kind == "command":
            # Something failed since the last exchange (bus-off, an error report): this one stops instead.
            frames_of = {m.index: self.protocol.velocity_frames(m.spec, 0.0) for m in self.motors}
            sent_qd, kind = np.zeros(robot.N_JOINTS), "stop"
        self.sent_log.append(SentExchange(self.stats.exchanges, time.monotonic(), kind, sent_qd))
        pending: dict[str, set[int]] = {}
        for bus, motors in self._by_bus.items():
            if bus in self.off_buses:
                pending[bus] = set()
                continue
            frames = [f for m in motors for f in frames_of.get(m.index, [])]
            self._send(bus, frames)
            pending[bus] = {m.spec.motor_id for m in motors if m.index in frames_of}
        deadline = time.monotonic() + timeout_s
        fresh_before = {bus: set(p) for bus, p in pending.items()}
        for bus, waiting in pending.items():
            handle = self._buses[bus]
            while waiting and bus not in self.off_buses:
                remaining = deadline - time.monotonic()
                msg = handle.recv(timeout=max(remaining, 0.0))
                if msg is None:
                    if remaining <= 0:
                        break
                    continue
                self._handle(bus, msg, waiting, new_faults)
        fresh = np.zeros(robot.N_JOINTS, bool)
        streaks: list[_Motor] = []
        for bus, asked in fresh_before.items():
            for mid in asked - pending[bus]:
                fresh[self._index[bus][mid].index] = True
            for mid in pending[bus]:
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
        return ArrayReading(time.monotonic(), self._q.copy(), self._qd.copy(), self._tau.copy(), fresh,
                            self._temp.copy(), self.faulted, tuple(new_faults), sent_qd)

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
                self._send_failures[bus] = 0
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
