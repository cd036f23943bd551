"""Evaluate a primitive in the simulator: play it for some cycles after a warm-up and measure the body.

Figures come from the simulator's ground-truth pose. Displacements are taken in the frame of the
body's heading when measurement starts (after the warm-up cycle), x forward and y left:

* ``speed_m_s``: forward displacement / measured time.
* ``lateral_drift_ratio``: |lateral displacement| / |forward displacement| (inf if it did not move).
* ``heading_change_rad_per_cycle``: mean heading change per cycle, signed (counter-clockwise
  positive: turn right gives a negative figure).
* ``lateral_m_per_cycle``: mean sideways motion per cycle in the frame of the body at that cycle's
  start, signed (left positive): with the forward motion and the heading change, the motion one
  cycle repeats, from which more cycles than were measured can be predicted (NaN in figures stored
  before it was measured).
* ``displacement_m_per_cycle``: mean planar distance between each cycle's start and end.
* ``max_tilt_rad``: the largest body tilt seen at any control tick.
* ``falls``: cycles in which the robot fell (it is then put back on its feet and warmed up again).
* ``peak_speed_ratio``: the largest measured joint speed over that joint's rated speed
  (:data:`daisyd.robot.MAX_SPEED`) at any control tick. The command law never asks for more than the
  rating, but a leg the body's weight swings can move faster; the hardware's safety layer stops the
  robot past ``limits.overspeed_factor`` (2) times the rating (NaN in figures stored before it was
  measured).
* ``held_speed_ratio``: the largest joint speed over its rating that a joint held through the
  hardware trip's duration (:class:`daisyd.safety.OverspeedWatch`, 3 readings at 200 Hz): what the
  trip itself sees, where a foot's strike back-drives a joint past it for a tick (NaN in figures
  stored before it was measured).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from daisyd import robot
from daisyd.control import ControlLoop, CycleRequest, Telemetry
from daisyd.defaults import SAMPLES_PER_CYCLE, SIM_RATE_HZ, TEST_CYCLES, TEST_PERIOD_S
from daisyd.learning.storage import has_fallen
from daisyd.primitives import Primitive
from daisyd.types import Pose, body_frame_delta


@dataclass(frozen=True)
class EvalResult:
    """What :func:`evaluate_primitive` measured (see the module docstring for the definitions)."""

    speed_m_s: float
    lateral_drift_ratio: float
    heading_change_rad_per_cycle: float
    displacement_m_per_cycle: float
    max_tilt_rad: float
    falls: int
    cycles: int
    period_s: float
    lateral_m_per_cycle: float = math.nan
    peak_speed_ratio: float = math.nan
    held_speed_ratio: float = math.nan

    def reflected(self, symmetry: str) -> EvalResult:
        """The figures that the same motion played through ``symmetry`` (a name of
        :data:`daisyd.robot.BODY_SYMMETRIES`) shows on a body that is its own image under it: the
        mirror flips the heading's sense, the half turn the walk's direction, the front/back
        reflection both; the sideways motion flips with one of them alone. Drift, displacement, tilt
        and falls are the same."""
        if symmetry not in robot.BODY_SYMMETRIES:
            raise ValueError(f"unknown symmetry {symmetry!r}; choose from {list(robot.BODY_SYMMETRIES)}")
        walk, turn = robot.BODY_SYMMETRY_SIGNS[symmetry]
        return replace(self, speed_m_s=walk * self.speed_m_s,
                       heading_change_rad_per_cycle=turn * self.heading_change_rad_per_cycle,
                       lateral_m_per_cycle=walk * turn * self.lateral_m_per_cycle)

    def to_json(self) -> dict[str, float | int]:
        return {k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v) for k, v in asdict(self).items()}


def evaluate_primitive(primitive: Primitive, period_s: float = TEST_PERIOD_S, cycles: int = TEST_CYCLES,
                       warmup_cycles: int = 1, name: str = "eval", seed: int = 0,
                       friction: float = 0.85) -> EvalResult:
    """Play ``primitive`` on a fresh simulated Daisy at ``period_s`` and measure it (see module docstring)."""
    from daisyd.sim.backend import PyBulletBackend

    if cycles < 1 or warmup_cycles < 0:
        raise ValueError("cycles must be >= 1 and warmup_cycles >= 0")
    backend = PyBulletBackend(rate_hz=SIM_RATE_HZ, physics_hz=SIM_RATE_HZ, friction=friction, seed=seed)
    try:
        backend.enable()
        loop = ControlLoop(backend)
        max_tilt = peak_speed = held_speed = 0.0

        def watch(t: Telemetry) -> None:
            nonlocal max_tilt
            max_tilt = max(max_tilt, backend.true_pose().tilt)

        request = CycleRequest(name, primitive, period_s, SAMPLES_PER_CYCLE)
        falls, done = 0, 0
        forward = lateral = heading = distance = sideways = 0.0
        while done < cycles:
            for _ in range(warmup_cycles):
                loop.play(request)
            loop.tick_listeners.append(watch)
            origin = backend.true_pose()
            segment: list[Pose] = [origin]
            fell = False
            while done < cycles:
                record = loop.play(request)
                peak_speed = max(peak_speed, record.peak_speed_ratio)  # the loop's, every tick
                held_speed = max(held_speed, record.held_speed_ratio)
                pose = backend.true_pose()
                if has_fallen(pose):
                    fell = True
                    break
                segment.append(pose)
                done += 1
            loop.tick_listeners.remove(watch)
            f, lat, head, dist, side = measure_segment(segment)
            forward, lateral, heading, distance = forward + f, lateral + lat, heading + head, distance + dist
            sideways += side
            if fell:
                falls += 1
                done += 1
                backend.reset()
                if falls > cycles:
                    break
        return eval_result(forward, lateral, heading, distance, sideways, max_tilt, falls, done, period_s,
                           peak_speed, held_speed)
    finally:
        backend.close()


def measure_segment(poses: list[Pose]) -> tuple[float, float, float, float, float]:
    """What the body did over a run of cycles, from its pose at each cycle boundary (at least one):
    forward and lateral displacement (m) in the frame of the first pose, the summed heading change
    (rad, counter-clockwise positive), the summed planar distance between consecutive boundaries (m)
    and the summed sideways motion of each cycle in the frame of its own start (m, left positive)."""
    d = body_frame_delta(poses[0], poses[-1])
    heading = distance = sideways = 0.0
    for a, b in zip(poses[:-1], poses[1:], strict=True):
        dx, dy, dyaw = body_frame_delta(a, b)
        heading += float(dyaw)
        distance += float(np.hypot(dx, dy))
        sideways += float(dy)
    return float(d[0]), float(d[1]), heading, distance, sideways


def eval_result(forward: float, lateral: float, heading: float, distance: float, sideways: float, max_tilt: float,
                falls: int, cycles: int, period_s: float, peak_speed_ratio: float = math.nan,
                held_speed_ratio: float = math.nan) -> EvalResult:
    """The figures of :class:`EvalResult` from the sums of :func:`measure_segment` over ``cycles``
    cycles (``falls`` of them ended in a fall and are not measured)."""
    measured = max(cycles - falls, 1)
    drift = abs(lateral) / abs(forward) if abs(forward) > 1e-9 else math.inf
    return EvalResult(forward / (measured * period_s), drift, heading / measured, distance / measured,
                      max_tilt, falls, cycles, period_s, sideways / measured, peak_speed_ratio, held_speed_ratio)


@dataclass(frozen=True)
class SlipResult:
    """How much the feet slide on the floor: ``slip_m_per_cycle`` is the distance the contact points
    of the feet in stance travel over the floor per cycle, summed over the six feet (m);
    ``stance_fraction`` the fraction of (tick, foot) pairs in contact; ``speed_m_s`` as in :class:`EvalResult`."""

    slip_m_per_cycle: float
    stance_fraction: float
    speed_m_s: float

    def to_json(self) -> dict[str, float]:
        return {k: round(v, 4) for k, v in asdict(self).items()}


def measure_slip(primitive: Primitive, period_s: float = TEST_PERIOD_S, cycles: int = 5,
                 friction: float = 0.85) -> SlipResult:
    """Play ``primitive`` after a warm-up cycle and measure how far the stance feet slide.

    A foot in contact at two consecutive ticks contributes the horizontal distance its contact point
    moved on the floor between them (sliding plus a little rolling of the 25 mm foot)."""
    from daisyd.sim.backend import PyBulletBackend
    from daisyd.sim.pybullet_import import pybullet as p

    backend = PyBulletBackend(rate_hz=SIM_RATE_HZ, physics_hz=SIM_RATE_HZ, friction=friction)
    try:
        backend.enable()
        loop = ControlLoop(backend)
        request = CycleRequest("slip", primitive, period_s, SAMPLES_PER_CYCLE)
        loop.play(request)
        last: dict[int, np.ndarray] = {}
        slip, contacts, pairs = 0.0, 0, 0

        def watch(_t: Telemetry) -> None:
            nonlocal slip, contacts, pairs
            for link in backend.foot_links:
                pts = p.getContactPoints(bodyA=backend.body, bodyB=backend.plane, linkIndexA=link,
                                         physicsClientId=backend.client)
                pairs += 1
                if pts:
                    contacts += 1
                    here = np.mean([pt[6][:2] for pt in pts], axis=0)
                    if link in last:
                        slip += float(np.linalg.norm(here - last[link]))
                    last[link] = here
                else:
                    last.pop(link, None)

        start = backend.true_pose()
        loop.tick_listeners.append(watch)
        for _ in range(cycles):
            loop.play(request)
        d = body_frame_delta(start, backend.true_pose())
        return SlipResult(slip / cycles, contacts / max(pairs, 1), float(d[0]) / (cycles * period_s))
    finally:
        backend.close()
