"""Jobs' common parts: the job and its manager, the library store, the cycle files."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import queue
import threading
import time
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from daisyd.control import AheadScheduler, CycleRecord, CycleRequest, Scheduler
from daisyd.daemon import db as dbm
from daisyd.daemon.loop import Conflict, Runner, set_thread_scheduling
from daisyd.library import PrimitiveLibrary
from daisyd.motorcare import MotorCareSettings
from daisyd.recording import RECORDING_NAME
from daisyd.safety import OVERSPEED_FACTOR
from daisyd.workspace import Area

#: How often (s) a worker writes its job's progress to the database.
PROGRESS_EVERY_S = 1.0


class LibraryStore:
    """The daemon's primitive library directory and the version currently loaded. Thread-safe."""

    def __init__(self, directory: Path):
        self.directory = directory
        self._lock = threading.Lock()
        self._library: PrimitiveLibrary | None = None

    def current(self) -> PrimitiveLibrary:
        """The current version (loaded once, reloaded after a save). Raises LibraryError if there is none."""
        with self._lock:
            if self._library is None:
                self._library = PrimitiveLibrary.load(self.directory)
            return self._library

    def save(self, library: PrimitiveLibrary) -> int:
        return self.write(lambda directory: library.save(directory))

    def write(self, writer: Callable[[Path], int]) -> int:
        """Run ``writer(directory)`` (which saves a new version and returns it) and reload."""
        with self._lock:
            version = writer(self.directory)
            self._library = PrimitiveLibrary.load(self.directory)
            return version


@dataclass
class JobContext:
    """What jobs reach the rest of the daemon through."""

    runner: Runner
    db: dbm.Database
    events: dbm.EventLog
    library: LibraryStore
    runs_dir: Path
    backend_kind: str
    #: SCHED_FIFO priority of job workers (0: normal scheduling).
    worker_priority: int = 0
    #: The tracked area (training keeps the robot inside it where nothing teleports it).
    area: Area | None = None
    #: When a training run rests the motors (the hardware configuration's ``[hardware.motor_care]``).
    motor_care: MotorCareSettings = dataclasses.field(default_factory=MotorCareSettings)
    #: The daemon's recorder (:class:`daisyd.recording.Recorder`; None: no recording of any kind): jobs
    #: give it their plans, outcomes and learning curves, for the session's files and the live view.
    recorder: Any = None
    #: Every run also into ``RUN_DIR/recording.mcap`` (with a recorder).
    record_runs: bool = True


class Job(ABC):
    """One run of the daemon (see the module docstring). Subclasses set ``kind``."""

    kind: ClassVar[str] = ""
    #: True for a job whose next cycle does not depend on the record of the cycle playing: the control
    #: core's client then queues it while that cycle plays (:class:`daisyd.control.AheadScheduler`).
    ahead: ClassVar[bool] = False

    def __init__(self, ctx: JobContext, params: dict[str, Any], resumed_from: int | None = None):
        self.ctx = ctx
        self.params = params
        self.resumed_from = resumed_from
        self.run_id: int = 0
        self.stop_event = threading.Event()
        self.final_status = dbm.DONE
        #: Set by :meth:`work` once the run did all it was for (saved what it made, played what it was
        #: asked): the run is done then, whatever stop arrives before it is closed.
        self.completed = False
        self.state = "starting"
        self.error: str | None = None
        self.records: queue.SimpleQueue[CycleRecord] = queue.SimpleQueue()
        self.cycles_done = 0
        self.started = time.time()
        self._finished = threading.Event()
        self._thread: threading.Thread | None = None
        self._overspeed_warned: set[str] = set()

    # -- loop thread ---------------------------------------------------------------------------------
    def schedule(self, last: CycleRecord | None) -> CycleRequest | None:
        """The loop's scheduler while this job is active."""
        if last is not None and self.owns(last):
            self.records.put(last)
        if self.stop_event.is_set():
            return None
        return self.next_cycle(last)

    @functools.cached_property
    def scheduler(self) -> Scheduler:
        """What the loop is handed: :meth:`schedule`, marked to be asked ahead where :attr:`ahead`."""
        return AheadScheduler(self.schedule, now=self.asks_ahead, keep=self.keeps) if self.ahead else self.schedule

    def asks_ahead(self) -> bool:
        """With :attr:`ahead`: whether the next cycle may be asked for now, while one plays (else it is
        asked for at the boundary, with the record of the cycle that ended)."""
        return True

    def keeps(self, request: CycleRequest) -> bool:
        """With :attr:`ahead`: whether ``request``, handed out ahead and dropped unplayed (a stand, a stop),
        is offered again when the loop asks next (else the scheduler is asked afresh)."""
        return True

    def owns(self, record: CycleRecord) -> bool:
        return record.tag == self.tag

    @property
    def tag(self) -> str:
        return f"{self.kind}-{self.run_id}"

    @abstractmethod
    def next_cycle(self, last: CycleRecord | None) -> CycleRequest | None:
        """The next cycle to play, or None to stand (quick: runs on the loop's thread)."""

    # -- worker thread -------------------------------------------------------------------------------
    @abstractmethod
    def work(self) -> None:
        """The job's slow half; returns when the job is over (done, or ``stop_event`` set)."""

    def on_fault(self, message: str) -> bool:
        """A loop fault stopped the motors (called on the loop's thread: quick). True if the job takes it
        over (and goes on, after whatever it does about it); False, the default, ends the job."""
        return False

    def progress(self) -> dict[str, Any]:
        """JSON progress for the API, the telemetry and the runs table (any thread)."""
        return {"state": self.state, "cycles": self.cycles_done}

    def take_records(self, timeout: float = 0.1) -> list[CycleRecord]:
        """Finished cycles of this job handed over by the loop (waits up to ``timeout`` s for the first)."""
        out: list[CycleRecord] = []
        try:
            out.append(self.records.get(timeout=timeout))
            while True:
                out.append(self.records.get_nowait())
        except queue.Empty:
            pass
        self.cycles_done += sum(1 for r in out if r.complete)
        for r in out:
            self._watch_joint_speed(r)
        return out

    def _watch_joint_speed(self, record: CycleRecord) -> None:
        """Warn, once per primitive and run, of a cycle whose fastest joint moved faster than the
        hardware's overspeed trip: on the simulator nothing stops it, on the robot the safety layer
        would (held for ``limits.persist_ticks``), and the joint was driven past its rating."""
        if record.peak_speed_ratio <= OVERSPEED_FACTOR or record.name in self._overspeed_warned:
            return
        self._overspeed_warned.add(record.name)
        self.ctx.events.post("joint_overspeed",
                             f"{self.kind} run {self.run_id}: a joint of {record.name} moved at "
                             f"{record.peak_speed_ratio:.2f} times its rated speed (the hardware stops the robot "
                             f"past {OVERSPEED_FACTOR:g} times)", level="warning", run_id=self.run_id,
                             primitive=record.name, peak_speed_ratio=round(record.peak_speed_ratio, 3))

    def run_dir(self) -> Path:
        d = self.ctx.runs_dir / f"{self.run_id:05d}"
        d.mkdir(parents=True, exist_ok=True)
        return d

    def recording_path(self) -> Path:
        """The run's MCAP recording (written while ``JobContext.recorder`` and ``record_runs`` are set)."""
        return self.run_dir() / RECORDING_NAME

    def summary(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "kind": self.kind, "params": self.params, "progress": self.progress(),
                "error": self.error}

    @property
    def finished(self) -> bool:
        return self._finished.is_set()

    @property
    def ended(self) -> bool:
        """Whether the run's final status is set (it may still be closing its recording)."""
        return self.state in dbm.FINAL_STATUSES

    def wait(self, timeout: float | None = None) -> bool:
        return self._finished.wait(timeout)


class JobManager:
    """Runs at most one job at a time on the daemon's loop."""

    def __init__(self, ctx: JobContext):
        self.ctx = ctx
        self._lock = threading.Lock()
        self.active: Job | None = None
        self.last: Job | None = None
        ctx.runner.fault_listeners.append(self._on_fault)

    def _on_fault(self, message: str) -> None:
        """A loop fault (the motors are stopped already; on the loop's thread): the active job ends,
        unless it takes the fault over itself (:meth:`Job.on_fault`)."""
        job = self.active
        if job is not None and not job.finished and job.on_fault(message):
            return
        self.stop_async(f"loop fault: {message}")

    def start(self, job: Job) -> Job:
        runner = self.ctx.runner
        with self._lock:
            if self.active is not None and not self.active.finished:
                a = self.active
                raise Conflict(f"a {a.kind} run (id {a.run_id}) is in progress: stop it first")
            if runner.estopped:
                raise Conflict("the e-stop is latched: reset it and enable the robot first")
            if not runner.enabled:
                raise Conflict("the robot is disabled: enable it first")
            job.run_id = self.ctx.db.create_run(job.kind, job.params, resumed_from=job.resumed_from)
            if self.ctx.recorder is not None and self.ctx.record_runs:
                self.ctx.recorder.open_file(job.recording_path(), {
                    "kind": job.kind, "run_id": str(job.run_id), "params": json.dumps(job.params),
                    "backend": self.ctx.backend_kind, "resumed_from": str(job.resumed_from or "")})
            self.active = job
            job._thread = threading.Thread(target=self._work, args=(job,), name=f"daisyd-{job.kind}", daemon=True)
            job._thread.start()
            runner.scheduler = job.scheduler
        self.ctx.events.post("run_started", f"{job.kind} run {job.run_id} started", run_id=job.run_id,
                             job_kind=job.kind, params=job.params)
        return job

    def _work(self, job: Job) -> None:
        # Heavy work (SAC updates, fits, disk) below the API and the loop, but real-time all the same when
        # they are: a worker that holds the GIL and is preempted by another process would hold the loop up.
        set_thread_scheduling(self.ctx.worker_priority)
        try:
            job.state = "running"
            job.work()
            if job.completed:
                status = dbm.DONE  # a stop that came after the work was all done stops nothing
            elif job.stop_event.is_set() and job.final_status == dbm.DONE:
                status = dbm.STOPPED
            else:
                status = job.final_status
        except Exception as e:  # noqa: BLE001 - a failed job is recorded, the daemon carries on
            job.error = f"{type(e).__name__}: {e}"
            status = dbm.FAILED
            traceback.print_exc()
        finally:
            if self.ctx.runner.scheduler == job.scheduler:
                self.ctx.runner.scheduler = None
        job.state = status
        self.ctx.db.update_progress(job.run_id, job.progress())
        self.ctx.db.finish_run(job.run_id, status, job.error)
        level = "error" if status == dbm.FAILED else "info"
        self.ctx.events.post("run_ended", f"{job.kind} run {job.run_id} {status}" + (f": {job.error}" if job.error
                             else ""), level=level, run_id=job.run_id, job_kind=job.kind, status=status)
        if self.ctx.recorder is not None and self.ctx.record_runs:
            self.ctx.events.flush(1.0)  # the run's last events into its recording
            try:
                self.ctx.recorder.close_file(job.recording_path(), {"status": status, "error": job.error or ""})
            except Exception:  # noqa: BLE001 - a recording that cannot be finished does not fail the run
                traceback.print_exc()
        with self._lock:
            if self.active is job:
                self.active = None
                self.last = job
        job._finished.set()

    def stop(self, reason: str, status: str = dbm.STOPPED, timeout: float = 30.0,
             kind: type[Job] | None = None) -> Job | None:
        """Stop the active job (its cycle in progress is cut short; its samples are kept) and wait for it.
        With ``kind``, only a job of that class; None when there is no such job to stop."""
        job = self.active
        if job is None or (kind is not None and not isinstance(job, kind)):
            return None
        job.final_status = status
        job.stop_event.set()
        if self.ctx.runner.scheduler == job.scheduler:
            self.ctx.runner.scheduler = None
        record = self.ctx.runner.abort_cycle()
        if record is not None and job.owns(record):
            job.records.put(record)
        self.ctx.events.post("run_stopping", f"{job.kind} run {job.run_id}: {reason}", run_id=job.run_id)
        job.wait(timeout)
        return job

    def stop_async(self, reason: str, status: str = dbm.STOPPED) -> None:
        """Stop from a thread that must not wait (the loop's, on a fault)."""
        job = self.active
        if job is None:
            return
        job.final_status = status
        job.stop_event.set()
        if self.ctx.runner.scheduler == job.scheduler:
            self.ctx.runner.scheduler = None
        self.ctx.events.post("run_stopping", f"{job.kind} run {job.run_id}: {reason}", run_id=job.run_id)

    def status(self) -> dict[str, Any] | None:
        job = self.active or self.last
        if job is None:
            return None
        return {**job.summary(), "active": self.is_active(job)}

    def is_active(self, job: Job) -> bool:
        """Whether ``job`` is the run in progress: the active one, its final status not yet set (once
        it is, the API reports the run ended, while it closes its recording)."""
        return job is self.active and not job.ended


def cycle_summary(record: CycleRecord) -> dict[str, Any]:
    """The part of a cycle record the daemon keeps on disk for every cycle (JSON)."""
    end = record.end
    return {"name": record.name, "period_s": record.period_s, "complete": record.complete,
            "tracked": record.tracked, "samples": len(record.samples),
            "start": record.start.pose.as_array().round(5).tolist(),
            "end": end.pose.as_array().round(5).tolist() if end is not None else None,
            "start_valid": record.start.pose_valid, "end_valid": bool(end is not None and end.pose_valid),
            "peak_speed_ratio": round(record.peak_speed_ratio, 4)}


def append_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    """Append rows to a JSON-lines file and fsync it (a crash keeps every row written)."""
    if not rows:
        return
    with path.open("a") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Rows of a JSON-lines file; a torn last line (a crash mid-write) is skipped."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows
