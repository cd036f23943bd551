"""Body-pose trackers: the Vive tracker through OpenVR, and a UDP pose stream from a separate process.

Both answer :meth:`Tracker.latest` with ``(pose, valid)``: the latest body pose in the world frame
and whether it can be trusted. Tracking is *lost* when the source says the pose is invalid, when it
is not finite, or when it is *stale*: no new pose for longer than ``stale_s`` (UDP: no packet; OpenVR:
the runtime handing back the very same pose, bit for bit, which a tracked device's jitter never does).
A pose returned is always finite: a non-finite one from a source is taken as tracking lost, with the
last finite pose kept. Times are ``time.monotonic()``.

*Mounting.* A tracker reports its own pose; the body's is that pose with the tracker's mounting on the
body undone: ``T_world_body = T_world_tracker @ inv(T_body_tracker)``, where :class:`Mount` is
``T_body_tracker`` (the tracker's position in the body frame, m, and its orientation, roll / pitch / yaw,
rad). :class:`MountedTracker` applies it; ``[*.tracker] mount_xyz`` / ``mount_rpy`` configure it, and
:func:`calibrate_mount` finds it from the tracker's pose while the robot stands at a known pose
(``daisyd tracker calibrate``: stand the robot level on the floor at the world origin facing +x, or at a
pose you give it; it averages the tracker's readings and stores the mounting in the configuration).

UDP pose packets (one datagram each, little-endian), built and read by the pure functions
:func:`encode_pose_packet` / :func:`decode_pose_packet`::

    magic b"DPS1" | u32 sequence | f64 source time (s) | 6 x f64 x, y, z (m), roll, pitch, yaw (rad) | u8 valid

A tracker process that finds binary awkward may send JSON instead:
``{"seq": 7, "t": 12.5, "pose": [x, y, z, roll, pitch, yaw], "valid": true}``.

OpenVR (SteamVR, ``pip install daisyd[vive]``): the standing universe is y up with -z forward; it is
turned into the world frame (z up) by ``x_w = x_vr, y_w = -z_vr, z_w = y_vr``
(:func:`pose_from_openvr`). The pose is polled in :meth:`OpenVRTracker.latest`, which is valid only
when ``bPoseIsValid`` and ``eTrackingResult == 200`` (Running_OK).
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import struct
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from daisyd.types import Pose

POSE_MAGIC = b"DPS1"
_PACKET = struct.Struct("<4sId6dB")
#: OpenVR's ETrackingResult value for a good pose.
TRACKING_RUNNING_OK = 200


@dataclass(frozen=True)
class PosePacket:
    """One pose sample from a tracker process: sequence number, the source's clock (s), the pose."""

    seq: int
    t: float
    pose: Pose
    valid: bool


def encode_pose_packet(pkt: PosePacket) -> bytes:
    return _PACKET.pack(POSE_MAGIC, pkt.seq & 0xFFFFFFFF, pkt.t, *pkt.pose.as_array().tolist(), int(pkt.valid))


def decode_pose_packet(data: bytes) -> PosePacket:
    """Parse a binary or JSON pose datagram. Raises ValueError for anything else."""
    if data[:1] == b"{":
        try:
            d = json.loads(data)
            pose = [float(v) for v in d["pose"]]
            if len(pose) != 6:
                raise ValueError("pose needs 6 numbers")
            return PosePacket(int(d.get("seq", 0)), float(d.get("t", 0.0)), Pose(*pose), bool(d.get("valid", True)))
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
            raise ValueError(f"bad JSON pose packet: {e}") from None
    if len(data) != _PACKET.size or data[:4] != POSE_MAGIC:
        raise ValueError(f"not a pose packet ({len(data)} bytes)")
    magic, seq, t, x, y, z, roll, pitch, yaw, valid = _PACKET.unpack(data)
    return PosePacket(seq, t, Pose(x, y, z, roll, pitch, yaw), bool(valid))


def pose_from_rotation(position: np.ndarray, rotation: np.ndarray) -> Pose:
    """Pose from a position (3,) and a rotation matrix (3, 3) body -> world (z-y-x Euler angles)."""
    r = rotation
    yaw = math.atan2(r[1, 0], r[0, 0])
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    roll = math.atan2(r[2, 1], r[2, 2])
    return Pose(float(position[0]), float(position[1]), float(position[2]), roll, pitch, yaw)


#: OpenVR standing universe (y up, -z forward) -> world (z up).
VR_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def pose_from_openvr(matrix34: np.ndarray, pose_is_valid: bool, tracking_result: int) -> tuple[Pose, bool]:
    """A Vive pose (``mDeviceToAbsoluteTracking``, 3 x 4, OpenVR frame) in the world frame, and whether
    it counts as tracked. The tracker's own axes are taken as the body's (mount it so)."""
    m = np.asarray(matrix34, dtype=float).reshape(3, 4)
    rot = VR_TO_WORLD @ m[:, :3] @ VR_TO_WORLD.T
    pose = pose_from_rotation(VR_TO_WORLD @ m[:, 3], rot)
    ok = bool(pose_is_valid) and tracking_result == TRACKING_RUNNING_OK and pose.is_finite()
    return pose, ok


class Tracker(ABC):
    """A source of body poses."""

    @abstractmethod
    def latest(self) -> tuple[Pose, bool]:
        """The latest pose (world frame) and whether tracking holds now."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release sockets / the OpenVR runtime."""


class NoTracker(Tracker):
    """No pose sensing: the pose is the origin and never valid."""

    def latest(self) -> tuple[Pose, bool]:
        return Pose(0.0, 0.0, 0.0), False


class UdpPoseTracker(Tracker):
    """Receives pose datagrams on ``host:port`` in a background thread. ``stale_s``: maximum age (s).

    Counters: ``received``, ``rejected`` (unparseable or out-of-order packets).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 19740, stale_s: float = 0.1):
        if not stale_s > 0:
            raise ValueError(f"stale_s must be > 0, got {stale_s}")
        self.stale_s = stale_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            raise ValueError(f"cannot listen for tracker poses on {host}:{port}: {e}") from None
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.received = 0
        self.rejected = 0
        #: Packets whose pose was not finite (taken as tracking lost).
        self.non_finite = 0
        self._lock = threading.Lock()
        self._last: PosePacket | None = None
        self._last_at = -math.inf
        self._running = True
        self._thread = threading.Thread(target=self._run, name="daisyd-udp-tracker", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while self._running:
            try:
                data = self.sock.recv(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.monotonic()
            try:
                pkt = decode_pose_packet(data)
            except ValueError:
                self.rejected += 1
                continue
            if not pkt.pose.is_finite():
                # The source lost the pose: tracking is lost, and the last finite pose is what is reported.
                self.non_finite += 1
                last = self._last.pose if self._last is not None else Pose(0.0, 0.0, 0.0)
                pkt = PosePacket(pkt.seq, pkt.t, last, False)
            with self._lock:
                # A sequence number going back means a restarted source or a reordered datagram:
                # accept a big jump back (restart), drop a small one (reorder).
                if self._last is not None and 0 < (self._last.seq - pkt.seq) % 2**32 < 1000:
                    self.rejected += 1
                    continue
                self._last, self._last_at = pkt, now
                self.received += 1

    def latest(self) -> tuple[Pose, bool]:
        with self._lock:
            pkt, at = self._last, self._last_at
        if pkt is None:
            return Pose(0.0, 0.0, 0.0), False
        fresh = time.monotonic() - at <= self.stale_s
        return pkt.pose, bool(pkt.valid and fresh and pkt.pose.is_finite())

    def close(self) -> None:
        self._running = False
        self.sock.close()
        self._thread.join(timeout=1.0)


class OpenVRTracker(Tracker):
    """A Vive tracker through SteamVR (``openvr`` package). ``serial``: the tracker's serial number,
    empty for the first generic tracker found. Polled on every :meth:`latest` call."""

    def __init__(self, serial: str = "", stale_s: float = 0.1, openvr_module: Any = None):
        if openvr_module is None:
            try:
                import openvr as openvr_module  # type: ignore[no-redef]
            except ImportError:
                raise ValueError("the OpenVR tracker needs the 'openvr' package: pip install 'daisyd[vive]'") from None
        self.vr_mod = openvr_module
        self.stale_s = stale_s
        try:
            self.system = openvr_module.init(openvr_module.VRApplication_Other)
        except Exception as e:  # openvr raises its own error types when SteamVR is not running
            raise ValueError(f"cannot start OpenVR (is SteamVR running?): {e}") from None
        self.index = self._find(serial)
        self._last = Pose(0.0, 0.0, 0.0)
        self._last_matrix: np.ndarray | None = None
        #: When the runtime last handed back a pose different from the one before.
        self._changed_at = -math.inf

    def _find(self, serial: str) -> int:
        vr = self.vr_mod
        for i in range(vr.k_unMaxTrackedDeviceCount):
            if self.system.getTrackedDeviceClass(i) != vr.TrackedDeviceClass_GenericTracker:
                continue
            s = self.system.getStringTrackedDeviceProperty(i, vr.Prop_SerialNumber_String)
            if not serial or s == serial:
                return i
        raise ValueError(f"no Vive tracker {'with serial ' + serial + ' ' if serial else ''}is connected")

    def latest(self) -> tuple[Pose, bool]:
        vr = self.vr_mod
        poses = self.system.getDeviceToAbsoluteTrackingPose(vr.TrackingUniverseStanding, 0,
                                                            vr.k_unMaxTrackedDeviceCount)
        p = poses[self.index]
        m = np.array([[p.mDeviceToAbsoluteTracking[r][c] for c in range(4)] for r in range(3)])
        pose, ok = pose_from_openvr(m, p.bPoseIsValid, p.eTrackingResult)
        now = time.monotonic()
        if self._last_matrix is None or not np.array_equal(m, self._last_matrix):
            self._last_matrix, self._changed_at = m, now
        if ok:
            self._last = pose
        # A pose that has not changed at all for stale_s is one the runtime no longer updates.
        return self._last, ok and now - self._changed_at <= self.stale_s

    def close(self) -> None:
        # Shutting down a runtime that may already be gone raises openvr's own error types.
        with contextlib.suppress(Exception):
            self.vr_mod.shutdown()


@dataclass(frozen=True)
class Mount:
    """Where the tracker sits on the body, ``T_body_tracker``: position ``xyz`` in the body frame (m) and
    orientation ``rpy`` (roll, pitch, yaw of the tracker's axes in the body frame, rad, z-y-x)."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def identity(self) -> bool:
        return not any(self.xyz) and not any(self.rpy)

    def matrix(self) -> np.ndarray:
        return pose_matrix(Pose(*self.xyz, *self.rpy))


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """The rotation matrix (3, 3) of z-y-x Euler angles (rad): ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw),
                              math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def pose_matrix(pose: Pose) -> np.ndarray:
    """The homogeneous transform (4, 4) of a pose."""
    t = np.eye(4)
    t[:3, :3] = rotation_from_rpy(pose.roll, pose.pitch, pose.yaw)
    t[:3, 3] = [pose.x, pose.y, pose.z]
    return t


def pose_of_matrix(t: np.ndarray) -> Pose:
    return pose_from_rotation(t[:3, 3], t[:3, :3])


def body_pose(tracker_pose: Pose, mount: Mount) -> Pose:
    """The body's pose in the world from the tracker's, ``T_world_tracker @ inv(T_body_tracker)``."""
    if mount.identity:
        return tracker_pose
    return pose_of_matrix(pose_matrix(tracker_pose) @ np.linalg.inv(mount.matrix()))


def calibrate_mount(tracker_poses: list[Pose], body: Pose) -> Mount:
    """The mounting that makes the tracker's poses (read while the body stood still at ``body``, world frame)
    say ``body``: ``T_body_tracker = inv(T_world_body) @ T_world_tracker``, the readings averaged (positions
    by their mean, orientations by the rotation nearest the mean of their matrices). Raises ValueError for
    no readings or non-finite ones."""
    if not tracker_poses or not all(p.is_finite() for p in tracker_poses):
        raise ValueError("calibration needs finite tracker poses")
    mats = np.array([pose_matrix(p) for p in tracker_poses])
    u, _, vt = np.linalg.svd(mats[:, :3, :3].mean(axis=0))
    mean = np.eye(4)
    mean[:3, :3] = u @ np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt)))]) @ vt
    mean[:3, 3] = mats[:, :3, 3].mean(axis=0)
    m = pose_of_matrix(np.linalg.inv(pose_matrix(body)) @ mean)
    return Mount((m.x, m.y, m.z), (m.roll, m.pitch, m.yaw))


class MountedTracker(Tracker):
    """A tracker whose poses are turned into the body's by its :class:`Mount`; ``raw`` is the tracker itself."""

    def __init__(self, raw: Tracker, mount: Mount):
        self.raw = raw
        self.mount = mount

    def latest(self) -> tuple[Pose, bool]:
        pose, valid = self.raw.latest()
        return body_pose(pose, self.mount), valid

    def close(self) -> None:
        self.raw.close()


def make_tracker(kind: str, host: str = "127.0.0.1", port: int = 19740, stale_s: float = 0.1,
                 serial: str = "", mount: Mount | None = None) -> Tracker:
    """The tracker the configuration names: "udp", "openvr" or "none", behind its ``mount`` when one is given."""
    tracker: Tracker
    if kind == "udp":
        tracker = UdpPoseTracker(host, port, stale_s)
    elif kind == "openvr":
        tracker = OpenVRTracker(serial, stale_s)
    elif kind == "none":
        return NoTracker()
    else:
        raise ValueError(f"unknown tracker kind {kind!r}")
    return tracker if mount is None or mount.identity else MountedTracker(tracker, mount)
