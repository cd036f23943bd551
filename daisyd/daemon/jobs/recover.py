"""Recovery from a dead joint (:func:`daisyd.planner.recovery.recover`) as a daemon run.

The recovery plays on the simulated robot with that joint dead (its own lockstep simulator, at the
daemon's simulated friction and with the run's seed), not on the daemon's robot, which stands still
meanwhile: the daemon's loop plays nothing for this job. It works in ``RUN_DIR/library`` (the
recovered library's intermediate versions) and ``RUN_DIR/training`` (the training runs' directories);
its result, the recovered primitives with the damaged robot's coarse models, is saved into the daemon's
library as one new version, which becomes the current one (nothing is overwritten). Every step is an
event (``recovery_step``), and so is the version saved (``library_recovered``).

A stop (``POST /api/runs/stop``, a disable, an e-stop) is heard at the next tick of a fit or the next
training cycle; a SAC update in progress finishes first. A stopped recovery saves nothing.
"""

from __future__ import annotations

import threading
from typing import Any

from daisyd.control import CycleRecord, CycleRequest
from daisyd.daemon.jobs.base import Job, JobContext
from daisyd.daemon.loop import Conflict
from daisyd.library import PrimitiveLibrary
from daisyd.planner.recovery import RecoveryConfig, RecoveryResult, RecoveryStopped, recover
from daisyd.sim.damage import DeadJoint, parse_dead_joint

#: RecoveryConfig's fields a request may set (the rest keep their defaults).
CONFIG_KEYS = ("max_samples", "fit_cycles", "max_iterations", "cycles_per_iteration", "validation_cycles",
               "validation_warmup_cycles", "seed", "friction")


class RecoverJob(Job):
    """Recover the current library for ``params["dead_joint"]`` (``NAME:limp|locked``); the params also
    carry :data:`CONFIG_KEYS`, and get ``from_version``, the library version recovered. Raises ValueError
    for a joint the robot lacks or a bad setting, Conflict for a library without the healthy robot's coarse
    models."""

    kind = "recover"

    def __init__(self, ctx: JobContext, params: dict[str, Any], resumed_from: int | None = None):
        from daisyd.planner.coarse import SECTION

        super().__init__(ctx, params, resumed_from)
        self.dead: DeadJoint = parse_dead_joint(str(params["dead_joint"]))
        self.config = RecoveryConfig(**{k: params[k] for k in CONFIG_KEYS if params.get(k) is not None})
        self.library = ctx.library.current()
        if SECTION not in self.library.sections:
            raise Conflict("the current library has no coarse models of the healthy robot to measure the damaged "
                           "one against: fit them first (POST /api/fit)")
        self.params["from_version"] = self.library.version
        fit = self.config.fit_samples(len(self.library.names))
        if fit > self.config.max_samples:
            raise ValueError(f"the re-fit alone takes {fit} samples ({self.config.run_cycles} cycles of each of "
                             f"{len(self.library.names)} primitives), over max_samples {self.config.max_samples}")
        self._lock = threading.Lock()
        self._log: list[str] = []
        self._training: dict[str, Any] | None = None
        self.result: RecoveryResult | None = None
        self.version: int | None = None

    def next_cycle(self, last: CycleRecord | None) -> CycleRequest | None:
        return None  # the daemon's robot stands: recovery plays on the simulated damaged robot

    def _say(self, message: str) -> None:
        with self._lock:
            self._log.append(message)
        self.ctx.events.post("recovery_step", message, run_id=self.run_id, dead_joint=self.dead.to_text())
        self.ctx.db.update_progress(self.run_id, self.progress())

    def _on_training(self, name: str, progress: Any) -> None:
        with self._lock:
            self._training = {"primitive": name, "event": progress.event, "iteration": progress.iteration,
                              "iterations": progress.iterations, "samples": progress.samples}

    def work(self) -> None:
        run_dir = self.run_dir()
        try:
            result = recover(self.library, self.dead, run_dir / "library", run_dir / "training", self.config,
                             log=self._say, stop=self.stop_event.is_set, on_training=self._on_training)
        except RecoveryStopped as e:
            self._say(f"{e}: nothing saved")
            return
        if self.stop_event.is_set():  # a stop that came during the last step: the run ends stopped, as it says
            self._say("stopped before the recovered library was saved: nothing saved")
            return
        recovered = PrimitiveLibrary.from_json(result.library.to_json())
        recovered.provenance = {**recovered.provenance, "recovery": {
            **recovered.provenance.get("recovery", {}), "run_id": self.run_id, "from_version": self.library.version}}
        self.result = result
        self.version = self.ctx.library.save(recovered)
        self.completed = True
        self.ctx.events.post("library_recovered", f"library version {self.version}: version {self.library.version} "
                             f"recovered for {self.dead.to_text()} in {result.samples} samples (re-trained: "
                             f"{', '.join(result.retrained) or 'none'})", run_id=self.run_id,
                             library_version=self.version, samples=result.samples, retrained=result.retrained)
        if result.past_trip:
            self.ctx.events.post("recovery_overspeed", result.overspeed_message(), level="warning", run_id=self.run_id,
                                 primitives=result.past_trip)

    def progress(self) -> dict[str, Any]:
        with self._lock:
            out: dict[str, Any] = {"state": self.state, "message": self._log[-1] if self._log else "",
                                   "log": list(self._log), "max_samples": self.config.max_samples}
            if self._training is not None:
                out["training"] = dict(self._training)
        r = self.result
        if r is not None:
            out |= {"samples": r.samples, "samples_by_step": dict(r.samples_by_step), "carried": dict(r.carried),
                    "retrained": list(r.retrained), "kept": dict(r.kept), "healthy": r.healthy,
                    "damaged": r.damaged, "recovered": r.recovered, "joint_speeds": r.joint_speeds,
                    "past_trip": r.past_trip, "library_version": self.version}
        return out
