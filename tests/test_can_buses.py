"""The motor array's buses: receive filters (each bus delivers its own motors' replies) and buses served
side by side (a bus that is slow to take frames, or takes none, does not hold up the others), on python-can
virtual buses against the emulated motors (no physics).

A stalled transmit (a SocketCAN bus whose queue is full because its frames lose arbitration or nobody
acknowledges them) cannot be had on a virtual bus, so :class:`HeldBus` is python-can's virtual bus with
its transmit held until the test lets it go: a send then waits, as SocketCAN's does, for at most its
timeout and fails with python-can's error. The tests judge by the order things happened in (which bus
answered before which send gave up), never by how long they took. The array serves the buses with a
thread each (``bus_threads=True``), as it does on every interface but python-can's virtual one.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from daisyd import robot
from daisyd.drivers.config import CONFIG_DIR, HardwareConfig, load_config, with_channels
from daisyd.drivers.emulator import EmulatedDaisy
from daisyd.drivers.motors import MotorArray
from daisyd.drivers.protocol import CANSIMPLE_GET_ENCODER_ESTIMATES, MotorFeedback, encode_reply

_ids = itertools.count()
ROOT = Path(__file__).resolve().parents[1]


def config(**watchdog: float) -> HardwareConfig:
    base = with_channels(load_config(CONFIG_DIR / "emulated.toml"), f"-buses-{next(_ids)}")
    # A generous deadline (the tests are about order, not speed): 10 Hz, 50 ms.
    wd = replace(base.watchdog, reply_timeout_s=0.05, max_missed_replies=3, enable_timeout_s=0.1)
    return replace(base, rate_hz=10.0, watchdog=replace(wd, **watchdog))


class Log:
    """What happened, in the order it happened, across threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, str]] = []

    def add(self, what: str, bus: str) -> None:
        with self.lock:
            self.items.append((what, bus))

    def index(self, what: str, bus: str) -> int:
        with self.lock:
            return self.items.index((what, bus))

    def last(self, what: str, bus: str) -> int:
        with self.lock:
            return max(i for i, item in enumerate(self.items) if item == (what, bus))


class HeldBus(VirtualBus):
    """A virtual bus whose transmit waits while it is held (see the module's docstring). With
    ``honours_timeout`` False it waits for the release whatever the timeout (an interface that ignores
    send timeouts)."""

    def __init__(self, channel: str, name: str, log: Log, honours_timeout: bool = True):
        super().__init__(channel=channel, receive_own_messages=False)
        self.name = name
        self.log = log
        self.honours_timeout = honours_timeout
        self.released = threading.Event()
        self.released.set()
        self.sending = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sending = True
        try:
            wait = timeout if self.honours_timeout else 10.0  # (a bound, so that a regression fails, not hangs)
            if not self.released.wait(wait):
                self.log.add("send failed", self.name)
                raise can.CanOperationError("Transmit buffer full")
            super().send(msg, timeout)
            self.log.add("sent", self.name)
        finally:
            self.sending = False


class ReplyingBus(VirtualBus):
    """The emulator's side of a bus, logging each reply it sends; ``after`` is called after each."""

    def __init__(self, channel: str, name: str, log: Log, after=lambda: None):
        super().__init__(channel=channel, receive_own_messages=False)
        self.name = name
        self.log = log
        self.after = after

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        super().send(msg, timeout)
        self.log.add("reply", self.name)
        self.after()


def _rig(cfg: HardwareConfig, held: str, log: Log, honours_timeout: bool = True, after=lambda: None):
    """The array with ``held``'s bus a :class:`HeldBus`, the emulator with logging buses."""
    emu_buses = {b.name: ReplyingBus(b.channel, b.name, log, after) for b in cfg.buses}
    emu = EmulatedDaisy(cfg, physics=False, tracker_port=None, buses=emu_buses)  # type: ignore[arg-type]
    bus = HeldBus(cfg.bus(held).channel, held, log, honours_timeout)
    arr = MotorArray(cfg, buses={held: bus}, bus_threads=True)
    return emu, emu_buses, bus, arr


def _close(emu: EmulatedDaisy, emu_buses: dict, bus: HeldBus, arr: MotorArray) -> None:
    bus.released.set()
    arr.close()
    emu.close()
    bus.shutdown()
    for b in emu_buses.values():
        b.shutdown()


def _on(cfg: HardwareConfig, bus: str) -> np.ndarray:
    return np.array([j.bus == bus for j in cfg.joints])


# -- receive filters -------------------------------------------------------------------------------


def test_each_bus_filters_on_its_motors_reply_id() -> None:
    cfg = config()
    emu = EmulatedDaisy(cfg, physics=False, tracker_port=None)
    arr = MotorArray(cfg)
    other = can.Bus(interface="virtual", channel=cfg.bus("front").channel, receive_own_messages=False)
    try:
        arr.enable()
        assert arr.filters["front"][0] == {"can_id": cfg.reply_id, "can_mask": 0x7FF, "extended": False}
        ranges = cfg.models["x8-9"].ranges
        stranger = encode_reply(MotorFeedback(99, 0.0, 0.0, 0.0), ranges)  # a reply from no motor of this bus
        other.send(can.Message(arbitration_id=0x123, data=stranger, is_extended_id=False))  # another device
        other.send(can.Message(arbitration_id=5, data=bytes(8), is_extended_id=False))  # a command to motor 5
        other.send(can.Message(arbitration_id=cfg.reply_id, data=stranger, is_extended_id=False))
        reading = arr.command(np.zeros(robot.N_JOINTS))
    finally:
        other.shutdown()
        arr.close()
        emu.close()
    # The two frames of other ids never reached the array; the one on the reply id did (MIT motors all
    # answer on it, their own id is in the data) and was found to be no motor's of this bus.
    assert arr.stats.foreign == {"front": 1, "middle": 0, "back": 0}
    assert reading.fresh.all() and reading.faulted == ()


def test_cansimple_buses_deliver_only_their_nodes_estimates() -> None:
    base = config()
    buses = (replace(base.buses[0], name="left", channel=f"odrive-left-{next(_ids)}"),
             replace(base.buses[1], name="right", channel=f"odrive-right-{next(_ids)}"))
    joints = tuple(replace(j, bus="left" if i < 9 else "right", motor_id=i + 1) for i, j in enumerate(base.joints))
    cfg = replace(base, protocol="cansimple", buses=buses, joints=joints)
    arr = MotorArray(cfg)
    other = can.Bus(interface="virtual", channel=buses[0].channel, receive_own_messages=False)
    try:
        estimates = {f["can_id"] for f in arr.filters["left"] if not f.get("extended", False)}
        assert estimates == {(node << 5) | CANSIMPLE_GET_ENCODER_ESTIMATES for node in range(1, 10)}
        for node, cmd in ((12, CANSIMPLE_GET_ENCODER_ESTIMATES),  # a node of the other bus
                          (40, CANSIMPLE_GET_ENCODER_ESTIMATES),  # a node of nobody's
                          (3, 0x001),  # a heartbeat of one of ours
                          (3, CANSIMPLE_GET_ENCODER_ESTIMATES)):  # its estimates, unasked
            other.send(can.Message(arbitration_id=(node << 5) | cmd, data=bytes(8), is_extended_id=False))
        reading = arr.query()
    finally:
        other.shutdown()
        arr.close()
    # Only node 3's estimates reached the array: found before the query went out (late), or taken for the
    # query's answer (CANSimple's estimates carry no sequence number either).
    assert arr.stats.foreign == {"left": 0, "right": 0}
    assert arr.stats.late[2] + reading.fresh[2] == 1
    assert arr.stats.late.sum() + reading.fresh.sum() == 1


# -- buses side by side ----------------------------------------------------------------------------


def test_a_slow_bus_does_not_hold_up_the_others() -> None:
    """The front bus takes no frame until both other buses' motors have answered: in one exchange every
    motor still answers, the front's after the others'."""
    cfg = config()
    log = Log()
    others = sum(j.bus != "front" for j in cfg.joints)
    count = itertools.count(1)
    state = {"armed": False}

    def after() -> None:
        if state["armed"] and next(count) == others:
            bus.released.set()

    emu, emu_buses, bus, arr = _rig(cfg, "front", log, after=after)
    try:
        arr.enable()
        bus.released.clear()
        state["armed"] = True
        start = len(log.items)
        reading = arr.command(np.full(robot.N_JOINTS, 0.1))
        items = log.items[start:]
    finally:
        _close(emu, emu_buses, bus, arr)
    assert reading.fresh.all() and reading.faulted == ()
    assert arr.stats.bus_errors == {"front": 0, "middle": 0, "back": 0}
    first_front = items.index(("sent", "front"))
    assert [w for w, b in items[:first_front] if w == "reply"] == ["reply"] * others
    assert items[first_front:].count(("reply", "front")) == sum(_on(cfg, "front"))


def test_a_bus_that_takes_no_frames_goes_off_and_the_others_go_on() -> None:
    """The front bus takes nothing: its sends give up at the reply deadline and it goes off (its motors
    faulted), after the other buses' motors had answered; the next exchange leaves it out."""
    cfg = config()
    log = Log()
    emu, emu_buses, bus, arr = _rig(cfg, "front", log)
    try:
        arr.enable()
        bus.released.clear()
        start = len(log.items)
        first = arr.command(np.zeros(robot.N_JOINTS))
        items = log.items[start:]
        second = arr.command(np.zeros(robot.N_JOINTS))
    finally:
        _close(emu, emu_buses, bus, arr)
    front = _on(cfg, "front")
    assert first.fresh[~front].all() and not first.fresh[front].any()
    assert set(first.new_faults) == {j.joint for j in cfg.joints if j.bus == "front"}
    assert arr.off_buses == {"front"} and "bus_off" in arr.events.kinds()
    gave_up = items.index(("send failed", "front"))
    assert items[:gave_up].count(("reply", "middle")) + items[:gave_up].count(("reply", "back")) == sum(~front)
    assert second.fresh[~front].all() and not any(j in second.faulted for j in np.array(robot.JOINT_NAMES)[~front])


def test_a_bus_stuck_in_a_send_is_left_out_and_its_motors_faulted() -> None:
    """The middle bus's interface ignores send timeouts and blocks: each exchange still ends, the other
    buses' motors fresh, while the middle bus is stuck; its motors miss their replies until they are
    faulted; once it comes free its late round is counted, and enable takes it back."""
    cfg = config()
    log = Log()
    emu, emu_buses, bus, arr = _rig(cfg, "middle", log, honours_timeout=False)
    middle = _on(cfg, "middle")
    try:
        arr.enable()
        bus.released.clear()
        readings = []
        for _ in range(cfg.watchdog.max_missed_replies):
            readings.append(arr.command(np.zeros(robot.N_JOINTS)))
            assert bus.sending  # the exchange ended with the middle bus's send still blocked
        bus.released.set()
        # The stuck round comes back, and a later exchange serves the middle bus again.
        for _ in range(20):
            after = arr.query()
            if after.fresh.all():
                break
    finally:
        _close(emu, emu_buses, bus, arr)
    for r in readings:
        assert r.fresh[~middle].all() and not r.fresh[middle].any()
    assert set(readings[-1].faulted) == {j.joint for j in cfg.joints if j.bus == "middle"}
    assert not readings[0].faulted
    assert after.fresh.all()


def test_the_multicast_buses_each_have_a_port_of_their_own() -> None:
    """A udp_multicast socket hears every group joined on its port: buses sharing one would carry each
    other's frames (with MIT motors numbered alike on every bus, another bus's reply would pass as ours)."""
    cfg = load_config(CONFIG_DIR / "emulated-multicast.toml")
    assert len({b.port for b in cfg.buses}) == len(cfg.buses) and all(b.port for b in cfg.buses)
    assert cfg.buses[1].can_kwargs() == {"interface": "udp_multicast", "channel": cfg.buses[1].channel,
                                         "port": cfg.buses[1].port}


def test_bench_can_runs_the_emulator_in_another_process() -> None:
    """``daisyd bench can`` over udp_multicast in a private network namespace: its figures, the host's own."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare(1) and ip(8) to make a private network namespace")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"the kernel refuses a private network namespace: {probe.stderr.strip()}")
    r = subprocess.run([sys.executable, "-m", "daisyd", "bench", "can", "--json", "--seconds", "0.5",
                        "--realtime-priority", "0"], capture_output=True, text=True, timeout=120, cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout)
    assert figures["emulator"] == "process" and figures["interface"] == "udp_multicast" and figures["buses"] == 3
    assert figures["exchanges"] > 0 and figures["motor_exchanges_per_s"] == pytest.approx(
        18 * figures["exchanges_per_s"], rel=1e-3)
    assert figures["foreign_frames"] == 0  # each bus hears its own motors only (a port of its own)
    assert figures["cpu_ms_per_exchange"] > 0 and figures["emulator_cpu_ms_per_exchange"] > 0
