"""A damaged joint in the simulator: its motor held limp, or its joint locked.

A :class:`DeadJoint` names a joint of :data:`daisyd.robot.JOINT_NAMES` and how it failed:

* ``"limp"``: the motor gives no torque (a burnt driver, a cut power line): the joint is held only
  by its gearbox's back-drive friction (:data:`daisyd.robot.BACKDRIVE_FRICTION`), so a leg in stance
  folds under the body's weight wherever the other joints put it;
* ``"locked"``: the joint is seized at the angle it had when it failed (a jammed gearbox): it moves
  neither with its command nor with the load.

Either way the joint's encoder still answers: the simulator reports its angle and speed as a healthy
one's, and only its behaviour (it does not follow its commands) tells it apart. A motor that stops
answering altogether is the hardware's (and the CAN emulator's ``dead`` fault): it reaches
:attr:`daisyd.types.RobotState.faults`. Both are what :mod:`daisyd.planner.damage` detects.
The type is pure (no PyBullet), so that commands and experiments can describe the damage without
starting a simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

from daisyd import robot

#: How a simulated joint can fail.
DEAD_JOINT_MODES = ("limp", "locked")


@dataclass(frozen=True)
class DeadJoint:
    """Joint ``name`` (a :data:`daisyd.robot.JOINT_NAMES` entry) failed in ``mode`` (limp or locked)."""

    name: str
    mode: str = "limp"

    def __post_init__(self) -> None:
        if self.name not in robot.JOINT_NAMES:
            raise ValueError(f"unknown joint {self.name!r}; joints are named LEG_KIND with LEG one of "
                             f"{', '.join(robot.LEGS)} and KIND one of {', '.join(robot.JOINT_KINDS)}")
        if self.mode not in DEAD_JOINT_MODES:
            raise ValueError(f"unknown dead-joint mode {self.mode!r}; choose from {', '.join(DEAD_JOINT_MODES)}")

    @property
    def index(self) -> int:
        """The joint's index in :data:`daisyd.robot.JOINT_NAMES` order."""
        return robot.JOINT_NAMES.index(self.name)

    @property
    def leg(self) -> str:
        return self.name.rsplit("_", 1)[0]

    @property
    def kind(self) -> str:
        """base, shoulder or elbow."""
        return self.name.rsplit("_", 1)[1]

    def to_text(self) -> str:
        return f"{self.name}:{self.mode}"


def parse_dead_joint(text: str) -> DeadJoint:
    """``"NAME"`` or ``"NAME:limp"`` / ``"NAME:locked"`` -> :class:`DeadJoint` (limp by default).
    Raises ValueError on anything else."""
    name, sep, mode = text.strip().partition(":")
    if sep and not mode:
        raise ValueError(f"dead joint {text!r}: expected NAME[:{'|'.join(DEAD_JOINT_MODES)}]")
    return DeadJoint(name, mode or "limp")
