"""The tracker finished: its mounting on the body (transform, calibration, the CLI that stores it), staleness
that trips on a source that stops updating, and non-finite poses refused."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from daisyd import robot
from daisyd.drivers.config import CONFIG_DIR, load_config
from daisyd.drivers.tracker import (
    Mount,
    MountedTracker,
    OpenVRTracker,
    PosePacket,
    UdpPoseTracker,
    body_pose,
    calibrate_mount,
    encode_pose_packet,
    pose_matrix,
    pose_of_matrix,
)
from daisyd.types import Pose

ROOT = Path(__file__).resolve().parents[1]
MOUNT = Mount((-0.05, 0.02, 0.12), (0.0, 0.1, math.pi / 2))


def _tracker_pose(body: Pose, mount: Mount) -> Pose:
    """Where a tracker mounted so on a body at ``body`` is: T_world_body @ T_body_tracker."""
    return pose_of_matrix(pose_matrix(body) @ mount.matrix())


def _close(a: Pose, b: Pose, tol: float = 1e-9) -> bool:
    return bool(np.allclose(a.as_array(), b.as_array(), atol=tol))


def test_the_mount_is_undone_to_give_the_body_pose() -> None:
    body = Pose(1.0, -2.0, 0.2, 0.05, -0.1, 2.5)
    seen = _tracker_pose(body, MOUNT)
    assert not _close(seen, body, 1e-3)
    assert _close(body_pose(seen, MOUNT), body)
    assert body_pose(seen, Mount()) == seen  # no mounting: the tracker's pose is the body's


def test_calibration_recovers_the_mount_from_a_standing_robot() -> None:
    rng = np.random.default_rng(0)
    body = Pose(0.3, 0.4, robot.stand_height(), 0.0, 0.0, 0.7)
    readings = []
    for _ in range(200):  # tracker jitter: 0.5 mm, 1 mrad
        p = _tracker_pose(body, MOUNT).as_array() + rng.normal(0.0, [5e-4] * 3 + [1e-3] * 3)
        readings.append(Pose.from_array(p))
    mount = calibrate_mount(readings, body)
    assert np.allclose(mount.xyz, MOUNT.xyz, atol=2e-4) and np.allclose(mount.rpy, MOUNT.rpy, atol=5e-4)
    with pytest.raises(ValueError):
        calibrate_mount([], body)
    with pytest.raises(ValueError):
        calibrate_mount([Pose(math.nan, 0.0, 0.0)], body)


def test_the_configuration_carries_the_mount(tmp_path: Path) -> None:
    text = (CONFIG_DIR / "emulated.toml").read_text().replace(
        "hold_when_lost = true", "hold_when_lost = true\nmount_xyz = [0.0, 0.0, 0.1]\nmount_rpy = [0.0, 0.0, 1.0]")
    path = tmp_path / "c.toml"
    path.write_text(text)
    tr = load_config(path).tracker
    assert tr.mount == Mount((0.0, 0.0, 0.1), (0.0, 0.0, 1.0))
    path.write_text(text.replace("mount_xyz = [0.0, 0.0, 0.1]", "mount_xyz = [0.0, 0.1]"))
    with pytest.raises(ValueError, match="mount_xyz"):
        load_config(path)


def test_a_nan_pose_from_the_stream_is_tracking_lost_and_never_returned() -> None:
    tracker = UdpPoseTracker("127.0.0.1", 0, stale_s=1.0)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        def send(seq: int, pose: Pose) -> None:
            sender.sendto(encode_pose_packet(PosePacket(seq, 0.0, pose, True)), tracker.address)

        send(1, Pose(1.0, 2.0, 0.2))
        wait = time.monotonic() + 1.0
        while tracker.received < 1 and time.monotonic() < wait:
            time.sleep(0.002)
        assert tracker.latest() == (Pose(1.0, 2.0, 0.2), True)
        send(2, Pose(math.nan, 2.0, 0.2, yaw=math.inf))
        while tracker.non_finite < 1 and time.monotonic() < wait + 1.0:
            time.sleep(0.002)
        pose, valid = tracker.latest()
        assert not valid and pose == Pose(1.0, 2.0, 0.2) and pose.is_finite()
        json.dumps(pose.as_array().tolist(), allow_nan=False)  # what /ws and /api/state serialise
    finally:
        sender.close()
        tracker.close()


class _FakeOpenVR:
    """An OpenVR runtime with one generic tracker whose pose the test sets (``matrix``)."""

    VRApplication_Other = 3
    TrackedDeviceClass_GenericTracker = 3
    Prop_SerialNumber_String = 1002
    TrackingUniverseStanding = 1
    k_unMaxTrackedDeviceCount = 4

    def __init__(self) -> None:
        self.matrix = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]]
        fake = self

        class System:
            def getTrackedDeviceClass(self, i: int) -> int:  # noqa: N802 - OpenVR's names
                return 3 if i == 2 else 0

            def getStringTrackedDeviceProperty(self, i: int, prop: int) -> str:  # noqa: N802
                return "LHR-TEST"

            def getDeviceToAbsoluteTrackingPose(self, universe: int, t: float, n: int) -> list:  # noqa: N802
                pose = SimpleNamespace(mDeviceToAbsoluteTracking=[row[:] for row in fake.matrix], bPoseIsValid=True,
                                       eTrackingResult=200)
                return [pose] * n

        self.system = System()

    def init(self, kind: int):  # type: ignore[no-untyped-def]
        return self.system

    def shutdown(self) -> None:
        pass


def test_openvr_pose_that_stops_updating_goes_stale() -> None:
    """Good reads that stop (the runtime keeps handing back the very same pose) mark the pose invalid after
    stale_s; a live tracker's jitter keeps it valid."""
    vr = _FakeOpenVR()
    tracker = OpenVRTracker(stale_s=0.1, openvr_module=vr)
    rng = np.random.default_rng(0)
    for _ in range(15):  # 0.15 s of a live tracker
        vr.matrix[0][3] = float(rng.normal(0.0, 1e-4))
        assert tracker.latest()[1]
        time.sleep(0.01)
    time.sleep(0.15)  # frozen: the same pose for longer than stale_s
    pose, valid = tracker.latest()
    assert not valid and pose.is_finite()
    vr.matrix[0][3] = 0.5
    assert tracker.latest()[1]


def test_a_mounted_tracker_reports_the_body() -> None:
    vr = _FakeOpenVR()
    mounted = MountedTracker(OpenVRTracker(stale_s=1.0, openvr_module=vr), MOUNT)
    raw, _ = mounted.raw.latest()
    pose, valid = mounted.latest()
    assert valid and _close(pose, body_pose(raw, MOUNT))


def test_cli_calibrate_stores_the_mount(tmp_path: Path) -> None:
    """``daisyd tracker calibrate --write``: a tracker stream from a robot standing at a marked pose, with its
    tracker mounted off-centre and turned; the stored mount makes the backend's tracker report the body."""
    config = tmp_path / "hw.toml"
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    config.write_text((CONFIG_DIR / "emulated.toml").read_text().replace("port = 19740", f"port = {port}"))
    body = Pose(0.5, -0.25, robot.stand_height(), 0.0, 0.0, 0.3)
    seen = _tracker_pose(body, MOUNT)
    stop = threading.Event()

    def stream() -> None:
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        seq = 0
        while not stop.is_set():
            seq += 1
            sender.sendto(encode_pose_packet(PosePacket(seq, seq * 0.01, seen, True)), ("127.0.0.1", port))
            time.sleep(0.01)
        sender.close()

    th = threading.Thread(target=stream, daemon=True)
    th.start()
    try:
        r = subprocess.run([sys.executable, "-m", "daisyd", "tracker", "calibrate", "--config", str(config), "--x",
                            "0.5", "--y", "-0.25", "--yaw", "0.3", "--seconds", "1", "--write"],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
    finally:
        stop.set()
        th.join()
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["written"] and out["samples"] >= 10
    assert np.allclose(out["mount_xyz"], MOUNT.xyz, atol=1e-4) and np.allclose(out["mount_rpy"], MOUNT.rpy, atol=1e-4)
    cfg = load_config(config)
    assert np.allclose(cfg.tracker.mount.xyz, MOUNT.xyz, atol=1e-4)
    assert _close(body_pose(seen, cfg.tracker.mount), body, 1e-4)
    # Written once more, it replaces the lines rather than adding to them.
    again = config.read_text()
    from daisyd.commands.tracker import write_mount

    assert write_mount(again, "hardware", cfg.tracker.mount).count("mount_xyz") == 1
    bad = subprocess.run([sys.executable, "-m", "daisyd", "tracker", "calibrate", "--config", str(config),
                          "--seconds", "0.3"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 1 and "valid poses" in bad.stderr  # nothing is streaming now
