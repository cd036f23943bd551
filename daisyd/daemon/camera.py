"""The dashboard's camera view: the robot drawn by PyBullet in a process of its own.

The renderer process keeps its own PyBullet client with the Daisy model and a floor, and never steps
physics: for each frame it is sent the body pose and the 18 joint angles from the telemetry, puts the
model there and renders a chase-camera image (tiny renderer, ~20 ms at 320 x 240), returned as JPEG.
Rendering in the loop's thread would stall the control loop; in another process it does not even
take the GIL. The same view works for the hardware backend: it mirrors what the tracker and the
encoders report.
"""

from __future__ import annotations

import contextlib
import io
import math
import multiprocessing as mp
import threading
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

WIDTH, HEIGHT = 320, 240


def _render_main(conn: Connection, width: int, height: int) -> None:
    import os

    # The renderer is no real-time work, whatever the daemon's scheduling it was started under.
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    import pybullet_data
    from PIL import Image

    from daisyd import robot
    from daisyd.sim.model import daisy_urdf_path
    from daisyd.sim.pybullet_import import pybullet as p

    client = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    p.loadURDF("plane.urdf", physicsClientId=client)
    body = p.loadURDF(str(daisy_urdf_path()), [0, 0, robot.stand_height()], physicsClientId=client)
    names = [p.getJointInfo(body, j, physicsClientId=client)[1].decode()
             for j in range(p.getNumJoints(body, physicsClientId=client))]
    joint_ids = [names.index(n) for n in robot.JOINT_NAMES]
    projection = p.computeProjectionMatrixFOV(60.0, width / height, 0.05, 30.0)
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        pose, q = msg
        x, y, z, roll, pitch, yaw = (float(v) for v in pose)
        p.resetBasePositionAndOrientation(body, [x, y, z], p.getQuaternionFromEuler([roll, pitch, yaw]),
                                          physicsClientId=client)
        for j, v in zip(joint_ids, q, strict=True):
            p.resetJointState(body, j, float(v), physicsClientId=client)
        # A chase camera behind and above the body, looking at it along its heading.
        view = p.computeViewMatrixFromYawPitchRoll([x, y, 0.1], 1.8, math.degrees(yaw) - 90.0, -30.0, 0.0, 2)
        img = p.getCameraImage(width, height, view, projection, renderer=p.ER_TINY_RENDERER,
                               physicsClientId=client)
        rgb = np.reshape(np.asarray(img[2], dtype=np.uint8), (height, width, 4))[:, :, :3]
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="JPEG", quality=80)
        conn.send_bytes(buf.getvalue())


class CameraView:
    """A renderer process and the latest frame it made. ``render`` blocks (call it off the event loop)."""

    def __init__(self, width: int = WIDTH, height: int = HEIGHT):
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc: Any = ctx.Process(target=_render_main, args=(child, width, height), name="daisyd-camera",
                                      daemon=True)
        self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self.frame: bytes | None = None
        self.frames = 0

    def render(self, pose: np.ndarray, q: np.ndarray, timeout_s: float = 5.0) -> bytes:
        """Render the robot at ``pose`` (x, y, z, roll, pitch, yaw) with joints ``q`` (18,); JPEG bytes."""
        with self._lock:
            self._conn.send((np.asarray(pose, dtype=float).tolist(), np.asarray(q, dtype=float).tolist()))
            if not self._conn.poll(timeout_s):
                raise TimeoutError("the camera renderer did not answer")
            data = self._conn.recv_bytes()
        self.frame = data
        self.frames += 1
        return data

    @property
    def alive(self) -> bool:
        return bool(self._proc.is_alive())

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self._conn.send(None)
        self._proc.join(timeout=3.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        self._conn.close()
