"""The paper's training protocol for one primitive, as a session that any control loop can drive.

A :class:`TrainingSession` owns a run directory (``samples.sqlite``, ``checkpoint.pt``,
``learning_curve.csv`` and ``.png``) and knows nothing of how the robot is stepped. Protocol: 100
samples per cycle, 10 cycles per iteration, then ``updates_per_iteration`` SAC gradient steps; the
cycle is played at ``train_period_s`` (slower than the test period); an episode is
``episode_cycles`` cycles, or ends when the robot falls. SAC's state is the phase; its action, at
each of the cycle's samples, is the 18 desired joint angles drawn from ``N(primitive(t), std^2)``.

Driving a session (what the daemon does on its own loop; :func:`run_lockstep` does the same on a
private simulator)::

    session = TrainingSession(run_dir, config, on_progress=callback)   # resumes if run_dir has a run
    session.attach(loop)          # adds session.on_tick / session.on_cycle to the loop's listeners
    # the loop's scheduler, while training:
    #     request = session.next_request()   # a CycleRequest with its exploration, or None
    # None means one of:
    #     session.finished       -> all iterations done (or session.stop() was called)
    #     session.update_due     -> the iteration's 10 cycles are in: hold the robot still and call
    #                               session.update() (heavy: seconds; run it off the loop's thread)
    #     session.episode_over   -> a simulator driver resets the robot, then every driver calls
    #                               session.start_episode() (hardware just carries on)
    #     session.busy           -> a cycle handed out has not finished yet
    # A driver that must queue the next cycle before the last one ends (the daemon's, on the control
    # core) asks next_request(ahead=True): a second cycle while the first plays, never past a boundary
    # the counts say is due (an update, an episode's last cycle, a validation's last). When a cycle's end
    # ends its episode early (a fall, the area's edge, tracking lost, cut short), the one handed out
    # after it is session.overrun(): the driver cuts it short (its samples are stored with the episode
    # it ended) or, not started, takes it back (session.forget_unstarted()).
    session.export_library(library_dir, command="...")  # saves the trained primitive

``on_tick`` commits each sample to SQLite the tick it is collected, ``on_cycle`` computes the
cycle's transitions with every primitive's reward and fsyncs; ``update`` checkpoints. A process
killed at any instant and restarted on the same run directory resumes at the iteration it was in,
with every collected sample kept (cycles it cut short are closed on the samples they have).
``on_progress`` gets a :class:`Progress` after every cycle and every update; ``stop()`` makes
``next_request`` return None from then on. The methods are meant for one thread at a time
(the loop's thread while collecting, any thread while ``update_due``).
"""

from __future__ import annotations

import copy
import csv
import fcntl
import io
import math
import os
import queue
import subprocess
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from daisyd import defaults, robot
from daisyd.backend import Backend
from daisyd.control import ControlLoop, CycleRecord, CycleRequest, Telemetry
from daisyd.learning.critic import CRITIC_DIM, critic_features
from daisyd.learning.policies import (
    ACT_DIM,
    CONTROLLERS,
    OBS_DIM,
    SYMMETRIES,
    actor_primitive,
    actor_std,
    distinct_images,
    make_actor,
    phase_features,
    reflect_actor,
    set_sinusoid,
)
from daisyd.learning.rewards import RewardConfig, tilt_excess_of
from daisyd.learning.sac import SAC, ReplayBuffer, SACConfig, StateIndependentActor
from daisyd.learning.storage import STATE_QD, SampleStore, TransitionArrays
from daisyd.learning.validation import figures_of, select_iteration, validation_figures, validation_score
from daisyd.library import FORMAT as LIBRARY_FORMAT
from daisyd.library import (
    FORWARD,
    STAND,
    TURN_LEFT,
    TURN_RIGHT,
    PrimitiveLibrary,
    atomic_write_text,
    fsync_dir,
)
from daisyd.primitives import Primitive, SinusoidPrimitive, StandStill
from daisyd.types import Pose, RobotState, body_frame_delta

if TYPE_CHECKING:
    from daisyd.recording import Recorder
from daisyd.workspace import Area, Homing, home_pose, near_edge

#: The primitives this module trains, and the library name each is saved under.
PRIMITIVES = {"forward": FORWARD, "turn": TURN_RIGHT}
#: The gait symmetry each primitive is held to unless a run says otherwise, sinusoid and network
#: alike (:class:`daisyd.learning.policies.SymmetricMean`): forward is its own left/right mirror half
#: a cycle on, a turn on the spot its own half turn.
PRIMITIVE_SYMMETRY = {"forward": "mirror", "turn": "half_turn"}
#: Whether each primitive explores along its symmetry only: noise the symmetric mean cannot follow
#: only blurs what the critics learn (forward's measurements with and without: benchmarks/learning).
SYMMETRIC_NOISE = {"forward": True, "turn": True}


#: The sinusoid's initial amplitudes (rad) per primitive, and the initial policies drawn and
#: validated before learning starts (the best one is the start; the draws' samples are counted in
#: the run's budget). Random sinusoids of 0.2-0.3 rad walk or turn anything from the wrong way to a
#: tenth of a metre or a quarter of a radian per cycle; the best of five starts nearer the goal.
#: Forward started from one draw of 0.02 rad before, a gait that hardly moves, and its runs climbed
#: slowly: seeds 0 and 7 validated under 0.05 m/s for five iterations and kept 0.20 and 0.25 m/s in
#: 15; from the best of five 0.2 rad draws they kept 0.51 and 0.31 in 14. From a single draw of 0.1
#: rad some seeds learned to walk backwards, which the reward then refined: the choice between
#: draws is what keeps a larger start from that. The turn's runs from 0.02 rad hardly turned in
#: 14,000 samples (0.02-0.13 rad per cycle). (benchmarks/learning/README.md)
INIT_AMPLITUDE_RAD = {"forward": 0.2, "turn": 0.3}
#: Whether each primitive's policy follows its better image while learning
#: (:attr:`TrainingConfig.follow_images`). Off: on the two seeds it was found on (11, 13) forward
#: kept 0.52 and 0.67 m/s against 0.02 and 0.32, but on the two fresh ones where it acted (0, 4 of
#: the pipeline) it kept 0.022 and 0.133, and seed 0 without it 0.199, reaching every goal where
#: with it none (benchmarks/learning/README.md). The turn's runs turned left at 5 of 428
#: validations stored here.
FOLLOW_IMAGES = {"forward": False, "turn": False}
INIT_CANDIDATES = {"forward": 5, "turn": 5}
#: SAC gradient steps per sample collected, per primitive. Forward's runs that climbed slowly (seeds
#: still under 0.15 m/s at 10,000 samples with one step per sample) reached 0.34-0.39 m/s with three
#: (benchmarks/learning/README.md); the samples are what the robot pays for, the steps only computer
#: time. The turn's too: seeds 1, 3 and 4 kept turns of 0.16-0.51 rad per cycle with one step and the
#: tilt weight below, 0.36-0.51 with three and no weight, 0.59-0.68 with both
#: (benchmarks/learning/README.md).
UPDATES_PER_SAMPLE = {"forward": 3, "turn": 3}
#: The turn's reward charge per rad of tilt past ``RewardConfig.tilt_limit_rad`` (0.12), resolved
#: into a turn run's :class:`~daisyd.learning.rewards.RewardConfig` where it leaves
#: ``turn_tilt_limit_weight`` None. From the first sample, where the tilt constraint's multiplier
#: acts only after validations past its target: the turns of seeds 1, 3 and 4 that grew by rocking
#: the body (0.18-0.20 rad) were pulled back too late or collapsed to a turn of 0.02-0.05 under a
#: multiplier of several hundred (benchmarks/learning/README.md).
TURN_TILT_LIMIT_WEIGHT = 200.0
#: The largest validated tilt (rad) each primitive is held to (:attr:`TrainingConfig.tilt_constraint_rad`;
#: 0: none): under the target's 0.15 by what two validation cycles miss of ten test cycles.
TILT_CONSTRAINT_RAD = {"forward": 0.13, "turn": 0.13}
#: How far each primitive's tilt multiplier moves per rad of validated tilt past its constraint
#: (:attr:`TrainingConfig.tilt_multiplier_rate`). The turn's rewards are ~20 times forward's (its
#: heading weight is 20), so its multipliers must be too to weigh the same.
TILT_MULTIPLIER_RATE = {"forward": 500.0, "turn": 2000.0}
#: The largest validated net displacement of the body per cycle (m) each primitive is held to
#: (:attr:`TrainingConfig.displacement_constraint_m`; 0: none): the turn is wanted on the spot,
#: under the target's 0.05 m per cycle.
DISPLACEMENT_CONSTRAINT_M = {"forward": 0.0, "turn": 0.04}
#: How far the displacement's multiplier moves per m of validated displacement per cycle past its
#: constraint (:attr:`TrainingConfig.displacement_multiplier_rate`): a validation 0.01 m past it
#: raises the charge on a cycle of 0.05 m/s net speed by 5 per sample, a quarter of what a turn of
#: 1 rad/s is paid. At 2,000 the multiplier took five iterations to weigh anything, and a turn
#: whose rate grew moved the body 0.05-0.07 m per cycle until the run's end
#: (benchmarks/learning/README.md).
DISPLACEMENT_MULTIPLIER_RATE = 10_000.0
#: The largest validated joint speed, over its rating, each primitive is held to
#: (:attr:`TrainingConfig.speed_constraint_ratio`; 0: none): under the validation's
#: :data:`~daisyd.learning.validation.SPEED_RATIO_LIMIT` (1.8) and the hardware's overspeed trip at
#: twice the rating. The shipped forward gait of before swung its back shoulders at 2.3 times their
#: rating at a 1 s cycle, and the safety layer stopped the emulated robot in its second cycle.
SPEED_CONSTRAINT_RATIO = {"forward": 1.7, "turn": 1.7}
#: Each sample is charged, per unit of the multiplier, its fastest joint's speed over its rating past
#: this ratio (at the sample's end).
SPEED_COST_FROM_RATIO = 1.5
#: How far the speed multiplier moves per unit of validated ratio past its constraint
#: (:attr:`TrainingConfig.speed_multiplier_rate`): a validation at twice the rating charges a sample
#: at that speed 2.4 after one validation, five times what forward's speed pays it; the turn's
#: rewards are ~20 times forward's.
SPEED_MULTIPLIER_RATE = {"forward": 10.0, "turn": 200.0}

#: Correlation time of the exploration noise (samples, :attr:`TrainingConfig.noise_correlation_samples`)
#: per (primitive, controller). With white noise a 20 ms perturbation of a joint target barely moves
#: the joint, and a forward gait reached 0.07 m/s after 4,000 samples; with 10, 0.23-0.30 m/s. The
#: sinusoid's forward runs with 25 (a quarter of a cycle) kept a gait at the whole target on 7 of 8
#: seeds (10-17) against 4 of 8 with 10, one seed far worse (0.024 m/s against 0.330); the network's
#: and the turn's runs were not measured with it (benchmarks/learning/README.md).
NOISE_CORRELATION_SAMPLES = {("forward", "sinusoid"): 25.0, ("forward", "nn"): 10.0,
                             ("turn", "sinusoid"): 10.0, ("turn", "nn"): 10.0}

#: Forward's reward form (:attr:`~daisyd.learning.rewards.RewardConfig.forward_form`) per controller,
#: where a run's rewards leave it None. The sinusoid's "mixed": forward at its whole target on 17 of 20
#: seeds (0-19; 14 of the 17 that played no part in choosing it), against 3 of 5 fresh seeds (10-14)
#: with "drift", which failed on other seeds there; the network's "drift" (measured over seeds 0-4 with
#: it, not with "mixed") (benchmarks/learning/README.md).
FORWARD_FORM = {"sinusoid": "mixed", "nn": "drift"}
#: Transitions the replay holds (:attr:`TrainingConfig.replay_capacity`) per (primitive, controller),
#: where a run leaves it None; the others keep :data:`REPLAY_CAPACITY_DEFAULT` (every sample of a run).
#: The state is the phase alone and the cycle-level reward terms pay each sample for its whole cycle,
#: so an old sample's reward is what its own iteration's gait did: with the last 6,000 samples the
#: sinusoid's forward (mixed form) was faster on 9 of 10 fresh seeds (10-19) and at its whole target on
#: 9 of 10 against 8 of 10 (benchmarks/learning/README.md).
REPLAY_CAPACITY = {("forward", "sinusoid"): 6_000}
REPLAY_CAPACITY_DEFAULT = 200_000

#: Tag prefixes of the cycles a session hands out: exploring (training) cycles and validation cycles.
TRAIN_TAG, VALIDATE_TAG = "train:", "validate:"
SESSION_TAGS = (TRAIN_TAG, VALIDATE_TAG)

#: KL weight of each primitive. The turn's rewards are ~20 times forward's (its heading weight is 20),
#: so its critics' gradients are too, and the same KL weight holds its policy far less: at 0.1 one
#: iteration took a hand-written turn of 0.5 rad per cycle to none, and runs wandered; at 1.0 they
#: climbed steadily but slowly; 0.3 did best (benchmarks/learning/README.md).
KL_WEIGHT = {"forward": 0.1, "turn": 0.3}


def default_sac_config(primitive: str = "forward") -> SACConfig:
    """SAC settings for ``primitive``'s runs (chosen by the benchmarks in ``benchmarks/learning``)."""
    return SACConfig(gamma=0.95, q_hidden=128, batch_size=256, policy_lr=1e-3, q_lr=1e-3, alpha_lr=1e-3,
                     kl_weight=KL_WEIGHT[primitive], policy_frequency=2)


@dataclass(frozen=True)
class TrainingConfig:
    """One primitive's training run."""

    #: "forward" or "turn" (turn right; turn left is its mirror).
    primitive: str = "forward"
    #: "sinusoid" (54 parameters) or "nn" (the phase MLP).
    controller: str = "sinusoid"
    iterations: int = 50
    seed: int = 0
    cycles_per_iteration: int = defaults.CYCLES_PER_ITERATION
    samples_per_cycle: int = defaults.SAMPLES_PER_CYCLE
    #: Cycle period while training and when testing (s).
    train_period_s: float = defaults.TRAIN_PERIOD_S
    test_period_s: float = defaults.TEST_PERIOD_S
    #: Cycles per episode (the simulator puts the robot back at the origin between episodes).
    episode_cycles: int = 5
    #: SAC gradient steps after each iteration (1,000 = one per sample of the paper's iteration);
    #: ``None`` takes the primitive's own number per sample collected (:data:`UPDATES_PER_SAMPLE`).
    updates_per_iteration: int | None = None
    #: Initial exploration spread, log of rad.
    init_log_std: float = math.log(0.1)
    #: The sinusoid starts with amplitudes uniform in [0, this] rad (random phases, offsets near
    #: stand); ``None`` takes the primitive's own (:data:`INIT_AMPLITUDE_RAD`).
    init_amplitude_rad: float | None = None
    #: Correlation time of the exploration noise, in samples: within a cycle the noise is an AR(1)
    #: process ``n[k] = rho n[k-1] + sqrt(1 - rho^2) std e[k]`` with ``rho = exp(-1 / this)``, so
    #: each sample is still drawn from the policy's Gaussian but a perturbation lasts long enough
    #: for the joints to follow it (colored exploration noise). 0 gives white noise. ``None`` takes
    #: the primitive's own for its controller (:data:`NOISE_CORRELATION_SAMPLES`).
    noise_correlation_samples: float | None = None
    #: Gait symmetry of the policy's mean: "mirror", "half_turn" or "none"; ``None`` takes the
    #: primitive's own (:data:`PRIMITIVE_SYMMETRY`) for the sinusoid and none for the network, and
    #: the configuration keeps the name it took.
    symmetry: str | None = None
    #: With a gait symmetry, explore only along it: the second half-cycle's noise is the first's
    #: carried to the legs opposite (each sample's marginal unchanged), so no exploration goes into
    #: motions the policy cannot make. ``None`` takes the primitive's own (:data:`SYMMETRIC_NOISE`).
    symmetric_noise: bool | None = None
    #: ``None`` takes the primitive's defaults (:func:`default_sac_config`).
    sac: SACConfig | None = None
    rewards: RewardConfig = field(default_factory=RewardConfig)
    #: Run directories whose transitions are relabelled with this primitive's reward and learned
    #: from too (turn training starts from the forward run's data).
    prior_runs: tuple[str, ...] = ()
    #: After each update, the policy's mean is played for this many measured cycles at the test
    #: period (after ``validation_warmup_cycles`` unmeasured ones) and scored from the tracked pose
    #: (:mod:`daisyd.learning.validation`); the run keeps the best-scoring iteration. Their samples
    #: count in the run's samples like any other. 0: no validation, the run keeps its last iteration.
    validation_cycles: int = 2
    validation_warmup_cycles: int = 1
    #: Steps summed into each of the critics' targets. SAC's state is the phase alone, so the next
    #: state does not depend on the action: with one-step targets the critics learn only what an
    #: action does to its own sample's reward, while a joint target moves the body through the
    #: joints' lag over the samples after it. n-step targets give them those samples too. 1 by
    #: default: 4 and 10 steps learned worse for forward (benchmarks/learning/README.md, variants).
    n_step: int = 1
    #: The critics see the robot's body as well as the phase (:mod:`daisyd.learning.critic`): its
    #: tilt, height, joint angles and speeds and its velocity at each sample. The policy still acts
    #: on the phase alone. One-step targets only (``n_step`` 1).
    critic_state: bool = False
    #: The tracked area (x_min, y_min, x_max, y_max, m, world frame), or None. With one, an episode
    #: ends at the end of a cycle that leaves the body within ``area_margin_m`` of its edge, tilted
    #: past ``max_tilt_rad`` at any sample, or unseen by the tracker at any sample (its samples stay
    #: stored; those without a tracked pose get no reward and are not learned from). The margin is
    #: what one cycle may carry the body (0.45 m at the fastest forward gaits measured here at 1 s).
    area: tuple[float, float, float, float] | None = None
    area_margin_m: float = 0.5
    max_tilt_rad: float = 0.5
    #: True: the simulator puts the robot back between episodes. False (hardware, or a simulator
    #: that behaves as hardware): the driver walks it back to the area's centre with the reset gait
    #: (:class:`daisyd.workspace.Homing`), or waits for the operator when it cannot.
    teleport: bool = True
    #: Transitions the replay buffer holds; when full, the oldest go first (they stay on disk).
    #: ``None`` takes the primitive's own for its controller (:data:`REPLAY_CAPACITY`).
    replay_capacity: int | None = None
    #: With validation, an iteration that scores worse than the best one so far by more than this
    #: fraction of the best score (and at least ``rollback_min``, in score units) sends the policy
    #: back to the best iteration's, and learning goes on from there (its data and critics kept).
    #: None (the default): never; at 0.3, forward seed 4 did not learn (benchmarks/learning).
    rollback_fraction: float | None = None
    rollback_min: float = 0.02
    #: Initial policies drawn before learning starts (the first is the seed's own): each one's mean
    #: is played and scored as a validation (a warm-up and ``validation_cycles`` cycles, counted in
    #: the samples), and SAC starts from the best. 1: start from the seed's own draw. ``None`` takes
    #: the primitive's own (:data:`INIT_CANDIDATES`).
    init_candidates: int | None = None
    #: Count each initial candidate also as its images under the body's symmetries
    #: (:data:`daisyd.robot.BODY_SYMMETRIES`; those that give another gait than its own symmetry
    #: does, :func:`~daisyd.learning.policies.distinct_images`: the turn's mirror, forward's half
    #: turn), scored from its own validation with the figures those images show
    #: (:meth:`~daisyd.learning.evaluate.EvalResult.reflected`: no samples of their own), so that a
    #: draw that turns left or walks backwards starts the turn right or the walk forward it is the
    #: image of. Of the turn's five draws the best turned left in seeds 3, 5, 6 and 9 (0.15-0.23
    #: rad per cycle, against 0.07-0.11 the other way); from their mirrors seeds 5 and 9 kept turns
    #: of 0.66 and 0.54 where they had kept 0.46 and 0.13. Forward's images helped seeds 2 and 3
    #: (0.51 and 0.49 m/s against 0.33 and 0.34) and lost seed 9's walk (0.18 against 0.45)
    #: (benchmarks/learning/README.md).
    init_reflections: bool = True
    #: One more initial candidate, after the drawn ones: a sinusoid gait's 54 parameters (amplitudes,
    #: phases, offsets, as :attr:`~daisyd.primitives.SinusoidPrimitive.params`), held to the run's
    #: gait symmetry, validated and counted (with its images) as the draws are. For the turn,
    #: :func:`turn_from_forward` makes one from the forward gait learned before it. Sinusoid only.
    init_gait: tuple[float, ...] | None = None
    #: Keep following the better image while learning: after an iteration's validation, when one
    #: of its images (as ``init_reflections`` counts them, from the same figures) scores above the
    #: iteration's own by more than ``reflection_margin``, the policy is played through that image
    #: from then on (its data and critics kept, the KL penalty measured from the image). An update
    #: that turns the walk backwards carries on as the walk forward it is the image of: forward's
    #: seed 11 went from -0.03 to -0.13 m/s and then stood still for the rest of its run (kept 0.024
    #: m/s); followed through its half turn after iterations 1 and 4, it walked 0.52 m/s by
    #: iteration 12. On fresh seeds it did not hold (see :data:`FOLLOW_IMAGES`). ``None`` takes
    #: the primitive's own (:data:`FOLLOW_IMAGES`).
    follow_images: bool | None = None
    reflection_margin: float = 0.02
    #: Learn from the initial candidates' validation cycles too (with ``init_candidates`` > 1): each
    #: draw's mean is a gait of its own, so their samples hold several actions at every phase where
    #: the first training cycles hold one gait's and its noise. The iterations' validation cycles
    #: stay out of the replay either way. Forward met its whole target on seeds 0-4 with it on 4 of 5
    #: against 2 of 5, on the fresh seeds 30-34 on 3 of 5 as without, and its worst seed stood still
    #: (seed 3: 0.061 m/s): an option, off (benchmarks/learning/README.md).
    learn_from_candidates: bool = False
    #: A constraint on the tilt the validation cycles measure (rad, their largest tilt from
    #: vertical; 0: none; ``None`` takes the primitive's own, :data:`TILT_CONSTRAINT_RAD`). With
    #: one, every sample is also charged ``lambda`` per rad that its tilt exceeds
    #: ``rewards.tilt_limit_rad``, and ``lambda`` (from 0) follows the validations: after
    #: each, ``lambda <- max(0, lambda + tilt_multiplier_rate (tilt - tilt_constraint_rad))`` (a
    #: Lagrange multiplier, as in constrained RL). The target's tilt is a peak, which the paper's
    #: linear roll and pitch terms cannot hold for every seed: fixed, a weight that stops one seed's
    #: fast gait from tilting holds another's back (benchmarks/learning/README.md).
    tilt_constraint_rad: float | None = None
    #: ``None`` takes the primitive's own (:data:`TILT_MULTIPLIER_RATE`).
    tilt_multiplier_rate: float | None = None
    #: A constraint on the body's net displacement per cycle that the validation cycles measure
    #: (m; 0: none; ``None`` takes the primitive's own, :data:`DISPLACEMENT_CONSTRAINT_M`), for a
    #: primitive that should not travel (the turn). With one, every sample is also charged
    #: ``mu`` per m/s of its cycle's net planar speed (the straight line from the cycle's start to
    #: its end, over its duration: what the target measures, not each sample's sway), and ``mu``
    #: follows the validations as the tilt's multiplier does, at ``displacement_multiplier_rate``
    #: per m of displacement past the constraint. The turn's reward charges each sample's speed
    #: at a fixed weight, and runs whose turn grew moved the body 0.07-0.10 m per cycle while doing
    #: it (benchmarks/learning/README.md).
    displacement_constraint_m: float | None = None
    #: ``None`` takes :data:`DISPLACEMENT_MULTIPLIER_RATE`.
    displacement_multiplier_rate: float | None = None
    #: A constraint on the joints' speed that the validation cycles measure (their fastest joint's
    #: largest speed over its rating; 0: none; ``None`` takes the primitive's own,
    #: :data:`SPEED_CONSTRAINT_RATIO`). With one, every sample is also charged ``nu`` per unit of its
    #: fastest joint's ratio past :data:`SPEED_COST_FROM_RATIO`, and ``nu`` follows the validations
    #: as the tilt's multiplier does, at ``speed_multiplier_rate`` per unit past the constraint.
    speed_constraint_ratio: float | None = None
    #: ``None`` takes the primitive's own (:data:`SPEED_MULTIPLIER_RATE`).
    speed_multiplier_rate: float | None = None
    #: The speed multiplier's least value (``nu`` starts there and never goes under it): the charge
    #: on a fast joint acts from the first sample. From 0 it acts only once a validation struck past
    #: the constraint, and a run whose speed came from such strikes must unlearn them: seed 0 walked
    #: 0.49 m/s at 2.5 times the rating, its speed's and tilt's multipliers rose together (to 35 and
    #: 73) and the walk collapsed (kept 0.153 m/s). From 3 (a sample at twice the rating charged 1.5,
    #: about what a 0.3 m/s gait's speed earns it) forward met its whole target on seeds 0-4 against 2
    #: of 5, but on the fresh seeds 30-34 on 2 of 5 against 3 of 5 and on 40-49 on 6 of 10 as the
    #: defaults did (13 of 20 against 11 of 20): an option, 0 by default (benchmarks/learning/README.md).
    speed_multiplier_floor: float = 0.0
    #: Joints (names) whose speed is neither charged nor validated: a joint known dead, which the body
    #: swings and nothing commands (recovery on a damaged robot). The run's loop leaves them out of each
    #: cycle's peak (:attr:`daisyd.control.ControlLoop.speed_scale`).
    speed_ignored: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.primitive not in PRIMITIVES:
            raise ValueError(f"unknown primitive {self.primitive!r}; choose from {sorted(PRIMITIVES)}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; choose from {list(CONTROLLERS)}")
        if self.replay_capacity is None:
            object.__setattr__(self, "replay_capacity", REPLAY_CAPACITY.get((self.primitive, self.controller),
                                                                             REPLAY_CAPACITY_DEFAULT))
        if self.rewards.forward_form is None:
            object.__setattr__(self, "rewards", replace(self.rewards, forward_form=FORWARD_FORM[self.controller]))
        for name in ("iterations", "cycles_per_iteration", "samples_per_cycle", "episode_cycles", "replay_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.rewards.turn_tilt_limit_weight is None:
            object.__setattr__(self, "rewards", replace(
                self.rewards, turn_tilt_limit_weight=TURN_TILT_LIMIT_WEIGHT if self.primitive == "turn" else 0.0))
        if self.updates_per_iteration is None:
            object.__setattr__(self, "updates_per_iteration", UPDATES_PER_SAMPLE[self.primitive]
                               * self.cycles_per_iteration * self.samples_per_cycle)
        if self.updates < 0:
            raise ValueError("updates_per_iteration must be >= 0")
        if self.tilt_constraint_rad is None:
            object.__setattr__(self, "tilt_constraint_rad",
                               TILT_CONSTRAINT_RAD[self.primitive] if self.validation_cycles else 0.0)
        if self.tilt_multiplier_rate is None:
            object.__setattr__(self, "tilt_multiplier_rate", TILT_MULTIPLIER_RATE[self.primitive])
        if self.displacement_multiplier_rate is None:
            object.__setattr__(self, "displacement_multiplier_rate", DISPLACEMENT_MULTIPLIER_RATE)
        if self.displacement_constraint_m is None:
            object.__setattr__(self, "displacement_constraint_m",
                               DISPLACEMENT_CONSTRAINT_M[self.primitive] if self.validation_cycles else 0.0)
        if self.speed_constraint_ratio is None:
            object.__setattr__(self, "speed_constraint_ratio",
                               SPEED_CONSTRAINT_RATIO[self.primitive] if self.validation_cycles else 0.0)
        if self.speed_multiplier_rate is None:
            object.__setattr__(self, "speed_multiplier_rate", SPEED_MULTIPLIER_RATE[self.primitive])
        if self.rollback_fraction is not None and not (0 < self.rollback_fraction < 1):
            raise ValueError(f"rollback_fraction must be in (0, 1), got {self.rollback_fraction}")
        if self.follow_images is None:
            object.__setattr__(self, "follow_images", FOLLOW_IMAGES[self.primitive] and bool(self.validation_cycles))
        if not (math.isfinite(self.reflection_margin) and self.reflection_margin >= 0):
            raise ValueError(f"reflection_margin must be finite and >= 0, got {self.reflection_margin}")
        if self.follow_images and not self.validation_cycles:
            raise ValueError("follow_images needs validation cycles to score the images")
        if self.init_candidates is None:
            object.__setattr__(self, "init_candidates", INIT_CANDIDATES[self.primitive] if self.validation_cycles else 1)
        if self.candidates < 1:
            raise ValueError(f"init_candidates must be >= 1, got {self.init_candidates}")
        if self.candidates > 1 and not self.validation_cycles:
            raise ValueError("init_candidates > 1 needs validation cycles to score them")
        if self.init_gait is not None:
            object.__setattr__(self, "init_gait", tuple(float(v) for v in self.init_gait))
            if self.controller != "sinusoid":
                raise ValueError("init_gait is a sinusoid's parameters: for the sinusoid controller only")
            if len(self.init_gait) != SinusoidPrimitive.n_params or not all(map(math.isfinite, self.init_gait)):
                raise ValueError(f"init_gait must be {SinusoidPrimitive.n_params} finite sinusoid parameters")
        object.__setattr__(self, "speed_ignored", tuple(str(j) for j in self.speed_ignored))
        unknown = [j for j in self.speed_ignored if j not in robot.JOINT_NAMES]
        if unknown:
            raise ValueError(f"speed_ignored names unknown joints {unknown}; the joints are {list(robot.JOINT_NAMES)}")
        if self.area is not None:
            object.__setattr__(self, "area", tuple(float(v) for v in self.area))
            if len(self.area) != 4:
                raise ValueError(f"area must be (x_min, y_min, x_max, y_max), got {self.area}")
            Area(self.area[0], self.area[2], self.area[1], self.area[3])  # validates
        for name in ("area_margin_m", "max_tilt_rad"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for constraint in self.constraints:
            if not (math.isfinite(constraint.target) and constraint.target >= 0):
                raise ValueError(f"{constraint.option} must be >= 0, got {constraint.target}")
            if not (math.isfinite(constraint.rate) and constraint.rate >= 0):
                raise ValueError(f"the {constraint.name} multiplier's rate must be >= 0, got {constraint.rate}")
            if not (math.isfinite(constraint.floor) and constraint.floor >= 0):
                raise ValueError(f"the {constraint.name} multiplier's floor must be >= 0, got {constraint.floor}")
            if constraint.target and not self.validation_cycles:
                raise ValueError(f"{constraint.option} follows the validations: it needs validation cycles")
        if self.displacement_constraint and self.primitive == "forward":
            raise ValueError("displacement_constraint_m holds a primitive on the spot: forward is meant to travel")
        if self.critic_state and self.n_step != 1:
            raise ValueError("critic_state learns from one-step targets: n_step must be 1")
        if self.n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {self.n_step}")
        if self.validation_cycles < 0 or self.validation_warmup_cycles < 0:
            raise ValueError("validation_cycles and validation_warmup_cycles must be >= 0")
        if self.noise_correlation_samples is None:
            object.__setattr__(self, "noise_correlation_samples",
                               NOISE_CORRELATION_SAMPLES[(self.primitive, self.controller)])
        if not (math.isfinite(self.correlation_samples) and self.correlation_samples >= 0):
            raise ValueError(f"noise_correlation_samples must be >= 0, got {self.noise_correlation_samples}")
        for name in ("train_period_s", "test_period_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be > 0 s, got {v}")
        if self.sac is None:
            object.__setattr__(self, "sac", default_sac_config(self.primitive))
        amplitude = INIT_AMPLITUDE_RAD[self.primitive] if self.init_amplitude_rad is None else self.init_amplitude_rad
        if not (math.isfinite(amplitude) and amplitude >= 0):
            raise ValueError(f"init_amplitude_rad must be >= 0 rad, got {amplitude}")
        object.__setattr__(self, "init_amplitude_rad", float(amplitude))
        if self.symmetry is None:
            object.__setattr__(self, "symmetry", PRIMITIVE_SYMMETRY[self.primitive])
        elif self.symmetry != "none" and self.symmetry not in SYMMETRIES:
            raise ValueError(f"unknown symmetry {self.symmetry!r}; choose from {['none', *SYMMETRIES]}")
        if self.symmetric_noise is None:
            object.__setattr__(self, "symmetric_noise", SYMMETRIC_NOISE[self.primitive] and self.symmetry != "none")
        if self.symmetric_noise and self.samples_per_cycle % 2:
            raise ValueError("symmetric exploration noise needs an even number of samples per cycle")

    @property
    def updates(self) -> int:
        """SAC gradient steps per iteration (:attr:`updates_per_iteration` as resolved)."""
        assert self.updates_per_iteration is not None  # set by __post_init__
        return self.updates_per_iteration

    @property
    def tilt_constraint(self) -> float:
        """The validated tilt the run is held to (rad; 0: none), :attr:`tilt_constraint_rad` as resolved."""
        assert self.tilt_constraint_rad is not None  # set by __post_init__
        return self.tilt_constraint_rad

    @property
    def displacement_constraint(self) -> float:
        """The validated displacement per cycle the run is held to (m; 0: none), as resolved."""
        assert self.displacement_constraint_m is not None  # set by __post_init__
        return self.displacement_constraint_m

    @property
    def constraints(self) -> tuple[Constraint, ...]:
        """Every constraint the run has (target not 0), in the order of the replay buffer's cost columns."""
        assert self.tilt_multiplier_rate is not None and self.displacement_multiplier_rate is not None
        assert self.speed_constraint_ratio is not None and self.speed_multiplier_rate is not None
        every = (Constraint("tilt", "tilt_constraint_rad", "max_tilt_rad", self.tilt_constraint,
                            self.tilt_multiplier_rate),
                 Constraint("displacement", "displacement_constraint_m", "displacement_m_per_cycle",
                            self.displacement_constraint, self.displacement_multiplier_rate),
                 Constraint("speed", "speed_constraint_ratio", "peak_speed_ratio", self.speed_constraint_ratio,
                            self.speed_multiplier_rate, self.speed_multiplier_floor))
        return tuple(c for c in every if c.target != 0)

    @property
    def correlation_samples(self) -> float:
        """The exploration noise's correlation time (:attr:`noise_correlation_samples` as resolved)."""
        assert self.noise_correlation_samples is not None  # set by __post_init__
        return self.noise_correlation_samples

    @property
    def candidates(self) -> int:
        """Initial candidates validated: :attr:`init_candidates` as resolved, and :attr:`init_gait`."""
        assert self.init_candidates is not None  # set by __post_init__
        return self.init_candidates + (self.init_gait is not None)

    @property
    def gait_symmetry(self) -> str:
        """The symmetry the policy's mean is held to ("none" for none)."""
        assert self.symmetry is not None  # set by __post_init__
        return self.symmetry

    @property
    def workspace(self) -> Area | None:
        """:attr:`area` as an :class:`~daisyd.workspace.Area` (None without one)."""
        if self.area is None:
            return None
        x0, y0, x1, y1 = self.area
        return Area(x0, x1, y0, y1)

    @property
    def speed_scale(self) -> np.ndarray:
        """How the run weighs each joint's speed (:func:`daisyd.robot.speed_scale`: ``speed_ignored`` left out)."""
        return robot.speed_scale(robot.JOINT_NAMES.index(j) for j in self.speed_ignored)

    @property
    def library_name(self) -> str:
        return PRIMITIVES[self.primitive]

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["rewards"] = self.rewards.to_json()
        d["prior_runs"] = list(self.prior_runs)
        d["speed_ignored"] = list(self.speed_ignored)
        return d

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrainingConfig:
        d = dict(data)
        d["sac"] = SACConfig(**d["sac"])
        d["rewards"] = RewardConfig.from_json(d["rewards"])
        d["prior_runs"] = tuple(d.get("prior_runs", ()))
        d.setdefault("noise_correlation_samples", 0.0)  # runs stored before it existed had white noise
        d.setdefault("symmetry", "none")  # and no gait symmetry
        d.setdefault("symmetric_noise", False)
        d.setdefault("validation_cycles", 0)  # nor validation cycles
        d.setdefault("n_step", 1)
        d.setdefault("tilt_constraint_rad", 0.0)  # stored before the constraint existed: none
        d.setdefault("tilt_multiplier_rate", 500.0)
        d.setdefault("displacement_constraint_m", 0.0)  # stored before it existed: none
        d.setdefault("speed_constraint_ratio", 0.0)  # nor this one
        d.setdefault("init_amplitude_rad", 0.1)  # and started from 0.1 rad
        d.setdefault("init_candidates", 1)
        d.setdefault("init_reflections", False)  # stored before they were counted: none
        d.setdefault("follow_images", False)  # nor followed while learning
        d.setdefault("critic_state", False)
        d.setdefault("replay_capacity", REPLAY_CAPACITY_DEFAULT)  # stored before it was per primitive
        d["speed_ignored"] = tuple(d.get("speed_ignored", ()))
        if d.get("area") is not None:
            d["area"] = tuple(d["area"])
        return cls(**d)


@dataclass(frozen=True)
class Progress:
    """What a progress bar shows. ``ret``: mean per-sample reward of the iteration so far;
    ``speed``: forward speed (m/s) or clockwise turn (rad/cycle) over its cycles at the train period;
    ``eval``: the test-period evaluation after an update, when the driver has an evaluator."""

    event: str
    samples: int
    iteration: int
    iterations: int
    cycles_in_iteration: int
    ret: float
    speed: float
    eval: dict[str, Any] | None = None


@dataclass
class _Active:
    tag: str
    noise: np.ndarray
    purpose: str
    iteration: int
    period_s: float
    cycle_id: int | None = None
    written: set[int] = field(default_factory=set)
    #: Handed out ahead, and the episode ended early before it (see TrainingSession.overrun).
    overrun: bool = False


def colored_noise(rng: np.random.Generator, n: int, correlation_samples: float) -> np.ndarray:
    """(n, ACT_DIM) standard-normal draws, correlated along the first axis as an AR(1) process with
    correlation time ``correlation_samples`` (0: independent). Every row is marginally N(0, I)."""
    e = rng.standard_normal((n, ACT_DIM))
    if correlation_samples <= 0:
        return e
    rho = math.exp(-1.0 / correlation_samples)
    out = np.empty_like(e)
    out[0] = e[0]
    k = math.sqrt(1.0 - rho * rho)
    for i in range(1, n):
        out[i] = rho * out[i - 1] + k * e[i]
    return out


def exploration_noise(rng: np.random.Generator, config: TrainingConfig, std: np.ndarray) -> np.ndarray:
    """One cycle's exploration noise (samples_per_cycle, ACT_DIM), rad: colored (:func:`colored_noise`)
    and scaled by the policy's spread ``std`` (ACT_DIM,); with ``symmetric_noise`` the second half
    of the cycle repeats the first on the legs opposite, as the gait symmetry has the mean do."""
    unit = colored_noise(rng, config.samples_per_cycle, config.correlation_samples)
    if config.symmetric_noise and config.gait_symmetry != "none":
        perm, sign = SYMMETRIES[config.gait_symmetry]
        half = config.samples_per_cycle // 2
        unit[half:] = unit[:half][:, perm] * sign
    return unit * std


def n_step_returns(rewards: np.ndarray, next_phase: np.ndarray, cycle: np.ndarray, n: int,
                   gamma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n-step transitions from one-step ones (N,), in the order stored (by cycle, then sample):
    for each, the discounted sum of its reward and the next ``n - 1`` rewards of the same cycle,
    the phase it then reaches, and the number of steps summed (fewer at the cycle's end, or where a
    reward is missing). Returns (rewards (N,), next phases (N,), steps (N,))."""
    count = len(rewards)
    total = np.where(np.isfinite(rewards), rewards, 0.0).astype(float)
    reach = next_phase.astype(float).copy()
    steps = np.ones(count)
    alive = np.isfinite(rewards)
    scale = 1.0
    for j in range(1, max(1, n)):
        scale *= gamma
        idx = np.arange(count) + j
        inside = idx < count
        same = np.zeros(count, bool)
        same[inside] = cycle[idx[inside]] == cycle[inside]
        ok = np.zeros(count, bool)
        ok[inside] = np.isfinite(rewards[idx[inside]])
        alive &= same & ok
        if not alive.any():
            break
        k = idx[alive]
        total[alive] += scale * rewards[k]
        reach[alive] = next_phase[k]
        steps[alive] += 1
    return total, reach, steps


@dataclass(frozen=True)
class Constraint:
    """A constraint on a figure the validation cycles measure, held by a Lagrange multiplier."""

    #: Its name in the learning curve (``<name>_multiplier``).
    name: str
    #: The :class:`TrainingConfig` field that sets it.
    option: str
    #: The validation figure it holds (an :class:`~daisyd.learning.evaluate.EvalResult` field).
    figure: str
    target: float
    #: How far the multiplier moves per unit of the figure past the target, per validation.
    rate: float
    #: The multiplier's least value: the charge acts from the first sample at this weight.
    floor: float = 0.0

    def multiplier(self, validations: Sequence[Mapping[str, Any] | None]) -> float:
        """The multiplier after ``validations`` (in order; None or without the figure: skipped):
        from ``floor``, ``max(floor, lambda + rate (figure - target))`` after each."""
        lam = self.floor
        for v in validations:
            value = None if v is None else v.get(self.figure)
            if value is not None and math.isfinite(float(value)):
                lam = max(self.floor, lam + self.rate * (float(value) - self.target))
        return lam


def cycle_net_speed(tr: TransitionArrays) -> np.ndarray:
    """Each transition's cycle's net planar speed (m/s, (N,)): the straight line from the cycle's
    start to the end of its last transition among ``tr``, over the time between; NaN where either
    end was not tracked. ``tr`` carries states and whole cycles."""
    assert tr.prev_state is not None and tr.next_state is not None
    out = np.full(len(tr), np.nan)
    if not len(tr):
        return out
    order = np.lexsort((tr.phase, tr.cycle))
    first = np.r_[0, np.flatnonzero(np.diff(tr.cycle[order])) + 1]
    last = np.r_[first[1:], len(tr)] - 1
    start, end = tr.prev_state[order[first]], tr.next_state[order[last]]
    seconds = end[:, 0] - start[:, 0]
    speed = np.hypot(end[:, 1] - start[:, 1], end[:, 2] - start[:, 2]) / np.where(seconds > 0, seconds, np.nan)
    speed[(start[:, 7] < 0.5) | (end[:, 7] < 0.5)] = np.nan
    out[order] = np.repeat(speed, last - first + 1)
    return out


def candidate_score(primitive: str, entry: Mapping[str, Any], image: str = "identity") -> float:
    """The validation score of an initial candidate's entry (``init:k``), or of its image under
    one of the body's symmetries (:data:`daisyd.robot.BODY_SYMMETRIES`); -inf for none."""
    if entry.get("score") is None:
        return -math.inf
    if image == "identity":
        return float(entry["score"])
    figures = figures_of(entry)
    return -math.inf if figures is None else validation_score(primitive, figures.reflected(image))


def initial_actor(config: TrainingConfig, k: int = 0) -> StateIndependentActor:
    """Initial policy draw ``k`` of ``config``'s run: 0 is the seed's own, the others are the
    candidates validated before learning starts (``init_candidates``)."""
    assert config.init_amplitude_rad is not None  # set by __post_init__
    rng = np.random.default_rng(config.seed if k == 0 else [config.seed, k])
    actor = make_actor(config.controller, rng, config.init_log_std, config.gait_symmetry, config.init_amplitude_rad)
    if config.init_gait is not None and k == config.candidates - 1:
        set_sinusoid(actor, SinusoidPrimitive.from_params(np.asarray(config.init_gait)))
    return actor


def turn_from_forward(forward: Primitive) -> tuple[float, ...]:
    """A turn to start from, made from a forward gait: the left legs walk it forward and each right
    leg plays the left leg opposite it (:data:`daisyd.robot.HALF_TURN_PERMUTATION`) half a cycle
    later, that is the walk backwards seen from the right side, so the two sides push the body round
    on the spot. Half-turn symmetric by construction (``q(t + 1/2) = q_P(t)``), with each side's
    stance timing as in the walk. Its mirror turns the other way; which way it turns is scored, as for
    every initial candidate, with its images (``init_reflections``)."""
    if not isinstance(forward, SinusoidPrimitive):
        raise ValueError(f"a turn is made from a sinusoid forward gait, not a {forward.kind} one")
    amplitude, phase, offset = forward.amplitude.copy(), forward.phase_offset.copy(), forward.offset.copy()
    for leg in robot.LEGS:
        if "right" in leg:
            for kind in robot.JOINT_KINDS:
                i = robot.joint_index(leg, kind)
                o = int(robot.HALF_TURN_PERMUTATION[i])
                amplitude[i], phase[i], offset[i] = amplitude[o], phase[o] + math.pi, offset[o]
    return tuple(float(v) for v in SinusoidPrimitive(amplitude, np.angle(np.exp(1j * phase)), offset).params)


def git_commit() -> str:
    """The commit daisyd's source is at, or "unknown"."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=5, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class TrainingSession:
    """See the module docstring."""

    def __init__(self, run_dir: str | os.PathLike[str], config: TrainingConfig | None = None,
                 on_progress: Callable[[Progress], None] | None = None,
                 evaluator: Callable[[Primitive], dict[str, Any]] | None = None):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        # One session per run directory: a second one would close the first one's open cycle.
        # The kernel drops the lock when the holder dies, so a killed run can be resumed at once.
        self._lock_fd = os.open(self.run_dir / "lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            raise ValueError(f"{self.run_dir} is in use by another training session") from None
        self.store = SampleStore(self.run_dir / "samples.sqlite")
        saved = self.store.get_meta("config")
        if saved is None:
            if config is None:
                raise ValueError(f"{self.run_dir} holds no training run and no configuration was given")
            self.store.set_meta("config", config.to_json())
        else:
            stored = TrainingConfig.from_json(saved)
            if config is not None and replace(config, iterations=stored.iterations) != stored:
                raise ValueError(f"{self.run_dir} holds a run with another configuration; use a new run directory")
            if config is not None and config.iterations != stored.iterations:
                self.store.set_meta("config", config.to_json())  # more (or fewer) iterations: fine
            config = config or stored
        self.config = config
        self._speed_scale = config.speed_scale
        self.on_progress = on_progress
        self.evaluator = evaluator
        self._lock = threading.RLock()
        self._stop = False
        torch.manual_seed(config.seed)
        self.actor = initial_actor(config, 0)
        critic_dim = CRITIC_DIM if config.critic_state else None
        self.sac = SAC(OBS_DIM, ACT_DIM, self.actor, config.sac, critic_obs_dim=critic_dim)
        self.iteration = 0
        self.wall_s = 0.0
        #: CPU seconds this run's processes spent (every thread: the simulator stepped in lockstep,
        #: the updates), over the run's whole life as ``wall_s``: its wall time on a core of its own.
        self.cpu_s = 0.0
        #: The iteration after whose validation the policy was last sent back or reflected (see
        #: rollback_fraction, follow_images).
        self._restored_after: int | None = None
        self._load_checkpoint()
        self.resumed_cycles = self.store.close_open_cycles(config.rewards)
        assert config.replay_capacity is not None  # set by __post_init__
        self.buffer = ReplayBuffer(OBS_DIM, ACT_DIM, capacity=config.replay_capacity, seed=config.seed,
                                   critic_obs_dim=critic_dim, n_costs=max(1, len(config.constraints)))
        self.prior_samples = 0
        for prior in config.prior_runs:
            other = SampleStore(Path(prior) / "samples.sqlite")
            try:
                self.prior_samples += self._add_to_buffer(other.transitions(relabel=config.rewards, purpose="train",
                                                                            states=self._needs_states))
            finally:
                other.close()
        self._loaded_upto = 0
        self._candidate_samples = 0
        self._add_candidates()  # resumed after the start was chosen
        self._load_new_transitions()
        self.cycles_in_iteration = self.store.count_complete_cycles(self.iteration)
        self.episode = self.store.max_episode() + 1
        self.episode_over = True
        #: Why the tracked-area rules (or a fall) ended the last episode early ("" if none did).
        self.episode_end_reason = ""
        self._episode_cycles = 0
        self._episode_start: RobotState | None = None
        #: The cycles handed out and not ended yet, oldest first, by tag (two at most: see next_request).
        self._out: dict[str, _Active] = {}
        self._counter = self.store.max_cycle()
        self._primitive = actor_primitive(self.actor)
        self._started, self._cpu_started = time.perf_counter(), time.process_time()
        #: Iterations in the last learning_curve.png drawn (-1: none yet).
        self._drawn_rows = -1
        # The iteration whose primitive is being validated (None: none), and its cycles so far.
        self._validating: int | None = None
        self._validation_records: list[CycleRecord] = []
        if config.validation_cycles and self.iteration >= 1:
            row = next((r for r in self.store.iterations() if r["iteration"] == self.iteration), None)
            if row is not None and "validation" not in row:
                self._validating = self.iteration  # killed while validating: validate again
            elif row is not None and self._restored_after != self.iteration:  # killed before the checkpoint
                if row["validation"].get("rolled_back_to"):
                    self._restore_actor(int(row["validation"]["rolled_back_to"]))
                if row["validation"].get("reflected_to"):
                    self._reflect_actor(str(row["validation"]["reflected_to"]))
        # The initial candidate being scored (None: none, or chosen already).
        self._candidate: int | None = None
        if self.iteration == 0 and config.candidates > 1:
            self._next_candidate()

    # -- state the driver reads ------------------------------------------------------------------------
    @property
    def samples(self) -> int:
        """Samples collected in this run (prior runs' data not counted)."""
        return self.store.count_samples()

    @property
    def update_due(self) -> bool:
        return (self.cycles_in_iteration >= self.config.cycles_per_iteration and self._validating is None
                and self.iteration < self.config.iterations)

    @property
    def validating(self) -> bool:
        """The cycles handed out are validation cycles of the last update's primitive."""
        return self._validating is not None

    @property
    def finished(self) -> bool:
        return self.iteration >= self.config.iterations and self._validating is None

    @property
    def stopped(self) -> bool:
        return self._stop

    @property
    def busy(self) -> bool:
        """A cycle handed out has not ended yet."""
        return bool(self._out)

    @property
    def in_flight(self) -> bool:
        """A cycle handed out has started (a sample of it is stored) and its end is not in yet."""
        return any(a.cycle_id is not None for a in list(self._out.values()))

    def overrun(self) -> list[str]:
        """Tags of the cycles handed out past the episode's end (ended early by the cycle before them:
        see the module docstring), oldest first."""
        with self._lock:
            return [t for t, a in self._out.items() if a.overrun]

    def forget_unstarted(self, tags: Sequence[str] | None = None) -> int:
        """Take back the cycles handed out (of ``tags``; default: all) that never started: no sample of
        them was stored, and none will be. Returns how many."""
        with self._lock:
            gone = [t for t, a in self._out.items() if a.cycle_id is None and (tags is None or t in tags)]
            for t in gone:
                del self._out[t]
            return len(gone)

    def close_unended(self) -> int:
        """Close the cycles out that started and whose ends never came (a driver that lost them: the
        loop's record of a cycle cut short did not arrive) on the samples they have, as a restart on the
        run directory would; the episode is over. Returns how many."""
        with self._lock:
            started = [t for t, a in self._out.items() if a.cycle_id is not None]
            for t in started:
                active = self._out.pop(t)
                assert active.cycle_id is not None
                self.store.close_cycle(active.cycle_id, None, False, self.config.rewards)
            if started:
                self._load_new_transitions()
                self.episode_over = True
            return len(started)

    def holds(self, tag: str) -> bool:
        """``tag`` is a cycle handed out that has not ended (nor been taken back)."""
        return tag in self._out

    @property
    def primitive(self) -> Primitive:
        """The current policy's mean: the primitive as trained so far."""
        return self._primitive

    def stop(self) -> None:
        """Hand out no more cycles (the cycle in progress still finishes and is stored)."""
        self._stop = True

    def start_episode(self) -> None:
        """Begin a new episode (after a simulator reset, or at once on hardware)."""
        with self._lock:
            self.episode_over = False
            self.episode_end_reason = ""
            self._episode_cycles = 0
            self._episode_start = None
            self.episode = max(self.episode, self.store.max_episode() + 1)

    # -- collecting ------------------------------------------------------------------------------------
    def end_episode(self, reason: str) -> None:
        """End the episode now (a driver's reason, e.g. a fault that stopped the robot): the next cycle
        starts a new one, after the driver's reset."""
        with self._lock:
            self.episode_over = True
            self.episode_end_reason = reason
            self._mark_overrun()

    def attach(self, loop: ControlLoop) -> None:
        """Listen to ``loop``'s ticks and cycles (needed for every sample to be stored as it comes)."""
        loop.tick_listeners.append(self.on_tick)
        loop.cycle_listeners.append(self.on_cycle)
        if self.config.speed_ignored:
            loop.speed_scale = self._speed_scale

    def next_request(self, ahead: bool = False) -> CycleRequest | None:
        """The next training cycle, or None (see the module docstring for why). ``ahead``: one may be
        out still (the next is queued while it plays), unless the cycles out end the iteration, the
        episode or the validation by their count."""
        # Checked before taking the lock: a loop's scheduler asks every idle tick, also while
        # update() holds the lock on another thread.
        if (self._stop or self.finished or self.update_due or self.episode_over or len(self._out) >= 1 + ahead
                or self._boundary_out()):
            return None
        with self._lock:
            if (self._stop or self.finished or self.update_due or self.episode_over
                    or len(self._out) >= 1 + ahead or self._boundary_out()):
                return None
            self._counter += 1
            c = self.config
            if self._validating is not None:
                active = _Active(f"{VALIDATE_TAG}{uuid.uuid4().hex[:12]}", np.zeros((c.samples_per_cycle, ACT_DIM)),
                                 "validate", self._validating, c.test_period_s)
            else:
                rng = np.random.default_rng([c.seed, self._counter])
                noise = exploration_noise(rng, c, actor_std(self.actor))
                active = _Active(f"{TRAIN_TAG}{uuid.uuid4().hex[:12]}", noise, "train", self.iteration, c.train_period_s)
            self._out[active.tag] = active
            return CycleRequest(c.library_name, self._primitive, active.period_s, c.samples_per_cycle, active.noise,
                                active.tag)

    def _boundary_out(self) -> bool:
        """The cycles out, once ended, make an update, an episode's end or a validation's end due:
        nothing more is handed out after them (the policy, the episode or the purpose changes). Reads
        only (checked before the lock too)."""
        n = len(self._out)
        if n == 0:
            return False
        c = self.config
        if self._validating is not None:  # an iteration's validation, or an initial candidate's
            return len(self._validation_records) + n >= c.validation_warmup_cycles + c.validation_cycles
        return self.cycles_in_iteration + n >= c.cycles_per_iteration or self._episode_cycles + n >= c.episode_cycles

    def _write_sample(self, active: _Active, k: int, phase: float, state: RobotState, action: np.ndarray,
                      target: np.ndarray) -> None:
        if active.cycle_id is None:
            if self._episode_start is None:
                self._episode_start = state
            active.cycle_id = self.store.begin_cycle(active.iteration, self.episode, self.config.library_name,
                                                     active.period_s, self._episode_start, state, active.purpose)
        if k not in active.written:
            self.store.add_sample(active.cycle_id, k, phase, state, action, target)
            active.written.add(k)

    def on_tick(self, telemetry: Telemetry) -> None:
        """Tick listener: commits the sample taken at this tick, if it took one of this session's."""
        # Fast path without the lock: the loop calls this every tick, also while update() runs on
        # another thread (no cycle is out then), and must never wait for it.
        sample = telemetry.sample
        if sample is None or telemetry.cycle_tag not in self._out:
            return
        with self._lock:
            active = self._out.get(telemetry.cycle_tag)
            if active is None:
                return
            self._write_sample(active, sample.index, sample.phase, sample.state, sample.action, sample.target)

    def on_ticks(self, pending: queue.SimpleQueue[Telemetry], wait: bool = True) -> bool:
        """Commit the ticks waiting on ``pending``, oldest first (:meth:`on_tick` each). ``wait`` False:
        only if no other thread is inside the session at this instant (else False: they wait there)."""
        if not self._lock.acquire(blocking=wait):
            return False
        try:
            while True:
                try:
                    telemetry = pending.get_nowait()
                except queue.Empty:
                    return True
                self.on_tick(telemetry)
        finally:
            self._lock.release()

    def on_cycle(self, record: CycleRecord) -> None:
        """Cycle listener: stores the cycle's transitions (fsynced) and advances the protocol."""
        if record.tag not in self._out:
            return  # not ours (the loop also plays other cycles); no lock taken
        with self._lock:
            active = self._out.pop(record.tag, None)
            if active is None:
                return
            for s in record.samples:
                self._write_sample(active, s.index, s.phase, s.state, s.action, s.target)
            if active.cycle_id is None:
                self.episode_over = True
                self._mark_overrun()
                return
            # Fsynced below, out of the lock: meanwhile the next cycle's samples can be committed.
            fell = self.store.close_cycle(active.cycle_id, record.end, record.complete, self.config.rewards,
                                          fsync=False)
            self._load_new_transitions()
            progress: Progress | None
            if active.overrun:
                progress = None  # stored, as every cycle played; the protocol counts it nowhere
            elif active.purpose == "validate":
                progress = self._validation_cycle(record, fell)
            else:
                if record.complete:
                    self.cycles_in_iteration += 1
                    self._episode_cycles += 1
                why = "fell" if fell else self._workspace_end(record)
                if why:
                    self.episode_end_reason = why
                if why or not record.complete or self._episode_cycles >= self.config.episode_cycles:
                    self.episode_over = True
                progress = self._progress("cycle")
            if self.episode_over:
                self._mark_overrun()
        self.store.fsync()
        if self.on_progress is not None and progress is not None:
            self.on_progress(progress)

    def _mark_overrun(self) -> None:
        """The episode is over: the cycles still out were handed out ahead, past an end that came early
        (lock held)."""
        for later in self._out.values():
            later.overrun = True

    def _workspace_end(self, record: CycleRecord) -> str:
        """Why the tracked-area rules end the episode after ``record`` ("" if they do not; only with
        an area)."""
        c = self.config
        area = c.workspace
        if area is None:
            return ""
        states = [s.state for s in record.samples] + ([record.end] if record.end is not None else [])
        if not states or not all(s.pose_valid for s in states):
            return "tracking lost"
        tilt = max(s.pose.tilt for s in states)
        if tilt > c.max_tilt_rad:
            return f"tilted {tilt:.2f} rad"
        end = states[-1].pose
        if near_edge(area, end, c.area_margin_m):
            return f"near the area's edge at ({end.x:.2f}, {end.y:.2f})"
        return ""

    def on_reset_cycle(self, record: CycleRecord) -> None:
        """Store a cycle of the reset gait (purpose "reset": kept, not learned from, not counted)."""
        with self._lock:
            cycle = self.store.begin_cycle(self.iteration, self.episode, record.name, record.period_s, record.start,
                                           record.start, "reset")
            for smp in record.samples:
                self.store.add_sample(cycle, smp.index, smp.phase, smp.state, smp.action, smp.target)
            self.store.close_cycle(cycle, record.end, record.complete, self.config.rewards)

    def ask_operator(self, reason: str) -> None:
        """Record that a person was asked to put the robot back (stored: the run's record of help)."""
        with self._lock:
            calls = self.operator_calls()
            calls.append({"samples": self.samples, "iteration": self.iteration, "reason": reason})
            self.store.set_meta("operator_calls", calls)

    def operator_calls(self) -> list[dict[str, Any]]:
        """Every time a person was asked to help, with the samples collected by then and why."""
        return list(self.store.get_meta("operator_calls") or [])

    def homing(self, read_state: Callable[[], RobotState | None]) -> Homing:
        """The reset walk between this run's episodes: to the centre of its area (the origin without
        one), done once the robot faces it with room ahead inside the area's margin."""
        c = self.config
        return Homing(home_pose(c.workspace), read_state=read_state, area=c.workspace,
                      margin_m=c.area_margin_m)

    @property
    def reset_samples(self) -> int:
        """Samples of the reset cycles stored in this run."""
        return self.store.count_samples(reset=True)

    def _validation_cycle(self, record: CycleRecord, fell: bool) -> Progress | None:
        """A validation cycle is in: score the iteration once all its cycles are (lock held)."""
        c = self.config
        if not record.complete:
            # Cut short (a stop, a fault): validate again from a fresh start; its samples are kept.
            self._validation_records = []
            self.episode_over = True
            return None
        self._validation_records.append(record)
        if not fell and len(self._validation_records) < c.validation_warmup_cycles + c.validation_cycles:
            return None
        figures = validation_figures(self._validation_records, c.validation_warmup_cycles, self._speed_scale)
        if figures is None and not fell:
            entry: dict[str, Any] = {"score": None, "note": "tracking lost during validation"}
        elif figures is None:
            entry = {"score": None, "falls": 1, "note": "fell during the warm-up"}
        else:
            score = validation_score(c.primitive, figures)
            entry = {**figures.to_json(), "score": round(score, 5) if math.isfinite(score) else None}
        entry["samples"] = self.samples
        self._validation_records = []
        self.episode_over = True
        if self._candidate is not None:
            self.store.set_meta(f"init:{self._candidate}", entry)
            self._next_candidate()
            return None
        assert self._validating is not None
        rows = {r["iteration"]: r for r in self.store.iterations()}
        row = rows.get(self._validating, {"iteration": self._validating})
        target = self._rollback_target(self._validating, entry["score"])
        image = self._better_image(entry) if target is None else None
        if target is not None:
            entry["rolled_back_to"] = target
        if image is not None:
            entry["reflected_to"] = image
        row["validation"] = entry
        self.store.add_iteration(self._validating, row)
        if target is not None:
            self._restore_actor(target)
        if image is not None:
            self._reflect_actor(image)
        if target is not None or image is not None:
            self._restored_after = self._validating
            self._save_checkpoint()
        self._validating = None
        self.write_curve()
        return self._progress("validation", row.get("eval"))

    def _candidate_actor(self, k: int, image: str = "identity") -> None:
        """Make the policy initial candidate ``k`` (:func:`initial_actor`), drawn afresh, played through
        ``image`` (one of :func:`~daisyd.learning.policies.distinct_images`)."""
        self.actor.load_state_dict(initial_actor(self.config, k).state_dict())
        if image != "identity":
            reflect_actor(self.actor, image)
        self.sac.snapshot_old_policy()
        self._primitive = actor_primitive(self.actor)

    def _next_candidate(self) -> None:
        """Validate the next initial candidate not scored yet, or start from the best one."""
        c = self.config
        scores = [self.store.get_meta(f"init:{k}") for k in range(c.candidates)]
        pending = [k for k, s in enumerate(scores) if s is None]
        if pending:
            self._candidate = pending[0]
            self._validating = 0
            self._candidate_actor(pending[0])
            return
        images = distinct_images(c.gait_symmetry) if c.init_reflections else ("identity",)
        values = np.array([[candidate_score(c.primitive, s, image) for image in images] for s in scores])
        chosen, image = np.unravel_index(int(np.argmax(values)), values.shape)  # the first of equals
        choice: dict[str, Any] = {"chosen": int(chosen), "scores": [s["score"] for s in scores]}
        if c.init_reflections:
            choice.update(image=images[image], image_scores={
                name: [None if not math.isfinite(v) else round(float(v), 5) for v in values[:, j]]
                for j, name in enumerate(images)})
        self.store.set_meta("init", choice)
        self._candidate = None
        self._validating = None
        self._candidate_actor(int(chosen), images[image])
        self._add_candidates()

    def _add_candidates(self) -> None:
        """With ``learn_from_candidates``: the initial candidates' cycles (validation cycles of
        iteration 0) into the replay, once the start is chosen, once."""
        if (self.config.learn_from_candidates and not self._candidate_samples
                and self.store.get_meta("init") is not None):
            self._candidate_samples = self._add_to_buffer(self.store.transitions(
                purpose="validate", iteration=0, states=self._needs_states))

    def _rollback_target(self, iteration: int, score: float | None) -> int | None:
        """The iteration to send the policy back to after ``iteration`` scored ``score``, or None."""
        c = self.config
        if c.rollback_fraction is None:
            return None
        rows = [r for r in self.store.iterations() if r["iteration"] != iteration]
        best, _ = select_iteration(rows, 0, c.primitive)
        if best == 0:
            return None  # nothing validated before
        best_score = float(next(r for r in rows if r["iteration"] == best)["validation"]["score"])
        margin = max(c.rollback_fraction * abs(best_score), c.rollback_min)
        return best if score is None or score < best_score - margin else None

    def _better_image(self, entry: Mapping[str, Any]) -> str | None:
        """The image of the policy just validated that scores above its own by more than
        ``reflection_margin`` from ``entry``'s figures (see ``follow_images``), or None."""
        c = self.config
        if not c.follow_images or entry.get("score") is None:
            return None
        images = [i for i in distinct_images(c.gait_symmetry) if i != "identity"]
        scores = [candidate_score(c.primitive, entry, image) for image in images]
        if not scores or max(scores) <= float(entry["score"]) + c.reflection_margin:
            return None
        return images[int(np.argmax(scores))]

    def _reflect_actor(self, image: str) -> None:
        """Play the policy through ``image`` from now on: the KL penalty's reference is the image
        and the policy's Adam moments start afresh (they belong to the joints it drove before)."""
        reflect_actor(self.actor, image)
        self._adopt_actor()

    def _restore_actor(self, iteration: int) -> None:
        """The policy as it was after ``iteration`` (its Adam moments start afresh)."""
        saved = self.store.get_meta(f"actor:{iteration}")
        if saved is None:
            raise ValueError(f"{self.run_dir} keeps no policy of iteration {iteration}")
        self.actor.load_state_dict({k: torch.tensor(v, dtype=torch.float32) for k, v in saved.items()})
        self._adopt_actor()

    def _adopt_actor(self) -> None:
        """Learning goes on from the policy the actor was just set to: the KL penalty's reference,
        fresh Adam moments, and the primitive played."""
        self.sac.snapshot_old_policy()
        self.sac.reset_actor_optimizer()
        self._primitive = actor_primitive(self.actor)

    # -- learning -------------------------------------------------------------------------------------
    def update(self, cancel: Callable[[], bool] | None = None) -> dict[str, Any] | None:
        """The iteration's SAC updates, its learning-curve row, and a checkpoint. Returns the row.

        ``cancel`` is asked before each gradient step (a stop requested from another thread): when
        it answers True, the steps taken are undone (the learner is as before them, as a run resumed
        from its checkpoint finds it), nothing is recorded and None is returned. The samples stay
        and the update is due again."""
        with self._lock:
            if not self.update_due:
                raise RuntimeError("no update is due: the iteration's cycles are not all in")
            c = self.config
            t0 = time.perf_counter()
            self.sac.snapshot_old_policy()
            torch.manual_seed(c.seed * 100_003 + self.iteration)
            self.buffer.rng = np.random.default_rng([c.seed, self.iteration, 7])
            info: dict[str, float] = {}
            multipliers = self.multipliers()
            self.buffer.cost_weight = np.array(list(multipliers.values()) or [0.0])
            before = copy.deepcopy(self.sac.state_dict()) if cancel is not None else None
            if len(self.buffer) >= self.sac.config.batch_size:
                for _ in range(c.updates):
                    if cancel is not None and cancel():
                        assert before is not None
                        self.sac.load_state_dict(before)
                        return None
                    info = self.sac.update(self.buffer.sample(self.sac.config.batch_size))
            update_s = time.perf_counter() - t0
            stats = self._iteration_stats(self.iteration)
            self.iteration += 1
            self._primitive = actor_primitive(self.actor)
            row: dict[str, Any] = {
                "iteration": self.iteration, "samples": self.samples, **stats,
                "alpha": round(self.sac.alpha, 5), "std_mean_rad": round(float(actor_std(self.actor).mean()), 5),
                "q_loss": round(info.get("q_loss", float("nan")), 5), "update_s": round(update_s, 2),
            }
            row.update({f"{name}_multiplier": round(lam, 3) for name, lam in multipliers.items()})
            self.store.set_meta(f"primitive:{self.iteration}",
                                {"kind": self._primitive.kind, "config": self._primitive.to_config()})
            if c.rollback_fraction is not None:
                self.store.set_meta(f"actor:{self.iteration}",
                                    {k: v.tolist() for k, v in self.actor.state_dict().items()})
            if self.evaluator is not None:
                row["eval"] = self.evaluator(self._primitive)
            now = time.perf_counter()
            cpu_now = time.process_time()
            self.wall_s += now - self._started
            self.cpu_s += cpu_now - self._cpu_started
            self._started, self._cpu_started = now, cpu_now
            row["wall_s"], row["cpu_s"] = round(self.wall_s, 1), round(self.cpu_s, 1)
            self.store.add_iteration(self.iteration, row)
            self._save_checkpoint()
            self.cycles_in_iteration = self.store.count_complete_cycles(self.iteration)
            if c.validation_cycles:
                self._validating = self.iteration
                self._validation_records = []
                self.episode_over = True
            self.write_curve()
            progress = self._progress("update", row.get("eval"))
        if self.on_progress is not None:
            self.on_progress(progress)
        return row

    def _iteration_stats(self, iteration: int) -> dict[str, float]:
        speeds, turns = [], []
        for _, start, end, period in self.store.cycle_rows(iteration):
            if end is not None and start.pose_valid and end.pose_valid:
                d = body_frame_delta(start.pose, end.pose)
                speeds.append(d[0] / period)
                turns.append(-d[2])
        tr = self.store.transitions()
        mine = tr.rewards[self._reward_name][np.isin(tr.cycle, [c for c, *_ in self.store.cycle_rows(iteration)])]
        mine = mine[np.isfinite(mine)]
        return {"return": round(float(mine.mean()), 5) if len(mine) else float("nan"),
                "train_speed_m_s": round(float(np.mean(speeds)), 4) if speeds else float("nan"),
                "train_turn_rad_per_cycle": round(float(np.mean(turns)), 4) if turns else float("nan")}

    @property
    def _reward_name(self) -> str:
        return "forward" if self.config.primitive == "forward" else "turn_right"

    def _add_to_buffer(self, tr: TransitionArrays) -> int:
        r = tr.rewards[self._reward_name]
        ok = np.isfinite(r)
        if ok.any():
            reward, next_phase, steps = n_step_returns(r, tr.next_phase, tr.cycle, self.config.n_step,
                                                       self.sac.config.gamma)
            critic: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
            if self.config.critic_state:
                assert tr.prev_state is not None and tr.state is not None and tr.next_state is not None
                critic = (critic_features(tr.phase[ok], tr.state[ok], tr.prev_state[ok]),
                          critic_features(tr.next_phase[ok], tr.next_state[ok], tr.state[ok]))
            columns = [n_step_returns(np.where(ok, self._cost(constraint, tr), np.nan), tr.next_phase, tr.cycle,
                                      self.config.n_step, self.sac.config.gamma)[0][ok]
                       for constraint in self.config.constraints]
            costs = np.stack(columns, axis=1) if columns else None
            self.buffer.add_many(phase_features(tr.phase[ok]), tr.action[ok].astype(np.float32), reward[ok],
                                 phase_features(next_phase[ok]), tr.done[ok], steps[ok], *critic, costs=costs)
        return int(ok.sum())

    def _cost(self, constraint: Constraint, tr: TransitionArrays) -> np.ndarray:
        """What each of ``tr``'s transitions is charged per unit of ``constraint``'s multiplier:
        its tilt past ``rewards.tilt_limit_rad`` at its end (rad), its cycle's net planar speed
        (m/s; 0 where the cycle's ends were not tracked), or its fastest joint's speed over its rating
        past :data:`SPEED_COST_FROM_RATIO` at its end."""
        assert tr.next_state is not None
        if constraint.name == "tilt":
            return tilt_excess_of(tr.next_state[:, 4], tr.next_state[:, 5], self.config.rewards.tilt_limit_rad)
        if constraint.name == "displacement":
            return np.nan_to_num(cycle_net_speed(tr), nan=0.0)
        if constraint.name == "speed":
            return np.maximum(robot.speed_ratios(tr.next_state[:, STATE_QD], self._speed_scale) - SPEED_COST_FROM_RATIO,
                              0.0)
        raise ValueError(f"unknown constraint {constraint.name!r}")

    @property
    def _needs_states(self) -> bool:
        return self.config.critic_state or bool(self.config.constraints)

    def multipliers(self) -> dict[str, float]:
        """Each constraint's multiplier for the next update, from the validations so far."""
        validations = [r.get("validation") for r in self.store.iterations()]
        return {c.name: c.multiplier(validations) for c in self.config.constraints}

    def _load_new_transitions(self) -> None:
        # Validation cycles are stored, not learned from: they are how the run is judged, and the
        # mean's noise-free samples are not the policy's (with them the same seeds learned slower).
        tr = self.store.transitions(after_cycle=self._loaded_upto, purpose="train", states=self._needs_states)
        self._add_to_buffer(tr)
        if len(tr):
            self._loaded_upto = int(tr.cycle.max())

    def _progress(self, event: str, ev: dict[str, Any] | None = None) -> Progress:
        rows = [] if event == "validation" else \
            list(self.store.cycle_rows(self.iteration if event == "cycle" else self.iteration - 1))
        speed = float("nan")
        vals = [body_frame_delta(s.pose, e.pose) for _, s, e, _ in rows if e is not None]
        if vals:
            if self.config.primitive == "forward":
                speed = float(np.mean([v[0] for v in vals])) / self.config.train_period_s
            else:
                speed = float(np.mean([-v[2] for v in vals]))
        ids = [r[0] for r in rows]
        tr = self.store.transitions(after_cycle=min(ids) - 1) if ids else None
        ret = float("nan")
        if tr is not None and len(tr):
            r = tr.rewards[self._reward_name][np.isin(tr.cycle, ids)]
            r = r[np.isfinite(r)]
            ret = float(r.mean()) if len(r) else ret
        return Progress(event, self.samples, self.iteration, self.config.iterations, self.cycles_in_iteration,
                        ret, speed, ev)

    # -- checkpoints and outputs ----------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def _save_checkpoint(self) -> None:
        buf = io.BytesIO()
        torch.save({"iteration": self.iteration, "sac": self.sac.state_dict(), "wall_s": self.wall_s,
                    "cpu_s": self.cpu_s,
                    "restored_after": self._restored_after}, buf)
        tmp = self.checkpoint_path.with_suffix(".pt.tmp")
        with open(tmp, "wb") as f:
            f.write(buf.getvalue())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.checkpoint_path)
        fsync_dir(self.run_dir)

    def _load_checkpoint(self) -> None:
        if not self.checkpoint_path.exists():
            return
        state = torch.load(self.checkpoint_path, weights_only=False)
        self.sac.load_state_dict(state["sac"])
        self.iteration = int(state["iteration"])
        self.wall_s = float(state.get("wall_s", 0.0))
        self.cpu_s = float(state.get("cpu_s", math.nan))  # not counted before it was kept: unknown
        self._restored_after = state.get("restored_after")

    def write_curve(self, draw: bool | None = None) -> None:
        """``learning_curve.csv`` in the run directory, from the iterations so far, and with ``draw``
        (default: once the run has finished) ``learning_curve.png``. Drawing takes matplotlib a few
        hundred milliseconds under the interpreter lock, which in the daemon is time taken from the
        threads that feed the robot (a 244 ms silence of the daemon, benchmarks/core/README.md), so a
        running session writes the table and draws when it finishes or closes."""
        rows = self.store.iterations()
        if not rows:
            return
        keys = ["iteration", "samples", "return", "train_speed_m_s", "train_turn_rad_per_cycle", "alpha",
                "std_mean_rad", "wall_s"]
        ev_keys = sorted({k for r in rows for k in (r.get("eval") or {})})
        out = io.StringIO()
        w = csv.writer(out)
        w.writerow(keys + [f"eval_{k}" for k in ev_keys])
        for r in rows:
            w.writerow([r.get(k) for k in keys] + [(r.get("eval") or {}).get(k) for k in ev_keys])
        atomic_write_text(self.run_dir / "learning_curve.csv", out.getvalue())
        if self.finished if draw is None else draw:
            plot_curve(rows, self.run_dir / "learning_curve.png", self.config.primitive)
            self._drawn_rows = len(rows)

    def selected_iteration(self) -> tuple[int, str]:
        """The iteration whose primitive the run keeps (1-based), and why."""
        if self.iteration < 1:
            raise ValueError(f"{self.run_dir} has no finished iteration")
        if not self.config.validation_cycles:
            return self.iteration, "last iteration (the run has no validation cycles)"
        return select_iteration(self.store.iterations(), self.iteration, self.config.primitive)

    def export_selected(self, library_dir: str | os.PathLike[str], command: str = "") -> tuple[int, int, str]:
        """Save the iteration :meth:`selected_iteration` chooses into the library (a new version);
        returns (version, iteration, why)."""
        chosen, why = self.selected_iteration()
        version = self.export_library(library_dir, command=command, iteration=chosen,
                                      extra_provenance={"selected_iteration": chosen, "selected_by": why})
        return version, chosen, why

    def primitive_at(self, iteration: int) -> Primitive:
        """The policy's mean as it was after ``iteration`` (1-based; every update keeps one)."""
        entry = self.store.get_meta(f"primitive:{iteration}")
        if entry is None:
            raise ValueError(f"{self.run_dir} keeps no primitive of iteration {iteration}")
        return PrimitiveLibrary.from_json({"format": LIBRARY_FORMAT, "primitives": {"p": entry}}).primitives["p"]

    def export_library(self, library_dir: str | os.PathLike[str], command: str = "",
                       extra_provenance: Mapping[str, Any] | None = None, iteration: int | None = None,
                       mirror_turn_left: bool = True) -> int:
        """Save the trained primitive (the latest, or that of ``iteration``) into the library at
        ``library_dir`` (a new version; other primitives kept), with turn left as the mirror of turn
        right (unless not ``mirror_turn_left``: the library's own turn left is kept, as a recovery keeps
        one made for a damaged robot) and stand as stand-still."""
        root = Path(library_dir)
        try:
            lib = PrimitiveLibrary.load(root)
        except (ValueError, FileNotFoundError):
            lib = PrimitiveLibrary()
        c = self.config
        prims = dict(lib.primitives)
        # Every sample of the run counts, also those after the kept iteration: choosing it took
        # every iteration's validation cycles.
        samples, iterations = self.samples, self.iteration
        if iteration is not None:
            prims[c.library_name] = self.primitive_at(iteration)
            iterations = iteration
        else:
            prims[c.library_name] = self._primitive
        ordered: dict[str, Primitive] = {}
        for name in (FORWARD, TURN_RIGHT):
            if name in prims:
                ordered[name] = prims[name]
        new = PrimitiveLibrary(ordered, dict(lib.sections), dict(lib.provenance))
        mirrored = TURN_RIGHT in ordered and (mirror_turn_left or TURN_LEFT not in prims)
        if mirrored:
            new.with_mirror(TURN_LEFT, TURN_RIGHT)
        elif TURN_LEFT in prims:
            new.primitives[TURN_LEFT] = prims[TURN_LEFT]
        new.primitives[STAND] = StandStill()
        for name, prim in prims.items():
            if name not in new.primitives:
                new.primitives[name] = prim
        new.sections["timing"] = {"train_period_s": c.train_period_s, "test_period_s": c.test_period_s}
        new.provenance[c.library_name] = {
            "command": command, "seed": c.seed, "commit": git_commit(), "samples": samples,
            "prior_samples": self.prior_samples, "iterations": iterations, "controller": c.controller,
            "method": "SAC with KL penalty (daisyd.learning)", "run_dir": str(self.run_dir),
            **(dict(extra_provenance) if extra_provenance else {}),
        }
        if mirrored:
            new.provenance[TURN_LEFT] = {"mirror_of": TURN_RIGHT}
        new.provenance[STAND] = {"kind": "holds the joints it starts from"}
        return new.save(root)

    def close(self) -> None:
        if self._lock_fd >= 0 and self._drawn_rows != len(self.store.iterations()):
            self.write_curve(draw=True)  # a run stopped before its end is drawn as far as it got
        self.store.close()
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1


def plot_curve(rows: list[dict[str, Any]], path: Path, primitive: str) -> None:
    """Return and test-period speed (or turn) against samples, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = [r["samples"] for r in rows]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5))
    a1.plot(samples, [r.get("return") for r in rows], marker=".")
    a1.set_xlabel("samples")
    a1.set_ylabel("mean reward per sample")
    a1.set_title(f"{primitive}: training return")
    evs = [r.get("eval") or {} for r in rows]
    if primitive == "forward":
        a2.plot(samples, [e.get("speed_m_s") for e in evs], marker=".", label="test speed (m/s)")
        a2.plot(samples, [r.get("train_speed_m_s") for r in rows], marker=".", label="train speed (m/s)")
        a2.axhline(0.3, ls="--", c="grey")
    else:
        a2.plot(samples, [-(e.get("heading_change_rad_per_cycle") or 0.0) for e in evs], marker=".",
                label="test turn (rad/cycle)")
        a2.plot(samples, [e.get("displacement_m_per_cycle") for e in evs], marker=".", label="test drift (m/cycle)")
        a2.axhline(0.5, ls="--", c="grey")
    a2.set_xlabel("samples")
    a2.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def run_lockstep(session: TrainingSession, backend: Backend | None = None,
                 operator: Callable[[str], None] | None = None, recorder: Recorder | None = None) -> TrainingSession:
    """Drive ``session`` to its end (or its stop) on ``backend`` in lockstep; by default a private
    :class:`~daisyd.sim.backend.PyBulletBackend`, reset at every episode end.

    With ``config.teleport`` off the backend is never reset: between episodes the reset gait walks the
    robot back to the area's centre (:func:`walk_home`), its cycles stored apart, and where it cannot
    (a fall, tracking lost, too far) ``operator(reason)`` is called, which must see that the robot
    stands at the start again (default: a simulator's :meth:`operator_place`, a person carrying it).
    With ``recorder`` (:class:`daisyd.recording.Recorder`) every tick and cycle goes to its outputs.
    """
    own = backend is None
    config = session.config
    if backend is None:
        from daisyd.sim.backend import PyBulletBackend

        area = config.workspace
        backend = PyBulletBackend(rate_hz=defaults.SIM_RATE_HZ, physics_hz=defaults.SIM_RATE_HZ, seed=config.seed,
                                  teleport=config.teleport, tracked_area=area)
    reset = getattr(backend, "reset", None) if config.teleport else None
    try:
        loop = ControlLoop(backend)
        session.attach(loop)
        if recorder is not None:
            recorder.attach(loop)
        backend.enable()
        while not session.finished and not session.stopped:
            if session.update_due:
                session.update()
                continue
            if session.episode_over:
                if reset is not None:
                    reset()
                elif not config.teleport:
                    walk_home(session, loop, operator)
                session.start_episode()
                continue
            request = session.next_request()
            if request is None:
                break
            loop.play(request)
    finally:
        backend.disable()
        if own:
            backend.close()
    return session


def walk_home(session: TrainingSession, loop: ControlLoop, operator: Callable[[str], None] | None = None,
              ) -> str:
    """Walk the robot back to the start of an episode with the reset gait (lockstep), storing the
    reset cycles in ``session``; where the gait cannot, ask ``operator`` (see :func:`run_lockstep`).
    Returns "" if the gait brought it back, else the reason the operator was asked."""
    homing = session.homing(loop.backend.read)
    home = homing.home
    request = homing(None)
    while request is not None:
        record = loop.play(request)
        session.on_reset_cycle(record)
        request = homing(record)
    if not homing.needs_operator:
        return ""
    reason = homing.needs_operator
    session.ask_operator(reason)
    if operator is not None:
        operator(reason)
    else:
        place = getattr(loop.backend, "operator_place", None)
        if not callable(place):
            raise RuntimeError(f"the robot needs a person to put it back ({reason}) and none was given")
        place(Pose(home[0], home[1], robot.stand_height(), yaw=home[2]))
    loop.hold_here()
    return reason
