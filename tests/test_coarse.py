"""Coarse models: body-frame deltas, the fitting scheduler, the library section and ``daisyd fit``."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from daisyd import robot
from daisyd.control import CycleRecord
from daisyd.gaits import tripod_forward, tripod_turn_right
from daisyd.library import PrimitiveLibrary
from daisyd.planner.coarse import (
    FIT_TAG,
    SECTION,
    CoarseFitter,
    CoarseModels,
    compose,
    fit_in_sim,
    fit_records,
)
from daisyd.primitives import StandStill
from daisyd.types import Pose, RobotState


def gait_library() -> PrimitiveLibrary:
    """The paper's four primitives made of the hand-written reference gaits (planner tests only)."""
    lib = PrimitiveLibrary({"forward": tripod_forward(), "turn_right": tripod_turn_right()},
                           provenance={"source": "hand-written reference gaits, for tests"})
    lib.with_mirror("turn_left", "turn_right")
    lib.primitives["stand"] = StandStill()
    return lib


def state(x: float, y: float, yaw: float, valid: bool = True) -> RobotState:
    z = np.zeros(robot.N_JOINTS)
    return RobotState(0.0, z, z, Pose(x, y, 0.2, 0.0, 0.0, yaw), valid)


def record(name: str, start: RobotState, end: RobotState, complete: bool = True, tag: str = FIT_TAG) -> CycleRecord:
    return CycleRecord(name, 1.0, start, end=end, complete=complete, tag=tag)


def test_fit_records_uses_the_body_frame_at_the_cycle_start() -> None:
    # Facing +y (yaw pi/2), +0.3 m in world y is 0.3 m forward; facing -x, -0.3 m in world x is too.
    recs = [
        record("forward", state(1.0, 1.0, math.pi / 2), state(1.0, 1.3, math.pi / 2)),
        record("forward", state(0.0, 0.0, math.pi), state(-0.3, 0.0, math.pi)),
        record("turn", state(0.0, 0.0, 3.0), state(0.0, 0.0, -3.0)),  # +0.283 rad across the +-pi seam
        record("turn", state(0.0, 0.0, -3.0), state(0.0, 0.0, -3.0 + 0.283)),
        # Left out: untracked end, cut short, and a primitive not asked for.
        record("forward", state(0, 0, 0), state(5.0, 0, 0, valid=False)),
        record("forward", state(0, 0, 0), state(5.0, 0, 0), complete=False),
        record("other", state(0, 0, 0), state(5.0, 0, 0)),
    ]
    models = fit_records(recs, ["forward", "turn"], 1.0)
    np.testing.assert_allclose(models.delta("forward"), [0.3, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(models.delta("turn"), [0.0, 0.0, 2 * math.pi - 6.0], atol=1e-3)
    assert models.std[models.index("turn"), 2] < 0.01  # not a +-pi average
    assert list(models.counts) == [2, 2]


def test_fit_records_keeps_a_table_of_deltas_after_each_primitive() -> None:
    def at(t: float, x: float, yaw: float) -> RobotState:
        s = state(x, 0.0, yaw)
        return RobotState(t, s.q, s.qd, s.pose, True)

    # stand, turn (0.5 rad after stand), turn (0.1 rad after turn), stand, turn (0.5), turn (0.1), back to back.
    recs, t, yaw = [], 0.0, 0.0
    for name, dyaw in (("stand", 0.0), ("turn", 0.5), ("turn", 0.1)) * 2:
        recs.append(record(name, at(t, 0.0, yaw), at(t + 1.0, 0.0, yaw + dyaw)))
        t, yaw = t + 1.0, yaw + dyaw
    models = fit_records(recs, ["turn", "stand"], 1.0)
    assert models.after_mean is not None and models.after_counts is not None
    assert models.after_mean[1, 0, 2] == pytest.approx(0.5) and models.after_mean[0, 0, 2] == pytest.approx(0.1)
    assert models.after_counts[1, 0] == 2 and models.after_counts[0, 1] == 1
    assert models.delta("turn")[2] == pytest.approx(0.3)
    # stand after turn was seen once: too few, so the table falls back on stand's overall mean.
    np.testing.assert_allclose(models.after_mean[0, 1], models.mean[1])
    again = CoarseModels.from_section(models.to_section())
    np.testing.assert_allclose(again.after_mean, models.after_mean)  # type: ignore[arg-type]


def test_fit_records_needs_a_tracked_cycle_of_every_primitive() -> None:
    recs = [record("forward", state(0, 0, 0), state(0.3, 0, 0))]
    with pytest.raises(ValueError, match="stand"):
        fit_records(recs, ["forward", "stand"], 1.0)


def test_compose_inverts_body_frame_delta() -> None:
    from daisyd.types import body_frame_delta

    rng = np.random.default_rng(3)
    for _ in range(20):
        a = Pose(float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)), 0.2, yaw=float(rng.uniform(-3, 3)))
        b = Pose(float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)), 0.2, yaw=float(rng.uniform(-3, 3)))
        d = body_frame_delta(a, b)
        out = compose(np.array([a.x, a.y, a.yaw]), d)
        np.testing.assert_allclose(out, [b.x, b.y, (b.yaw + np.pi) % (2 * np.pi) - np.pi], atol=1e-9)


def test_fitter_plays_balanced_random_rounds_and_makes_up_for_lost_tracking() -> None:
    fitter = CoarseFitter(gait_library(), cycles=8, seed=1, min_tracked=2)
    played: list[str] = []
    # The loop had played someone else's cycle just before: it does not count as the fitter's.
    request = fitter(record("forward", state(0, 0, 0), state(9, 9, 0), tag="other"))
    while request is not None:
        played.append(request.name)
        assert request.tag == FIT_TAG and request.period_s == 1.0 and request.samples_per_cycle == 100
        # Tracking is lost at the end of the first three stand cycles, so stand needs more than its 2.
        valid = request.name != "stand" or played.count("stand") > 3
        request = fitter(record(request.name, state(0, 0, 0), state(0.1, 0, 0, valid=valid)))
    assert sorted(played[:8]) == sorted(["forward", "turn_right", "turn_left", "stand"] * 2)
    # Stands 1-3 were lost, so three more stand cycles bring it to min_tracked=2 tracked ones.
    assert played[8:] == ["stand", "stand", "stand"]
    assert fitter.done and fitter.progress().played == 11 and fitter(None) is None
    models = fitter.result()
    assert list(models.counts) == [2, 2, 2, 2]
    np.testing.assert_allclose(models.delta("forward"), [0.1, 0.0, 0.0])


def ask_ahead(fitter: CoarseFitter, tracked: Callable[[int, str], bool] = lambda i, name: True,
              ) -> tuple[list[Any], list[Any]]:
    """Drive ``fitter`` as the control core's client does: cycle k+1 asked for while k plays, with the
    record of k-1, until it answers None. Returns the requests and the records made (the last not given
    to it yet); ``tracked(i, name)``: whether cycle i's end is tracked. Checks its count of cycles out."""
    handed = [fitter(None)]
    made: list[Any] = []
    while handed[-1] is not None:
        i = len(handed) - 1  # cycle i plays
        handed.append(fitter(made[i - 1] if i >= 1 else None))
        assert fitter.outstanding == sum(r is not None for r in handed) - i
        name = handed[i].name
        made.append(record(name, state(0, 0, 0), state(0.1, 0, 0, valid=tracked(i, name))))
    return handed, made


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_primitives_short_of_tracked_cycles_are_each_played_before_any_again(seed: int) -> None:
    """The first round lost tracking on both turns, and the fitter is asked ahead: the next two cycles
    are one of each turn, a cycle out counting for its primitive (drawn from the records alone, one
    turn could be played until the cap). Then, with the last record in, it is done."""
    fitter = CoarseFitter(gait_library(), cycles=4, seed=seed)
    handed, made = ask_ahead(fitter, lambda i, name: not (name.startswith("turn") and i < 4))
    played = [r.name for r in handed if r is not None]
    assert sorted(played[4:]) == ["turn_left", "turn_right"] and not fitter.done
    assert fitter(made[-1]) is None and fitter.done and fitter.outstanding == 0


def test_a_fitter_asked_ahead_is_not_done_while_a_cycle_out_may_come_back_untracked() -> None:
    fitter = CoarseFitter(gait_library(), cycles=4, seed=0)
    handed, made = ask_ahead(fitter, lambda i, name: i != 3)
    assert len(handed) == 5 and not fitter.done  # asked while the fourth played: nothing more for now
    again = fitter(made[-1])  # the fourth came back untracked: its primitive gets another cycle
    assert again is not None and again.name == handed[3].name and not fitter.done
    assert fitter(record(again.name, state(0, 0, 0), state(0.1, 0, 0))) is None and fitter.done
    assert list(fitter.result().counts) == [1, 1, 1, 1]


def test_a_fitter_asked_ahead_plays_what_one_asked_at_each_boundary_plays() -> None:
    """Asked ahead, the cycles handed out count as played, so it plays the same rounds as one asked at
    each boundary, and no more."""
    at_boundary = CoarseFitter(gait_library(), cycles=8, seed=4)
    played: list[str] = []
    request = at_boundary(None)
    while request is not None:
        played.append(request.name)
        request = at_boundary(record(request.name, state(0, 0, 0), state(0.1, 0, 0)))
    ahead = CoarseFitter(gait_library(), cycles=8, seed=4)
    handed, made = ask_ahead(ahead)
    assert [r.name for r in handed if r is not None] == played
    assert ahead.outstanding == 1 and not ahead.done  # the last record is not in: it may call for more
    assert ahead(made[-1]) is None and ahead.done
    assert ahead.outstanding == 0 and list(ahead.result().counts) == list(at_boundary.result().counts)


def test_fit_in_sim_separates_the_primitives_and_round_trips_through_the_library(tmp_path: Path) -> None:
    lib = gait_library()
    models = fit_in_sim(lib, cycles=8, seed=0, tracking_noise_m=0.01)
    assert models.names == ("forward", "turn_right", "turn_left", "stand")
    assert list(models.counts) == [2, 2, 2, 2]
    assert models.delta("forward")[0] > 0.2
    assert models.delta("turn_right")[2] < -0.5 and models.delta("turn_left")[2] > 0.5
    assert np.all(np.abs(models.delta("stand")) < 0.08)
    assert models.info["samples"] == 800
    lib.sections[SECTION] = models.to_section()
    version = lib.save(tmp_path)
    again = CoarseModels.from_library(PrimitiveLibrary.load(tmp_path, version))
    np.testing.assert_allclose(again.mean, models.mean)
    np.testing.assert_allclose(again.std, models.std)
    assert again.period_s == 1.0


def test_library_without_models_or_with_a_missing_primitive_is_refused() -> None:
    lib = gait_library()
    with pytest.raises(ValueError, match="daisyd fit"):
        CoarseModels.from_library(lib)
    section = fit_records([record("forward", state(0, 0, 0), state(0.3, 0, 0))], ["forward"], 1.0).to_section()
    lib.sections[SECTION] = section
    with pytest.raises(ValueError, match="lack"):
        CoarseModels.from_library(lib)


def test_fit_command_saves_a_new_library_version(tmp_path: Path) -> None:
    gait_library().save(tmp_path)
    out = subprocess.run([sys.executable, "-m", "daisyd", "fit", "--library", str(tmp_path), "--cycles", "4",
                          "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    figures = json.loads(out.stdout)
    assert figures["version"] == 2
    saved = PrimitiveLibrary.load(tmp_path)
    assert saved.version == 2 and set(saved.sections[SECTION]["models"]) == set(saved.names)
    assert saved.sections[SECTION]["models"]["forward"]["cycles"] == 1
    bad = subprocess.run([sys.executable, "-m", "daisyd", "fit", "--library", str(tmp_path), "--cycles", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "cycles" in bad.stderr


def test_fingerprint_follows_what_a_primitive_does(tmp_path: Path) -> None:
    from daisyd.library import fingerprint
    from daisyd.primitives import NeuralPrimitive

    lib = gait_library()
    lib.primitives["nn"] = NeuralPrimitive()
    before = lib.fingerprints()
    assert list(before) == lib.names and all(len(f) == 64 for f in before.values())
    lib.save(tmp_path)
    assert PrimitiveLibrary.load(tmp_path).fingerprints() == before  # a save and a load keep them
    assert before["stand"] == fingerprint(StandStill())  # stand has nothing to change
    assert before["turn_left"] != before["turn_right"]
    # A mirror follows its source: a new turn right is a new turn left too.
    lib.primitives["turn_right"] = tripod_turn_right(angle=0.4)
    lib.with_mirror("turn_left", "turn_right")
    after = lib.fingerprints()
    assert after["turn_right"] != before["turn_right"] and after["turn_left"] != before["turn_left"]
    assert after["forward"] == before["forward"] and after["nn"] == before["nn"]
    # The name does not count, what the primitive does does.
    renamed = PrimitiveLibrary({"walk": tripod_forward()})
    assert renamed.fingerprints()["walk"] == before["forward"]


def test_models_record_the_primitives_they_were_fitted_on(tmp_path: Path) -> None:
    lib = gait_library()
    fitter = CoarseFitter(lib, cycles=4, seed=0)
    request = fitter(None)
    while request is not None:
        request = fitter(record(request.name, state(0, 0, 0), state(0.1, 0, 0)))
    models = fitter.result()
    assert models.fitted_on == lib.fingerprints()
    lib.sections[SECTION] = models.to_section()
    lib.save(tmp_path)
    again = CoarseModels.from_library(PrimitiveLibrary.load(tmp_path))
    assert again.fitted_on == lib.fingerprints()


def test_models_of_a_changed_or_unrecorded_primitive_are_refused() -> None:
    from daisyd.planner.coarse import StaleModelsError, stale_models_problem

    lib = gait_library()
    recs = [record(n, state(0, 0, 0), state(0.1, 0, 0)) for n in lib.names]
    lib.sections[SECTION] = fit_records(recs, lib.names, 1.0, fitted_on=lib.fingerprints()).to_section()
    assert stale_models_problem(lib, CoarseModels.from_library(lib)) is None
    # What ``daisyd train`` leaves: a new primitive beside the old section.
    lib.primitives["forward"] = tripod_forward(stride=0.1)
    lib.version = 3
    with pytest.raises(StaleModelsError, match=r"'forward' of library version 3 has changed.*run `daisyd fit`"):
        CoarseModels.from_library(lib)
    # A new turn right changes its mirror as well: both are named.
    lib.primitives["forward"] = tripod_forward()
    lib.primitives["turn_right"] = tripod_turn_right(angle=0.3)
    lib.with_mirror("turn_left", "turn_right")
    with pytest.raises(StaleModelsError, match=r"'turn_right', 'turn_left' \(the mirror of 'turn_right'\)"):
        CoarseModels.from_library(lib)
    # Models saved before fingerprints were recorded say nothing about what they were fitted on.
    old = dict(lib.sections[SECTION])
    del old["fitted_on"]
    lib.sections[SECTION] = old
    with pytest.raises(StaleModelsError, match="predate.*must be refitted: run `daisyd fit`"):
        CoarseModels.from_library(lib)
