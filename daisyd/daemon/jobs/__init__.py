"""What the daemon's loop plays: primitive playback, coarse-model fits, goals and training runs.

A :class:`Job` has two halves:

* its *scheduler* (``Job.schedule``), called on the loop's side between cycles (the control core's client
  thread that receives the core's ticks, :class:`daisyd.core.CoreClient`; with the loop in process, the
  loop's own thread): quick, it only hands out ready-made :class:`daisyd.control.CycleRequest` objects
  (a goal's decision was searched ahead on a planning thread of its own), or None to let the robot stand;
* its *worker* (``Job.work``), on a thread of its own: everything slow (writing cycles to disk, fitting,
  SAC updates, saving a library version). The loop hands each finished cycle of the job to the worker
  through a queue, so the loop never waits for a disk or a gradient step. A training run's session is
  called into from both halves, one at a time: :class:`~.handoff.SessionHandoff` says whose turn it is.

:class:`JobManager` runs one job at a time. Starting a job while another is in progress is a
:class:`~daisyd.daemon.loop.Conflict` (HTTP 409), never a silent override. Disabling the robot, an e-stop
or a fault stops the active job (status ``stopped``); the daemon shutting down marks it ``interrupted``.
Each job is a row of the ``runs`` table; its progress is written there as it goes.

The jobs live one kind a module: :mod:`.base` (the job, its manager, the library store, the cycle
files), :mod:`.play`, :mod:`.fit`, :mod:`.goal` and :mod:`.train` (with :mod:`.handoff`, the turns
between a training run's two halves).
"""

from daisyd.daemon.jobs.base import (
    PROGRESS_EVERY_S,
    Job,
    JobContext,
    JobManager,
    LibraryStore,
    append_jsonl,
    cycle_summary,
    read_jsonl,
)
from daisyd.daemon.jobs.fit import FitJob, record_of_summary
from daisyd.daemon.jobs.goal import GoalJob
from daisyd.daemon.jobs.handoff import SessionHandoff
from daisyd.daemon.jobs.play import PlayJob
from daisyd.daemon.jobs.train import TrainJob

__all__ = ["PROGRESS_EVERY_S", "FitJob", "GoalJob", "Job", "JobContext", "JobManager", "LibraryStore", "PlayJob",
           "SessionHandoff", "TrainJob", "append_jsonl", "cycle_summary", "read_jsonl", "record_of_summary"]
