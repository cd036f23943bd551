"""One primitive trained from start to shipped: the run, the choice of the iteration to keep, the export.

:func:`train_primitive` is what ``daisyd train`` and ``daisyd experiment pipeline`` do: it runs (or
resumes) a :class:`~daisyd.learning.train.TrainingSession` on a private simulator, keeps the
iteration that the session's own selection chose (:meth:`TrainingSession.selected_iteration`: by
its validation cycles, never by the test evaluation), saves it into the library as a new version,
and measures it with the test evaluation (:func:`daisyd.learning.evaluate.evaluate_primitive`),
which is reported and nothing else.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from daisyd.learning.train import Progress, TrainingConfig, TrainingSession, run_lockstep

if TYPE_CHECKING:
    from daisyd.recording import Recorder


def default_run_dir(library: str | os.PathLike[str], config: TrainingConfig) -> Path:
    """``LIBRARY/runs/<primitive>_<controller>_seed<S>``."""
    return Path(library) / "runs" / f"{config.primitive}_{config.controller}_seed{config.seed}"


def forward_runs(library: str | os.PathLike[str]) -> tuple[str, ...]:
    """The library's forward runs that hold data (what turn training relabels and learns from)."""
    return tuple(sorted(str(d.resolve()) for d in (Path(library) / "runs").glob("forward_*")
                        if (d / "samples.sqlite").exists()))


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train_primitive` did. ``final_eval``: the test evaluation of the exported primitive
    (:class:`~daisyd.learning.evaluate.EvalResult` as JSON); ``version``: the library version written
    (None when the run stopped before its end)."""

    run_dir: Path
    finished: bool
    samples: int
    prior_samples: int
    wall_s: float
    version: int | None = None
    exported_iteration: int | None = None
    selected_by: str = ""
    final_eval: dict[str, Any] = field(default_factory=dict)
    curve: list[dict[str, Any]] = field(default_factory=list)
    #: Without teleports: samples of the reset gait's cycles, and the times a person was asked to help.
    reset_samples: int = 0
    operator_calls: list[dict[str, Any]] = field(default_factory=list)


def train_primitive(library: str | os.PathLike[str], config: TrainingConfig, *, run_dir: str | os.PathLike[str] | None = None,
                    command: str = "", on_progress: Callable[[Progress], None] | None = None,
                    evaluator: Callable[[Any], dict[str, Any]] | None = None,
                    on_session: Callable[[TrainingSession], None] | None = None,
                    eval_cycles: int = 10, recorder: Recorder | None = None) -> TrainResult:
    """Train (or resume) ``config``'s primitive in the simulator and save it into ``library``.

    ``evaluator`` (optional) is called on each iteration's primitive for the learning curve (the
    test evaluation: reported, never used to choose). ``on_session`` gets the session before it runs
    (to wire a stop signal to :meth:`TrainingSession.stop`). A run that stops early exports nothing.
    ``recorder`` gets every tick and cycle (:func:`run_lockstep`) and each iteration's learning-curve row.
    """
    from daisyd.learning.evaluate import evaluate_primitive

    rd = Path(run_dir) if run_dir is not None else default_run_dir(library, config)
    t0 = time.perf_counter()
    progress = on_progress
    if recorder is not None:
        from daisyd.recording import curve_row

        def progress(p: Progress) -> None:
            if p.event == "update":
                recorder.curve(curve_row(p))
            if on_progress is not None:
                on_progress(p)

    session = TrainingSession(rd, config, on_progress=progress, evaluator=evaluator)
    try:
        if on_session is not None:
            on_session(session)
        run_lockstep(session, recorder=recorder)
        if not session.finished:
            return TrainResult(rd, False, session.samples, session.prior_samples, time.perf_counter() - t0,
                               curve=session.store.iterations(), reset_samples=session.reset_samples,
                               operator_calls=session.operator_calls())
        version, chosen, why = session.export_selected(library, command=command)
        final = evaluate_primitive(session.primitive_at(chosen), session.config.test_period_s, cycles=eval_cycles,
                                   seed=session.config.seed).to_json()
        return TrainResult(rd, True, session.samples, session.prior_samples, time.perf_counter() - t0, version,
                           chosen, why, final, session.store.iterations(), session.reset_samples,
                           session.operator_calls())
    finally:
        session.close()
