"""``daisyd goto X Y``: walk the simulated Daisy from the origin to (X, Y) with MPC over the library's primitives.

``--json`` prints ``{"reached", "state", "reason", "final_distance_m", "cycles", "path", "collisions",
"adapted"}`` (``collisions``: contacts begun between the robot and the ``--obstacle`` solids; ``adapted``:
per primitive the cycles that updated its coarse model, the fitted and adapted mean delta, the drift,
the spread; null with ``--no-adapt``; ``--save-adapted`` saves the adapted models as a new version of ``--library``,
nothing overwritten). The coarse models adapt to the floor walked on (every tracked
cycle updates its primitive's model: ``daisyd.planner.adapt``); the floor can have zones of their own
friction (``--friction-zone``) and a slope (``--slope-deg``). The run stops
at arrival, at the cycle cap ("gave_up"), when no sequence makes progress ("stuck") or when the robot
walks away while the plans predict progress ("diverging": the coarse models are wrong); any of these
exits 0. A library whose coarse models were not fitted on its primitives as they are now is refused
(exit 2: run ``daisyd fit``), and so is a goal inside a keep-out zone inflated by the body's clearance
(exit 2).

With ``--dead-joint NAME[:limp|locked]`` the simulated robot has that joint failed from the start, and
the run goes in three steps: the walk starts and stops at the tick the joint is found dead (within a
cycle; the event goes to stderr); recovery re-fits the coarse models on the damaged robot and re-trains
the primitives that no longer carry it, from the library's own, with the KL-constrained SAC, within
``--recovery-samples`` (``daisyd.planner.recovery``); then the robot walks on with the recovered library
from where the first walk stopped (its true pose, put down standing there), to the waypoints it had not
passed. That library is saved as a new version of ``--recover-into`` (default: a temporary directory,
removed at the end). ``--json`` then adds ``"damage"`` (the events, the recovery: samples per step and
what was re-trained, the first walk's outcome and ``continued_from``, the pose the walk went on from);
the other fields are those of the walk after recovery."""

from __future__ import annotations

import argparse
import functools
import json
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from daisyd import defaults
from daisyd.cliargs import (
    finite_float,
    non_negative_float,
    parsed_by,
    positive_float,
    positive_int,
    probability,
)
from daisyd.library import PrimitiveLibrary
from daisyd.obstacles import (
    DEFAULT_MARGIN_M,
    KeepOut,
    body_radius,
    parse_circle,
    parse_polygon,
)
from daisyd.planner.adapt import AdaptConfig
from daisyd.planner.coarse import CoarseModels
from daisyd.planner.goals import DEFAULT_TOLERANCE_M, parse_waypoints
from daisyd.planner.mpc import DEFAULT_PROGRESS_WEIGHT
from daisyd.planner.recovery import RecoveryConfig, recover
from daisyd.planner.runner import (
    CONTROLLERS,
    EpisodeResult,
    coarse_models_for,
    load_library,
    log_stderr,
    run_goal_episode,
)
from daisyd.recording import recording_to
from daisyd.sim.damage import DEAD_JOINT_MODES, parse_dead_joint
from daisyd.sim.floor import MAX_SLOPE_DEG, Floor, parse_friction_zone


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("goto", help="walk to a goal (through waypoints) in the simulator", description=__doc__)
    parser.add_argument("x", type=finite_float, metavar="X", help="goal x in the world frame (m)")
    parser.add_argument("y", type=finite_float, metavar="Y", help="goal y in the world frame (m)")
    parser.add_argument("--waypoints", metavar="x,y;x,y;...",
                        help="waypoints (m) to pass through, in order, before the goal")
    parser.add_argument("--library", help="library directory (default: the shipped library of --controller)")
    parser.add_argument("--controller", choices=CONTROLLERS, default=None,
                        help="primitive kind: picks the shipped library, or is checked against --library")
    parser.add_argument("--friction", type=positive_float, default=0.85, help="foot friction (default 0.85)")
    parser.add_argument("--tracking-noise", type=non_negative_float, default=0.0, metavar="METRES",
                        help="tracker noise: position std in m (heading std: the same number in rad)")
    parser.add_argument("--tracking-dropout", type=probability, default=0.0, metavar="P",
                        help="chance per second that tracking is lost (for 1 s each time)")
    parser.add_argument("--max-cycles", type=positive_int, default=200, help="give up after N cycles (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="simulator and tracker seed (default 0)")
    parser.add_argument("--horizon", type=positive_int, default=defaults.PLANNER_HORIZON,
                        help=f"planner horizon in cycles (default {defaults.PLANNER_HORIZON})")
    parser.add_argument("--tolerance", type=positive_float, default=DEFAULT_TOLERANCE_M, metavar="METRES",
                        help=f"arrival tolerance at each waypoint (default {DEFAULT_TOLERANCE_M})")
    parser.add_argument("--orientation-weight", type=non_negative_float, default=0.0, metavar="M_PER_RAD",
                        help="weight of the heading-to-goal term of the cost (the paper's hardware cost; default 0)")
    parser.add_argument("--progress-weight", type=non_negative_float, default=DEFAULT_PROGRESS_WEIGHT,
                        help="weight of the running distance term that breaks ties towards progress now "
                             f"(default {DEFAULT_PROGRESS_WEIGHT}; 0 = the paper's end-of-horizon cost alone)")
    parser.add_argument("--coarse-context", action="store_true",
                        help="predict each cycle from the deltas after the previous primitive (needs models "
                             "fitted by this daisyd)")
    parser.add_argument("--record", metavar="FILE.mcap",
                        help="record the run (state every tick, cycles, plans, outcome) into an MCAP file "
                             "(needs the record extra)")
    parser.add_argument("--obstacle", type=parsed_by(parse_circle), action="append", default=[], metavar="X,Y,R",
                        help="a round keep-out zone (m, world frame), built as a solid in the simulator; "
                             "repeatable (a negative first number: --obstacle=-1,2,0.3)")
    parser.add_argument("--obstacle-poly", type=parsed_by(parse_polygon), action="append", default=[], metavar="X1,Y1,X2,Y2,...",
                        help="a polygonal keep-out zone (at least 3 vertices, in order, simple); repeatable")
    parser.add_argument("--obstacle-margin", type=non_negative_float, default=DEFAULT_MARGIN_M, metavar="METRES",
                        help="clearance the planner keeps beyond the body radius "
                             f"({body_radius():.2f} m; default margin {DEFAULT_MARGIN_M})")
    parser.add_argument("--friction-zone", type=parsed_by(parse_friction_zone), action="append", default=[],
                        metavar="X0,Y0,X1,Y1,MU",
                        help="a rectangle of the floor (m, world frame) with foot friction MU; repeatable, the last "
                             "given holds where zones overlap (--friction-zone=-9,-9,-2,9,0.3 for a negative x0)")
    parser.add_argument("--slope-deg", type=finite_float, default=0.0, metavar="DEG",
                        help=f"the floor's slope, rising towards +x (negative: falling; at most {MAX_SLOPE_DEG:g})")
    parser.add_argument("--no-adapt", action="store_true",
                        help="keep the coarse models as fitted (default: every cycle walked updates its model)")
    parser.add_argument("--forgetting", type=_forgetting, default=AdaptConfig().forgetting, metavar="LAMBDA",
                        help="weight a cycle keeps per cycle after it in the adapted models (0 < LAMBDA <= 1; "
                             f"default {AdaptConfig().forgetting}: a window of about "
                             f"{AdaptConfig().window_cycles:g} cycles)")
    parser.add_argument("--save-adapted", action="store_true",
                        help="save the adapted coarse models as a new version of --library (the one walked with is "
                             "kept as it was)")
    parser.add_argument("--dead-joint", type=parsed_by(parse_dead_joint), default=None,
                        metavar=f"NAME[:{'|'.join(DEAD_JOINT_MODES)}]",
                        help="fail this joint from the start (limp by default): detect it, recover (re-fit, re-train "
                             "what no longer carries the robot), then walk on five legs")
    parser.add_argument("--recovery-samples", type=positive_int, default=RecoveryConfig().max_samples, metavar="N",
                        help=f"the most samples recovery may spend (default {RecoveryConfig().max_samples})")
    parser.add_argument("--recovery-iterations", type=positive_int, default=RecoveryConfig().max_iterations,
                        metavar="N", help="the most training iterations per re-trained primitive "
                                          f"(default {RecoveryConfig().max_iterations}; fewer if the budget is short)")
    parser.add_argument("--recover-into", metavar="DIR",
                        help="library directory the recovered library is saved into (default: a temporary one)")
    parser.add_argument("--json", action="store_true", help="print only the result as JSON")
    parser.set_defaults(func=_main)


def _forgetting(text: str) -> float:
    value = finite_float(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return value


def _recover(args: argparse.Namespace, library: PrimitiveLibrary, models: CoarseModels,
             walk: Callable[..., EpisodeResult],
             ) -> tuple[PrimitiveLibrary, CoarseModels, dict[str, Any], EpisodeResult]:
    """The first walk, stopped where the dead joint is found, and the recovery after it."""
    first = walk(library, models, stop_on_damage=True)
    for event in first.damage:
        log_stderr(f"dead joint: {event['message']} (t = {event['t']:.2f} s, cycle {first.cycles + 1})")
    if not first.damage:
        raise RuntimeError(f"the dead joint {args.dead_joint.name} was not detected in the first walk "
                           f"({first.cycles} cycles, {first.state})")
    config = RecoveryConfig(max_samples=args.recovery_samples, max_iterations=args.recovery_iterations,
                            seed=args.seed, friction=args.friction)
    with tempfile.TemporaryDirectory(prefix="daisyd-recover-") as work:
        out = args.recover_into or str(Path(work) / "library")
        recovered = recover(library, args.dead_joint, out, Path(work) / "runs", config, log=log_stderr)
    return recovered.library, recovered.models, {
        "events": first.damage, "detected_after_cycles": first.cycles, "first_walk": first.summary(),
        "recovery": recovered.summary(), "library": args.recover_into,
        "continued_from": [round(v, 4) for v in first.end_pose]}, first


def _main(args: argparse.Namespace) -> int:
    waypoints = parse_waypoints(args.waypoints) if args.waypoints is not None else []
    waypoints.append((args.x, args.y))
    obstacles = [*args.obstacle, *args.obstacle_poly]
    if obstacles:  # a goal inside a zone is refused before anything is loaded
        keep = KeepOut(obstacles, args.obstacle_margin)
        for i, point in enumerate(waypoints):
            keep.check_goal(point, (0.0, 0.0) if i == 0 else waypoints[i - 1])
    floor = Floor.of(args.friction_zone, args.slope_deg)
    if args.save_adapted and args.dead_joint is not None:
        raise ValueError("--save-adapted saves into --library, which --dead-joint does not walk with at the end: "
                         "give --recover-into instead")
    if args.save_adapted and (args.no_adapt or args.library is None):
        raise ValueError("--save-adapted needs --library (a library of your own, not the shipped one) and adaptation "
                         "(not --no-adapt)")
    library, _ = load_library(args.library, args.controller)
    damage: dict[str, Any] | None = None
    with recording_to(args.record, {"kind": "goal", "command": "daisyd " + " ".join(sys.argv[1:]),
                                    "waypoints": json.dumps(waypoints)}) as recorder:
        models = coarse_models_for(library, seed=args.seed, friction=args.friction, log=log_stderr)
        walk = functools.partial(run_goal_episode, waypoints=waypoints, friction=args.friction,
                                 tracking_noise_m=args.tracking_noise, tracking_dropout=args.tracking_dropout,
                                 max_cycles=args.max_cycles, seed=args.seed, horizon=args.horizon,
                                 tolerance_m=args.tolerance, orientation_weight=args.orientation_weight,
                                 progress_weight=args.progress_weight, context=args.coarse_context,
                                 recorder=recorder, obstacles=obstacles, obstacle_margin_m=args.obstacle_margin,
                                 floor=floor, adapt=None if args.no_adapt else AdaptConfig(args.forgetting),
                                 dead_joint=args.dead_joint)
        if args.dead_joint is None:
            result = walk(library, models)
        else:
            library, models, damage, first = _recover(args, library, models, walk)
            # On from where it stopped, to the waypoints it had not passed.
            result = walk(library, models, start_pose=first.end_pose,
                          waypoints=waypoints[min(first.waypoint_index, len(waypoints) - 1):])
    summary = result.summary()
    if damage is not None:
        summary["damage"] = damage
    if args.save_adapted and result.adapted_models is not None:
        from daisyd.planner.coarse import save_models

        library.provenance = {**library.provenance, "coarse_models": {
            "adapted_from_version": library.version, "command": "daisyd " + " ".join(sys.argv[1:]),
            "cycles": int(result.adapted.get("updates", 0)) if result.adapted else 0}}
        version = save_models(library, result.adapted_models, args.library)
        log_stderr(f"adapted coarse models saved as version {version} of {args.library}")
    if args.json:
        print(json.dumps(summary))
    else:
        if damage is not None:
            rec = damage["recovery"]
            print(f"{args.dead_joint.name} found dead after {damage['detected_after_cycles']} cycle(s) "
                  f"({damage['events'][0]['cause']}); recovered in {rec['samples']} samples "
                  f"(re-trained: {', '.join(rec['retrained']) or 'none'}); walking on from "
                  f"({damage['continued_from'][0]:.2f}, {damage['continued_from'][1]:.2f})")
        verdict = "reached" if result.reached else "did not reach"
        print(f"{verdict} ({args.x:g}, {args.y:g}) after {result.cycles} cycles; "
              f"final distance {result.final_distance_m:.3f} m"
              + (f"; {result.collisions} collision(s) with obstacles" if obstacles else ""))
        if not result.reached:
            print(f"stopped: {result.state.replace('_', ' ')}: {result.reason}")
    # A run that does not arrive (cap, stuck, diverging) is a result, not an error: exit 0 all the same.
    return 0
