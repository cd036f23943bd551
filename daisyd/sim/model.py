"""Generate the Daisy URDF from :mod:`daisyd.robot` (primitive shapes, explicit inertias).

Links per leg: ``hip`` (carries the shoulder actuator), ``upper`` (tube plus the elbow actuator at its
far end), ``lower`` (tube plus foot). The base actuators are fixed to the chassis, so their mass is
part of the chassis link.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import tempfile
from pathlib import Path

from daisyd import robot


def _box_inertia(m: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    return (m * (y * y + z * z) / 12.0, m * (x * x + z * z) / 12.0, m * (x * x + y * y) / 12.0)


def _rod_x_inertia(m: float, length: float, radius: float) -> tuple[float, float, float]:
    """Solid cylinder along x."""
    axial = 0.5 * m * radius * radius
    trans = m * (3 * radius * radius + length * length) / 12.0
    return (axial, trans, trans)


def _inertial(m: float, com: tuple[float, float, float], i: tuple[float, float, float]) -> str:
    return (
        f'<inertial><origin xyz="{com[0]:.6f} {com[1]:.6f} {com[2]:.6f}"/><mass value="{m:.6f}"/>'
        f'<inertia ixx="{i[0]:.8f}" iyy="{i[1]:.8f}" izz="{i[2]:.8f}" ixy="0" ixz="0" iyz="0"/></inertial>'
    )


def _rod_x(length: float, radius: float, colour: str, collide: bool) -> str:
    geom = (f'<origin xyz="{length / 2:.6f} 0 0" rpy="0 {math.pi / 2:.6f} 0"/>'
            f'<geometry><cylinder length="{length:.6f}" radius="{radius:.6f}"/></geometry>')
    out = f'<visual>{geom}<material name="{colour}"/></visual>'
    if collide:
        out += f"<collision>{geom}</collision>"
    return out


def _sphere(x: float, radius: float, colour: str) -> str:
    geom = f'<origin xyz="{x:.6f} 0 0"/><geometry><sphere radius="{radius:.6f}"/></geometry>'
    return f'<visual>{geom}<material name="{colour}"/></visual><collision>{geom}</collision>'


def _joint(name: str, parent: str, child: str, xyz: tuple[float, float, float], rpy: tuple[float, float, float],
           axis: tuple[float, float, float]) -> str:
    i = robot.JOINT_NAMES.index(name)
    return (
        f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz[0]:.6f} {xyz[1]:.6f} {xyz[2]:.6f}" rpy="{rpy[0]:.6f} {rpy[1]:.6f} {rpy[2]:.6f}"/>'
        f'<axis xyz="{axis[0]} {axis[1]} {axis[2]}"/>'
        f'<limit lower="{robot.JOINT_LOWER[i]:.6f}" upper="{robot.JOINT_UPPER[i]:.6f}" '
        f'effort="{robot.MAX_TORQUE[i]:.3f}" velocity="{robot.MAX_SPEED[i]:.3f}"/>'
        f'<dynamics damping="0.0" friction="0.0"/></joint>'
    )


def daisy_urdf() -> str:
    """The URDF text of the Daisy model."""
    chassis_mass = robot.CHASSIS_MASS + robot.N_LEGS * robot.X8_9.mass
    r, h = robot.CHASSIS_RADIUS, robot.CHASSIS_HEIGHT
    chassis_i = (chassis_mass * (3 * r * r + h * h) / 12.0,) * 2 + (0.5 * chassis_mass * r * r,)
    parts = [
        '<?xml version="1.0"?>',
        '<robot name="daisy">',
        '<material name="body"><color rgba="0.25 0.27 0.32 1"/></material>',
        '<material name="leg"><color rgba="0.85 0.35 0.15 1"/></material>',
        '<material name="foot"><color rgba="0.1 0.1 0.1 1"/></material>',
        '<link name="chassis">',
        _inertial(chassis_mass, (0, 0, 0), chassis_i),
        f'<visual><geometry><cylinder length="{h}" radius="{r}"/></geometry><material name="body"/></visual>',
        f'<collision><geometry><cylinder length="{h}" radius="{r}"/></geometry></collision>',
        "</link>",
    ]
    upper_mass = robot.UPPER_TUBE_MASS + robot.X8_9.mass
    upper_com = (robot.UPPER_TUBE_MASS * robot.UPPER_LINK_LENGTH / 2 + robot.X8_9.mass * robot.UPPER_LINK_LENGTH) / upper_mass
    lower_mass = robot.LOWER_TUBE_MASS + robot.FOOT_MASS
    lower_com = (robot.LOWER_TUBE_MASS * robot.LOWER_LINK_LENGTH / 2 + robot.FOOT_MASS * robot.LOWER_LINK_LENGTH) / lower_mass
    for mount in robot.MOUNTS:
        leg = mount.leg
        mx, my, _ = mount.position
        hip_i = _box_inertia(robot.X8_16.mass, 0.1, 0.08, 0.08)
        parts += [
            f'<link name="{leg}_hip">{_inertial(robot.X8_16.mass, (robot.HIP_LINK_LENGTH, 0, 0), hip_i)}'
            f'{_rod_x(robot.HIP_LINK_LENGTH, 0.04, "leg", False)}</link>',
            f'<link name="{leg}_upper">'
            f'{_inertial(upper_mass, (upper_com, 0, 0), _rod_x_inertia(upper_mass, robot.UPPER_LINK_LENGTH, 0.04))}'
            f'{_rod_x(robot.UPPER_LINK_LENGTH, robot.LINK_RADIUS, "leg", False)}'
            f'{_sphere(robot.UPPER_LINK_LENGTH, 0.04, "leg")}</link>',
            f'<link name="{leg}_lower">'
            f'{_inertial(lower_mass, (lower_com, 0, 0), _rod_x_inertia(lower_mass, robot.LOWER_LINK_LENGTH, 0.02))}'
            f'{_rod_x(robot.LOWER_LINK_LENGTH, robot.LINK_RADIUS, "leg", False)}'
            f'{_sphere(robot.LOWER_LINK_LENGTH, robot.FOOT_RADIUS, "foot")}</link>',
            _joint(f"{leg}_base", "chassis", f"{leg}_hip", (mx, my, 0.0), (0.0, 0.0, mount.angle), (0, 0, 1)),
            _joint(f"{leg}_shoulder", f"{leg}_hip", f"{leg}_upper", (robot.HIP_LINK_LENGTH, 0, 0), (0, 0, 0), (0, -1, 0)),
            _joint(f"{leg}_elbow", f"{leg}_upper", f"{leg}_lower", (robot.UPPER_LINK_LENGTH, 0, 0), (0, 0, 0), (0, 1, 0)),
        ]
    parts.append("</robot>")
    return "\n".join(parts)


def write_daisy_urdf(directory: str | Path | None = None) -> Path:
    """Write the URDF to a file (a fresh temporary folder by default) and return its path."""
    folder = Path(directory) if directory is not None else Path(tempfile.mkdtemp(prefix="daisyd-urdf-"))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "daisy.urdf"
    path.write_text(daisy_urdf())
    return path


@functools.cache
def daisy_urdf_path() -> Path:
    """The URDF in the temporary folder, named by its content: one file shared by every process.

    A folder per process removed at exit would leak one folder for every process that does not run
    its exit handlers (worker processes, a killed run); a file named by the model's hash is written
    once per model and re-used. It is written to a private name and renamed, so a process never
    reads another's half-written file.
    """
    text = daisy_urdf()
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = Path(tempfile.gettempdir()) / f"daisyd-{os.getuid()}-{digest}.urdf"  # per user: /tmp is sticky
    if not path.exists() or path.read_text() != text:
        fd, partial = tempfile.mkstemp(prefix=f".daisyd-{digest}-", suffix=".urdf", dir=path.parent)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(partial, path)
    return path
