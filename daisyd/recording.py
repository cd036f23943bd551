"""Recordings in the tools robotics people use: MCAP files and the Foxglove live view.

A :class:`Recorder` takes what the control loop and the jobs produce (every tick's
:class:`~daisyd.control.Telemetry`, every finished :class:`~daisyd.control.CycleRecord`, the planner's
decisions, events, the learning curve) and writes it to any number of *outputs*: MCAP files (one per run),
a session's rotating files (:class:`Session`) and a Foxglove WebSocket server's live view. A tick is written
into a row of an array by the thread that reports it (a few microseconds) and the other items are queued;
every :data:`BATCH_S` a feeder thread hands what came, in order, to a process of the recorder's own, which
builds and writes every message (:func:`writer_main`).

Topics (JSON with a JSON schema unless a Foxglove well-known schema fits, and the state, written every
tick, packed in the ROS 1 encoding (:data:`STATE_DEFINITION`), which Foxglove decodes as well; joint arrays (18,) in
``daisyd.robot.JOINT_NAMES`` order, world = the tracker's frame):

==========================  ======================  ============================================================
topic                       schema                  what, when
==========================  ======================  ============================================================
``/daisyd/state``           ``daisyd/State`` (ros1) every tick: q (rad), qd (rad/s), command (rad/s), target
                                                    (rad), pose (m, rad) and its validity, faults, primitive,
                                                    phase, enabled, the learning sample taken (or null)
``/daisyd/pose``            ``foxglove.PoseInFrame`` at :data:`POSE_HZ` while the tracker sees the body (frame
                                                    ``world``), for the 3D panel
``/daisyd/cycle``           ``daisyd.Cycle``        every finished cycle: name, tag, start and end poses, samples,
                                                    its fastest joint over its rating
``/daisyd/plan``            ``daisyd.Plan``         every cycle of a goal run, as it starts: the decision that
                                                    chose it (waypoints, sequence, predicted poses, distance)
``/daisyd/plan_scene``      ``foxglove.SceneUpdate`` the same decision for the 3D panel: waypoints, the predicted
                                                    path, the tracked path so far
``/daisyd/events``          ``foxglove.Log``        the daemon's events (and a command's own)
``/daisyd/learning_curve``  ``daisyd.LearningCurve`` every training iteration: return, speeds, test figures
``/daisyd/outcome``         ``daisyd.Outcome``      once, at the end of a goal run: reached, state, reason
==========================  ======================  ============================================================

Log times are the backend's clock (its ``RobotState.t``) anchored at the wall clock of the recording's
first tick, so a lockstep simulation faster than real time still plays back at its own pace and
everything in a file is stamped on one clock: the other topics at the latest tick's time (what comes before
the first tick, such as the first plan, at the first tick's). Needs the ``record`` extra (``mcap``, ``foxglove-sdk``).
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import itertools
import json
import math
import os
import pickle
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from daisyd import robot
from daisyd.types import RobotState

if TYPE_CHECKING:
    from daisyd.control import CycleRecord, Telemetry

STATE = "/daisyd/state"
POSE = "/daisyd/pose"
CYCLE = "/daisyd/cycle"
PLAN = "/daisyd/plan"
PLAN_SCENE = "/daisyd/plan_scene"
EVENTS = "/daisyd/events"
LEARNING_CURVE = "/daisyd/learning_curve"
OUTCOME = "/daisyd/outcome"
TOPICS = (STATE, POSE, CYCLE, PLAN, PLAN_SCENE, EVENTS, LEARNING_CURVE, OUTCOME)
#: ``/daisyd/pose`` messages per second of the backend's clock (the 3D panel's; the state has every tick's).
POSE_HZ = 50.0
POSE_PERIOD_NS = int(1e9 / POSE_HZ)
#: How often (s) the recorder sends what came to its process (commands go at once).
BATCH_S = 0.05
#: How often (s) at most the recording process reports its counts (written, dropped) between commands.
COUNTS_S = 1.0
#: The file name of a run's recording in its run directory.
RECORDING_NAME = "recording.mcap"
#: The frame the poses are in (the tracker's).
WORLD_FRAME = "world"
#: The names of a session's rotating files (``open_session``): UTC start time, then a sequence number.
SESSION_GLOB = "session-*.mcap"

_EXTRA_HELP = "install the record extra: pip install 'daisyd[record]' (mcap, foxglove-sdk)"


class RecordingUnavailable(ValueError):
    """The ``record`` extra is not installed."""


def require() -> Any:
    """The foxglove SDK module, or :class:`RecordingUnavailable` saying how to install it."""
    try:
        import foxglove
        import mcap  # noqa: F401 - the reader, for replay and tests
    except ImportError as e:
        raise RecordingUnavailable(f"recording needs the foxglove-sdk and mcap packages ({e}): {_EXTRA_HELP}") from None
    return foxglove


def available() -> bool:
    try:
        require()
    except RecordingUnavailable:
        return False
    return True


# -- schemas (JSON schema, draft 2020-12) ------------------------------------------------------------
_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_JOINTS = {"type": "array", "items": _NUM, "minItems": robot.N_JOINTS, "maxItems": robot.N_JOINTS}
_POSE = {"type": "object", "description": "world frame: m and rad (roll, pitch, yaw: intrinsic z-y-x)",
         "properties": {k: _NUM_OR_NULL for k in ("x", "y", "z", "roll", "pitch", "yaw")}}
_POSE6 = {"type": ["array", "null"], "items": _NUM_OR_NULL, "description": "x, y, z (m), roll, pitch, yaw (rad)"}
_XYYAW = {"type": "array", "items": {"type": "array", "items": _NUM}, "description": "(x m, y m, yaw rad) rows"}
_XY = {"type": "array", "items": {"type": "array", "items": _NUM}, "description": "(x, y) rows, m"}
SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    CYCLE: ("daisyd.Cycle", {
        "type": "object", "title": "daisyd.Cycle",
        "properties": {"name": {"type": "string"}, "tag": {"type": "string"}, "period_s": _NUM,
                       "complete": {"type": "boolean"}, "tracked": {"type": "boolean"},
                       "samples": {"type": "integer"}, "start": _POSE6, "end": _POSE6,
                       "start_t": _NUM, "end_t": {"type": ["number", "null"]},
                       "peak_speed_ratio": {"type": "number", "description": "the cycle's fastest joint at any "
                                            "tick, over its rated speed (the safety layer trips past 2)"}}}),
    PLAN: ("daisyd.Plan", {
        "type": "object", "title": "daisyd.Plan",
        "properties": {"state": {"type": "string"}, "waypoints": _XY, "index": {"type": "integer"},
                       "distance_m": {"type": ["number", "null"]}, "cycles": {"type": "integer"},
                       "sequence": {"type": "array", "items": {"type": "string"}},
                       "predicted": _XYYAW, "path": _XY, "reason": {"type": "string"},
                       "playing": {"type": "string", "description": "the primitive of the cycle it chose"}}}),
    LEARNING_CURVE: ("daisyd.LearningCurve", {
        "type": "object", "title": "daisyd.LearningCurve",
        "description": "One training iteration (the run's learning_curve.csv row)",
        "additionalProperties": True,
        "properties": {"iteration": {"type": "integer"}, "samples": {"type": "integer"}, "return": _NUM,
                       "eval": {"type": ["object", "null"]}}}),
    OUTCOME: ("daisyd.Outcome", {
        "type": "object", "title": "daisyd.Outcome",
        "properties": {"reached": {"type": "boolean"}, "state": {"type": "string"}, "reason": {"type": "string"},
                       "cycles": {"type": "integer"}, "distance_m": {"type": ["number", "null"]},
                       "waypoints": _XY}}),
}


#: ``/daisyd/state`` is written at the loop rate, so it is packed (ROS 1 message encoding, which Foxglove
#: decodes from this definition) rather than JSON: a JSON state took ~20 times as long to make, and on a
#: simulator stepped faster than real time it halved the steps per second (``daisyd bench sim --record``).
STATE_SCHEMA_NAME = "daisyd/State"
STATE_DEFINITION = f"""# One control tick. Joint arrays in daisyd.robot.JOINT_NAMES order; world = the tracker's frame.
uint32 tick
float64 t
float64[{robot.N_JOINTS}] q
float64[{robot.N_JOINTS}] qd
float64[{robot.N_JOINTS}] command
float64[{robot.N_JOINTS}] target
float64 x
float64 y
float64 z
float64 roll
float64 pitch
float64 yaw
bool pose_valid
bool enabled
float64 phase
int32 sample
string primitive
string cycle_tag
string[] faults
float64[] tau
float64[] temperature
"""
#: Units: t s (backend clock), q and target rad, qd and command rad/s, x y z m, roll pitch yaw rad
#: (intrinsic z-y-x), tau N m, temperature deg C; target NaN while disabled; sample -1 on ticks that took
#: no learning sample; tau and temperature empty where the backend does not measure them.
_HEAD = struct.Struct("<Id")
_POSE_ETC = struct.Struct("<6d??di")
_U32 = struct.Struct("<I")
_F8 = np.dtype("<f8")
_EMPTY = _U32.pack(0)
_N = robot.N_JOINTS
_NAN18 = np.full(_N, np.nan, dtype=_F8)
_JOINT_ROW = (_F8, (_N,))
#: The part of a state message every tick has (ROS 1: packed, little-endian), as one row of an array, so
#: that a block of ticks is packed in a few array operations; the strings and the variable-length arrays
#: follow it.
STATE_FIXED = np.dtype([("tick", "<u4"), ("t", _F8), ("q", *_JOINT_ROW), ("qd", *_JOINT_ROW),
                        ("command", *_JOINT_ROW), ("target", *_JOINT_ROW), ("pose", _F8, (6,)),
                        ("pose_valid", "?"), ("enabled", "?"), ("phase", _F8), ("sample", "<i4")])
assert STATE_FIXED.itemsize == _HEAD.size + 4 * _N * 8 + _POSE_ETC.size

#: A tick as the recorder keeps it until it is sent: one float64 row of a ring array, written by the
#: tick's own thread in two array operations (:func:`fill_row`) while its arrays are in the cache. The
#: joint arrays (q, qd, command, target, tau, temperature; NaN where there is none), then the scalars, the
#: index of the tick's strings (primitive, cycle tag, faults) in the recorder's table among them.
ROW_ARRAYS = ("q", "qd", "command", "target", "tau", "temperature")
ROW_SCALARS = ("tick", "t", "x", "y", "z", "roll", "pitch", "yaw", "phase", "pose_valid", "enabled", "sample",
               "strings", "has_tau", "has_temperature")
_SCALAR0 = len(ROW_ARRAYS) * _N
ROW_WIDTH = _SCALAR0 + len(ROW_SCALARS)
_COL = {name: _SCALAR0 + i for i, name in enumerate(ROW_SCALARS)}
_TICK, _T, _X, _PHASE, _VALID, _ENABLED, _SAMPLE, _STRINGS, _HAS_TAU, _HAS_TEMP = (
    _COL[k] for k in ("tick", "t", "x", "phase", "pose_valid", "enabled", "sample", "strings", "has_tau",
                      "has_temperature"))

#: The strings of a tick: primitive, cycle tag, faults.
Strings = tuple[str, str, tuple[str, ...]]


def fill_row(row: np.ndarray, tick: int, state: RobotState, command: np.ndarray, target: np.ndarray | None,
             phase: float, enabled: bool, sample: int, strings: int) -> None:
    """Write one tick into ``row`` (:data:`ROW_WIDTH` float64s); ``strings``: its strings' index. ValueError
    where a joint array does not hold 18 values."""
    tau, temperature, p = state.tau, state.temperature, state.pose
    np.concatenate((state.q, state.qd, command, _NAN18 if target is None else target,
                    _NAN18 if tau is None else tau, _NAN18 if temperature is None else temperature),
                   out=row[:_SCALAR0])
    row[_SCALAR0:] = (tick, state.t, p.x, p.y, p.z, p.roll, p.pitch, p.yaw, phase, state.pose_valid, enabled,
                      sample, strings, tau is not None, temperature is not None)


def _ros_string(text: str) -> bytes:
    b = text.encode()
    return _U32.pack(len(b)) + b


def strings_bytes(strings: Strings) -> bytes:
    """The ROS 1 encoding of a tick's strings, as they follow the fixed part of its state message."""
    primitive, cycle_tag, faults = strings
    return b"".join((_ros_string(primitive), _ros_string(cycle_tag), _U32.pack(len(faults)),
                     *(_ros_string(f) for f in faults)))


def _joint_floats(rows: np.ndarray, start: int, present: np.ndarray) -> list[bytes]:
    head = _U32.pack(_N)
    block = np.ascontiguousarray(rows[:, start:start + _N])
    return [head + block[i].tobytes() if present[i] else _EMPTY for i in range(len(rows))]


def encode_rows(rows: np.ndarray, strings: list[bytes]) -> list[bytes]:
    """``/daisyd/state`` of each tick of ``rows`` (:func:`fill_row`'s), in the ROS 1 encoding of
    :data:`STATE_DEFINITION`; ``strings``: the encoded strings (:func:`strings_bytes`) by index."""
    n = len(rows)
    fixed = np.empty(n, STATE_FIXED)
    fixed["tick"] = rows[:, _TICK].astype(np.int64).astype(np.uint32)  # modulo 2**32, as the field is
    fixed["t"] = rows[:, _T]
    for i, name in enumerate(ROW_ARRAYS[:4]):
        fixed[name] = rows[:, i * _N:(i + 1) * _N]
    fixed["pose"] = rows[:, _X:_X + 6]
    fixed["pose_valid"] = rows[:, _VALID] != 0
    fixed["enabled"] = rows[:, _ENABLED] != 0
    fixed["phase"] = rows[:, _PHASE]
    fixed["sample"] = rows[:, _SAMPLE].astype(np.int32)
    packed = memoryview(fixed.tobytes())
    size = STATE_FIXED.itemsize
    key = rows[:, _STRINGS].astype(np.int64)
    tau = _joint_floats(rows, 4 * _N, rows[:, _HAS_TAU] != 0)
    temperature = _joint_floats(rows, 5 * _N, rows[:, _HAS_TEMP] != 0)
    return [b"".join((packed[i * size:(i + 1) * size], strings[key[i]], tau[i], temperature[i])) for i in range(n)]


def encode_state(tel: Telemetry) -> bytes:
    """``/daisyd/state`` for one tick (what the recorder writes of it)."""
    row = np.empty((1, ROW_WIDTH), _F8)
    fill_row(row[0], tel.tick, tel.state, tel.command, tel.target, tel.phase, tel.enabled,
             tel.sample.index if tel.sample is not None else -1, 0)
    return encode_rows(row, [strings_bytes((tel.primitive, tel.cycle_tag, tel.state.faults))])[0]


def decode_state(data: bytes) -> dict[str, Any]:
    """The fields of an :func:`encode_state` message (arrays as numpy arrays)."""
    n = robot.N_JOINTS
    tick, t = _HEAD.unpack_from(data, 0)
    off = _HEAD.size
    joints = np.frombuffer(data, dtype="<f8", count=4 * n, offset=off).reshape(4, n)
    off += 4 * n * 8
    x, y, z, roll, pitch, yaw, pose_valid, enabled, phase, sample = _POSE_ETC.unpack_from(data, off)
    off += _POSE_ETC.size

    def string() -> str:
        nonlocal off
        (length,) = _U32.unpack_from(data, off)
        text = data[off + 4:off + 4 + length].decode()
        off += 4 + length
        return text

    def floats() -> np.ndarray:
        nonlocal off
        (count,) = _U32.unpack_from(data, off)
        a = np.frombuffer(data, dtype="<f8", count=count, offset=off + 4)
        off += 4 + 8 * count
        return a

    primitive, cycle_tag = string(), string()
    (n_faults,) = _U32.unpack_from(data, off)
    off += 4
    faults = [string() for _ in range(n_faults)]
    tau, temperature = floats(), floats()
    if off != len(data):
        raise ValueError(f"a state message of {len(data)} bytes holds {off}")
    return {"tick": tick, "t": t, "q": joints[0], "qd": joints[1], "command": joints[2], "target": joints[3],
            "pose": {"x": x, "y": y, "z": z, "roll": roll, "pitch": pitch, "yaw": yaw}, "pose_valid": pose_valid,
            "enabled": enabled, "phase": phase, "sample": None if sample < 0 else sample, "primitive": primitive,
            "cycle_tag": cycle_tag, "faults": faults, "tau": tau, "temperature": temperature}


# -- messages (pure) ---------------------------------------------------------------------------------
def _f(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _floats(a: np.ndarray | None, digits: int = 6) -> list[float | None] | None:
    if a is None:
        return None
    return [round(float(v), digits) if math.isfinite(v) else None for v in np.asarray(a, dtype=float)]


def cycle_message(record: CycleRecord) -> dict[str, Any]:
    """``/daisyd/cycle`` for one finished cycle."""
    end = record.end
    return {"name": record.name, "tag": record.tag, "period_s": record.period_s, "complete": record.complete,
            "tracked": record.tracked, "samples": len(record.samples),
            "start": _floats(record.start.pose.as_array()),
            "end": _floats(end.pose.as_array()) if end is not None else None,
            "start_t": record.start.t, "end_t": end.t if end is not None else None,
            "peak_speed_ratio": round(record.peak_speed_ratio, 4)}


def plan_message(status: Any, playing: str = "") -> dict[str, Any]:
    """``/daisyd/plan`` from a :class:`daisyd.planner.goals.GoalStatus` (the decision that chose ``playing``)."""
    return {"state": status.state, "waypoints": [list(w) for w in status.waypoints], "index": status.index,
            "distance_m": status.distance_m if math.isfinite(status.distance_m) else None,
            "cycles": status.cycles, "sequence": list(status.plan), "predicted": [list(p) for p in status.predicted],
            "path": [list(p) for p in status.path], "reason": status.reason, "playing": playing}


def outcome_message(status: Any) -> dict[str, Any]:
    """``/daisyd/outcome`` from a goal run's final :class:`daisyd.planner.goals.GoalStatus`."""
    return {"reached": bool(status.reached), "state": status.state, "reason": status.reason,
            "cycles": status.cycles, "distance_m": status.distance_m if math.isfinite(status.distance_m) else None,
            "waypoints": [list(w) for w in status.waypoints]}


def curve_row(progress: Any) -> dict[str, Any]:
    """``/daisyd/learning_curve`` from a training :class:`daisyd.learning.train.Progress` after an update:
    the iteration, the samples so far, the mean per-sample reward, the train speed (m/s, or rad per cycle
    clockwise for a turn) and the test evaluation (when the run has an evaluator)."""
    return {"iteration": int(progress.iteration), "iterations": int(progress.iterations),
            "samples": int(progress.samples), "return": _f(float(progress.ret)), "speed": _f(float(progress.speed)),
            "eval": progress.eval}


def quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the intrinsic z-y-x rotation (yaw, then pitch, then roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)


class _Foxglove:
    """Builders of the well-known messages (the SDK's classes, encoded by the SDK)."""

    def __init__(self) -> None:
        from foxglove import messages as m

        self.m = m

    def timestamp(self, ns: int) -> Any:
        return self.m.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def pose(self, x: float, y: float, z: float, rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Any:
        qx, qy, qz, qw = quaternion(*rpy)
        return self.m.Pose(position=self.m.Vector3(x=x, y=y, z=z), orientation=self.m.Quaternion(x=qx, y=qy, z=qz, w=qw))

    def pose_in_frame(self, p: list[float], ns: int) -> Any:
        """``p``: x, y, z, roll, pitch, yaw."""
        return self.m.PoseInFrame(timestamp=self.timestamp(ns), frame_id=WORLD_FRAME,
                                  pose=self.pose(p[0], p[1], p[2], (p[3], p[4], p[5])))

    def log(self, level: str, message: str, name: str, ns: int) -> Any:
        lv = {"warning": self.m.LogLevel.Warning, "error": self.m.LogLevel.Error}.get(level, self.m.LogLevel.Info)
        return self.m.Log(timestamp=self.timestamp(ns), level=lv, message=message, name=name)

    def plan_scene(self, plan: Mapping[str, Any], ns: int) -> Any:
        m = self.m
        stamp = self.timestamp(ns)

        def line(points: list[list[float]], rgba: tuple[float, float, float, float], z: float) -> Any:
            return m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, thickness=0.02,
                                   points=[m.Point3(x=float(p[0]), y=float(p[1]), z=z) for p in points],
                                   color=m.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))

        size = m.Vector3(x=0.15, y=0.15, z=0.15)
        spheres = [m.SpherePrimitive(pose=self.pose(float(x), float(y), 0.0), size=size,
                                     color=m.Color(r=0.1, g=0.7, b=0.2, a=0.8 if i >= plan["index"] else 0.3))
                   for i, (x, y) in enumerate(plan["waypoints"])]
        lines = []
        if len(plan["predicted"]) >= 2:
            lines.append(line(plan["predicted"], (1.0, 0.5, 0.0, 1.0), 0.05))
        if len(plan["path"]) >= 2:
            lines.append(line(plan["path"], (0.2, 0.4, 1.0, 1.0), 0.02))
        return m.SceneUpdate(entities=[m.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="goal",
                                                     frame_locked=False, spheres=spheres, lines=lines)])


class Output:
    """One destination of the recorder's topics: a Foxglove context with an MCAP file on it, or one that a
    live server serves. Used in the recording process only.

    A file's channels are made on a topic's first message (every topic in a file has messages); a live
    one's all at once, so that a client sees them advertised, and nothing is encoded for a topic no
    client subscribed to."""

    def __init__(self, context: Any, live: bool, writer: Any = None, path: Path | None = None):
        self.context = context
        self.live = live
        self.writer = writer
        self.path = path
        self.messages = 0
        #: The log time of the file's first message (ns; 0 before it).
        self.first_ns = 0
        self._channels: dict[str, Any] = {}
        if live:
            for topic in TOPICS:
                self.channel(topic)

    def channel(self, topic: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove
            from foxglove import channels as fc

            if topic == STATE:
                ch = foxglove.Channel(topic, message_encoding="ros1", context=self.context,
                                      schema=foxglove.Schema(name=STATE_SCHEMA_NAME, encoding="ros1msg",
                                                             data=STATE_DEFINITION.encode()))
            elif topic in SCHEMAS:
                name, schema = SCHEMAS[topic]
                ch = foxglove.Channel(topic, message_encoding="json", context=self.context,
                                      schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                             data=json.dumps(schema).encode()))
            else:
                kind = {POSE: fc.PoseInFrameChannel, PLAN_SCENE: fc.SceneUpdateChannel, EVENTS: fc.LogChannel}[topic]
                ch = kind(topic, context=self.context)
            self._channels[topic] = ch
        return ch

    def wants(self, topic: str) -> bool:
        return not self.live or self.channel(topic).has_sinks()

    def log(self, topic: str, message: Any, ns: int) -> None:
        self.channel(topic).log(message, log_time=ns)
        self.messages += 1
        if not self.first_ns:
            self.first_ns = ns

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class Session:
    """A recording of everything, in files of ``directory`` that rotate: the current one is finished and a
    new one started once it holds ``max_bytes`` on disk or ``max_s`` of the recording's clock, and only the
    newest ``keep`` of the directory's session files (this session's and earlier ones') are kept."""

    def __init__(self, directory: Path, max_bytes: int, max_s: float, keep: int, metadata: Mapping[str, str]):
        if max_bytes < 1 or not max_s > 0 or keep < 1:
            raise ValueError(f"a session needs max_bytes >= 1, max_s > 0 and keep >= 1, got {max_bytes}, {max_s}, "
                             f"{keep}")
        self.directory = directory
        self.max_bytes = max_bytes
        self.max_ns = int(max_s * 1e9)
        self.keep = keep
        self.metadata = dict(metadata)
        self.output: Output | None = None
        self.files = 0
        self.removed = 0

    def next_path(self) -> Path:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        self.files += 1
        return self.directory / f"session-{stamp}-{self.files:04d}.mcap"

    def due(self, now_ns: int) -> bool:
        """Whether the current file is full (by its size on disk, or the span of its log times)."""
        o = self.output
        if o is None or not o.messages:
            return False
        if o.first_ns and now_ns - o.first_ns >= self.max_ns:
            return True
        try:
            return o.path is not None and o.path.stat().st_size >= self.max_bytes
        except OSError:
            return False

    def prune(self) -> None:
        """Remove the oldest session files beyond ``keep`` (never the open one)."""
        current = self.output.path if self.output is not None else None
        files = sorted(p for p in self.directory.glob(SESSION_GLOB) if p != current)
        for old in files[:max(0, len(files) - (self.keep - (current is not None)))]:
            try:
                old.unlink()
                self.removed += 1
            except OSError:
                pass


#: The recorder's commands, answered by its process (the other items are messages).
_COMMANDS = ("open", "close", "live", "session", "stop")
#: How long (s) :meth:`Recorder.close` waits for the recording process to finish its files and exit.
CLOSE_TIMEOUT_S = 30.0


class RecorderGone(RuntimeError):
    """The recording process ended (or could not be reached): nothing more is recorded."""


class Recorder:
    """Records the loop, the jobs and the events into its outputs, which a process of its own writes
    (see the module docstring). Every method may be called from any thread and returns at once, but
    :meth:`open_file`, :meth:`close_file`, :meth:`open_session`, :meth:`add_live` and :meth:`close`, which
    wait for the recording process to have done it.

    Here, a tick is written into a row of a ring array by the thread that reports it (:func:`fill_row`: two
    array operations, while its arrays are in the cache) and the other items are queued as they are; a
    feeder thread sends what came every :data:`BATCH_S`, in order, to the recording process
    (:func:`writer_main`), which builds and writes every message. A loop that steps a simulator faster
    than real time thus pays a few microseconds a tick and shares the interpreter lock with one short copy
    per batch. If this process dies, the recording process reads the end of its input and finishes every
    file.

    ``on_tick`` and ``on_cycle`` are the control loop's listeners. ``max_ticks`` (rows of the ring: 82 s of
    a 200 Hz loop) and ``max_queue`` (other items) bound the backlog: past them, items are dropped and
    counted (``dropped``), never waited for."""

    def __init__(self, max_ticks: int = 16_384, max_queue: int = 50_000):
        require()
        self.max_queue = max_queue
        #: Items other than ticks, each with the number of ticks written before it: (ticks, item).
        self._queue: collections.deque[tuple[int, tuple[Any, ...]]] = collections.deque()
        self._ring = np.empty((max_ticks, ROW_WIDTH), _F8)
        self._written_ticks = 0  # ticks written into the ring (by the sources)
        self._sent_ticks = 0  # ticks sent (by the feeder)
        self._tick_lock = threading.Lock()
        self._strings: dict[Strings, int] = {}
        self._string_list: list[Strings] = []
        self._strings_sent = 0
        self._dropped_here = 0
        self._dropped_there = 0
        self.written = 0
        self.last_error: str | None = None
        self._files = 0
        self._session_dir: Path | None = None
        self._pending: dict[int, concurrent.futures.Future[Any]] = {}
        self._ids = itertools.count(1)
        self._gone: str | None = None
        here, there = socket.socketpair()
        package_root = str(Path(__file__).resolve().parents[1])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            p for p in (package_root, os.environ.get("PYTHONPATH", "")) if p)}
        try:
            # A session of its own: a Ctrl-C at the terminal is for the command, which finishes the files.
            self._process = subprocess.Popen(
                [sys.executable, "-c", "import sys; from daisyd.recording import writer_main; "
                 "writer_main(int(sys.argv[1]))", str(there.fileno())],
                pass_fds=(there.fileno(),), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env,
                start_new_session=True)
        finally:
            there.close()
        self._conn = Connection(here.detach())
        self._running = True
        self._wake = threading.Event()
        self._feeder = threading.Thread(target=self._feed, name="daisyd-recorder", daemon=True)
        self._receiver = threading.Thread(target=self._receive, name="daisyd-recorder-replies", daemon=True)
        self._feeder.start()
        self._receiver.start()

    # -- sources (any thread, never blocking) ---------------------------------------------------------
    def _put(self, item: tuple[Any, ...]) -> None:
        if not self._running or len(self._queue) >= self.max_queue:
            self._dropped_here += 1
            return
        self._queue.append((self._written_ticks, item))

    def on_step(self, tick: int, state: RobotState, command: np.ndarray, target: np.ndarray | None = None,
                primitive: str = "", phase: float = 0.0, enabled: bool = True, sample: int = -1,
                cycle_tag: str = "") -> None:
        """One tick, from its fields (``sample``: the learning sample's index, -1 for none): what
        :meth:`on_tick` records of a :class:`~daisyd.control.Telemetry`, for a loop that has none
        (``daisyd bench sim``: building one costs more than recording it)."""
        key = (primitive, cycle_tag, state.faults)
        strings = self._strings.get(key)
        with self._tick_lock:
            if strings is None:
                strings = self._strings.setdefault(key, len(self._string_list))
                if strings == len(self._string_list):
                    self._string_list.append(key)
            w = self._written_ticks
            ring = self._ring
            if not self._running or w - self._sent_ticks >= len(ring):
                self._dropped_here += 1
                return
            try:
                fill_row(ring[w % len(ring)], tick, state, command, target, phase, enabled, sample, strings)
            except (ValueError, TypeError) as e:
                self._dropped_here += 1
                self.last_error = f"a tick not recorded: {type(e).__name__}: {e}"
                return
            self._written_ticks = w + 1

    def on_tick(self, telemetry: Telemetry) -> None:
        tel = telemetry
        self.on_step(tel.tick, tel.state, tel.command, tel.target, tel.primitive, tel.phase, tel.enabled,
                     tel.sample.index if tel.sample is not None else -1, tel.cycle_tag)

    def on_cycle(self, record: CycleRecord) -> None:
        self._put(("cycle", record))

    def attach(self, loop: Any) -> None:
        """Record every tick and cycle of ``loop`` (a :class:`daisyd.control.ControlLoop`)."""
        loop.tick_listeners.append(self.on_tick)
        loop.cycle_listeners.append(self.on_cycle)

    def plan(self, status: Any, playing: str = "") -> None:
        """A goal run's decision (a :class:`daisyd.planner.goals.GoalStatus`) that chose the cycle of
        ``playing`` about to start."""
        self._put(("plan", plan_message(status, playing)))

    def outcome(self, status: Any) -> None:
        self._put(("outcome", outcome_message(status)))

    def event(self, kind: str, message: str, level: str = "info") -> None:
        self._put(("event", kind, message, level))

    def curve(self, row: Mapping[str, Any]) -> None:
        """One training iteration's row of the learning curve (plain JSON values)."""
        self._put(("curve", dict(row)))

    @property
    def dropped(self) -> int:
        """Items not recorded: past ``max_queue`` here, or that could not be written there."""
        return self._dropped_here + self._dropped_there

    # -- outputs (wait for the recording process) ----------------------------------------------------
    def _call(self, *item: Any, timeout: float = 30.0) -> Any:
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        if self._gone is not None or not self._running:
            raise RecorderGone(self._gone or "the recorder is closed")
        # Commands are never dropped: they are rare and must not be lost; the feeder sends them at once.
        self._queue.append((self._written_ticks, (*item, future)))
        self._wake.set()
        return future.result(timeout)

    def open_file(self, path: str | Path, metadata: Mapping[str, str] | None = None) -> Path:
        """Start recording into a new MCAP file at ``path`` (replaced if it exists)."""
        opened = Path(self._call("open", Path(path).absolute(), dict(metadata or {})))
        self._files += 1
        return opened

    def close_file(self, path: str | Path, metadata: Mapping[str, str] | None = None) -> int:
        """Finish the file at ``path`` (after everything queued before); returns its message count."""
        messages = int(self._call("close", Path(path).absolute(), dict(metadata or {})))
        self._files -= 1
        return messages

    def open_session(self, directory: str | Path, max_bytes: int, max_s: float, keep: int,
                     metadata: Mapping[str, str] | None = None) -> Path:
        """Record everything into rotating files in ``directory`` (see :class:`Session`) until :meth:`close`;
        returns the first file's path."""
        session = Session(Path(directory).absolute(), max_bytes, max_s, keep, dict(metadata or {}))
        first = Path(self._call("session", session))
        self._session_dir = session.directory
        return first

    @property
    def session_files(self) -> list[Path]:
        """The session's files on disk, oldest first (the last one is being written)."""
        d = self._session_dir
        return sorted(d.glob(SESSION_GLOB)) if d is not None else []

    def add_live(self, name: str = "daisyd") -> int:
        """Also publish into a Foxglove WebSocket server that the recording process starts on a loopback
        port; returns that port (:class:`daisyd.daemon.foxglove_live.FoxgloveLive` is the gate to it)."""
        return int(self._call("live", name))

    @property
    def recording(self) -> bool:
        return self._files > 0 or self._session_dir is not None

    def close(self) -> None:
        """Write what is queued, finish every file and end the recording process."""
        if self._running:
            try:
                self._call("stop", timeout=CLOSE_TIMEOUT_S)
            except (RecorderGone, concurrent.futures.TimeoutError) as e:
                self.last_error = self.last_error or f"{type(e).__name__}: {e}"
            self._running = False
            self._feeder.join(5.0)
        try:
            self._process.wait(CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._conn.close()
        self._receiver.join(5.0)

    # -- the feeder thread: what is queued, in order, to the recording process -------------------------
    def _rows(self, start: int, end: int) -> np.ndarray:
        """A copy of the ring's rows of ticks ``start`` to ``end`` (not included), across its wrap."""
        return self._ring[np.arange(start, end) % len(self._ring)]

    def _batch(self) -> tuple[list[tuple[Any, ...]], bool]:
        """What came since the last batch, as the recording process's segments, in order: the strings new
        to its table, the ticks' rows and the other items; and whether the stop is among them."""
        pop = self._queue.popleft
        items = [pop() for _ in range(len(self._queue))]
        # Read after the items: every item taken was queued after the ticks it counts, and the rows of
        # every tick counted here, and their strings, are written.
        end = self._written_ticks
        segments: list[tuple[Any, ...]] = []
        known = len(self._string_list)
        if known > self._strings_sent:
            segments.append(("strings", [strings_bytes(k) for k in self._string_list[self._strings_sent:known]]))
            self._strings_sent = known
        sent = self._sent_ticks
        stop = False
        for ticks, item in items:
            if ticks > sent:
                segments.append(("rows", self._rows(sent, ticks)))
                sent = ticks
            kind = item[0]
            if kind == "cycle":
                try:
                    segments.append(("cycle", cycle_message(item[1])))
                except Exception as e:  # noqa: BLE001 - a record that cannot be read must not stop recording
                    self._dropped_here += 1
                    self.last_error = f"{type(e).__name__}: {e}"
            elif kind in _COMMANDS:
                ident = next(self._ids)
                self._pending[ident] = item[-1]
                segments.append(("command", ident, *item[:-1]))
                stop = stop or kind == "stop"
            else:
                segments.append(item)
        if end > sent:
            segments.append(("rows", self._rows(sent, end)))
        self._sent_ticks = end
        return segments, stop

    def _feed(self) -> None:
        while self._running:
            self._wake.wait(BATCH_S)
            self._wake.clear()
            segments, stop = self._batch()
            if not segments:
                continue
            try:
                self._conn.send_bytes(self._pickle(segments))
            except (OSError, ValueError) as e:
                self._end(f"the recording process cannot be reached: {type(e).__name__}: {e}")
                return
            if stop:
                return

    def _pickle(self, segments: list[tuple[Any, ...]]) -> bytes:
        """The batch as it is sent; a segment that cannot be pickled is dropped (and a command's caller told)."""
        try:
            return pickle.dumps(segments, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # noqa: BLE001 - whatever pickling raises: find the segment
            kept = []
            for segment in segments:
                try:
                    pickle.dumps(segment, protocol=pickle.HIGHEST_PROTOCOL)
                except Exception as e:  # noqa: BLE001
                    self._dropped_here += 1
                    self.last_error = f"{type(e).__name__}: {e}"
                    if segment[0] == "command":
                        self._pending.pop(segment[1]).set_exception(ValueError(f"cannot record it: {e}"))
                    continue
                kept.append(segment)
            return pickle.dumps(kept, protocol=pickle.HIGHEST_PROTOCOL)

    def _receive(self) -> None:
        """The recording process's answers: its counts (with each command's result, and at most every
        :data:`COUNTS_S` between them), and the commands' results."""
        while True:
            try:
                _, written, dropped, last_error, replies = self._conn.recv()
            except (EOFError, OSError, ValueError):
                code = self._process.poll()
                self._end("the recording process ended" + (f" (exit status {code})" if code else ""))
                return
            self.written, self._dropped_there = written, dropped
            if last_error:
                self.last_error = last_error
            for ident, ok, value in replies:
                future = self._pending.pop(ident, None)
                if future is not None:
                    if ok:
                        future.set_result(value)
                    else:
                        future.set_exception(value)

    def _end(self, why: str) -> None:
        if self._gone is None:
            self._gone = why
        for future in list(self._pending.values()):
            if not future.done():
                future.set_exception(RecorderGone(why))
        self._pending.clear()


class _Writer:
    """The recording process's state: its outputs and the recording's clock (see :class:`Recorder`)."""

    def __init__(self) -> None:
        self._fox = _Foxglove()
        self._outputs: list[Output] = []
        self._servers: list[Any] = []
        self.dropped = 0
        self.written = 0
        self.last_error: str | None = None
        self._anchor: tuple[int, float] | None = None  # (wall ns, backend t) of the first tick
        self._shift_ns = 0
        self._last_tick_ns = 0
        self._now_ns = 0
        self._next_pose_ns = 0
        # Messages handled before the first tick: they wait for it, to be stamped at its time.
        self._early: list[tuple[Any, ...]] = []
        self._session: Session | None = None
        #: The ticks' strings, encoded (:func:`strings_bytes`), by the index the rows carry.
        self._strings: list[bytes] = []

    def _stamp(self, t: float) -> int:
        """The log time (ns) of a tick at backend time ``t``: on one increasing clock even where the
        backend's clock starts again (a simulator's reset)."""
        if self._anchor is None:
            self._anchor = (time.time_ns(), t)
        wall, t0 = self._anchor
        ns = wall + int(round((t - t0) * 1e9)) + self._shift_ns
        if ns <= self._last_tick_ns:
            self._shift_ns += self._last_tick_ns - ns + 1_000_000
            ns = self._last_tick_ns + 1_000_000
        self._last_tick_ns = ns
        self._now_ns = ns
        return ns

    def _now(self) -> int:
        """The log time of a message that is not a tick's: the latest tick's (the decision made during a
        tick, before its telemetry, is stamped at the tick before it, or at the first tick's time for the
        first), or the wall clock where no tick ever came."""
        if not self._now_ns:
            self._now_ns = time.time_ns()
        return self._now_ns

    def _flush_early(self, replies: list[tuple[int, bool, Any]]) -> None:
        early, self._early = self._early, []
        for segment in early:
            self._handle(segment, replies)

    def _emit(self, topic: str, build: Any, ns: int, json_message: bool = True) -> None:
        targets = [o for o in self._outputs if o.wants(topic)]
        if not targets:
            return
        message = build()
        if json_message:
            message = json.dumps(message, allow_nan=False, default=_jsonable).encode()
        for o in targets:
            o.log(topic, message, ns)
        self.written += 1

    def _ticks(self, rows: np.ndarray, replies: list[tuple[int, bool, Any]]) -> None:
        states = encode_rows(rows, self._strings)
        logs = [(o, o.channel(STATE).base.log) for o in self._outputs if o.wants(STATE)]
        t, pose, valid = rows[:, _T], rows[:, _X:_X + 6], rows[:, _VALID]
        fox = self._fox
        for i, data in enumerate(states):
            ns = self._stamp(float(t[i]))
            if self._early:
                self._flush_early(replies)
                logs = [(o, o.channel(STATE).base.log) for o in self._outputs if o.wants(STATE)]
            for o, log in logs:
                log(data, ns)
                o.messages += 1
                if not o.first_ns:
                    o.first_ns = ns
            if logs:
                self.written += 1
            # The 3D panel's pose at POSE_HZ (the state carries it every tick).
            if ns >= self._next_pose_ns and valid[i] and np.isfinite(pose[i]).all():
                self._next_pose_ns = ns + POSE_PERIOD_NS
                row = [float(v) for v in pose[i]]
                self._emit(POSE, lambda row=row, ns=ns: fox.pose_in_frame(row, ns), ns, json_message=False)

    def batch(self, segments: list[tuple[Any, ...]]) -> tuple[list[tuple[int, bool, Any]], bool]:
        """Handle one batch; returns the commands' replies and whether to go on (no stop among them)."""
        replies: list[tuple[int, bool, Any]] = []
        running = True
        for segment in segments:
            try:
                running = self._handle(segment, replies) and running
            except Exception as e:  # noqa: BLE001 - a message that cannot be written must not stop recording
                self.dropped += len(segment[1]) if segment[0] == "rows" else 1
                self.last_error = f"{type(e).__name__}: {e}"
        # Between two batches, so a file ends after a whole tick's messages and the next begins with a tick.
        if running and self._session is not None and self._session.due(self._last_tick_ns):
            try:
                self._rotate()
            except Exception as e:  # noqa: BLE001 - recording carries on into the outputs it has
                self.last_error = f"{type(e).__name__}: {e}"
        return replies, running

    def _handle(self, segment: tuple[Any, ...], replies: list[tuple[int, bool, Any]]) -> bool:
        kind = segment[0]
        fox = self._fox
        if kind == "rows":
            self._ticks(segment[1], replies)
            return True
        if kind == "strings":
            self._strings.extend(segment[1])
            return True
        if kind != "command" and not self._now_ns:
            # Before the first tick: its time is unknown until it is handled, and the wall clock of this
            # batch would put the message up to BATCH_S before the file's clock starts.
            self._early.append(segment)
            return True
        if kind == "cycle":
            self._emit(CYCLE, lambda: segment[1], self._now())
        elif kind == "plan":
            plan = segment[1]
            ns = self._now()
            self._emit(PLAN, lambda: plan, ns)
            self._emit(PLAN_SCENE, lambda: fox.plan_scene(plan, ns), ns, json_message=False)
        elif kind == "outcome":
            self._emit(OUTCOME, lambda: segment[1], self._now())
        elif kind == "event":
            _, name, message, level = segment
            ns = self._now()
            self._emit(EVENTS, lambda: fox.log(level, message, name, ns), ns, json_message=False)
        elif kind == "curve":
            self._emit(LEARNING_CURVE, lambda: segment[1], self._now())
        elif kind == "command":
            if self._early:
                # A file opened, closed or stopped with no tick yet: what waited goes out on the wall clock.
                self._now()
                self._flush_early(replies)
            ident, command = segment[1], segment[2:]
            try:
                replies.append((ident, True, self._command(command)))
            except Exception as e:  # noqa: BLE001 - handed to the caller
                replies.append((ident, False, _sendable(e)))
            return command[0] != "stop"
        else:
            raise ValueError(f"unknown recorder item {kind!r}")
        return True

    def _open(self, path: Path, metadata: Mapping[str, str]) -> Output:
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        path.parent.mkdir(parents=True, exist_ok=True)
        context = foxglove.Context()
        # Chunks not compressed: the state, nine tenths of the bytes, is float64s that LZ4 shrinks by 8 % and
        # zstd by 24 %, for 3 and 4 us more CPU per tick than writing it as it is (1.5 us; benchmarks/recording).
        writer = foxglove.open_mcap(path, allow_overwrite=True, context=context,
                                    writer_options=MCAPWriteOptions(compression=None))
        if metadata:
            writer.write_metadata("daisyd", dict(metadata))
        return Output(context, live=False, writer=writer, path=path)

    def _rotate(self) -> Path:
        """Finish the session's file (if one is open), start the next one, and remove the oldest."""
        s = self._session
        assert s is not None
        if s.output is not None:
            s.output.close()
            self._outputs.remove(s.output)
        path = s.next_path()
        s.output = self._open(path, {**s.metadata, "session_file": str(s.files)})
        self._outputs.append(s.output)
        s.prune()
        return path

    def _command(self, item: tuple[Any, ...]) -> Any:
        kind = item[0]
        if kind == "open":
            path, metadata = item[1], item[2]
            self._outputs.append(self._open(path, metadata))
            return path
        if kind == "session":
            session: Session = item[1]
            if self._session is not None:
                raise ValueError(f"a session is recorded already, into {self._session.directory}")
            session.directory.mkdir(parents=True, exist_ok=True)
            self._session = session
            return self._rotate()
        if kind == "close":
            path, metadata = item[1], item[2]
            for o in list(self._outputs):
                if o.path == path and (self._session is None or o is not self._session.output):
                    if metadata and o.writer is not None:
                        o.writer.write_metadata("daisyd_end", metadata)
                    o.close()
                    self._outputs.remove(o)
                    return o.messages
            raise ValueError(f"no recording open at {path}")
        if kind == "live":
            import foxglove

            context = foxglove.Context()
            server = foxglove.start_server(name=item[1], host="127.0.0.1", port=0, context=context)
            self._servers.append(server)
            self._outputs.append(Output(context, live=True))
            return int(server.port)
        if kind == "stop":
            self.finish()
            return None
        raise ValueError(f"unknown recorder command {kind!r}")

    def finish(self) -> None:
        """Finish every file and stop the live servers."""
        for o in self._outputs:
            o.close()
        self._outputs.clear()
        if self._session is not None:
            self._session.output = None
        for server in self._servers:
            server.stop()
        self._servers.clear()


def writer_main(fd: int) -> None:
    """The recording process (started by :class:`Recorder`, its socket ``fd``): handles each batch it is
    sent and answers it; finishes every file when told to stop or when its input ends (the process that
    started it is gone). Interrupts and terminations are the starting process's to handle: it stops this one."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with contextlib.suppress(OSError, AttributeError):
        # Normal scheduling whatever the starting thread had (a daemon under SCHED_FIFO): writing files is
        # not real-time work, and must not take a core from the loop.
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    conn = Connection(fd)
    writer = _Writer()
    next_counts = 0.0
    try:
        while True:
            try:
                segments = conn.recv()
            except (EOFError, OSError):
                return
            replies, running = writer.batch(segments)
            now = time.monotonic()
            if not (replies or now >= next_counts) and running:
                continue  # the counts at most every COUNTS_S: each answer takes the other side's interpreter lock
            next_counts = now + COUNTS_S
            try:
                conn.send(("done", writer.written, writer.dropped, writer.last_error, replies))
            except (OSError, ValueError):
                return
            if not running:
                return
    finally:
        writer.finish()
        conn.close()


def _sendable(error: Exception) -> Exception:
    """``error``, or where it cannot be pickled (an extension's own), a RuntimeError saying what it was."""
    try:
        pickle.dumps(error)
    except Exception:  # noqa: BLE001 - whatever pickling raises
        return RuntimeError(f"{type(error).__name__}: {error}")
    return error


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON")


@contextlib.contextmanager
def recording_to(path: str | Path | None, metadata: Mapping[str, str]) -> Iterator[Recorder | None]:
    """A :class:`Recorder` writing one MCAP file at ``path`` for the ``with`` block (finished when it
    ends, however it ends), or None when ``path`` is None (a command run without ``--record``)."""
    if path is None:
        yield None
        return
    recorder = Recorder()
    try:
        recorder.open_file(path, metadata)
        yield recorder
    finally:
        recorder.close()
