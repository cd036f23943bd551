"""Trackers: the pose packet codec, the UDP pose stream on a real loopback socket, OpenVR pose maths."""

from __future__ import annotations

import importlib.util
import json
import math
import socket
import struct
import time

import numpy as np
import pytest

from daisyd.drivers.tracker import (
    NoTracker,
    PosePacket,
    UdpPoseTracker,
    decode_pose_packet,
    encode_pose_packet,
    make_tracker,
    pose_from_openvr,
    pose_from_rotation,
)
from daisyd.types import Pose


def test_packet_layout_and_round_trip() -> None:
    pkt = PosePacket(7, 12.5, Pose(1.0, -2.0, 0.2, 0.01, -0.02, 3.0), True)
    data = encode_pose_packet(pkt)
    assert len(data) == 4 + 4 + 8 + 6 * 8 + 1
    assert data[:4] == b"DPS1" and struct.unpack_from("<I", data, 4)[0] == 7
    assert struct.unpack_from("<d", data, 16)[0] == 1.0 and data[-1] == 1
    assert decode_pose_packet(data) == pkt


def test_json_packet() -> None:
    data = json.dumps({"seq": 3, "t": 1.0, "pose": [1, 2, 3, 0, 0, 0.5], "valid": False}).encode()
    pkt = decode_pose_packet(data)
    assert pkt.seq == 3 and pkt.pose == Pose(1, 2, 3, 0, 0, 0.5) and not pkt.valid


@pytest.mark.parametrize("bad", [b"", b"DPS1", b"XXXX" + bytes(61), b'{"pose": [1, 2]}', b"{not json"])
def test_bad_packets_are_refused(bad: bytes) -> None:
    with pytest.raises(ValueError):
        decode_pose_packet(bad)


@pytest.fixture
def stream():
    tracker = UdpPoseTracker("127.0.0.1", 0, stale_s=0.1)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(seq: int, pose: Pose, valid: bool = True) -> None:
        sender.sendto(encode_pose_packet(PosePacket(seq, 0.0, pose, valid)), tracker.address)

    yield tracker, send
    sender.close()
    tracker.close()


def _wait(tracker: UdpPoseTracker, received: int) -> None:
    deadline = time.monotonic() + 1.0
    while tracker.received + tracker.rejected < received and time.monotonic() < deadline:
        time.sleep(0.002)


def test_udp_stream_valid_then_stale(stream) -> None:
    tracker, send = stream
    assert tracker.latest() == (Pose(0.0, 0.0, 0.0), False)  # nothing heard yet
    send(1, Pose(1.0, 2.0, 0.2, yaw=0.5))
    _wait(tracker, 1)
    pose, valid = tracker.latest()
    assert valid and pose.x == 1.0 and pose.yaw == 0.5
    time.sleep(0.15)
    pose, valid = tracker.latest()
    assert not valid and pose.x == 1.0  # the last pose is kept, but it is stale


def test_udp_stream_invalid_and_non_finite(stream) -> None:
    tracker, send = stream
    send(1, Pose(1.0, 0.0, 0.0), valid=False)
    _wait(tracker, 1)
    assert not tracker.latest()[1]
    send(2, Pose(math.nan, 0.0, 0.0))
    _wait(tracker, 2)
    assert not tracker.latest()[1]
    send(3, Pose(0.5, 0.0, 0.0))
    _wait(tracker, 3)
    assert tracker.latest() == (Pose(0.5, 0.0, 0.0), True)


def test_udp_stream_drops_reordered_accepts_restart(stream) -> None:
    tracker, send = stream
    send(5000, Pose(1.0, 0.0, 0.0))
    send(4999, Pose(9.0, 0.0, 0.0))  # arrived late: older than what we have
    _wait(tracker, 2)
    assert tracker.latest()[0].x == 1.0 and tracker.rejected == 1
    send(1, Pose(2.0, 0.0, 0.0))  # far back (over 1000): the source restarted
    _wait(tracker, 3)
    assert tracker.latest()[0].x == 2.0


def test_udp_port_in_use_is_a_clear_error() -> None:
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(ValueError, match="cannot listen"):
            UdpPoseTracker("127.0.0.1", busy.getsockname()[1], 0.1)
    finally:
        busy.close()
    with pytest.raises(ValueError, match="stale_s"):
        UdpPoseTracker("127.0.0.1", 0, 0.0)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def test_pose_from_rotation_recovers_euler_angles() -> None:
    r = _rot_z(0.7) @ _rot_y(0.2)
    pose = pose_from_rotation(np.array([1.0, 2.0, 3.0]), r)
    assert pose.yaw == pytest.approx(0.7) and pose.pitch == pytest.approx(0.2) and pose.roll == pytest.approx(0.0)


def test_openvr_frame_is_turned_to_z_up() -> None:
    # In OpenVR's standing universe y is up and -z is forward: a tracker 1 m up and 2 m "ahead" (z = -2),
    # turned 0.5 rad about the vertical (y) axis, is at world (0, 2, 1) with yaw 0.5.
    m = np.zeros((3, 4))
    m[:, :3] = _rot_y(0.5)
    m[:, 3] = [0.0, 1.0, -2.0]
    pose, ok = pose_from_openvr(m, True, 200)
    assert ok
    assert (pose.x, pose.y, pose.z) == pytest.approx((0.0, 2.0, 1.0))
    assert pose.yaw == pytest.approx(0.5) and abs(pose.roll) < 1e-9 and abs(pose.pitch) < 1e-9


def test_openvr_validity() -> None:
    m = np.hstack([np.eye(3), np.zeros((3, 1))])
    assert pose_from_openvr(m, True, 200)[1]
    assert not pose_from_openvr(m, False, 200)[1]
    assert not pose_from_openvr(m, True, 101)[1]  # e.g. Running_OutOfRange
    m[0, 3] = math.nan
    assert not pose_from_openvr(m, True, 200)[1]


def test_tracker_factory() -> None:
    assert make_tracker("none").latest()[1] is False
    assert isinstance(make_tracker("none"), NoTracker)
    with pytest.raises(ValueError, match="unknown tracker"):
        make_tracker("gps")
    if importlib.util.find_spec("openvr") is None:
        with pytest.raises(ValueError, match="openvr"):
            make_tracker("openvr")
