"""A training run that starts from a primitive the library already has, not from random draws.

:class:`~daisyd.learning.train.TrainingSession` starts its policy from initial draws
(:func:`~daisyd.learning.train.initial_actor`, the best of ``init_candidates``) and has no way to
start from a primitive given to it. :class:`WarmStartSession` is that session with one change: before
any update its policy's mean is ``start`` (the exploration spread is the configuration's
``init_log_std`` as usual), and the KL penalty's reference policy is the same, so SAC begins by
staying near the gait it is given. Everything else (storage, validation, the kept iteration, resuming,
export) is the session's own.

Which primitives can start a run: a sinusoid (with the run's symmetry "none", or the symmetry the
sinusoid already has: its symmetric part is taken) and a network whose own symmetry is the run's.
The configuration must draw no initial candidates (``init_candidates=1``): the start is given.
A run directory remembers the start's :func:`~daisyd.library.fingerprint`; resuming it with another
start is refused.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import torch

from daisyd.learning.policies import PhaseMLPMean, SinusoidMean, SymmetricMean, actor_primitive
from daisyd.learning.sac import StateIndependentActor
from daisyd.learning.train import Progress, TrainingConfig, TrainingSession
from daisyd.library import fingerprint
from daisyd.primitives import NeuralPrimitive, Primitive, SinusoidPrimitive

#: Key of the start primitive in the run's sample store.
START_META = "start_primitive"


def load_mean(actor: StateIndependentActor, start: Primitive, symmetry: str) -> None:
    """Set ``actor``'s mean to ``start`` in place (its spread is left as it is). Raises ValueError when
    ``start`` is not a primitive the actor's mean can be (see the module docstring)."""
    mean = actor.mean_net
    inner = mean.inner if isinstance(mean, SymmetricMean) else mean
    if isinstance(start, SinusoidPrimitive) and isinstance(inner, SinusoidMean):
        with torch.no_grad():
            inner.amplitude.copy_(torch.as_tensor(start.amplitude, dtype=torch.float32))
            inner.phase_offset.copy_(torch.as_tensor(start.phase_offset, dtype=torch.float32))
            inner.offset.copy_(torch.as_tensor(start.offset, dtype=torch.float32))
        return
    if isinstance(start, NeuralPrimitive) and isinstance(inner, PhaseMLPMean):
        if start.symmetry != symmetry:
            raise ValueError(f"the network to start from is held to symmetry {start.symmetry!r}, the run to "
                             f"{symmetry!r}: give the run the network's own")
        inner.net.load_state_dict(start.net.state_dict())
        return
    raise ValueError(f"a {type(inner).__name__} policy cannot start from a {start.kind} primitive")


class WarmStartSession(TrainingSession):
    """A :class:`TrainingSession` whose policy starts as ``start`` (see the module docstring)."""

    def __init__(self, run_dir: str | os.PathLike[str], config: TrainingConfig, start: Primitive,
                 on_progress: Callable[[Progress], None] | None = None,
                 evaluator: Callable[[Primitive], dict[str, Any]] | None = None):
        if config.candidates != 1:
            raise ValueError("a run that starts from a primitive draws no initial candidates: set init_candidates=1")
        super().__init__(run_dir, config, on_progress, evaluator)
        try:
            mark = fingerprint(start)
            saved = self.store.get_meta(START_META)
            if saved is not None and saved.get("fingerprint") != mark:
                raise ValueError(f"{self.run_dir} holds a run started from another primitive; use a new run directory")
            if saved is None:
                self.store.set_meta(START_META, {"fingerprint": mark, "kind": start.kind, "config": start.to_config()})
            if self.iteration == 0:  # a fresh run, or one stopped before its first update: start (again) from start
                load_mean(self.actor, start, self.config.gait_symmetry)
                self.sac.snapshot_old_policy()
                self._primitive = actor_primitive(self.actor)
        except BaseException:
            self.close()
            raise
