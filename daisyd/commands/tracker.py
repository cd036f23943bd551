"""``daisyd tracker``: the body-pose tracker on its own. ``calibrate`` measures where the tracker sits on the body.

Calibration, step by step:

1. Stand the robot level on the floor at a marked pose: the world origin facing +x by default, or give
   ``--x --y --yaw`` (m, rad in the tracker's world frame); the body is then at the stand height
   (``daisyd.robot.stand_height()``, or ``--z``), roll and pitch zero. The robot must stand by itself: on a
   stand at its standing height, or held by the daemon (SteamVR serves both; a UDP pose stream is received
   by one process only: send a copy to another port and give ``--port``).
2. ``daisyd tracker calibrate --config FILE`` reads the raw tracker (its mounting in FILE is ignored) for
   ``--seconds`` (2), averages the valid poses and prints the mounting ``T_body_tracker`` as JSON;
   ``--write`` stores it as ``mount_xyz`` / ``mount_rpy`` in FILE's ``[hardware.tracker]`` or
   ``[hebi.tracker]`` table.
3. Check: the body pose the backend reports now (``GET /api/state``) is the marked pose.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

from daisyd import robot
from daisyd.drivers.config import TrackerSettings, parse_tracker
from daisyd.drivers.tracker import Mount, Tracker, calibrate_mount, make_tracker
from daisyd.types import Pose


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    parser = sub.add_parser("tracker", help="the body-pose tracker: calibrate its mounting on the body",
                            description=__doc__.split("\n\n")[0] if __doc__ else None)
    tsub = parser.add_subparsers(dest="tracker_command", required=True)
    cal = tsub.add_parser("calibrate", help="read the tracker while the robot stands at a known pose; store the mount",
                          description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    cal.add_argument("--config", required=True, help="a TOML file with a [hardware] or [hebi] table (its tracker)")
    cal.add_argument("--x", type=float, default=0.0, help="where the body stands, world x (m)")
    cal.add_argument("--y", type=float, default=0.0, help="world y (m)")
    cal.add_argument("--yaw", type=float, default=0.0, help="heading (rad)")
    cal.add_argument("--z", type=float, default=None, help="body height (m; default: the stand height)")
    cal.add_argument("--seconds", type=float, default=2.0, help="how long to read (s)")
    cal.add_argument("--port", type=int, default=None, help="receive the UDP pose stream on this port instead")
    cal.add_argument("--write", action="store_true", help="store the mounting in the configuration file")
    cal.set_defaults(func=_calibrate)


def tracker_table(text: str) -> tuple[str, dict[str, Any]]:
    """The name (``hardware`` or ``hebi``) and the tracker table of a configuration's text."""
    data = tomllib.loads(text)
    for name in ("hebi", "hardware"):
        if isinstance(data.get(name), dict):
            return name, dict(data[name].get("tracker", {}))
    raise ValueError("the configuration has no [hardware] or [hebi] table")


def write_mount(text: str, table: str, mount: Mount) -> str:
    """``text`` with ``[TABLE.tracker]``'s ``mount_xyz`` / ``mount_rpy`` set to ``mount`` (the table is added at the
    end if missing); the rest of the file as it was."""
    lines = text.splitlines()
    header = f"[{table}.tracker]"
    new = [f"mount_xyz = [{', '.join(f'{v:.5f}' for v in mount.xyz)}]  # m, tracker in the body frame "
           "(daisyd tracker calibrate)",
           f"mount_rpy = [{', '.join(f'{v:.5f}' for v in mount.rpy)}]  # rad"]
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == header)
    except StopIteration:
        return "\n".join([*lines, "", header, *new]) + "\n"
    end = next((i for i in range(start + 1, len(lines)) if re.match(r"\s*\[", lines[i])), len(lines))
    body = [line for line in lines[start + 1:end] if not re.match(r"\s*mount_(xyz|rpy)\s*=", line)]
    return "\n".join([*lines[:start + 1], *new, *body, *lines[end:]]) + "\n"


def read_poses(tracker: Tracker, seconds: float, interval_s: float = 0.01) -> list[Pose]:
    """The valid poses ``tracker`` gives over ``seconds``, polled every ``interval_s``."""
    poses: list[Pose] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        pose, valid = tracker.latest()
        if valid:
            poses.append(pose)
        time.sleep(interval_s)
    return poses


def _calibrate(args: argparse.Namespace) -> int:
    path = Path(args.config)
    try:
        text = path.read_text()
        table, raw = tracker_table(text)
        settings: TrackerSettings = parse_tracker(raw)
    except (OSError, ValueError, tomllib.TOMLDecodeError) as e:
        print(f"daisyd tracker calibrate: {e}", file=sys.stderr)
        return 2
    if settings.kind == "none":
        print("daisyd tracker calibrate: the configuration has no tracker (kind = \"none\")", file=sys.stderr)
        return 2
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        print("daisyd tracker calibrate: --seconds must be > 0", file=sys.stderr)
        return 2
    body = Pose(args.x, args.y, robot.stand_height() if args.z is None else args.z, 0.0, 0.0, args.yaw)
    try:
        tracker = make_tracker(settings.kind, settings.host, args.port or settings.port, settings.stale_s,
                               settings.serial)  # the raw tracker: no mount
    except ValueError as e:
        print(f"daisyd tracker calibrate: {e}", file=sys.stderr)
        return 2
    try:
        poses = read_poses(tracker, args.seconds)
    finally:
        tracker.close()
    if len(poses) < 10:
        print(f"daisyd tracker calibrate: only {len(poses)} valid poses in {args.seconds:g} s: is the tracker seen?",
              file=sys.stderr)
        return 1
    mount = calibrate_mount(poses, body)
    spread = max(math.dist((p.x, p.y, p.z), (poses[0].x, poses[0].y, poses[0].z)) for p in poses)
    out = {"mount_xyz": list(mount.xyz), "mount_rpy": list(mount.rpy), "samples": len(poses),
           "spread_m": spread, "body": body.as_array().tolist(), "written": False}
    if spread > 0.01:
        print(f"daisyd tracker calibrate: the tracker moved {spread:.3f} m while reading: stand the robot still",
              file=sys.stderr)
        print(json.dumps(out))
        return 1
    if args.write:
        path.write_text(write_mount(text, table, mount))
        parse_tracker(tracker_table(path.read_text())[1])  # what was written reads back
        out["written"] = True
    print(json.dumps(out))
    return 0
