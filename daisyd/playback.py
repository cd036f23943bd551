"""A recording played back as the dashboard's WebSocket messages (``daisyd replay FILE.mcap --serve``).

:func:`messages` reads an MCAP recording (:mod:`daisyd.recording`) in log-time order and yields what the
daemon's ``/ws`` would have sent while it was made (:mod:`daisyd.daemon.telemetry`'s wire format), each
with its offset from the recording's first message (s, on the recording's clock):

* ``telemetry`` frames at ``rate_hz``: the latest ``/daisyd/state`` tick (pose, joints, primitive,
  phase, faults) with the goal's plan as the latest ``/daisyd/plan`` left it (its state, reason and
  distance from ``/daisyd/outcome`` once the run ended), a training run's learning curve as the job's
  progress, and ``replay`` (``{"file", "position_s", "duration_s"}``);
* ``event`` messages for ``/daisyd/events`` (foxglove.Log, decoded with the schema the file carries).

Pure reading; the pacing (recorded speed, or faster) is the server's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from daisyd.recording import CYCLE, EVENTS, LEARNING_CURVE, OUTCOME, PLAN, POSE, STATE, decode_state, require

#: foxglove.LogLevel -> the daemon's event levels.
_LEVELS = {0: "info", 1: "info", 2: "info", 3: "warning", 4: "error", 5: "error"}
#: Telemetry frames per second of the recording's clock (the daemon's default telemetry rate).
DEFAULT_RATE_HZ = 20.0


def _floats(a: Any, digits: int = 4) -> list[float]:
    return [round(float(v), digits) if math.isfinite(v) else 0.0 for v in a]


def state_frame(state: dict[str, Any]) -> dict[str, Any]:
    """The tick's part of a ``telemetry`` frame from a :func:`daisyd.recording.decode_state` message (the
    keys and rounding of :func:`daisyd.daemon.telemetry.telemetry_frame`)."""
    return {"tick": state["tick"], "t": round(state["t"], 4),
            "pose": {k: round(float(v), 4) for k, v in state["pose"].items()}, "pose_valid": bool(state["pose_valid"]),
            "q": _floats(state["q"]), "qd": _floats(state["qd"]), "command": _floats(state["command"]),
            "primitive": state["primitive"], "phase": round(state["phase"], 4), "enabled": bool(state["enabled"]),
            "faults": list(state["faults"])}


class _LogDecoder:
    """foxglove.Log messages decoded with the protobuf schema the file carries for them."""

    def __init__(self) -> None:
        self._classes: dict[int, Any] = {}

    def __call__(self, schema: Any, data: bytes) -> dict[str, Any]:
        cls = self._classes.get(schema.id)
        if cls is None:
            from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(fd)
            cls = self._classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        m = cls.FromString(data)
        return {"t": m.timestamp.seconds + m.timestamp.nanos * 1e-9, "level": _LEVELS.get(int(m.level), "info"),
                "kind": m.name, "message": m.message}


def extent(path: str | Path, margin_m: float = 1.0) -> dict[str, float]:
    """The map's area for a recording (world frame, m): the tracked poses and the waypoints, ``margin_m``
    around them, at least 2 m either side of the origin."""
    require()
    from mcap.reader import make_reader

    xs, ys = [0.0], [0.0]
    with Path(path).open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=[STATE, PLAN]):
            if channel.topic == STATE:
                s = decode_state(message.data)
                if s["pose_valid"] and math.isfinite(s["pose"]["x"]) and math.isfinite(s["pose"]["y"]):
                    xs.append(s["pose"]["x"])
                    ys.append(s["pose"]["y"])
            else:
                for x, y in json.loads(message.data)["waypoints"]:
                    xs.append(x)
                    ys.append(y)
    return {"x_min": min(min(xs) - margin_m, -2.0), "x_max": max(max(xs) + margin_m, 2.0),
            "y_min": min(min(ys) - margin_m, -2.0), "y_max": max(max(ys) + margin_m, 2.0)}


def messages(path: str | Path, rate_hz: float = DEFAULT_RATE_HZ) -> Iterator[tuple[float, dict[str, Any]]]:
    """``(offset s, message)`` for the recording at ``path``, in order (see the module docstring). Raises
    ValueError for a file that is not a readable MCAP recording (before the first message)."""
    if not rate_hz > 0:
        raise ValueError("the telemetry rate must be > 0")
    require()
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    f = path.open("rb")
    try:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            stats = summary.statistics if summary is not None else None
            if stats is None:
                raise ValueError("no statistics (a recording cut short?)")
            metadata: dict[str, str] = {}
            for record in reader.iter_metadata():
                metadata.update(record.metadata)
        except (McapError, EOFError, ValueError, KeyError) as e:
            raise ValueError(f"{path} is not a readable MCAP recording: {e}") from None
        start, end = int(stats.message_start_time), int(stats.message_end_time)
        duration_s = (end - start) / 1e9
        period_ns = int(round(1e9 / rate_hz))
        decode_log = _LogDecoder()
        plan: dict[str, Any] | None = None
        curve: list[dict[str, Any]] = []
        cycles = 0
        state: dict[str, Any] | None = None
        next_ns = start
        last_frame_ns = -1
        kind = metadata.get("kind", "")

        def frame(ns: int) -> dict[str, Any]:
            nonlocal last_frame_ns
            assert state is not None
            last_frame_ns = ns
            out: dict[str, Any] = {"type": "telemetry", "ts": ns / 1e9, **state_frame(state), "estop": False,
                                   "loop": {"healthy": True, "reason": "", "rate_hz": None, "scheduling": "replay"},
                                   "plan": plan, "job": job(), "library_version": None,
                                   "clients": {"clients": 1, "dropped_clients": 0},
                                   "replay": {"file": path.name, "position_s": round((ns - start) / 1e9, 3),
                                              "duration_s": round(duration_s, 3)}}
            return out

        def job() -> dict[str, Any] | None:
            if kind == "train" and curve:
                last = curve[-1]
                return {"kind": "train", "run_id": metadata.get("run_id"), "active": False,
                        "progress": {"state": "replay", "primitive": metadata.get("primitive", ""),
                                     "iteration": last.get("iteration"), "iterations": last.get("iterations"),
                                     "samples": last.get("samples"), "last_return": last.get("return"),
                                     "curve": [[r.get("samples"), r.get("return")] for r in curve]}}
            if kind in ("goal", "play", "fit"):
                return {"kind": kind, "run_id": metadata.get("run_id"), "active": False,
                        "progress": {"state": "replay", "cycles": cycles}}
            return None

        for schema, channel, message in reader.iter_messages(log_time_order=True):
            ns = message.log_time
            topic = channel.topic
            if topic == STATE:
                # The frames due before this tick show the tick before it (the latest, as on the daemon).
                while state is not None and next_ns < ns:
                    yield (next_ns - start) / 1e9, frame(next_ns)
                    next_ns += period_ns
                if state is None:
                    next_ns = ns  # the first frame is the first tick's
                state = decode_state(message.data)
                if next_ns == ns:
                    yield (ns - start) / 1e9, frame(ns)
                    next_ns += period_ns
            elif topic == PLAN:
                last_frame_ns = -1
                plan = {k: v for k, v in json.loads(message.data).items() if k != "playing"}
            elif topic == OUTCOME:
                outcome = json.loads(message.data)
                last_frame_ns = -1
                plan = {**(plan or {"waypoints": outcome["waypoints"], "index": 0, "sequence": [], "predicted": [],
                                    "path": []}),
                        **{k: outcome[k] for k in ("state", "reason", "cycles", "distance_m")}}
            elif topic == LEARNING_CURVE:
                curve.append(json.loads(message.data))
                last_frame_ns = -1
            elif topic == CYCLE:
                cycles += 1
                last_frame_ns = -1
            elif topic == EVENTS and schema is not None:
                yield (ns - start) / 1e9, {"type": "event", "id": None, "data": {}, **decode_log(schema, message.data)}
            elif topic == POSE:
                continue
        if state is not None and last_frame_ns != end:
            # The last frame shows the recording's end (the outcome comes with the last tick, after it).
            yield duration_s, frame(end)
    finally:
        f.close()
