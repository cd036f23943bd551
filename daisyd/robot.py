"""The one description of the Daisy hexapod that every other part of daisyd reads.

Frames and units, written once:

* Body frame: x forward, y left, z up, origin at the chassis centre. Metres, radians.
* World frame: the tracker's frame (z up). The simulator uses the same convention.
* Joint order: leg-major, ``LEGS`` order, and within a leg ``base, shoulder, elbow``
  (index ``3 * leg + k``). Every array of 18 joint values in daisyd uses this order.
* Joint zero: the leg stretched straight out horizontally along its mount direction.
  ``base`` is a yaw about the body z axis (positive = counter-clockwise seen from above, the same
  sense on both sides); ``shoulder`` positive lifts the knee; ``elbow`` positive folds the lower
  link down.

Geometry and actuator figures are HEBI's public Daisy description and X-series data sheets.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

LEGS: tuple[str, ...] = (
    "front_left",
    "middle_left",
    "back_left",
    "front_right",
    "middle_right",
    "back_right",
)
JOINT_KINDS: tuple[str, ...] = ("base", "shoulder", "elbow")
JOINT_NAMES: tuple[str, ...] = tuple(f"{leg}_{kind}" for leg in LEGS for kind in JOINT_KINDS)
N_LEGS = len(LEGS)
N_JOINTS = len(JOINT_NAMES)


@dataclass(frozen=True)
class ActuatorModel:
    """A HEBI X-series actuator. Speed in rad/s, torque in N m, mass in kg.

    ``backdrive_friction_nm`` (Coulomb, N m) and ``backdrive_damping_nms`` (viscous, N m s / rad): what
    resists the joint, at the joint, when the motor gives no torque (out of motor mode, unpowered). The
    hardware path drives backdrivable MIT-mode motors (quasi-direct drive: 9:1 and 16:1 gearboxes):
    their back-drive torque is a few tenths of a N m (0.37 N m measured on a 6:1 quasi-direct-drive
    actuator, Perez-Diaz et al. 2024, "Design and experimental characterisation of a novel quasi-direct
    drive actuator"), about 2 % of peak here, reflected friction growing with the gear ratio. Standing
    needs 2-7 N m at the shoulders, so an unpowered Daisy folds onto its belly.
    """

    name: str
    max_speed: float
    max_torque: float
    mass: float
    backdrive_friction_nm: float = 0.0
    backdrive_damping_nms: float = 0.0


X8_9 = ActuatorModel("X8-9", max_speed=3.14, max_torque=20.0, mass=0.480, backdrive_friction_nm=0.4,
                     backdrive_damping_nms=0.05)
X8_16 = ActuatorModel("X8-16", max_speed=1.57, max_torque=38.0, mass=0.500, backdrive_friction_nm=0.8,
                      backdrive_damping_nms=0.1)

#: Which actuator drives each joint kind.
ACTUATOR_OF_KIND: dict[str, ActuatorModel] = {"base": X8_9, "shoulder": X8_16, "elbow": X8_9}


@dataclass(frozen=True)
class LegMount:
    """Where a leg attaches to the chassis: radius (m) and angle (rad) in the body frame."""

    leg: str
    radius: float
    angle: float

    @property
    def position(self) -> np.ndarray:
        """Mount point in the body frame, metres, shape (3,)."""
        return np.array([self.radius * math.cos(self.angle), self.radius * math.sin(self.angle), 0.0])

    @property
    def is_left(self) -> bool:
        return self.angle > 0.0


MOUNTS: tuple[LegMount, ...] = (
    LegMount("front_left", 0.2375, math.radians(30.0)),
    LegMount("middle_left", 0.1875, math.radians(90.0)),
    LegMount("back_left", 0.2375, math.radians(150.0)),
    LegMount("front_right", 0.2375, math.radians(-30.0)),
    LegMount("middle_right", 0.1875, math.radians(-90.0)),
    LegMount("back_right", 0.2375, math.radians(-150.0)),
)

# Links after the shoulder and after the elbow (m).
UPPER_LINK_LENGTH = 0.325
LOWER_LINK_LENGTH = 0.325
LINK_RADIUS = 0.02
FOOT_RADIUS = 0.025
FOOT_MASS = 0.06
UPPER_TUBE_MASS = 0.20
LOWER_TUBE_MASS = 0.15
HIP_LINK_LENGTH = 0.06  # base actuator axis to shoulder actuator axis (m)

CHASSIS_MASS = 5.0
CHASSIS_RADIUS = 0.20
CHASSIS_HEIGHT = 0.10

# Joint position limits (rad), in the zero convention above. Set inside the mechanical range of
# the HEBI legs with margin: the base yaw is kept small so that neighbouring legs never meet.
JOINT_LIMITS_OF_KIND: dict[str, tuple[float, float]] = {
    "base": (-0.6, 0.6),
    "shoulder": (-0.3, 1.2),
    "elbow": (0.0, 2.6),
}

#: The standing pose: body ~0.2 m high with the feet well outside the chassis.
STAND_OF_KIND: dict[str, float] = {"base": 0.0, "shoulder": 0.40, "elbow": 1.60}


def _per_joint(values_of_kind: dict[str, float]) -> np.ndarray:
    return np.array([values_of_kind[kind] for _ in LEGS for kind in JOINT_KINDS], dtype=float)


JOINT_LOWER: np.ndarray = np.array([JOINT_LIMITS_OF_KIND[k][0] for _ in LEGS for k in JOINT_KINDS])
JOINT_UPPER: np.ndarray = np.array([JOINT_LIMITS_OF_KIND[k][1] for _ in LEGS for k in JOINT_KINDS])
MAX_SPEED: np.ndarray = _per_joint({k: a.max_speed for k, a in ACTUATOR_OF_KIND.items()})
MAX_TORQUE: np.ndarray = _per_joint({k: a.max_torque for k, a in ACTUATOR_OF_KIND.items()})
STAND_POSE: np.ndarray = _per_joint(STAND_OF_KIND)
#: Back-drive friction of each joint's motor out of motor mode: Coulomb (N m) and viscous (N m s / rad).
BACKDRIVE_FRICTION: np.ndarray = _per_joint({k: a.backdrive_friction_nm for k, a in ACTUATOR_OF_KIND.items()})
BACKDRIVE_DAMPING: np.ndarray = _per_joint({k: a.backdrive_damping_nms for k, a in ACTUATOR_OF_KIND.items()})
for _arr in (JOINT_LOWER, JOINT_UPPER, MAX_SPEED, MAX_TORQUE, STAND_POSE, BACKDRIVE_FRICTION, BACKDRIVE_DAMPING):
    _arr.setflags(write=False)


_INVERSE_MAX_SPEED = 1.0 / MAX_SPEED


def speed_scale(ignored: Iterable[int] = ()) -> np.ndarray:
    """What :func:`speed_ratios` multiplies each joint's speed by: one over its rating
    (:data:`MAX_SPEED`), 0 for the joints ``ignored`` (indices): a joint known dead is swung by the
    body and nothing commands it, so its speed says nothing of the gait's. (18,), a copy."""
    scale = _INVERSE_MAX_SPEED.copy()
    scale[list(ignored)] = 0.0
    return scale


def speed_ratios(qd: np.ndarray, scale: np.ndarray = _INVERSE_MAX_SPEED) -> np.ndarray:
    """Per row of joint speeds ``qd`` (rad/s, (N, 18)), the largest over its joint's rated speed
    (:data:`MAX_SPEED`; NaN readings skipped; 0 for none), (N,); ``scale``: :func:`speed_scale`, to
    leave joints out."""
    return np.fmax.reduce(np.abs(np.asarray(qd, float)) * scale, axis=-1, initial=0.0)


def speed_ratio(qd: np.ndarray, scale: np.ndarray = _INVERSE_MAX_SPEED) -> float:
    """The largest of the joint speeds ``qd`` (rad/s, (18,) or (N, 18)) over its joint's rated speed
    (:data:`MAX_SPEED`; NaN readings skipped; 0 for none); ``scale`` as :func:`speed_ratios`'."""
    return float(np.fmax.reduce(speed_ratios(np.atleast_2d(qd), scale), initial=0.0))


def joint_index(leg: str, kind: str) -> int:
    """Index of a joint in every 18-vector."""
    return 3 * LEGS.index(leg) + JOINT_KINDS.index(kind)


def _mirror_maps() -> tuple[np.ndarray, np.ndarray]:
    """Permutation and signs that reflect a joint vector through the body's x-z plane."""
    perm = np.zeros(N_JOINTS, dtype=int)
    sign = np.ones(N_JOINTS)
    for i, leg in enumerate(LEGS):
        other = leg.replace("left", "@").replace("right", "left").replace("@", "right")
        j = LEGS.index(other)
        for k, kind in enumerate(JOINT_KINDS):
            perm[3 * i + k] = 3 * j + k
            if kind == "base":
                sign[3 * i + k] = -1.0
    return perm, sign


MIRROR_PERMUTATION, MIRROR_SIGN = _mirror_maps()


def _half_turn_maps() -> tuple[np.ndarray, np.ndarray]:
    """Permutation and signs that turn a joint vector half a turn about the body's z axis.

    Each leg takes the joints of the leg mounted opposite it (front left <-> back right, middle
    left <-> middle right, back left <-> front right). A rotation keeps the sense of every yaw, so
    no joint changes sign.
    """
    perm = np.zeros(N_JOINTS, dtype=int)
    for i, mount in enumerate(MOUNTS):
        opposite = [j for j, m in enumerate(MOUNTS)
                    if m.radius == mount.radius and math.isclose(abs(m.angle - mount.angle), math.pi)]
        if len(opposite) != 1:
            raise ValueError(f"leg {mount.leg} has no single leg opposite it")
        perm[3 * i: 3 * i + 3] = np.arange(3) + 3 * opposite[0]
    return perm, np.ones(N_JOINTS)


HALF_TURN_PERMUTATION, HALF_TURN_SIGN = _half_turn_maps()
#: Gait symmetries a primitive can be held to: name -> (joint permutation, signs), so that the
#: second half of a cycle is the first played by the legs opposite, ``q(t + 1/2) = S q_P(t)``.
GAIT_SYMMETRIES: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "mirror": (MIRROR_PERMUTATION, MIRROR_SIGN),
    "half_turn": (HALF_TURN_PERMUTATION, HALF_TURN_SIGN),
}


def then(first: tuple[np.ndarray, np.ndarray], second: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The joint map ``first`` followed by ``second`` (each ``q -> S q_P``), as one permutation and signs."""
    (p1, s1), (p2, s2) = first, second
    return p1[p2], s1[p2] * s2


#: The body's own symmetries as maps of joint vectors, ``q -> S q_P``: a motion played through one
#: is the same motion seen in that symmetry of the world, so its figures follow (see
#: :func:`daisyd.learning.evaluate.EvalResult.reflected`). "mirror" reflects through the x-z plane
#: (left <-> right: a turn's sense flips), "half_turn" turns half a turn about z (a walk's direction
#: flips), "front_back" reflects through the y-z plane (the other two together: both flip).
BODY_SYMMETRIES: dict[str, tuple[np.ndarray, np.ndarray]] = {
    **GAIT_SYMMETRIES,
    "front_back": then(GAIT_SYMMETRIES["half_turn"], GAIT_SYMMETRIES["mirror"]),
}
#: What each of :data:`BODY_SYMMETRIES` does to a motion's figures: (sign of its walk, sign of its
#: turn). The front/back reflection is the other two together, so its signs are their products.
BODY_SYMMETRY_SIGNS: dict[str, tuple[float, float]] = {"mirror": (1.0, -1.0), "half_turn": (-1.0, 1.0),
                                                       "front_back": (-1.0, -1.0)}
#: The map that leaves every joint where it is, in the form of :data:`BODY_SYMMETRIES`.
IDENTITY_MAP: tuple[np.ndarray, np.ndarray] = (np.arange(N_JOINTS), np.ones(N_JOINTS))


def mirror_joints(q: np.ndarray) -> np.ndarray:
    """Reflect joint values (..., 18) left <-> right: the mirrored robot does the same motion in the mirror.

    The joint of each leg takes the value of its opposite leg; yaw (base) joints change sign.
    """
    return np.asarray(q)[..., MIRROR_PERMUTATION] * MIRROR_SIGN


def total_mass() -> float:
    """Mass of the whole robot (kg) as the simulator builds it."""
    per_leg = X8_9.mass + X8_16.mass + UPPER_TUBE_MASS + X8_9.mass + LOWER_TUBE_MASS + FOOT_MASS
    return CHASSIS_MASS + N_LEGS * per_leg


def foot_position_leg_frame(q_leg: np.ndarray) -> np.ndarray:
    """Forward kinematics of one leg in its mount frame (x out along the mount, z up), metres.

    ``q_leg`` = (base, shoulder, elbow) in rad. The mount frame is the body frame turned by the
    mount angle about z, origin at the mount point.
    """
    yaw, sh, el = (float(v) for v in q_leg)
    reach = HIP_LINK_LENGTH + UPPER_LINK_LENGTH * math.cos(sh) + LOWER_LINK_LENGTH * math.cos(sh - el)
    z = UPPER_LINK_LENGTH * math.sin(sh) + LOWER_LINK_LENGTH * math.sin(sh - el)
    return np.array([reach * math.cos(yaw), reach * math.sin(yaw), z])


def stand_height() -> float:
    """Chassis-centre height (m) in the stand pose on flat ground."""
    foot = foot_position_leg_frame(STAND_POSE[:3])
    return -float(foot[2]) + FOOT_RADIUS
