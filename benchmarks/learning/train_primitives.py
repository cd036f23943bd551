"""Learning curves of the forward or turn primitive over several seeds, in the simulator.

Runs ``daisyd train`` in-process (the same :class:`~daisyd.learning.train.TrainingSession`, the same
defaults) once per seed, one run at a time with one torch thread. After every iteration the
primitive is evaluated at the test cycle period over 10 cycles after a warm-up cycle (``daisyd eval``'s
figures). Writes, under ``--out``: ``<primitive>_<controller>.json`` (every iteration of every seed,
the fewest samples at which the target holds, wall time per 1,000 samples) and a PNG of the curves.

Targets: forward >= 0.3 m/s, lateral drift < 10 %, tilt < 0.15 rad, no falls; turn >= 0.5 rad per
cycle with < 0.05 m per cycle of body motion, no falls; both with every joint under the overspeed trip.

    .venv/bin/python benchmarks/learning/train_primitives.py forward --seeds 0 1 2 --iterations 20
    .venv/bin/python benchmarks/learning/train_primitives.py turn --seeds 0 1 2 --iterations 15 \
        --prior-library /tmp/bench_lib   # turn learns from that library's forward runs, as the paper
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from daisyd.learning.evaluate import evaluate_primitive
from daisyd.learning.rewards import FORWARD_FORMS, RewardConfig
from daisyd.learning.train import TrainingConfig, default_sac_config, turn_from_forward
from daisyd.learning.trainer import train_primitive
from daisyd.library import PrimitiveLibrary
from daisyd.safety import OVERSPEED_FACTOR


def meets_target(primitive: str, e: dict[str, Any]) -> bool:
    """Whether test figures ``e`` meet the primitive's whole target, joint speeds under the hardware's
    overspeed trip included (figures stored before the peak was measured: not counted)."""
    joints = not float(e.get("peak_speed_ratio", 0.0)) >= OVERSPEED_FACTOR
    if primitive == "forward":
        return bool(e["speed_m_s"] >= 0.3 and e["lateral_drift_ratio"] < 0.1 and e["max_tilt_rad"] < 0.15
                    and e["falls"] == 0 and joints)
    return bool(-e["heading_change_rad_per_cycle"] >= 0.5 and e["displacement_m_per_cycle"] < 0.05
                and e["falls"] == 0 and joints)


def headline(primitive: str, e: dict[str, Any]) -> float:
    """The target's main figure: forward speed (m/s) or clockwise turn (rad per cycle)."""
    return float(e["speed_m_s"]) if primitive == "forward" else float(-e["heading_change_rad_per_cycle"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("primitive", choices=["forward", "turn"])
    ap.add_argument("--controller", choices=["sinusoid", "nn"], default="sinusoid")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--kl-weight", type=float, default=None)
    ap.add_argument("--work", type=Path, default=Path("/tmp/daisyd_bench_learning"),
                    help="where the runs go (a library directory per seed)")
    ap.add_argument("--prior-library", type=Path, default=None,
                    help="turn: reuse the forward runs of <this>/seed<S>/runs (default: --work)")
    ap.add_argument("--reward", action="append", default=[], metavar="NAME.wK=JSON",
                    help="reward weight override, as daisyd train --reward (repeatable)")
    ap.add_argument("--turn-form", choices=["error", "rate", "cycle"], default="cycle",
                    help="the turn reward's heading term (daisyd.learning.rewards.RewardConfig.turn_form)")
    ap.add_argument("--forward-form", choices=list(FORWARD_FORMS), default=RewardConfig.forward_form,
                    help="forward's motion terms (daisyd.learning.rewards.RewardConfig.forward_form)")
    ap.add_argument("--forward-cycle-share", type=float, default=RewardConfig.forward_cycle_share,
                    help="the mixed forward form's share of the cycle's net speed (RewardConfig.forward_cycle_share)")
    ap.add_argument("--tilt-limit-weight", type=float, default=None,
                    help="reward cost per rad of tilt past RewardConfig.tilt_limit_rad, for both primitives "
                         "(default: the config's, RewardConfig.tilt_limit_weight and turn_tilt_limit_weight)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON",
                    help="a TrainingConfig field (or sac.FIELD) for every run, e.g. noise_correlation_samples=8")
    ap.add_argument("--turn-from-forward", action="store_true",
                    help="turn: one more initial candidate made from the forward gait of the prior library's "
                         "current version (TrainingConfig.init_gait, daisyd.learning.train.turn_from_forward)")
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sac = default_sac_config(args.primitive)
    if args.kl_weight is not None:
        sac = replace(sac, kl_weight=args.kl_weight)
    results: list[dict[str, Any]] = []
    for seed in args.seeds:
        lib = args.work / f"seed{seed}"
        run_dir = lib / "runs" / f"{args.primitive}_{args.controller}_seed{seed}"
        prior: tuple[str, ...] = ()
        if args.primitive == "turn":
            base = (args.prior_library or args.work) / f"seed{seed}" / "runs"
            prior = tuple(sorted(str(d) for d in base.glob("forward_*") if (d / "samples.sqlite").exists()))
        overrides = {k: json.loads(v) for k, _, v in (o.partition("=") for o in args.reward)}
        fields = {k: json.loads(v) for k, _, v in (o.partition("=") for o in args.set)}
        if args.turn_from_forward:
            fields["init_gait"] = turn_from_forward(
                PrimitiveLibrary.load((args.prior_library or args.work) / f"seed{seed}")["forward"])
        run_sac = replace(sac, **{k[4:]: v for k, v in fields.items() if k.startswith("sac.")})
        config = TrainingConfig(primitive=args.primitive, controller=args.controller, iterations=args.iterations,
                                seed=seed, sac=run_sac, prior_runs=prior,
                                rewards=RewardConfig.from_presets(overrides=overrides, turn_form=args.turn_form,
                                                                  forward_form=args.forward_form,
                                                                  tilt_limit_weight=args.tilt_limit_weight,
                                                                  turn_tilt_limit_weight=args.tilt_limit_weight,
                                                                  forward_cycle_share=args.forward_cycle_share),
                                **{k: v for k, v in fields.items() if not k.startswith("sac.")})
        # The test evaluation after each iteration is for the curve only: the run keeps the
        # iteration its own validation cycles chose (TrainingSession.selected_iteration).
        out = train_primitive(lib, config, run_dir=run_dir,
                              command=f"benchmarks/learning/train_primitives.py {args.primitive} seed {seed}",
                              evaluator=lambda p: evaluate_primitive(p, 1.0, 10).to_json())
        rows = out.curve
        wall = out.wall_s
        first = next((r["samples"] for r in rows if meets_target(args.primitive, r["eval"])), None)
        best = max(headline(args.primitive, r["eval"]) for r in rows)
        kept = headline(args.primitive, out.final_eval)
        res = {"seed": seed, "config": config.to_json(), "samples": out.samples, "prior_samples": out.prior_samples,
               "exported_iteration": out.exported_iteration, "exported_because": out.selected_by,
               "kept_eval": out.final_eval, "kept_meets_target": meets_target(args.primitive, out.final_eval),
               "best_test_headline": best, "kept_over_best": round(kept / best, 3) if best > 0 else None,
               "wall_s": round(wall, 1), "wall_s_per_1000_samples": round(1000 * wall / max(out.samples, 1), 1),
               "first_samples_at_target": first, "final_eval": rows[-1]["eval"] if rows else None,
               "curve": [{"samples": r["samples"], "return": r["return"], **r["eval"],
                          **{f"validation_{k}": v for k, v in (r.get("validation") or {}).items()}} for r in rows]}
        if config.area is not None:
            res.update(workspace_figures(run_dir, config, out))
        print(json.dumps({k: v for k, v in res.items() if k != "curve"}), flush=True)
        results.append(res)
    firsts = [r["first_samples_at_target"] for r in results]
    summary = {"primitive": args.primitive, "controller": args.controller, "seeds": args.seeds,
               "reward_overrides": args.reward, "config": results[0].get("config"),
               "iterations": args.iterations, "seeds_kept_at_target": sum(r["kept_meets_target"] for r in results),
               "worst_kept_headline": min(headline(args.primitive, r["kept_eval"]) for r in results),
               "worst_kept_over_best": min((r["kept_over_best"] for r in results if r["kept_over_best"] is not None),
                                           default=None),
               "seeds_at_target": sum(f is not None for f in firsts),
               "fewest_samples_at_target": min((f for f in firsts if f is not None), default=None),
               "median_wall_s_per_1000_samples": float(np.median([r["wall_s_per_1000_samples"] for r in results]))}
    print(json.dumps(summary))
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"{args.primitive}_{args.controller}{args.tag}"
    (args.out / f"{stem}.json").write_text(json.dumps({"summary": summary, "runs": results}, indent=1) + "\n")
    plot(results, args.primitive, args.out / f"{stem}.png")


def workspace_figures(run_dir: Path, config: TrainingConfig, out: Any) -> dict[str, Any]:
    """For a run inside a tracked area: whether any stored state was outside it (or untracked), the
    share of robot time the reset gait took, and when the operator was asked to help."""
    from daisyd.learning.storage import SampleStore, blob_to_state

    area = config.workspace
    assert area is not None
    store = SampleStore(run_dir / "samples.sqlite")
    try:
        rows = store.db.execute("SELECT s.state, c.purpose FROM samples s JOIN cycles c ON c.id = s.cycle").fetchall()
        seconds = dict(store.db.execute("SELECT purpose, SUM(period_s) FROM cycles GROUP BY purpose").fetchall())
    finally:
        store.close()
    states = [blob_to_state(b) for b, _ in rows]
    outside = sum(1 for st in states if not st.pose_valid or not area.contains(st.pose.x, st.pose.y))
    edge = min(area.edge_distance(st.pose.x, st.pose.y) for st in states if st.pose_valid)
    total = sum(seconds.values())
    per_iteration = config.cycles_per_iteration * config.samples_per_cycle
    return {"area": list(config.area or ()), "teleport": config.teleport, "states_stored": len(states),
            "states_outside_or_untracked": outside, "closest_to_edge_m": round(edge, 3),
            "reset_samples": out.reset_samples, "reset_time_share": round(seconds.get("reset", 0.0) / total, 3),
            "operator_calls": out.operator_calls,
            "operator_calls_after_iteration_3": sum(1 for c in out.operator_calls
                                                    if c["samples"] > 3 * per_iteration)}


def plot(results: list[dict[str, Any]], primitive: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for r in results:
        s = [c["samples"] for c in r["curve"]]
        if primitive == "forward":
            ax[0].plot(s, [c["speed_m_s"] for c in r["curve"]], marker=".", label=f"seed {r['seed']}")
            ax[1].plot(s, [min(c["lateral_drift_ratio"], 1.0) if math.isfinite(c["lateral_drift_ratio"]) else 1.0
                           for c in r["curve"]], marker=".")
        else:
            ax[0].plot(s, [-c["heading_change_rad_per_cycle"] for c in r["curve"]], marker=".", label=f"seed {r['seed']}")
            ax[1].plot(s, [c["displacement_m_per_cycle"] for c in r["curve"]], marker=".")
    if primitive == "forward":
        ax[0].set_ylabel("test speed (m/s), 1 s cycle")
        ax[0].axhline(0.3, ls="--", c="grey")
        ax[1].set_ylabel("lateral drift / distance (clipped at 1)")
        ax[1].axhline(0.1, ls="--", c="grey")
    else:
        ax[0].set_ylabel("clockwise turn (rad/cycle), 1 s cycle")
        ax[0].axhline(0.5, ls="--", c="grey")
        ax[1].set_ylabel("body motion (m/cycle)")
        ax[1].axhline(0.05, ls="--", c="grey")
    for a in ax:
        a.set_xlabel("samples")
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
