"""The training protocol on the real simulator: sessions, durability (a SIGKILLed ``daisyd train``
resumes with every sample kept), relabelled prior data, the library it saves, ``daisyd eval``."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from daisyd import robot
from daisyd.control import ControlLoop
from daisyd.learning.sac import SACConfig
from daisyd.learning.train import Progress, TrainingConfig, TrainingSession, colored_noise, run_lockstep
from daisyd.library import PrimitiveLibrary
from daisyd.primitives import MirroredPrimitive, SinusoidPrimitive, StandStill

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parent.parent

TINY = TrainingConfig(iterations=2, cycles_per_iteration=2, samples_per_cycle=20, train_period_s=0.5,
                      episode_cycles=2, updates_per_iteration=20, validation_cycles=0,
                      sac=SACConfig(q_hidden=16, batch_size=16, kl_weight=1.0))


def _keys(db: Path) -> set[tuple[int, int]]:
    con = sqlite3.connect(db)
    try:
        return {(int(c), int(k)) for c, k in con.execute("SELECT cycle, k FROM samples")}
    finally:
        con.close()


def test_session_protocol_export_and_turn_from_forward_data(tmp_path: Path) -> None:
    fwd = TrainingSession(tmp_path / "fwd", TINY)
    run_lockstep(fwd)
    assert fwd.finished and fwd.iteration == 2
    assert fwd.samples == 2 * 2 * 20
    assert (tmp_path / "fwd" / "checkpoint.pt").exists()
    assert (tmp_path / "fwd" / "learning_curve.png").stat().st_size > 0  # drawn once the run finished
    curve = (tmp_path / "fwd" / "learning_curve.csv").read_text().splitlines()
    assert len(curve) == 3 and curve[0].startswith("iteration,samples")
    tr = fwd.store.transitions()
    assert len(tr) == 80
    # The explorer's actions are the primitive's targets plus noise, inside the joint range.
    con = sqlite3.connect(tmp_path / "fwd" / "samples.sqlite")
    rows = con.execute("SELECT action, target FROM samples").fetchall()
    con.close()
    acts = np.array([np.frombuffer(a) for a, _ in rows])
    tgts = np.array([np.frombuffer(t) for _, t in rows])
    assert np.all(acts >= robot.JOINT_LOWER - 1e-12) and np.all(acts <= robot.JOINT_UPPER + 1e-12)
    assert 0.01 < np.abs(acts - tgts).mean() < 0.5
    # Every transition carries the reward of every primitive.
    assert np.isfinite(tr.rewards["forward"]).all() and np.isfinite(tr.rewards["turn_right"]).all()
    # Every update keeps its primitive; a run can ship an earlier iteration's.
    first, last = fwd.primitive_at(1), fwd.primitive_at(2)
    assert isinstance(first, SinusoidPrimitive) and isinstance(last, SinusoidPrimitive)
    assert np.allclose(last.params, fwd.primitive.params) and not np.allclose(first.params, last.params)
    with pytest.raises(ValueError, match="no primitive of iteration 3"):
        fwd.primitive_at(3)
    lib_dir = tmp_path / "lib"
    assert fwd.export_library(tmp_path / "early", command="test", iteration=1) == 1
    early = PrimitiveLibrary.load(tmp_path / "early")
    assert np.allclose(early["forward"].params, first.params)
    # The whole run's samples count, also those after the kept iteration.
    assert early.provenance["forward"]["samples"] == 80 and early.provenance["forward"]["iterations"] == 1
    assert fwd.export_library(lib_dir, command="test") == 1
    fwd.close()

    turn = TrainingSession(tmp_path / "turn", replace(TINY, primitive="turn", iterations=1,
                                                      prior_runs=(str(tmp_path / "fwd"),)))
    assert turn.prior_samples == 80 and len(turn.buffer) == 80
    run_lockstep(turn)
    assert len(turn.buffer) == 80 + 40
    assert turn.export_library(lib_dir, command="test") == 2
    turn.close()
    lib = PrimitiveLibrary.load(lib_dir)
    assert lib.names == ["forward", "turn_right", "turn_left", "stand"]
    assert isinstance(lib["forward"], SinusoidPrimitive) and isinstance(lib["turn_right"], SinusoidPrimitive)
    assert isinstance(lib["turn_left"], MirroredPrimitive) and isinstance(lib["stand"], StandStill)
    assert lib.sections["timing"] == {"train_period_s": 0.5, "test_period_s": 1.0}
    for name in ("forward", "turn_right"):
        prov = lib.provenance[name]
        assert prov["command"] == "test" and prov["seed"] == 0 and prov["samples"] > 0 and prov["commit"]
    assert lib.provenance["turn_right"]["prior_samples"] == 80
    # A turn left of its own (a recovery's, made for a damaged robot) stays when asked, in its place.
    own = SinusoidPrimitive.from_params(np.full(SinusoidPrimitive.n_params, 0.05))
    PrimitiveLibrary({**lib.primitives, "turn_left": own}, dict(lib.sections), dict(lib.provenance)).save(lib_dir)
    turn = TrainingSession(tmp_path / "turn", replace(TINY, primitive="turn", iterations=1,
                                                      prior_runs=(str(tmp_path / "fwd"),)))
    turn.export_library(lib_dir, command="test", mirror_turn_left=False)
    turn.close()
    kept = PrimitiveLibrary.load(lib_dir)
    assert kept.names == ["forward", "turn_right", "turn_left", "stand"]
    assert isinstance(kept["turn_left"], SinusoidPrimitive) and np.allclose(kept["turn_left"].params, own.params)


def test_samples_are_committed_as_they_come_on_a_scheduled_loop(tmp_path: Path) -> None:
    """Driven the way the daemon does (loop scheduler + listeners): a sample is readable from the
    file by another connection the tick after it is taken, long before its cycle ends."""
    from daisyd.sim.backend import PyBulletBackend

    session = TrainingSession(tmp_path / "run", replace(TINY, iterations=1, updates_per_iteration=100))
    backend = PyBulletBackend()
    try:
        loop = ControlLoop(backend, scheduler=lambda _record: session.next_request())
        session.attach(loop)
        backend.enable()
        assert session.next_request() is None and session.episode_over  # a new run starts with an episode
        session.start_episode()
        for _ in range(40):  # 40 of the cycle's 120 ticks: about 7 of its 20 samples
            loop.tick()
        assert session.busy
        seen = len(_keys(tmp_path / "run" / "samples.sqlite"))
        assert 5 <= seen <= 8
        while not session.update_due:
            loop.tick()
            if session.episode_over:
                session.start_episode()
        assert loop.active_name in ("hold", "forward")
        # The update runs off the loop's thread, as in the daemon; the loop, paced at its rate as the
        # daemon's is, keeps ticking meanwhile (a tick waiting on the update would take its whole length).
        worker = threading.Thread(target=session.update)
        t_start = time.perf_counter()
        worker.start()
        slowest, ticks = 0.0, 0
        while worker.is_alive():
            t0 = time.perf_counter()
            loop.tick()
            slowest = max(slowest, time.perf_counter() - t0)
            ticks += 1
            time.sleep(1.0 / 240.0)
        worker.join()
        update_s = time.perf_counter() - t_start
        assert ticks >= 5 and slowest < max(0.5 * update_s, 0.05)
        assert session.finished and session.next_request() is None
    finally:
        backend.close()
        session.close()


def test_resume_extends_a_finished_run_and_refuses_another_config(tmp_path: Path) -> None:
    one = TrainingSession(tmp_path / "run", replace(TINY, iterations=1))
    run_lockstep(one)
    before = _keys(tmp_path / "run" / "samples.sqlite")
    params = one.primitive.params.copy()  # type: ignore[attr-defined]
    one.close()
    two = TrainingSession(tmp_path / "run", TINY)
    assert two.iteration == 1 and not two.finished
    with pytest.raises(ValueError, match="in use"):
        TrainingSession(tmp_path / "run", TINY)
    assert np.allclose(two.primitive.params, params)  # type: ignore[attr-defined]
    run_lockstep(two)
    assert two.iteration == 2 and before <= _keys(tmp_path / "run" / "samples.sqlite")
    two.close()
    with pytest.raises(ValueError, match="another configuration"):
        TrainingSession(tmp_path / "run", replace(TINY, seed=5))


def _train_cmd(lib: Path) -> list[str]:
    return [sys.executable, "-m", "daisyd", "train", "forward", "--iterations", "2", "--library", str(lib),
            "--seed", "1", "--updates-per-iteration", "5", "--eval-cycles", "1", "--json"]


def test_sigkilled_train_resumes_with_every_sample(tmp_path: Path) -> None:
    lib = tmp_path / "lib"
    db = lib / "runs" / "forward_sinusoid_seed1" / "samples.sqlite"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(_train_cmd(lib), cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        seen = 0
        while time.monotonic() < deadline:
            if db.exists():
                try:
                    seen = len(_keys(db))
                except sqlite3.DatabaseError:  # the writer is still creating the file
                    seen = 0
                if seen >= 1250:  # into the second iteration, mid-cycle most likely
                    break
            time.sleep(0.05)
        assert seen >= 1250, "the training run did not get going"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    kept = _keys(db)
    assert len(kept) >= seen
    done = subprocess.run(_train_cmd(lib), cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout)
    assert set(summary) == {"samples", "wall_s", "forward_speed_m_s"}
    after = _keys(db)
    assert kept <= after
    con = sqlite3.connect(db)
    complete = dict(con.execute("SELECT purpose, COUNT(*) FROM cycles WHERE complete = 1 GROUP BY purpose"))
    iterations = con.execute("SELECT COUNT(*) FROM iterations").fetchone()[0]
    con.close()
    # 10 training cycles per iteration; a warm-up and 2 validation cycles after each update (a
    # validation cut short by the kill is played again: its finished cycles are kept too).
    assert complete["train"] == 20 and complete["validate"] >= 6 and iterations == 2
    assert summary["samples"] == len(after) >= 2000
    lib_loaded = PrimitiveLibrary.load(lib)
    assert isinstance(lib_loaded["forward"], SinusoidPrimitive)
    assert lib_loaded.provenance["forward"]["samples"] == len(after)


def test_cli_eval_and_bad_input(tmp_path: Path) -> None:
    run = subprocess.run([sys.executable, "-m", "daisyd", "eval", "forward", "--json"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    figures = json.loads(run.stdout)
    assert set(figures) == {"speed_m_s", "lateral_drift_ratio", "heading_change_rad_per_cycle",
                            "displacement_m_per_cycle", "max_tilt_rad", "falls", "lateral_m_per_cycle",
                            "peak_speed_ratio", "held_speed_ratio"}
    assert 0 < figures["peak_speed_ratio"] < 2.0  # the shipped gait stays under the hardware's overspeed trip
    assert 0 < figures["held_speed_ratio"] <= figures["peak_speed_ratio"]  # what the trip sees: a held speed
    missing = subprocess.run([sys.executable, "-m", "daisyd", "eval", "turn", "--library", str(tmp_path / "none")],
                             cwd=REPO, capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "no library" in missing.stderr
    bad = subprocess.run([sys.executable, "-m", "daisyd", "train", "forward", "--iterations", "0", "--library",
                          str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--iterations" in bad.stderr


def test_colored_noise_keeps_the_policy_marginal_and_correlates_along_the_cycle() -> None:
    rng = np.random.default_rng(0)
    white = colored_noise(rng, 4000, 0.0)
    red = colored_noise(rng, 4000, 10.0)
    assert white.shape == red.shape == (4000, robot.N_JOINTS)
    # Each sample is still a draw from the policy's Gaussian: unit variance per joint.
    assert np.allclose(red.std(axis=0), 1.0, atol=0.15)
    assert np.allclose(white.std(axis=0), 1.0, atol=0.1)

    def lag1(x: np.ndarray) -> float:
        return float(np.mean([np.corrcoef(x[:-1, j], x[1:, j])[0, 1] for j in range(x.shape[1])]))

    assert abs(lag1(white)) < 0.05
    assert lag1(red) == pytest.approx(np.exp(-1 / 10.0), abs=0.03)
    with pytest.raises(ValueError, match="noise_correlation_samples"):
        TrainingConfig(noise_correlation_samples=-1.0)
    # Each primitive's own for its controller unless a run says otherwise; a stored run keeps what it had.
    assert TrainingConfig(primitive="forward").noise_correlation_samples == 25.0
    assert TrainingConfig(primitive="forward", controller="nn").noise_correlation_samples == 10.0
    assert TrainingConfig(primitive="turn").noise_correlation_samples == 10.0
    assert TrainingConfig(primitive="forward", noise_correlation_samples=10.0).correlation_samples == 10.0
    stored = TrainingConfig.from_json(asdict(TrainingConfig(primitive="forward", noise_correlation_samples=4.0)))
    assert stored.noise_correlation_samples == 4.0


def test_a_running_session_writes_its_table_and_draws_its_curve_only_at_the_end_or_when_closed(tmp_path: Path) -> None:
    """Drawing the PNG holds the interpreter lock for a few hundred milliseconds: not while a run goes on."""
    from dataclasses import replace

    def stop_after_the_first_update(p: Progress) -> None:
        if p.event == "update":
            session.stop()

    session = TrainingSession(tmp_path / "run", replace(TINY, iterations=3), on_progress=stop_after_the_first_update)
    png, table = tmp_path / "run" / "learning_curve.png", tmp_path / "run" / "learning_curve.csv"
    run_lockstep(session)
    assert session.iteration == 1 and not session.finished
    assert table.exists() and not png.exists()
    session.close()
    assert png.stat().st_size > 0  # stopped before its end: drawn as far as it got


def test_updates_cancelled_midway_are_undone_and_the_run_learns_as_one_never_cancelled(tmp_path: Path) -> None:
    """A cancel among an iteration's gradient steps (a stop) leaves the learner as it was before
    them: every tensor of its state (networks, optimisers, temperature) equal, no row, the update due
    again; the run that then goes on ends with the same policy as one that was never cancelled."""
    config = replace(TINY, updates_per_iteration=40)
    plain = run_lockstep(TrainingSession(tmp_path / "plain", config))
    session = TrainingSession(tmp_path / "cancelled", config)
    update = session.update
    asked = 0

    def cancel() -> bool:
        nonlocal asked
        asked += 1
        return asked > 7

    def cancelled_first(cancel_: object = None) -> object:
        if asked == 0:
            before = dict(_flat(session.sac.state_dict()))
            assert update(cancel=cancel) is None
            assert asked == 8 and session.update_due and session.iteration == 0 and not session.store.iterations()
            after = dict(_flat(session.sac.state_dict()))
            assert before.keys() == after.keys()
            for k, v in before.items():
                same = torch.equal(v, after[k]) if isinstance(v, torch.Tensor) else v == after[k]
                assert same, k
        return update()

    session.update = cancelled_first  # type: ignore[method-assign]
    run_lockstep(session)
    assert asked == 8
    assert np.array_equal(session.primitive.params, plain.primitive.params)
    plain.close()
    session.close()


def _flat(state: object, prefix: str = "") -> list[tuple[str, object]]:
    """Every leaf of a nested state dict, as (dotted key, a copy of the value)."""
    if isinstance(state, dict):
        return [kv for k, v in state.items() for kv in _flat(v, f"{prefix}{k}.")]
    if isinstance(state, list | tuple):
        return [kv for i, v in enumerate(state) for kv in _flat(v, f"{prefix}{i}.")]
    return [(prefix, state.clone() if isinstance(state, torch.Tensor) else state)]


def test_a_turn_made_from_a_forward_gait_is_half_turn_symmetric_and_starts_as_the_last_candidate() -> None:
    from daisyd.learning.policies import actor_primitive, symmetrize_sinusoid
    from daisyd.learning.train import initial_actor, turn_from_forward

    rng = np.random.default_rng(3)
    forward = symmetrize_sinusoid(SinusoidPrimitive(rng.uniform(0, 0.4, 18), rng.uniform(-np.pi, np.pi, 18),
                                                    robot.STAND_POSE + rng.normal(0, 0.05, 18)), "mirror")
    gait = SinusoidPrimitive.from_params(np.array(turn_from_forward(forward)))
    phases = np.linspace(0, 1, 50, endpoint=False)
    # Already the half turn's own: its symmetric part is itself.
    np.testing.assert_allclose(symmetrize_sinusoid(gait, "half_turn").evaluate(phases, robot.STAND_POSE)[0],
                               gait.evaluate(phases, robot.STAND_POSE)[0], atol=1e-9)
    # The left legs walk as forward does; each right leg plays the left leg opposite it half a cycle later.
    q_f, q = forward.evaluate(phases, robot.STAND_POSE)[0], gait.evaluate(phases + 0.5, robot.STAND_POSE)[0]
    for leg in robot.LEGS:
        for kind in robot.JOINT_KINDS:
            i = robot.joint_index(leg, kind)
            if "left" in leg:
                np.testing.assert_allclose(gait.evaluate(phases, robot.STAND_POSE)[0][:, i], q_f[:, i], atol=1e-9)
            else:
                np.testing.assert_allclose(q[:, i], q_f[:, robot.HALF_TURN_PERMUTATION[i]], atol=1e-9)
    config = TrainingConfig(primitive="turn", seed=2, init_gait=turn_from_forward(forward))
    assert config.candidates == config.init_candidates + 1
    assert TrainingConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    start = actor_primitive(initial_actor(config, config.candidates - 1))
    np.testing.assert_allclose(start.evaluate(phases, robot.STAND_POSE)[0], gait.evaluate(phases, robot.STAND_POSE)[0],
                               atol=1e-5)  # float32 parameters
    # The drawn candidates are the same draws with or without it.
    plain = replace(config, init_gait=None)
    for k in range(plain.candidates):
        np.testing.assert_array_equal(actor_primitive(initial_actor(config, k)).params,
                                      actor_primitive(initial_actor(plain, k)).params)
    with pytest.raises(ValueError, match="sinusoid controller only"):
        TrainingConfig(primitive="turn", controller="nn", init_gait=turn_from_forward(forward))
    with pytest.raises(ValueError, match="54 finite"):
        TrainingConfig(primitive="turn", init_gait=(0.0,) * 53)


def test_the_forward_form_and_the_replay_are_the_controllers_own_unless_named() -> None:
    from daisyd.learning.rewards import RewardConfig
    from daisyd.learning.train import REPLAY_CAPACITY_DEFAULT

    sinusoid, nn = TrainingConfig(primitive="forward"), TrainingConfig(primitive="forward", controller="nn")
    assert (sinusoid.rewards.forward_form, sinusoid.replay_capacity) == ("mixed", 6000)
    assert (nn.rewards.forward_form, nn.replay_capacity) == ("drift", REPLAY_CAPACITY_DEFAULT)
    assert TrainingConfig(primitive="turn").replay_capacity == REPLAY_CAPACITY_DEFAULT
    named = TrainingConfig(primitive="forward", rewards=RewardConfig(forward_form="drift"), replay_capacity=50_000)
    assert (named.rewards.forward_form, named.replay_capacity) == ("drift", 50_000)
    # A stored configuration says what its run trained with, so resuming it keeps it.
    assert TrainingConfig.from_json(json.loads(json.dumps(sinusoid.to_json()))) == sinusoid
    old = sinusoid.to_json()
    del old["replay_capacity"]
    assert TrainingConfig.from_json(old).replay_capacity == REPLAY_CAPACITY_DEFAULT  # stored before it was per primitive
