"""Recovery from a dead joint on a tiny budget: re-fit, re-train from the library's own, re-fit."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daisyd.cli import main
from daisyd.library import SHIPPED_LIBRARY, PrimitiveLibrary, fingerprint
from daisyd.planner.coarse import CoarseModels, check_fitted_on
from daisyd.planner.recovery import RecoveryConfig, carries, recover
from daisyd.planner.runner import run_goal_episode
from daisyd.sim.damage import DeadJoint

LIMP_SHOULDER = DeadJoint("front_left_shoulder", "limp")


def test_carries() -> None:
    c = RecoveryConfig()
    healthy = np.array([0.5, 0.0, 0.0])
    assert carries("forward", healthy, np.array([0.45, 0.02, 0.05]), c)
    assert not carries("forward", healthy, np.array([0.2, 0.0, 0.0]), c)  # too slow
    assert not carries("forward", healthy, np.array([0.45, 0.0, -0.4]), c)  # walks in a circle
    turn = np.array([0.0, 0.0, -0.8])
    assert carries("turn_right", turn, np.array([0.0, 0.0, -0.6]), c)
    assert not carries("turn_right", turn, np.array([0.0, 0.0, -0.2]), c)
    assert not carries("turn_right", turn, np.array([0.0, 0.0, 0.6]), c)  # the wrong way round
    assert carries("stand", np.zeros(3), np.array([0.1, 0.1, 0.1]), c)


def test_config_refusals() -> None:
    for bad in ({"max_samples": 0}, {"fit_cycles": 0}, {"carry_fraction": 0.0}, {"validation_cycles": 0},
                {"friction": -1.0}):
        with pytest.raises(ValueError):
            RecoveryConfig(**bad)  # type: ignore[arg-type]


def test_a_budget_under_the_refit_is_refused(tmp_path: Path) -> None:
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    with pytest.raises(ValueError, match="budget"):
        recover(library, LIMP_SHOULDER, tmp_path / "lib", tmp_path / "runs", RecoveryConfig(max_samples=300))


def test_recovery_on_a_tiny_budget(tmp_path: Path) -> None:
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    config = RecoveryConfig(max_samples=1000, fit_cycles=1, max_iterations=1, cycles_per_iteration=3,
                            validation_cycles=1, validation_warmup_cycles=0)
    result = recover(library, LIMP_SHOULDER, tmp_path / "lib", tmp_path / "runs", config)
    # The limp front shoulder drops the shipped forward gait well under 60 % of its healthy pace.
    assert result.carried["forward"] is False
    assert "forward" in result.retrained
    assert result.samples_by_step["fit"] == 4 * 100
    assert result.training["forward"]["samples"] == 400  # 3 training cycles and 1 validation cycle
    assert result.samples == sum(result.samples_by_step.values()) <= config.max_samples
    assert result.kept["forward"] in ("retrained", "start")
    saved = PrimitiveLibrary.load(tmp_path / "lib")
    assert saved.version == result.version
    models = CoarseModels.from_library(saved)
    check_fitted_on(saved, models)  # the models are of the primitives the recovered library holds
    assert models.info["dead_joint"] == "front_left_shoulder:limp"
    assert saved.provenance["recovery"]["samples"] == result.samples
    same = fingerprint(saved["forward"]) == fingerprint(library["forward"])
    assert same == (result.kept["forward"] == "start")
    json.dumps(result.summary())


def test_goto_dead_joint_detects_recovers_and_walks(tmp_path: Path) -> None:
    out = tmp_path / "recovered"
    proc = subprocess.run([sys.executable, "-m", "daisyd", "goto", "1", "0", "--dead-joint", "back_right_elbow:locked",
                           "--recovery-samples", "800", "--max-cycles", "2", "--recover-into", str(out), "--json"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    damage = result["damage"]
    assert [(e["joint"], e["cause"]) for e in damage["events"]] == [("back_right_elbow", "locked")]
    assert damage["detected_after_cycles"] <= 1 and damage["first_walk"]["state"] == "damaged"
    assert damage["recovery"]["samples"] == 800 and damage["recovery"]["retrained"] == []  # the re-fit took it all
    # From where the first walk stopped (about a cycle on), the second may arrive within its 2 cycles.
    assert 1 <= result["cycles"] <= 2 and "dead joint" in proc.stderr
    assert PrimitiveLibrary.load(out).provenance["recovery"]["dead_joint"] == "back_right_elbow:locked"
    # The walk after recovery goes on from where the first one stopped, not from the origin.
    x, y, _ = damage["continued_from"]
    assert math.hypot(x, y) > 0.1  # the first walk got somewhere before the joint was found
    assert result["path"][0] == pytest.approx([x, y], abs=0.05)


def test_a_walk_starts_where_it_is_put_down() -> None:
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    models = CoarseModels.from_library(library)
    r = run_goal_episode(library, models, [(3.0, -2.0)], max_cycles=1, start_pose=(1.5, -0.5, -1.0))
    assert r.path[0] == pytest.approx((1.5, -0.5), abs=0.03)
    assert r.cycles == 1 and r.waypoint_index == 0
    assert math.hypot(r.end_pose[0] - 1.5, r.end_pose[1] + 0.5) > 0.05  # it walked from there
    # Where it stands once stopped: the last cycle's end, and what the stop sequence moved it on from there.
    assert math.hypot(r.end_pose[0] - r.path[-1][0], r.end_pose[1] - r.path[-1][1]) < 0.15
    with pytest.raises(ValueError, match="finite"):
        run_goal_episode(library, models, [(3.0, -2.0)], max_cycles=1, start_pose=(math.nan, 0.0, 0.0))


def test_goto_refuses_an_unknown_dead_joint(capsys: pytest.CaptureFixture[str]) -> None:
    try:
        code = main(["goto", "1", "0", "--dead-joint", "front_left_knee"])
    except SystemExit as e:  # argparse's own error
        code = int(e.code or 0)
    assert code == 2 and "unknown joint" in capsys.readouterr().err
