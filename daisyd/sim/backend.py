"""The PyBullet backend: the simulated Daisy behind the same interface as the hardware.

Joints are velocity controlled each physics step, with the command clipped to the motors' speed
limits and the motor force capped at their peak torque. The body pose is reported through a
simulated tracker with configurable noise, drift and dropouts, as the Vive tracker would.

The world is lockstep: simulated time passes in ``write`` (one tick each) and in ``reset``'s settle,
never with the wall clock. Stopping (``disable``, ``estop``) is the hardware's stop
(:class:`daisyd.safety.StopSequence`), played out in simulated time when it is asked for: every motor
holds its joint with the MIT law ``kp (q_target - q) - kd qd`` (capped at peak torque, evaluated every
physics step) until the robot rests, then, as the :class:`~daisyd.safety.StopSettings` say, the
stand-down and the exit from motor mode, after which the motors give no torque and only their
gearboxes' back-drive friction (:data:`daisyd.robot.BACKDRIVE_FRICTION`, ``BACKDRIVE_DAMPING``) holds
the joints: a robot let go of then folds onto its belly, which is played out too, until it rests.
Disabled then means what the stop left: joints held in motor mode (the default here,
:data:`SIM_STOP`: no exit, so that a disable between runs leaves the robot standing where learning and
the planner go on from) or motors off; the world waits until the next ``write`` or ``reset``.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from daisyd import robot, safety
from daisyd.backend import Backend, BackendError, BackendInactive, check_command
from daisyd.obstacles import Circle, Polygon, Zone
from daisyd.sim.damage import DeadJoint
from daisyd.sim.floor import Floor
from daisyd.sim.model import daisy_urdf_path
from daisyd.sim.pybullet_import import pybullet as p
from daisyd.types import Pose, RobotState
from daisyd.workspace import Area


@dataclass(frozen=True)
class TrackerConfig:
    """The simulated tracker.

    ``noise_m`` / ``noise_rad``: white noise (standard deviation) on position and on roll, pitch, yaw.
    ``drift_m_per_sqrt_s``: random-walk bias on x, y (m per sqrt(s)).
    ``dropout_rate_hz``: how often tracking is lost (events per second); each loss lasts
    ``dropout_duration_s``. While lost the pose is the last one seen and ``pose_valid`` is False.
    """

    noise_m: float = 0.0
    noise_rad: float = 0.0
    drift_m_per_sqrt_s: float = 0.0
    dropout_rate_hz: float = 0.0
    dropout_duration_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("noise_m", "noise_rad", "drift_m_per_sqrt_s", "dropout_rate_hz", "dropout_duration_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"tracker {name} must be finite and >= 0, got {v}")


#: The simulator's default stop: the hardware's hold, kept (no stand-down, no exit from motor mode).
SIM_STOP = safety.StopSettings(exit_motor_mode=False)
#: Height (m) of the obstacles' solids: above the body, so that no leg steps over one.
OBSTACLE_HEIGHT_M = 0.6
_OBSTACLE_RGBA = [0.8, 0.3, 0.2, 1.0]
#: The longest a robot let go of (motors out of motor mode) is played out after a stop, waiting for it to rest (s).
LIMP_SETTLE_S = 3.0
#: A locked (seized) joint: the torque (N m) and the gain (1/s) of the velocity motor that keeps it at the angle it
#: seized at, ten times the strongest actuator's peak, so that neither the load nor a command moves it.
LOCKED_TORQUE_NM = 10 * float(robot.MAX_TORQUE.max())
LOCKED_GAIN = 50.0


class TeleportRefused(RuntimeError):
    """A reset asked of a simulated robot that behaves as hardware (``teleport=False``)."""


class SimTracker:
    """Turns the true body pose into what a tracker would report."""

    def __init__(self, config: TrackerConfig, rng: np.random.Generator):
        self.config = config
        self.rng = rng
        self.bias = np.zeros(2)
        self.lost_until = -math.inf
        self.last = Pose(0.0, 0.0, 0.0)
        self.perfect = config == TrackerConfig()

    def observe(self, true_pose: Pose, t: float, dt: float) -> tuple[Pose, bool]:
        c = self.config
        if self.perfect:
            self.last = true_pose
            return true_pose, True
        if c.drift_m_per_sqrt_s > 0:
            self.bias += self.rng.normal(0.0, c.drift_m_per_sqrt_s * math.sqrt(dt), 2)
        if c.dropout_rate_hz > 0 and t >= self.lost_until and self.rng.random() < c.dropout_rate_hz * dt:
            self.lost_until = t + c.dropout_duration_s
        if t < self.lost_until:
            return self.last, False
        a = true_pose.as_array()
        a[:2] += self.bias
        if c.noise_m > 0:
            a[:3] += self.rng.normal(0.0, c.noise_m, 3)
        if c.noise_rad > 0:
            a[3:] += self.rng.normal(0.0, c.noise_rad, 3)
            a[5] = (a[5] + math.pi) % (2 * math.pi) - math.pi
        self.last = Pose.from_array(a)
        return self.last, True


class PyBulletBackend(Backend):
    """Simulated Daisy.

    ``rate_hz``: control ticks per second; each ``write`` advances ``physics_hz / rate_hz`` physics
    steps (must divide evenly). ``friction``: lateral friction of the feet on the floor.
    ``solver_iterations``: PyBullet's contact solver iterations per step. Its default, 50, costs
    about 1.6 times the step time of 10; the tripod gait's speed and turn rate differ by under 5 %
    between the two on flat ground.
    ``paced``: when True ``write`` waits so that simulated time keeps up with the wall clock, never
    runs ahead of it; when False the simulation runs in lockstep, as fast as the CPU allows.
    ``stop``: how ``disable`` and ``estop`` stop the robot (default :data:`SIM_STOP`; the robot's own is
    ``daisyd.drivers.config.load_config(...).stop``). Thread-safe: one call at a time.
    ``obstacles``: keep-out zones built as static solids :data:`OBSTACLE_HEIGHT_M` tall (a cylinder per
    circle, a prism per triangle of a polygon), so that walking into one is a contact, not a number:
    :attr:`collisions` counts the contacts begun (ticks where PyBullet reports a contact point between a
    link of the robot and an obstacle after none the tick before), :attr:`contact_ticks` the ticks in
    contact. More are added with :meth:`add_obstacle`.
    ``floor``: zones of their own friction and a slope (:class:`daisyd.sim.floor.Floor`): every tick each
    foot gets the friction of the zone its tip stands over (``friction`` outside every zone), and
    gravity leans by the slope.
    ``dead_joint``: a joint whose motor is held limp or whose joint is locked from the start
    (:class:`daisyd.sim.damage.DeadJoint`); :meth:`kill_joint` fails one later. Its encoder still
    answers: ``read`` reports it as any other joint, and only its motion tells that it does not follow.
    """

    def __init__(self, rate_hz: float = 240.0, physics_hz: float = 240.0, friction: float = 0.85,
                 tracker: TrackerConfig | None = None, seed: int = 0, paced: bool = False,
                 solver_iterations: int = 10, gui: bool = False, stop: safety.StopSettings | None = None,
                 teleport: bool = True, tracked_area: Area | None = None, obstacles: tuple[Zone, ...] = (),
                 floor: Floor | None = None, dead_joint: DeadJoint | None = None):
        substeps = physics_hz / rate_hz
        if abs(substeps - round(substeps)) > 1e-9 or substeps < 1:
            raise ValueError(f"physics_hz ({physics_hz}) must be a whole multiple of rate_hz ({rate_hz})")
        if not math.isfinite(friction) or friction <= 0:
            raise ValueError(f"friction must be finite and > 0, got {friction}")
        self.rate_hz = rate_hz
        self.physics_hz = physics_hz
        self.substeps = int(round(substeps))
        self.paced = paced
        self._forces = robot.MAX_TORQUE.tolist()
        self.solver_iterations = int(solver_iterations)
        self.rng = np.random.default_rng(seed)
        self.tracker = SimTracker(tracker or TrackerConfig(), self.rng)
        self.stop_settings = stop or SIM_STOP
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        self._lock = threading.RLock()
        self._enabled = False
        self._estop_reason = ""
        #: What the motors do while disabled: "held" (in motor mode, the stop's hold) or "off" (zero torque).
        self.motors = "off"
        #: The phases the last stop went through, with the simulated time each began (s).
        self.last_stop: list[tuple[str, float]] = []
        self._t = 0.0
        self._wall_start: float | None = None
        self._cmd = np.zeros(robot.N_JOINTS)
        self._urdf = daisy_urdf_path()
        #: False: the simulator behaves as hardware does: ``reset`` is refused once the robot stands
        #: (nothing moves it but its motors, or :meth:`operator_place`, a person carrying it).
        self.teleport = teleport
        #: Where the simulated tracker sees the body (None: everywhere); outside, the pose is invalid.
        self.tracked_area = tracked_area
        #: Times a person put the robot down (:meth:`operator_place`).
        self.operator_placements = 0
        self._placed = False
        #: Obstacle zones and the PyBullet bodies that make each one.
        self.obstacles: list[tuple[Zone, list[int]]] = []
        self.collisions = 0
        self.contact_ticks = 0
        self._touching = False
        self.floor = floor or Floor()
        #: The friction coefficient each foot has now (robot.LEGS order).
        self.foot_friction: list[float] = []
        #: The failed joint (None: all healthy), and the angle (rad) a locked one is held at.
        self.dead_joint: DeadJoint | None = None
        self._locked_at = 0.0
        self._build(friction)
        if dead_joint is not None:
            self.kill_joint(dead_joint, robot.STAND_POSE[dead_joint.index])
        for zone in obstacles:
            self.add_obstacle(zone)
        self.reset()

    # -- damage ------------------------------------------------------------------------------------
    def kill_joint(self, dead: DeadJoint, locked_at: float | None = None) -> None:
        """Fail joint ``dead.name`` from the next tick on: limp, or locked at ``locked_at`` (rad; default
        the angle it has now). One joint at a time: a second call replaces the first."""
        with self._lock:
            self.dead_joint = dead
            q = float(p.getJointState(self.body, self.joint_ids[dead.index], physicsClientId=self.client)[0])
            self._locked_at = q if locked_at is None else float(locked_at)

    def _dead_motor(self) -> None:
        """Override the dead joint's velocity motor: the gearbox's friction alone (limp) or a seized joint."""
        dead = self.dead_joint
        if dead is None:
            return
        j = self.joint_ids[dead.index]
        if dead.mode == "limp":
            target, force = 0.0, float(robot.BACKDRIVE_FRICTION[dead.index])
        else:
            q = p.getJointState(self.body, j, physicsClientId=self.client)[0]
            target, force = LOCKED_GAIN * (self._locked_at - q), LOCKED_TORQUE_NM
        p.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, targetVelocity=target, force=force,
                                physicsClientId=self.client)

    # -- obstacles ---------------------------------------------------------------------------------
    def add_obstacle(self, zone: Zone) -> None:
        """Build ``zone`` as a static solid standing on the floor."""
        c = self.client
        bodies: list[int] = []
        h = OBSTACLE_HEIGHT_M
        with self._lock:
            if isinstance(zone, Circle):
                shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=zone.radius, height=h, physicsClientId=c)
                seen = p.createVisualShape(p.GEOM_CYLINDER, radius=zone.radius, length=h, rgbaColor=_OBSTACLE_RGBA,
                                           physicsClientId=c)
                bodies.append(p.createMultiBody(0, shape, seen, [zone.x, zone.y, h / 2], physicsClientId=c))
            elif isinstance(zone, Polygon):
                for tri in zone.triangles():
                    corners = [zone.vertices[i] for i in tri]
                    verts = [[x, y, z] for x, y in corners for z in (0.0, h)]
                    shape = p.createCollisionShape(p.GEOM_MESH, vertices=verts, physicsClientId=c)
                    bodies.append(p.createMultiBody(0, shape, -1, [0, 0, 0], physicsClientId=c))
            else:
                raise TypeError(f"not an obstacle zone: {zone!r}")
            for b in bodies:
                p.changeDynamics(b, -1, lateralFriction=0.5, physicsClientId=c)
            self.obstacles.append((zone, bodies))

    def remove_obstacle(self, zone: Zone) -> bool:
        """Take the (first) obstacle built for ``zone`` out of the world; False if there is none."""
        with self._lock:
            for i, (built, bodies) in enumerate(self.obstacles):
                if built == zone:
                    for b in bodies:
                        p.removeBody(b, physicsClientId=self.client)
                    del self.obstacles[i]
                    return True
            return False

    def clear_obstacles(self) -> None:
        """Take every obstacle out of the world."""
        with self._lock:
            for _, bodies in self.obstacles:
                for b in bodies:
                    p.removeBody(b, physicsClientId=self.client)
            self.obstacles.clear()
            self._touching = False

    def obstacle_contacts(self) -> int:
        """Contact points (PyBullet's, after the last step) between the robot and the obstacles."""
        return sum(len(p.getContactPoints(bodyA=self.body, bodyB=b, physicsClientId=self.client))
                   for _, bodies in self.obstacles for b in bodies)

    def _count_contacts(self) -> None:
        touching = bool(self.obstacles) and self.obstacle_contacts() > 0
        if touching:
            self.contact_ticks += 1
            if not self._touching:
                self.collisions += 1
        self._touching = touching

    # -- world -------------------------------------------------------------------------------------
    def _build(self, friction: float) -> None:
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(*self.floor.gravity(), physicsClientId=c)
        p.setTimeStep(1.0 / self.physics_hz, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=self.solver_iterations, physicsClientId=c)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self.plane = p.createMultiBody(0, plane, physicsClientId=c)
        flags = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS
        self.body = p.loadURDF(str(self._urdf), [0, 0, robot.stand_height()], flags=flags, physicsClientId=c)
        names = [p.getJointInfo(self.body, j, physicsClientId=c)[1].decode() for j in
                 range(p.getNumJoints(self.body, physicsClientId=c))]
        self.joint_ids = [names.index(n) for n in robot.JOINT_NAMES]
        self.foot_links = [names.index(f"{leg}_elbow") for leg in robot.LEGS]
        for j in self.joint_ids:
            # Disable the default velocity motors, so that only our commands drive the joints.
            p.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, force=0, physicsClientId=c)
        p.changeDynamics(self.plane, -1, lateralFriction=1.0, physicsClientId=c)
        self.set_friction(friction)

    def set_friction(self, friction: float) -> None:
        """Lateral friction of the feet (the floor's is 1, PyBullet multiplies the two)."""
        if not math.isfinite(friction) or friction <= 0:
            raise ValueError(f"friction must be finite and > 0, got {friction}")
        self.friction = friction
        for link in self.foot_links:
            p.changeDynamics(self.body, link, lateralFriction=friction, physicsClientId=self.client)
        self.foot_friction = [friction] * len(self.foot_links)
        self._floor_friction()

    def foot_positions(self) -> np.ndarray:
        """World positions (6, 3) of the feet's tips (m), in robot.LEGS order."""
        c = self.client
        states = p.getLinkStates(self.body, self.foot_links, physicsClientId=c)
        tip = [robot.LOWER_LINK_LENGTH, 0.0, 0.0]
        return np.array([p.multiplyTransforms(s[4], s[5], tip, [0, 0, 0, 1], physicsClientId=c)[0] for s in states])

    def _floor_friction(self) -> None:
        """Give each foot the friction of the floor under its tip (only the feet whose zone changed)."""
        if not self.floor.zones:
            return
        for i, (x, y, _) in enumerate(self.foot_positions()):
            mu = self.floor.friction_at(float(x), float(y), self.friction)
            if mu != self.foot_friction[i]:
                p.changeDynamics(self.body, self.foot_links[i], lateralFriction=mu, physicsClientId=self.client)
                self.foot_friction[i] = mu

    def reset(self, pose: Pose | None = None, q: np.ndarray | None = None, settle_s: float = 0.5) -> RobotState:
        """Put the robot at ``pose`` (x, y, yaw used; default origin) with joints ``q`` (default stand),
        let it settle on the floor holding that pose for ``settle_s`` seconds, and restart the clock.

        Without ``teleport`` only the first placement (at construction) is allowed: a reset after it
        raises :class:`TeleportRefused`, as hardware has no such thing."""
        if self._placed and not self.teleport:
            raise TeleportRefused("this simulated robot behaves as hardware (teleport off): nothing puts it back but "
                                  "its own legs or a person (operator_place)")
        return self._place(pose, q, settle_s)

    def operator_place(self, pose: Pose | None = None, settle_s: float = 0.5) -> RobotState:
        """A person picks the robot up and puts it down standing at ``pose`` (default: the origin);
        allowed with teleport off, and counted (:attr:`operator_placements`)."""
        self.operator_placements += 1
        return self._place(pose, None, settle_s)

    def _place(self, pose: Pose | None, q: np.ndarray | None, settle_s: float) -> RobotState:
        self._placed = True
        pose = pose or Pose(0.0, 0.0, robot.stand_height())
        q0 = robot.STAND_POSE if q is None else np.asarray(q, dtype=float)
        c = self.client
        quat = p.getQuaternionFromEuler([0.0, 0.0, pose.yaw])
        p.resetBasePositionAndOrientation(self.body, [pose.x, pose.y, robot.stand_height() + 0.01], quat,
                                          physicsClientId=c)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        if self.dead_joint is not None and self.dead_joint.mode == "locked":
            q0 = q0.copy()
            q0[self.dead_joint.index] = self._locked_at  # a person carrying the robot does not free a seized joint
        for j, v in zip(self.joint_ids, q0, strict=True):
            p.resetJointState(self.body, j, float(v), 0.0, physicsClientId=c)
        for _ in range(int(settle_s * self.physics_hz)):
            q, qd = self._joint_state()[:2]
            self._apply(safety.command_law(q0, q, qd))
            p.stepSimulation(physicsClientId=c)
        self._apply(np.zeros(robot.N_JOINTS))
        self._t = 0.0
        self._wall_start = None
        self.tracker.lost_until = -math.inf
        self.tracker.bias[:] = 0.0
        self._observe()
        return self.read()

    # -- backend interface -------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def estop_latched(self) -> bool:
        return bool(self._estop_reason)

    def enable(self) -> None:
        with self._lock:
            if self._estop_reason:
                raise BackendError(f"the e-stop is latched ({self._estop_reason}): reset it first")
            self._enabled = True
            self.motors = "on"

    def disable(self) -> None:
        """Stop the robot (played out in simulated time, see the module docstring) and go inactive."""
        with self._lock:
            if self._enabled:
                self._enabled = False
                self._play_stop()

    def estop(self, reason: str = "e-stop") -> None:
        """Latch the e-stop and stop the robot as :meth:`disable` does; ``reset_estop()`` then ``enable()``."""
        with self._lock:
            self._estop_reason = self._estop_reason or reason
            self.disable()

    def reset_estop(self) -> None:
        """Clear the e-stop latch. The robot stays disabled."""
        with self._lock:
            self._estop_reason = ""

    def _play_stop(self) -> None:
        """Run the stop in lockstep from the current state until it is held or the motors are off and the
        robot let go of rests. Simulated time advances by as long as it takes."""
        c, ids = self.client, self.joint_ids
        settings = self.stop_settings
        stop = safety.StopSequence(settings, self._q, self._t)
        self.last_stop = [("hold", self._t)]
        limp_until = math.inf
        rest_since: float | None = None
        while True:
            step = stop.update(self._t, self._q, self._qd)
            if step.phase != self.last_stop[-1][0]:
                self.last_stop.append((step.phase, self._t))
            if step.phase == "held":
                self.motors = "held"
                return
            if step.off and limp_until == math.inf:
                limp_until = self._t + LIMP_SETTLE_S
            if step.off:
                # Motors out of motor mode: the robot is let go of; play it until it rests.
                if np.all(np.abs(self._qd) < settings.rest_speed_rad_s):
                    rest_since = self._t if rest_since is None else rest_since
                else:
                    rest_since = None
                if self._t >= limp_until or (rest_since is not None and self._t - rest_since >= settings.rest_s):
                    self.motors = "off"
                    return
            # Coulomb friction as a velocity motor held at zero with at most the friction torque (it sticks
            # under a smaller load), the motors' law and the viscous friction as joint torques.
            p.setJointMotorControlArray(self.body, ids, p.VELOCITY_CONTROL, targetVelocities=[0.0] * len(ids),
                                        forces=robot.BACKDRIVE_FRICTION.tolist(), physicsClientId=c)
            self._dead_motor()
            for _ in range(self.substeps):
                q, qd = self._joint_state()[:2]
                tau = np.clip(step.kp * (step.q - q) - step.kd * qd, -robot.MAX_TORQUE, robot.MAX_TORQUE)
                if self.dead_joint is not None:
                    tau[self.dead_joint.index] = 0.0  # a dead motor holds nothing
                p.setJointMotorControlArray(self.body, ids, p.TORQUE_CONTROL,
                                            forces=(tau - robot.BACKDRIVE_DAMPING * qd).tolist(), physicsClientId=c)
                p.stepSimulation(physicsClientId=c)
            self._t += self.dt
            self._wall_start = None  # a paced robot takes the wall clock up again from here
            self._observe()

    def _joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q, qd, _, tau = zip(*p.getJointStates(self.body, self.joint_ids, physicsClientId=self.client), strict=True)
        return np.array(q), np.array(qd), np.array(tau)

    def true_pose(self) -> Pose:
        """Ground-truth body pose (simulation only; controllers must use ``read().pose``)."""
        pos, quat = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        roll, pitch, yaw = p.getEulerFromQuaternion(quat)
        return Pose(pos[0], pos[1], pos[2], roll, pitch, yaw)

    def _observe(self) -> None:
        self._count_contacts()
        true = self.true_pose()
        self._pose, self._pose_valid = self.tracker.observe(true, self._t, self.dt)
        if self.tracked_area is not None and not self.tracked_area.contains(true.x, true.y):
            self._pose, self._pose_valid = self.tracker.last, False
        self._q, self._qd, self._tau = self._joint_state()

    def read(self) -> RobotState:
        with self._lock:
            return RobotState(t=self._t, q=self._q.copy(), qd=self._qd.copy(), pose=self._pose,
                              pose_valid=self._pose_valid, tau=self._tau.copy(),
                              faults=("estop",) if self._estop_reason else (), sent=self._cmd.copy())

    def _apply(self, qd_des: np.ndarray) -> None:
        self._cmd = safety.clamp_velocities(qd_des)
        p.setJointMotorControlArray(self.body, self.joint_ids, p.VELOCITY_CONTROL,
                                    targetVelocities=self._cmd.tolist(), forces=self._forces,
                                    physicsClientId=self.client)
        self._dead_motor()

    def write(self, qd_des: np.ndarray) -> None:
        with self._lock:
            if not self._enabled:
                raise BackendInactive("the simulated robot is not enabled")
            self._apply(check_command(qd_des))
            self._floor_friction()
            for _ in range(self.substeps):
                p.stepSimulation(physicsClientId=self.client)
            self._t += self.dt
            if self.paced:
                now = time.monotonic()
                if self._wall_start is None:
                    self._wall_start = now - self._t
                ahead = self._wall_start + self._t - now
                if ahead > 0:
                    time.sleep(ahead)
            self._observe()

    def close(self) -> None:
        if self.client >= 0:
            with contextlib.suppress(p.error):
                p.disconnect(physicsClientId=self.client)
            self.client = -1
