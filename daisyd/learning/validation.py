"""Which iteration of a training run to keep: validation cycles of the run's own, and their score.

After each iteration's update a :class:`~daisyd.learning.train.TrainingSession` plays the policy's
mean (no exploration noise) at the test cycle period for ``validation_warmup_cycles`` +
``validation_cycles`` cycles from a fresh episode start, on the robot it trains on. Their samples are
stored and counted like any others (they are part of the run's budget); the figures come from the
*tracked* pose at the cycle boundaries and samples, as they would on hardware, never from the
simulator's ground truth or from the test evaluation (:mod:`daisyd.learning.evaluate`), which is
kept for reporting.

The score ranks iterations by the primitive's targets: forward, the net forward speed less the
sideways speed that the test's cycles would see (:func:`expected_drift_ratio`), steeply past
:data:`DRIFT_LIMIT`, and the tilt past :data:`TILT_LIMIT_RAD`; turn, the clockwise turn per cycle less
what the body moves per cycle (steeply past a limit) and the tilt past the limit. Both pay steeply
for a joint that moves faster than :data:`SPEED_RATIO_LIMIT` times its rating at any tick: the
hardware's safety layer stops the robot at twice the rating (``limits.overspeed_factor``), and the
shipped forward gait of before did so in its second cycle on the emulated robot. A fall scores minus
infinity.

The limits are the targets with the margins two validation cycles need, and what the primitive is
for (forward's speed, the turn's rate); a run keeps the best-scoring iteration among those that met
the most of them (:func:`limits_met`, :func:`select_iteration`). Charged by the score alone, a limit
traded against speed: a forward run kept an iteration that validated 0.498 m/s at 0.154 rad of tilt
(tested 0.158, past the target) over one of 0.372 m/s at 0.134. Held to the margins before the
purpose, a run whose fast iterations all validated a little past one kept a gait standing nearly
still: 0.04 m/s within every margin over 0.53 m/s at 8.6 % expected drift (the limit 8 %, the target
10 %). The initial draws are chosen by the score alone: a start is not what the run keeps.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, fields
from typing import Any

import numpy as np

from daisyd import robot
from daisyd.control import CycleRecord
from daisyd.defaults import TEST_CYCLES
from daisyd.learning.evaluate import EvalResult, eval_result, measure_segment
from daisyd.learning.storage import has_fallen

#: Tilt (rad) a gait may reach before its score pays for it: the forward target's 0.15 less what two
#: validation cycles miss of the peak that ten test cycles see (a gait that validated at 0.148 rad
#: tested at 0.171; most validate within 0.005 of their test).
TILT_LIMIT_RAD = 0.14
#: Score paid per rad of tilt past the limit (steep: the limit is a constraint, not a preference).
TILT_COST_PER_RAD = 10.0
#: Turn: score paid per metre the body moves per cycle (0.05 m per cycle costs 0.25 rad per cycle),
#: and steeply past :data:`TURN_DISPLACEMENT_LIMIT_M` (a turn on the spot is a constraint; the limit
#: sits under the target's 0.05 m because two validation cycles see less than ten test cycles).
TURN_DISPLACEMENT_COST_PER_M = 5.0
TURN_DISPLACEMENT_LIMIT_M = 0.04
TURN_DISPLACEMENT_EXCESS_COST_PER_M = 20.0
#: Forward: the drift ratio a gait may reach over the test's cycles before its score pays steeply
#: (the target's 10 %, with room for what two validation cycles miss), and the score paid per unit
#: of drift ratio past it.
DRIFT_LIMIT = 0.08
DRIFT_EXCESS_COST = 2.0
#: The largest joint speed, over its rating, a gait may reach at any tick of its validation cycles:
#: under the safety layer's overspeed trip (twice the rating, for 3 ticks in a row) by what two
#: validation cycles miss of the peak that ten test cycles see. Past it the score pays
#: :data:`SPEED_EXCESS_COST` per unit of the ratio (m/s for forward, rad per cycle for the turn).
SPEED_RATIO_LIMIT = 1.8
SPEED_EXCESS_COST = 2.0
#: What each primitive is for (the project's targets): forward's net speed (m/s) and the turn's
#: clockwise rate (rad per cycle) that a kept gait should validate at.
FORWARD_SPEED_TARGET_M_S = 0.30
TURN_RATE_TARGET_RAD = 0.5


def expected_drift_ratio(e: EvalResult, cycles: int = TEST_CYCLES) -> float:
    """The sideways drift ratio that ``cycles`` cycles would show, from the figures of fewer.

    A cyclic gait repeats one planar motion each cycle: forward d, sideways l (in the frame of the
    cycle's start) and a turn h. ``cycles`` of them compose into a path whose end's sideways offset
    from the first heading, over its forward one, is the drift the test's cycles see. The turn alone
    walks an arc (about d h n^2 / 2 to the side after n cycles, a ratio of h n / 2: two validation
    cycles see a fifth of what ten see), and a gait that crabs one way while it turns the other
    cancels part of it: of 578 validated iterations of 54 forward runs that walked over 0.1 m/s in
    their test, the composed motion predicted the test's drift within 0.007 (median; the sum of the
    drift and the turn's share, without the sides, 0.013), and 45 at the drift target were outside
    :data:`DRIFT_LIMIT` against 81 (``benchmarks/learning/drift_prediction.py``). Figures stored
    without their sideways motion take that sum.
    """
    if not math.isfinite(e.lateral_drift_ratio):
        return math.inf
    if e.cycles >= cycles:
        return float(e.lateral_drift_ratio)
    if not math.isfinite(e.lateral_m_per_cycle):
        return float(e.lateral_drift_ratio + (cycles - e.cycles) / 2.0 * abs(e.heading_change_rad_per_cycle))
    step = e.speed_m_s * e.period_s
    x = y = heading = 0.0
    for _ in range(cycles):
        x += step * math.cos(heading) - e.lateral_m_per_cycle * math.sin(heading)
        y += step * math.sin(heading) + e.lateral_m_per_cycle * math.cos(heading)
        heading += e.heading_change_rad_per_cycle
    return abs(y) / abs(x) if abs(x) > 1e-9 else math.inf


def validation_figures(records: Sequence[CycleRecord], warmup_cycles: int,
                       speed_scale: np.ndarray | None = None) -> EvalResult | None:
    """The :class:`EvalResult` figures of validation cycles from their tracked poses (the joints'
    speed from every tick, as the loop measured it, and from the samples weighed by ``speed_scale``,
    :func:`daisyd.robot.speed_scale`, default every joint), the first ``warmup_cycles`` not measured. None
    when the tracker lost the body at a measured sample or
    boundary (the figures would not mean anything), or when no cycle is measured."""
    measured = list(records[warmup_cycles:])
    if not measured or any(r.end is None for r in measured):
        return None
    states = [measured[0].start] + [s.state for r in measured for s in r.samples] + \
        [r.end for r in measured if r.end is not None]
    if not all(s.pose_valid for s in states):
        return None
    boundaries = [measured[0].start.pose] + [r.end.pose for r in measured if r.end is not None]
    fell = any(has_fallen(s.pose) for s in states)
    forward, lateral, heading, distance, sideways = measure_segment(boundaries)
    max_tilt = max(s.pose.tilt for s in states)
    return eval_result(forward, lateral, heading, distance, sideways, max_tilt, int(fell), len(measured),
                       measured[0].period_s,
                       max(robot.speed_ratio(np.stack([s.qd for s in states]),
                                             robot.speed_scale() if speed_scale is None else speed_scale),
                           max(r.peak_speed_ratio for r in measured)),
                       max(r.held_speed_ratio for r in measured))


def validation_score(primitive: str, e: EvalResult) -> float:
    """Higher is better (see the module docstring): m/s for forward, rad per cycle for turn."""
    if e.falls:
        return -math.inf
    tilt_cost = TILT_COST_PER_RAD * max(0.0, e.max_tilt_rad - TILT_LIMIT_RAD)
    if e.peak_speed_ratio > SPEED_RATIO_LIMIT:  # NaN (stored before it was measured): not charged
        tilt_cost += SPEED_EXCESS_COST * (e.peak_speed_ratio - SPEED_RATIO_LIMIT)
    if primitive == "forward":
        drift = expected_drift_ratio(e)
        if not math.isfinite(drift):
            return float(e.speed_m_s - tilt_cost)  # no forward motion to compare the sideways with
        return float(e.speed_m_s - drift * abs(e.speed_m_s) - DRIFT_EXCESS_COST * max(0.0, drift - DRIFT_LIMIT)
                     - tilt_cost)
    if primitive == "turn":
        excess = max(0.0, e.displacement_m_per_cycle - TURN_DISPLACEMENT_LIMIT_M)
        return float(-e.heading_change_rad_per_cycle - TURN_DISPLACEMENT_COST_PER_M * e.displacement_m_per_cycle
                     - TURN_DISPLACEMENT_EXCESS_COST_PER_M * excess - tilt_cost)
    raise ValueError(f"unknown primitive {primitive!r}")


def _margins(primitive: str, e: EvalResult) -> tuple[bool, bool]:
    """Whether ``e`` is inside the tilt limit, and inside forward's expected drift limit or the
    turn's body-motion limit."""
    if primitive == "forward":
        side = expected_drift_ratio(e) <= DRIFT_LIMIT
    elif primitive == "turn":
        side = e.displacement_m_per_cycle <= TURN_DISPLACEMENT_LIMIT_M
    else:
        raise ValueError(f"unknown primitive {primitive!r}")
    return bool(e.max_tilt_rad <= TILT_LIMIT_RAD), bool(side)


def within_limits(primitive: str, e: EvalResult) -> bool:
    """Whether validation figures ``e`` are inside every limit the score charges: no fall, tilt up
    to :data:`TILT_LIMIT_RAD` and joint speeds up to :data:`SPEED_RATIO_LIMIT` times their rating,
    and forward's expected drift up to :data:`DRIFT_LIMIT` or the turn's
    body motion up to :data:`TURN_DISPLACEMENT_LIMIT_M`."""
    tilt, side = _margins(primitive, e)
    return not e.falls and tilt and side and speed_ok(e)


def speed_ok(e: EvalResult) -> bool:
    """Whether no joint of validation figures ``e`` moved faster than :data:`SPEED_RATIO_LIMIT` times
    its rating (figures stored before the speed was measured: taken as within)."""
    return not e.peak_speed_ratio > SPEED_RATIO_LIMIT


#: How many limits :func:`limits_met` counts.
LIMITS = 3


def limits_met(primitive: str, e: EvalResult) -> int:
    """How many of the primitive's three limits validation figures ``e`` meet: the two margins that
    :func:`within_limits` checks besides falls and the joints' speed, and what the primitive is for
    (forward's speed
    :data:`FORWARD_SPEED_TARGET_M_S`, the turn's clockwise rate :data:`TURN_RATE_TARGET_RAD`)."""
    tilt, side = _margins(primitive, e)
    return int(tilt) + int(side) + int(purpose_met(primitive, e))


def purpose_met(primitive: str, e: EvalResult) -> bool:
    """Whether validation figures ``e`` do what the primitive is for: forward's speed
    :data:`FORWARD_SPEED_TARGET_M_S`, the turn's clockwise rate :data:`TURN_RATE_TARGET_RAD`."""
    if primitive == "forward":
        return bool(e.speed_m_s >= FORWARD_SPEED_TARGET_M_S)
    if primitive == "turn":
        return bool(-e.heading_change_rad_per_cycle >= TURN_RATE_TARGET_RAD)
    raise ValueError(f"unknown primitive {primitive!r}")


#: How :func:`select_iteration` chooses, as recorded with what it chose (a pipeline stage done
#: under another rule is chosen again).
SELECTION = (f"joint speeds within {SPEED_RATIO_LIMIT} x rating first, then the most limits met (tilt "
             f"{TILT_LIMIT_RAD} rad, expected drift {DRIFT_LIMIT} from the cycle's motion composed or turn motion "
             f"{TURN_DISPLACEMENT_LIMIT_M} m per cycle, speed "
             f"{FORWARD_SPEED_TARGET_M_S} m/s or turn {TURN_RATE_TARGET_RAD} rad per cycle), then the speed or "
             "turn met, then the best validation score")


def figures_of(validation: Mapping[str, Any]) -> EvalResult | None:
    """A stored validation entry's figures (None when it has none: tracking lost, a fall in the warm-up)."""
    present = {f.name: validation[f.name] for f in fields(EvalResult) if isinstance(validation.get(f.name), int | float)}
    if any(f.default is MISSING and f.name not in present for f in fields(EvalResult)):
        return None
    return EvalResult(**present)


def validated(rows: Sequence[dict]) -> list[tuple[float, int, EvalResult | None]]:
    """(score, iteration, figures) of the learning-curve ``rows`` whose validation scored a finite
    score (figures None where the entry holds none)."""
    return [(float(r["validation"]["score"]), int(r["iteration"]), figures_of(r["validation"])) for r in rows
            if isinstance(r.get("validation"), dict) and r["validation"].get("score") is not None
            and np.isfinite(r["validation"]["score"])]


def select_iteration(rows: Sequence[dict], last: int, primitive: str) -> tuple[int, str]:
    """The iteration (1-based) the learning-curve ``rows`` keep: among the validated ones that did not
    fall, those whose joints stayed under the speed limit (:func:`speed_ok`: past it the hardware's
    safety layer would stop the robot, whatever else the gait does), of those the ones that met the
    most of the primitive's limits (:func:`limits_met`; an entry without
    figures meets none), of those the ones that met what the primitive is for (:func:`purpose_met`),
    and of those the best validation score (ties: the later one); ``last`` when none was validated.

    A gait that walks at the target a little past a margin is kept over one that meets the margins
    standing nearly still: what it misses, the score already charges steeply. Where each misses one
    limit, the margins (0.14 rad of tilt, 8 % of drift, 0.04 m of turn motion) lie inside the targets
    (0.15 rad, 10 %, 0.05 m) and the speed and rate limits are the targets themselves: an iteration
    past a margin may still meet the target, one short of the speed or rate does not."""
    scored = validated(rows)
    if not scored:
        return last, "last iteration (no validated iteration)"
    ranked = [(True, 0, False, score, iteration) if e is None else
              (speed_ok(e), limits_met(primitive, e), purpose_met(primitive, e), score, iteration)
              for score, iteration, e in scored]
    calm, met, purpose, score, iteration = max(ranked)
    tied = sum(1 for c, m, p, _, _ in ranked if (c, m, p) == (calm, met, purpose))
    what = "the speed" if primitive == "forward" else "the turn"
    among = "" if met in (0, LIMITS) else f", {what} {'among them' if purpose else 'not'}"
    joints = "" if calm else f"; every one moved a joint faster than {SPEED_RATIO_LIMIT} x its rating"
    return iteration, (f"best validation score ({score:.4f}) of the {tied} of {len(scored)} validated iterations "
                       f"that met {met} of the {LIMITS} limits{among}{joints}")
