"""The interface between the robot (simulated or real) and everything above it.

Lifecycle, as ros2_control has it: a backend starts *inactive* (reading allowed, nothing moves);
``enable()`` makes it *active* (``write`` may move the robot); ``disable()`` stops the robot and
returns to inactive. ``write`` on an inactive backend raises :class:`BackendInactive`. A stop holds
the joints where they are first: a legged robot whose motors simply let go falls (see
:class:`daisyd.safety.StopSettings`).

One control tick is ``read()`` then ``write()``: ``write`` carries the tick's command and advances
the backend by one tick (the simulator steps its physics; the hardware exchanges frames on the bus).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from daisyd.types import RobotState


class BackendError(RuntimeError):
    """A backend cannot do what was asked."""


class BackendInactive(BackendError):
    """A command was written while the backend is not enabled."""


class Backend(ABC):
    """A robot that can be read every tick and, once enabled, commanded with 18 joint velocities."""

    #: Control ticks per second this backend is driven at.
    rate_hz: float

    @property
    def dt(self) -> float:
        """Duration of one control tick (s)."""
        return 1.0 / self.rate_hz

    @property
    @abstractmethod
    def enabled(self) -> bool:
        """True while the backend may move the robot."""

    @abstractmethod
    def enable(self) -> None:
        """Go active: later ``write`` calls move the robot."""

    @abstractmethod
    def disable(self) -> None:
        """Go inactive and stop the robot (each backend says how: the joints held, not let go of). Always
        safe to call."""

    @abstractmethod
    def read(self) -> RobotState:
        """The latest state of the robot. Allowed in either state."""

    @abstractmethod
    def write(self, qd_des: np.ndarray) -> None:
        """Command 18 desired joint velocities (rad/s) for one tick and advance one tick."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the backend's resources; the robot is left disabled."""


def check_command(qd_des: np.ndarray) -> np.ndarray:
    """Validate a joint-velocity command: shape (18,), finite. Returns it as float64."""
    cmd = np.asarray(qd_des, dtype=float)
    if cmd.shape != (18,):
        raise ValueError(f"joint velocity command must have shape (18,), got {cmd.shape}")
    if not np.isfinite(cmd).all():
        raise ValueError("joint velocity command contains NaN or infinity")
    return cmd
