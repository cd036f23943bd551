"""``daisyd train forward|turn``: learn a primitive with KL-constrained SAC in the simulator and save
it into a primitive library.

The run lives in ``LIBRARY/runs/<primitive>_<controller>_seed<S>`` (or ``--run-dir``): started
again with the same arguments after any interruption, even SIGKILL, it resumes where it was.
Turn training also learns from every ``LIBRARY/runs/forward_*`` run's data, relabelled with the
turn reward (``--prior`` chooses other runs, ``--no-prior`` none). After each update the run plays the
policy's mean for a warm-up and ``--validation-cycles`` cycles at the test period and saves the
iteration those cycles choose (:func:`daisyd.learning.validation.select_iteration`: the most limits
met, then the speed or rate met, then the best score; never the test evaluation, which is reported
only).

``--json`` prints ``{"samples", "wall_s", "forward_speed_m_s"}`` (forward) or
``{"samples", "wall_s", "turn_rate_rad_per_cycle"}`` (turn: the clockwise turn per cycle, negative
when it turns the other way), both measured by ``daisyd eval`` at the test cycle period.
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from daisyd import defaults
from daisyd.cliargs import non_negative_int, positive_float, positive_int


def _override(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"reward override {text!r} must look like forward.w3=0.02")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        raise argparse.ArgumentTypeError(f"reward override value {value!r} is not JSON") from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="learn the forward or turn primitive with KL-constrained SAC (simulator)",
                       description=__doc__)
    p.add_argument("primitive", choices=["forward", "turn"])
    p.add_argument("--controller", choices=["sinusoid", "nn"], default="sinusoid")
    p.add_argument("--iterations", type=positive_int, default=50, help="iterations of 1,000 samples (default 50)")
    p.add_argument("--library", required=True, help="primitive library directory to save into")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print only a JSON summary on stdout")
    p.add_argument("--run-dir", help="run directory (default LIBRARY/runs/<primitive>_<controller>_seed<S>)")
    p.add_argument("--updates-per-iteration", type=int, default=None,
                   help="SAC gradient steps per iteration (default: 3 per sample collected, forward and turn alike)")
    p.add_argument("--kl-weight", type=float, default=None, help="weight of the KL penalty (0 = plain SAC)")
    p.add_argument("--symmetry", choices=["none", "mirror", "half_turn"], default=None,
                   help="gait symmetry the sinusoid is held to (default: mirror for forward, half_turn for turn; "
                        "none for the network)")
    p.add_argument("--episode-cycles", type=positive_int, default=5, help="cycles per episode (default 5)")
    p.add_argument("--train-period", type=positive_float, default=defaults.TRAIN_PERIOD_S,
                   help=f"cycle period while training, s (default {defaults.TRAIN_PERIOD_S})")
    p.add_argument("--test-period", type=positive_float, default=defaults.TEST_PERIOD_S,
                   help=f"cycle period for testing, s (default {defaults.TEST_PERIOD_S})")
    p.add_argument("--forward-preset", default="daisyd-forward",
                   help="reward preset of forward: daisyd-forward (default) or Table I's sim-forward, hw-forward")
    p.add_argument("--turn-preset", default="daisyd-turn",
                   help="reward preset of turn: daisyd-turn (default) or Table I's sim-turn, hw-turn")
    p.add_argument("--reward", type=_override, action="append", default=[], metavar="NAME.wK=JSON",
                   help="override a reward weight in daisyd's frame, e.g. forward.w3=0.02 (repeatable)")
    p.add_argument("--turn-per-cycle", type=float, default=1.0, help="desired clockwise turn per cycle, rad")
    p.add_argument("--turn-form", choices=["error", "rate", "cycle"], default="cycle",
                   help="turn reward's heading term: the cycle's mean clockwise rate paid to each of its samples "
                        "(default), each sample's own rate, or the error from the desired rate (the paper's)")
    p.add_argument("--prior", action="append", default=None, help="run directory whose data to reuse (repeatable)")
    p.add_argument("--no-prior", action="store_true", help="learn from this run's data only")
    p.add_argument("--eval-cycles", type=positive_int, default=10, help="test cycles after each iteration")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="record the run (state every tick, each cycle, the learning curve) into an MCAP file (needs "
                        "the record extra)")
    p.add_argument("--validation-cycles", type=non_negative_int, default=2,
                   help="cycles of the policy's mean played after each update (after a warm-up cycle) to choose "
                        "the iteration the run keeps; counted in the samples (default 2; 0: keep the last)")
    p.add_argument("--area", type=_area, default=None, metavar="X0,Y0,X1,Y1",
                   help="the tracked area (m): an episode ends near its edge, on a tilt or when tracking is lost")
    p.add_argument("--area-margin", type=positive_float, default=0.5,
                   help="distance (m) from the area's edge at which an episode ends (default 0.5)")
    p.add_argument("--no-teleport", action="store_true",
                   help="the simulator behaves as hardware: nothing puts the robot back between episodes; the reset "
                        "gait walks it to the area's centre, and a person (here: the simulator, counted) helps "
                        "where it cannot")
    p.set_defaults(func=_main)


def _area(text: str) -> Any:
    from daisyd.workspace import Area

    try:
        a = Area.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return (a.x_min, a.y_min, a.x_max, a.y_max)


def _main(args: argparse.Namespace) -> int:
    import torch

    from daisyd.learning.evaluate import evaluate_primitive
    from daisyd.learning.rewards import RewardConfig
    from daisyd.learning.train import Progress, TrainingConfig, default_sac_config
    from daisyd.learning.trainer import default_run_dir, forward_runs, train_primitive

    torch.set_num_threads(1)
    library = Path(args.library)
    if args.no_prior:
        prior: list[str] = []
    elif args.prior is not None:
        prior = [str(Path(d).resolve()) for d in args.prior]
        for d in prior:
            if not (Path(d) / "samples.sqlite").exists():
                raise ValueError(f"prior run {d} has no samples.sqlite")
    elif args.primitive == "turn":
        prior = list(forward_runs(library))
    else:
        prior = []
    sac = default_sac_config(args.primitive)
    if args.kl_weight is not None:
        sac = replace(sac, kl_weight=args.kl_weight)
    rewards = RewardConfig.from_presets(args.forward_preset, args.turn_preset, dict(args.reward), args.turn_per_cycle,
                                        args.turn_form)
    config = TrainingConfig(primitive=args.primitive, controller=args.controller, iterations=args.iterations,
                            seed=args.seed, train_period_s=args.train_period, test_period_s=args.test_period,
                            episode_cycles=args.episode_cycles, updates_per_iteration=args.updates_per_iteration,
                            symmetry=args.symmetry, sac=sac, rewards=rewards, prior_runs=tuple(prior),
                            validation_cycles=args.validation_cycles, area=args.area, area_margin_m=args.area_margin,
                            teleport=not args.no_teleport)
    if args.no_teleport and args.area is None:
        raise ValueError("--no-teleport needs --area X0,Y0,X1,Y1: the area the robot is walked back into")
    run_dir = Path(args.run_dir) if args.run_dir else default_run_dir(library, config)
    if (run_dir / "samples.sqlite").exists():
        # A resumed run keeps the prior data it started with.
        from daisyd.learning.storage import SampleStore

        store = SampleStore(run_dir / "samples.sqlite")
        saved = store.get_meta("config")
        store.close()
        if saved is not None and args.prior is None and not args.no_prior:
            config = replace(config, prior_runs=tuple(saved.get("prior_runs", ())))

    from tqdm import tqdm

    per_iteration = config.cycles_per_iteration * config.samples_per_cycle
    bar = tqdm(total=config.iterations * per_iteration, unit="sample", file=sys.stderr, dynamic_ncols=True,
               desc=f"train {args.primitive}")
    unit = "m/s" if args.primitive == "forward" else "rad/cycle"

    def progress(p: Progress) -> None:
        bar.n = min(p.iteration * per_iteration + p.cycles_in_iteration * config.samples_per_cycle, bar.total)
        post = {"samples": p.samples, "iter": f"{p.iteration}/{p.iterations}", "return": f"{p.ret:.3f}",
                "speed": f"{p.speed:.3f} {unit}"}
        if p.eval:
            post["test"] = (f"{p.eval['speed_m_s']:.3f} m/s" if args.primitive == "forward"
                            else f"{-p.eval['heading_change_rad_per_cycle']:.3f} rad/cycle")
        bar.set_postfix(post, refresh=True)

    def evaluator(primitive: Any) -> dict[str, Any]:
        return evaluate_primitive(primitive, config.test_period_s, cycles=args.eval_cycles, seed=args.seed).to_json()

    def on_session(session: Any) -> None:
        signal.signal(signal.SIGTERM, lambda *_: session.stop())
        bar.n = min(session.iteration * per_iteration + session.cycles_in_iteration * config.samples_per_cycle,
                    bar.total)
        bar.refresh()

    previous = signal.getsignal(signal.SIGTERM)
    command = "daisyd " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    from daisyd.recording import recording_to

    try:
        with recording_to(args.record, {"kind": "train", "command": command, "run_dir": str(run_dir)}) as recorder:
            result = train_primitive(library, config, run_dir=run_dir, command=command, on_progress=progress,
                                     evaluator=evaluator, on_session=on_session, recorder=recorder)
    finally:
        signal.signal(signal.SIGTERM, previous)
        bar.close()
    if not result.finished:
        print(f"daisyd train: stopped at {result.samples} samples; run again to resume", file=sys.stderr)
        return 1
    final = result.final_eval
    samples = result.samples
    summary: dict[str, Any] = {"samples": samples, "wall_s": round(result.wall_s, 1)}
    if not config.teleport:
        summary["reset_samples"] = result.reset_samples
        summary["operator_calls"] = len(result.operator_calls)
    if args.primitive == "forward":
        summary["forward_speed_m_s"] = round(final["speed_m_s"], 4)
    else:
        summary["turn_rate_rad_per_cycle"] = round(-final["heading_change_rad_per_cycle"], 4)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"trained {config.library_name} ({args.controller}) in {samples} samples, {summary['wall_s']} s; "
              f"kept iteration {result.exported_iteration} ({result.selected_by}); "
              f"saved library version {result.version} in {library}")
        print(f"test at {config.test_period_s} s per cycle: {json.dumps(final)}")
        print(f"learning curve: {run_dir / 'learning_curve.png'}")
    return 0
