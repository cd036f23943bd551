"""Training (daisyd.learning.train.TrainingSession on the daemon's loop)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from daisyd import defaults, robot
from daisyd.control import CycleRecord, CycleRequest, Telemetry
from daisyd.daemon import db as dbm
from daisyd.daemon.jobs.base import PROGRESS_EVERY_S, Job, JobContext
from daisyd.daemon.jobs.handoff import SessionHandoff
from daisyd.daemon.loop import Conflict
from daisyd.motorcare import CoolingWatch, MotorCare
from daisyd.primitives import ToPose
from daisyd.recording import curve_row
from daisyd.workspace import RESET_TAG, Homing

#: (what the simulator's own reset settles for when it settles inside the call).
EPISODE_SETTLE_S = 0.5
#: Cycles per training iteration on the hardware: the paper's hardware runs collected 500 samples per
#: iteration (its Fig. 5), half of its simulator's 1,000 (``defaults.CYCLES_PER_ITERATION``).
HARDWARE_CYCLES_PER_ITERATION = 5
#: Where the motors rest: the body lying on its chassis, the legs out with the feet off the floor (base 0,
#: shoulder 0.40, elbow 0.70 rad: each foot 3 cm above the chassis' underside). The motors then carry the
#: legs' own weight and no more: on the simulated Daisy the shoulders 2.7 N m at most and the elbows 0.4,
#: where a stand on six feet asks 5 N m of a shoulder, and more of one that a stand left carrying more
#: than its share (the body is held by six feet, more than it needs: 14 N m was seen, which never cooled).
REST_POSE = np.array([v for _ in robot.LEGS for v in (0.0, 0.40, 0.70)])
#: The robot moves into :data:`REST_POSE` over this long (s) before its motors rest, and back into the
#: stand over as long after (the body lowered onto its chassis and lifted off it with all six feet).
REST_TRANSITION_S = 2.0
#: Tag of those moves' cycles (not training samples: nothing stores them).
REST_TAG = "rest"


class TrainJob(Job):
    """Train the move-forward or turn primitive on the daemon's own robot.

    The loop's side only hands out the session's cycles (``next_request``) and commits each sample
    the tick it is taken (``on_tick``: one SQLite commit, no fsync). Everything else runs on the
    worker: closing each cycle (``on_cycle``: transitions with every primitive's reward, fsync), the SAC
    updates with the robot standing, the simulator's episode resets (between two ticks), and saving the
    trained primitive as a new library version when the run ends. Which of the two may call into the
    session when is :class:`~.handoff.SessionHandoff`'s (``turn``), so the loop's side never waits on the
    session's lock. The session's cycles reach the worker through it, not through :class:`Job`'s records
    (``owns`` is False); a rest's moves (down onto the chassis, back up) and the reset gait's walk back come
    before the session's cycles in the scheduler.

    Inside an episode the next cycle is asked for while one plays (``ahead``; the core's client queues it
    in the core, the in-process loop finds it ready in the handoff), so the robot goes from one cycle to
    the next without a tick held while the worker stores the last. When a cycle's end ends its episode
    early (a fall, the area's edge, tracking lost, a fault), the cycle queued after it is cut short at
    once (:meth:`_cut_overrun`), its samples kept.

    A resumed run reopens the run directory of the run it resumes: every sample stored there is kept.
    Turn training learns from the daemon's earlier forward runs' data too (relabelled), as the paper does.

    Motor care: every tick feeds a :class:`daisyd.motorcare.MotorCare` (per-motor temperature, work and
    heating over the run, in its progress as ``motors``). When a motor reports more than
    ``pause_above_c``, the run rests before its next cycle (after the cycle in progress, one queued in the
    core already included, or the update or the walk back under way): the robot lowers its body onto its
    chassis (:data:`REST_POSE`) and lies there holding its joints, ``waiting_for`` says which motor is how
    hot, until every motor is below ``resume_below_c``; then it stands up and goes on by itself, every
    sample kept (the next cycle starts from the stand).
    On the hardware an iteration is :data:`HARDWARE_CYCLES_PER_ITERATION` cycles unless asked otherwise,
    and the rewards are the paper's hardware weights (Table I's hw-forward / hw-turn).
    """

    kind = "train"
    #: The session's next cycle is queued while one plays (no pause at the boundary): the core's client
    #: asks for it ahead, except while the reset gait walks back (planned from the last cycle's record).
    ahead = True

    def __init__(self, ctx: JobContext, params: dict[str, Any], resumed_from: int | None = None,
                 run_dir: str | None = None):
        from daisyd.learning.train import TrainingConfig

        super().__init__(ctx, params, resumed_from)
        self.session: Any = None
        #: Whose turn it is with the session: the loop's side or this job's worker.
        self.turn = SessionHandoff()
        self.resume_dir = Path(run_dir) if run_dir else None
        self.config: TrainingConfig | None = None if self.resume_dir else self._config(params)
        self.latest: dict[str, Any] = {}
        self.curve: list[list[float]] = []
        self.version: int | None = None
        #: While the reset gait walks the robot back between episodes: its scheduler.
        self._homing: Homing | None = None
        self._reset_records: queue.SimpleQueue[CycleRecord] = queue.SimpleQueue()
        #: What the run waits for ("" while it runs): the reset walk, or the operator and why.
        self.waiting_for = ""
        self._continue = threading.Event()
        #: Times this run asked the operator to put the robot back.
        self.operator_calls = 0
        #: A loop fault that stopped the motors during the run, until the operator has seen to it.
        self._fault: str | None = None
        self.motor_care = MotorCare(ctx.motor_care)
        #: Rests to cool the motors: how many, and how long in all (s).
        self.cooling_pauses = 0
        self.cooling_s = 0.0
        if resumed_from is not None:
            # A resumed run carries on the totals of the runs it resumes.
            earlier = (ctx.db.get_run(resumed_from) or {}).get("progress") or {}
            if isinstance(earlier.get("motors"), dict):
                self.motor_care.restore(earlier["motors"])
            cooling = earlier.get("cooling") or {}
            self.cooling_pauses = int(cooling.get("pauses", 0))
            self.cooling_s = float(cooling.get("seconds", 0.0))
        #: A move of a rest (down onto the chassis, or back up), until the scheduler hands it out; set when it ended.
        self._rest: CycleRequest | None = None
        self._rested = threading.Event()

    def _config(self, params: dict[str, Any]) -> Any:
        from daisyd.learning.rewards import RewardConfig
        from daisyd.learning.train import TrainingConfig, default_sac_config

        hw = self.ctx.backend_kind != "sim"  # a real robot, on CAN motors or HEBI modules
        cycles = params.get("cycles_per_iteration")
        if cycles is None:
            cycles = HARDWARE_CYCLES_PER_ITERATION if hw else defaults.CYCLES_PER_ITERATION
            self.params = params = {**params, "cycles_per_iteration": cycles}
        overrides: dict[str, Any] = {}
        weights = params.get("reward_weights")
        name = "forward" if params["primitive"] == "forward" else "turn_right"
        if weights:
            overrides = {f"{name}.w1": weights["w1"], f"{name}.w2": weights["w2"], f"{name}.w3": weights["w3"][0]}
        rewards = RewardConfig.from_presets("hw-forward" if hw else "daisyd-forward", "hw-turn" if hw else "daisyd-turn",
                                            overrides)
        sac = default_sac_config(params["primitive"])
        if params.get("kl_weight") is not None:
            sac = dataclasses.replace(sac, kl_weight=float(params["kl_weight"]))
        prior: tuple[str, ...] = ()
        if params["primitive"] == "turn":
            prior = tuple(r["run_dir"] for r in self.ctx.db.list_runs("train")
                          if r["run_dir"] and r["params"].get("primitive") == "forward"
                          and (Path(r["run_dir"]) / "samples.sqlite").exists())
        # Where nothing puts the robot back (hardware, or a simulator that behaves as it), episodes stay
        # inside the configured area and the reset gait walks the robot back between them.
        teleport = bool(getattr(self.ctx.runner.backend, "teleport", False))
        area = self.ctx.area
        workspace = None if teleport or area is None else (area.x_min, area.y_min, area.x_max, area.y_max)
        return TrainingConfig(primitive=params["primitive"], controller=params["controller"], teleport=teleport,
                              area=workspace,
                              iterations=int(params["iterations"]), seed=int(params["seed"]), rewards=rewards,
                              sac=sac, prior_runs=prior,
                              cycles_per_iteration=int(cycles),
                              updates_per_iteration=params.get("updates_per_iteration"),
                              init_candidates=params.get("init_candidates"),
                              episode_cycles=int(params.get("episode_cycles", 5)), symmetry=params.get("symmetry"))

    def owns(self, record: CycleRecord) -> bool:
        return False  # the session's cycles come through _on_cycle, never through the base class

    def asks_ahead(self) -> bool:
        return self._homing is None

    def keeps(self, request: CycleRequest) -> bool:
        """A cycle dropped unplayed is offered again if the session still holds it, or if it is a move of
        a rest the worker waits for; never a reset cycle (planned from a pose gone by)."""
        if request.tag == REST_TAG:
            return not self._rested.is_set()
        return self.turn.keeps(request)

    # -- loop thread ---------------------------------------------------------------------------------
    def schedule(self, last: CycleRecord | None) -> CycleRequest | None:
        rest = self._rest
        if rest is not None and not self.stop_event.is_set():
            self._rest = None
            return rest
        homing = self._homing
        if homing is not None and not self.stop_event.is_set():
            return homing(last)
        if self.stop_event.is_set():
            return None
        if self.turn.workers_turn and self.motor_care.too_hot() is not None:
            # A motor past the rest limit while the worker sees to a cycle's end: the ready spare is not
            # handed out, the worker rests the motors first (a cycle queued in the core already still
            # plays, and the rest follows it; after a rest the worker gives the turn back, and an
            # operator's continue goes on training however warm the motor still is).
            return None
        # None: the worker's turn, or the session has none to give (an update is due, an episode is
        # over, the run is finished: the turn goes to the worker, which sees to it).
        return self.turn.next_request()

    def next_cycle(self, last: CycleRecord | None) -> CycleRequest | None:
        return self.schedule(last)

    def _on_tick(self, telemetry: Telemetry) -> None:
        self.motor_care.observe(telemetry.state)
        self.turn.on_tick(telemetry)

    def _on_cycle(self, record: CycleRecord) -> None:
        from daisyd.learning.train import SESSION_TAGS

        if record.tag == REST_TAG:
            self._rested.set()
        elif record.tag == RESET_TAG:
            self._reset_records.put(record)
        elif record.tag.startswith(SESSION_TAGS):
            self.turn.cycle_ended(record)

    def _on_progress(self, p: Any) -> None:
        ret = float(p.ret)
        self.latest = {"event": p.event, "samples": p.samples, "iteration": p.iteration, "iterations": p.iterations,
                       "cycles_in_iteration": p.cycles_in_iteration,
                       "last_return": round(ret, 5) if math.isfinite(ret) else None,
                       "speed": round(float(p.speed), 4) if math.isfinite(p.speed) else None}
        if p.event == "update" and math.isfinite(ret):
            self.curve.append([int(p.samples), round(ret, 5)])
            if self.ctx.recorder is not None:
                self.ctx.recorder.curve(curve_row(p))

    # -- worker thread -------------------------------------------------------------------------------
    def work(self) -> None:
        import torch

        from daisyd.learning.train import TrainingSession

        torch.set_num_threads(1)  # the simulator and the API share the machine's cores
        run_dir = self.resume_dir or self.run_dir()
        self.ctx.db.set_run_dir(self.run_id, str(run_dir))
        session = TrainingSession(run_dir, self.config, on_progress=self._on_progress)
        try:
            self._train(session)
        finally:
            session.close()  # releases the run directory's lock, so the run can be resumed at once
            self._write_motor_care(run_dir)

    def _write_motor_care(self, run_dir: Path) -> None:
        """``motor_care.json`` beside the run's samples: each motor's work, heating and peak temperature
        over the run (a resumed run's totals include the runs it resumes) and the rests it took."""
        record = {"run_id": self.run_id, **self.motor_care.summary(),
                  "cooling": {"pauses": self.cooling_pauses, "seconds": round(self.cooling_s, 1)}}
        tmp = run_dir / "motor_care.json.tmp"
        tmp.write_text(json.dumps(record, indent=1) + "\n")
        os.replace(tmp, run_dir / "motor_care.json")

    def _train(self, session: Any) -> None:
        self.curve = [[int(r["samples"]), float(r["return"])] for r in session.store.iterations()
                      if r.get("return") is not None and math.isfinite(float(r["return"]))]
        self.latest.update({"samples": session.samples, "iteration": session.iteration,
                            "iterations": session.config.iterations})
        self.operator_calls = len(session.operator_calls())
        runner = self.ctx.runner
        runner.add_listeners(tick=self._on_tick, cycle=self._on_cycle)
        self.session = self.turn.session = session
        last_progress = 0.0
        try:
            while not self.stop_event.is_set():
                self._drain(session)
                if self._fault is not None and not self._recover_from_fault(session):
                    break  # stopped while waiting for the operator
                if self.turn.workers_turn:
                    if session.finished:
                        break
                    if session.update_due:
                        # Seconds of SAC, the robot holding its joints; a stop undoes them at once.
                        session.update(cancel=self.stop_event.is_set)
                        self.ctx.db.update_progress(self.run_id, self.progress())
                    elif session.episode_over:
                        if session.config.teleport:
                            self._reset_episode(runner)
                        elif not self._walk_home(session):
                            break  # stopped while walking back or waiting for the operator
                        session.start_episode()
                    if not session.finished and not self._cool_down():
                        break  # stopped while the motors cooled
                    self.turn.release()
                if time.monotonic() - last_progress > PROGRESS_EVERY_S:
                    self.ctx.db.update_progress(self.run_id, self.progress())
                    last_progress = time.monotonic()
            session.stop()
            self._drain_cut_cycle(session)
        finally:
            runner.remove_listeners(tick=self._on_tick, cycle=self._on_cycle)
            self._drain(session, timeout=0.0)
        if session.finished:
            command = f"POST /api/train {json.dumps(self.params)} (daemon run {self.run_id})"
            self.version = self.ctx.library.write(lambda d: int(session.export_selected(d, command=command)[0]))
            self.completed = True
        else:
            self.final_status = dbm.INTERRUPTED if self.final_status == dbm.INTERRUPTED else dbm.STOPPED

    def _walk_home(self, session: Any) -> bool:
        """Walk the robot back to the area's centre with the reset gait (its cycles stored apart); where
        it cannot, wait for the operator (``POST /api/train/continue``). False if stopped meanwhile."""
        homing = session.homing(self.ctx.runner.latest_state)
        home = homing.home
        self.waiting_for = "reset: the reset gait walks the robot back to the start"
        self._homing = homing
        try:
            # A fault stops the walk too: the operator is asked about it (_recover_from_fault).
            while not homing.done and not self.stop_event.is_set() and self._fault is None:
                self._store_reset_cycles(session, timeout=0.05)
        finally:
            self._homing = None
            # The reset cycle in progress, if any, ends at the next boundary or with the stop.
        deadline = time.monotonic() + 5.0
        while self.ctx.runner.control.active_name.startswith("reset_") and time.monotonic() < deadline:
            self._store_reset_cycles(session, timeout=0.05)
        self._store_reset_cycles(session, timeout=0.0)
        if self.stop_event.is_set():
            return False
        if self._fault is not None:
            return True  # the episode starts after the operator has seen to the fault
        if homing.needs_operator and not self._wait_for_operator(
                homing.needs_operator, f"put the robot back at ({home[0]:.2f}, {home[1]:.2f}) facing {home[2]:.2f} rad"):
            return False
        self.waiting_for = ""
        return True

    def on_fault(self, message: str) -> bool:
        """Where nothing teleports the robot (the hardware, or a simulator that behaves as one), a trip
        (a motor's fault or limit, a bus error) pauses the run for the operator instead of ending it:
        a lab's unattended run waits, its samples kept, until someone has looked at the robot."""
        session = self.session
        if session is None or session.config.teleport or self.stop_event.is_set():
            return False
        self._fault = message
        self.turn.claim()
        return True

    def _recover_from_fault(self, session: Any) -> bool:
        """After a loop fault: keep the samples of the cycle it cut short, end the episode, wait for the
        operator, and enable the motors again on their continue (an e-stop latched meanwhile, or a
        robot that will not enable, ends the run as a fault would). False if stopped meanwhile."""
        reason, self._fault = self._fault, None
        self._drain_cut_cycle(session)
        session.end_episode("fault")
        self._cut_overrun(session)
        self.ctx.events.post("train_fault", f"training run {self.run_id} paused by a fault: {reason}",
                             level="error", run_id=self.run_id, reason=reason)
        if not self._wait_for_operator(
                f"the robot stopped itself ({reason})",
                "check the robot and its motors, stand it in the area; continuing enables the motors again"):
            return False
        self.ctx.runner.enable()
        self.turn.claim()  # the episode the fault ended: the worker starts the next one
        return True

    def _wait_for_operator(self, reason: str, what: str) -> bool:
        """Ask the operator to help (``reason``; ``what`` they should do) and wait for
        ``POST /api/train/continue``, the robot holding its joints. False if the run was stopped meanwhile."""
        if self.session is not None:
            self.session.ask_operator(reason)
        self.operator_calls += 1
        self.waiting_for = f"operator: {reason}; {what} and continue (POST /api/train/continue)"
        self.ctx.events.post("train_waiting", f"training run {self.run_id} waits for the operator: {reason}",
                             level="warning", run_id=self.run_id, reason=reason)
        self.ctx.db.update_progress(self.run_id, self.progress())
        while not self._continue.wait(0.1):
            if self.stop_event.is_set():
                return False
        self._continue.clear()
        self.ctx.runner.control.hold_here()
        self.ctx.events.post("train_continued", f"training run {self.run_id} continues", run_id=self.run_id)
        return True

    def _cool_down(self) -> bool:
        """Between cycles (on the worker's turn: the scheduler hands out none): if a motor is too hot,
        rest the motors (:meth:`_rest_motors`). False if the run was stopped meanwhile."""
        hot = self.motor_care.too_hot()
        if hot is None:
            return True
        started = time.monotonic()
        try:
            return self._rest_motors(*hot)
        finally:
            self.cooling_s += time.monotonic() - started
            self.waiting_for = ""

    def _rest_move(self, name: str, target: np.ndarray) -> bool:
        """Play the rest's move ``name`` into the pose ``target`` (:data:`REST_TRANSITION_S`), then let the
        body settle and hold where it is. False if the run was stopped meanwhile."""
        self._rested.clear()
        self._rest = CycleRequest(name, ToPose(target), REST_TRANSITION_S, defaults.SAMPLES_PER_CYCLE, tag=REST_TAG)
        deadline = time.monotonic() + REST_TRANSITION_S + 5.0
        while not self._rested.is_set() and time.monotonic() < deadline:
            if self.stop_event.wait(0.05):
                self._rest = None
                return False
        self._rest = None
        if self.stop_event.wait(EPISODE_SETTLE_S):
            return False
        self.ctx.runner.control.hold_here()
        return True

    def _rest_motors(self, joint: str, temp: float) -> bool:
        """``joint`` is at ``temp`` deg C: the body down onto its chassis (:data:`REST_POSE`) until every
        motor is below ``resume_below_c`` (``waiting_for`` says which motor is how hot meanwhile), or until
        the operator continues where the rest does not cool; then back into the stand."""
        if not self._rest_lying(joint, temp):
            return False
        self.waiting_for = "rest over: standing up"
        return self._rest_move("rest_stand_up", robot.STAND_POSE)

    def _rest_lying(self, joint: str, temp: float) -> bool:
        care = self.motor_care.settings
        started = time.monotonic()
        self.cooling_pauses += 1

        def say(joint: str, temp: float) -> None:
            self.waiting_for = (f"cooling: motor {joint} at {temp:.0f} deg C; the robot lies on its chassis until "
                                f"every motor is below {care.resume_below_c:g} deg C")

        say(joint, temp)
        if self.session is not None:
            # The next training cycle, not started yet, waits until after the rest; one started already
            # (queued in the core while the last played) is the cycle in progress, and the rest follows it.
            self._take_back_spare(self.session)
        self.ctx.events.post("train_cooling", f"training run {self.run_id} rests the motors: {joint} at {temp:.0f} "
                             f"deg C (above {care.pause_above_c:g})", level="warning", run_id=self.run_id,
                             joint=joint, temperature_c=round(temp, 1))
        self.ctx.db.update_progress(self.run_id, self.progress())
        # Where a cycle ends is no place to rest. On the emulated Daisy, a tripod gait's cycle ends on three
        # feet, whose elbows then carry 10 N m each (an X8-9's continuous rating is 9); and the hold taken as
        # it ended can be one the joints cannot reach (the body's momentum carried a middle leg's base 0.3
        # rad past it, foot stuck), its motor pushing at its peak torque for as long as the robot stood. A
        # stand on six feet is no sure place either: which foot carries how much is left to chance, and a
        # shoulder that carries twice its share never cools. So the body goes down onto its chassis.
        if not self._rest_move("rest_lie_down", REST_POSE):
            return False
        last_progress = time.monotonic()
        watch = CoolingWatch(care.cooling_window_s, care.min_cooling_c)
        while not self.motor_care.cooled():
            if self.stop_event.wait(0.1):
                return False
            hottest = self.motor_care.hottest()
            if hottest is not None:
                watch.add(time.monotonic(), hottest[1])
            joint, temp = hottest if hottest is not None else (joint, temp)
            if watch.stalled():
                return self._wait_for_operator(
                    f"motor {joint} at {temp:.0f} deg C has not cooled by {care.min_cooling_c:g} deg C in the last "
                    f"{care.cooling_window_s:g} s of rest (it should fall below {care.resume_below_c:g}): the "
                    "stand's own load may keep it warm", "unload the robot or let it cool")
            if time.monotonic() - started > care.max_rest_s:
                return self._wait_for_operator(
                    f"motor {joint} still at {temp:.0f} deg C after {care.max_rest_s:g} s of rest (it should fall below "
                    f"{care.resume_below_c:g})", "check what keeps it warm, let it cool")
            if hottest is not None:
                say(*hottest)
            if time.monotonic() - last_progress > PROGRESS_EVERY_S:
                self.ctx.db.update_progress(self.run_id, self.progress())
                last_progress = time.monotonic()
        rested = time.monotonic() - started
        self.ctx.events.post("train_cooled", f"training run {self.run_id} goes on after {rested:.0f} s of rest "
                             f"(every motor below {care.resume_below_c:g} deg C)", run_id=self.run_id,
                             rested_s=round(rested, 1))
        return True

    def _store_reset_cycles(self, session: Any, timeout: float) -> None:
        try:
            record = self._reset_records.get(timeout=timeout) if timeout > 0 else self._reset_records.get_nowait()
        except queue.Empty:
            return
        while True:
            session.on_reset_cycle(record)
            try:
                record = self._reset_records.get_nowait()
            except queue.Empty:
                return

    def continue_after_operator(self) -> None:
        """The operator put the robot back: go on (Conflict when the run is not waiting for them)."""
        if not self.waiting_for.startswith("operator"):
            raise Conflict("the training run is not waiting for the operator"
                           + (f" ({self.waiting_for})" if self.waiting_for else ""))
        self._continue.set()

    def _reset_episode(self, runner: Any) -> None:
        """The simulator's episode reset: the robot put back at the origin between two ticks, then
        left to settle on the loop's own ticks, holding its stand, for EPISODE_SETTLE_S. Settling
        inside the reset (hundreds of physics steps in one call) held the loop's thread for 50 ms.
        On hardware there is nothing to reset here: the next episode starts where the robot is."""
        reset = getattr(runner.backend, "reset", None)
        if not callable(reset):
            return

        def teleport() -> None:
            reset(settle_s=0.0)
            runner.control.hold_here()

        runner.call_on_loop(teleport).result(timeout=30.0)
        self.stop_event.wait(EPISODE_SETTLE_S)

    def _drain_cut_cycle(self, session: Any, timeout: float = 2.0) -> None:
        """The cycle cut short by a stop or a fault reaches us after it: keep its samples too (waits up
        to ``timeout`` s for it). The cycles handed out that never started are taken back."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._drain(session, timeout=0.05)
            self.turn.store_ticks()  # a cycle that started while the turn was the worker's is in flight
            if not session.in_flight:
                break
        self.turn.take_spare()
        session.forget_unstarted()  # the spare's too
        if session.close_unended():  # its record never came: closed on the samples it has, none lost
            self.ctx.events.post("train_cycle_lost_end", f"training run {self.run_id}: a cut cycle's record did "
                                 "not arrive; it is closed on the samples stored", level="warning",
                                 run_id=self.run_id)

    def _drain(self, session: Any, timeout: float = 0.05) -> None:
        """Store the session's cycles that ended (waits up to ``timeout`` s for one); the turn goes back
        to the loop's side unless something is due."""
        records = self.turn.ended_cycles(timeout)
        if not records:
            return
        self._store(session, records)
        self._cut_overrun(session)
        if (not session.update_due and not session.episode_over and not session.finished
                and self.motor_care.too_hot() is None):
            self.turn.release()  # else the worker sees to it (and rests the motors first if they are hot)

    def _take_back_spare(self, session: Any) -> None:
        """The session's next cycle, asked for ahead and not handed to the loop yet, is not played."""
        spare = self.turn.take_spare()
        if spare is not None:
            session.forget_unstarted([spare.tag])

    def _store(self, session: Any, records: list[CycleRecord]) -> None:
        """Store ended cycles (on the worker's turn), after the samples queued while they played."""
        self.turn.store_ticks()
        for record in records:
            session.on_cycle(record)
            self.cycles_done += int(record.complete)
        self.turn.store_ticks()

    def _cut_overrun(self, session: Any) -> None:
        """A cycle's end ended its episode early (a fall, the area's edge, tracking lost, a fault) while
        the next cycle was handed out ahead: that one does not play on. Not started, it is taken back;
        playing, it is cut short at once, its samples stored with the episode it ran past."""
        if not session.overrun():
            return
        self._take_back_spare(session)
        if not session.overrun():
            return
        # The record of a cycle it cuts short reaches the listeners before abort_cycle returns (in
        # process: inside it; from the core: ahead of the reply naming it).
        self.ctx.runner.abort_cycle()
        self._store(session, self.turn.ended_cycles(timeout=0.0))
        session.forget_unstarted(session.overrun())  # dropped from the core's slot unplayed

    def progress(self) -> dict[str, Any]:
        return {"state": self.state, "primitive": self.params.get("primitive"), **self.latest,
                "curve": self.curve[-500:], "library_version": self.version, "waiting_for": self.waiting_for,
                "operator_calls": self.operator_calls, "motors": self.motor_care.summary(),
                "cooling": {"pauses": self.cooling_pauses, "seconds": round(self.cooling_s, 1)}}
