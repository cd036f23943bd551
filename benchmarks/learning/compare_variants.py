"""Training settings compared over seeds: how many seeds each kept a primitive at the whole target, and
whether that share differs by more than chance.

Reads ``train_primitives.py`` result files (``--variant NAME FILE [FILE ...]``, one per setting, the
first the baseline; a file not named ``.json`` is read for the seed lines the script prints as each
run ends) and pipeline results (``results.json`` of ``daisyd experiment pipeline``: its
forward or turn stage, by ``--primitive``). Per seed: the kept figures at the test period and whether
they meet the target (``train_primitives.meets_target``, joint speeds under the overspeed trip
included). Per setting: seeds at the target, the worst seed's headline figure, and against the
baseline the one-sided p-value of Fisher's exact test that its share is no higher, over the seeds
both ran. A seed's whole learning process is redrawn by almost any change to training (the runs are
the same to the digit until the change first acts), so what a setting can move is the share of seeds
at the target, and five seeds tell 0.5 from 0.8 only about three times in four.

    .venv/bin/python benchmarks/learning/compare_variants.py --primitive forward \\
        --variant defaults results/pipeline/sinusoid_joint_speeds.json \\
                           results/pipeline/sinusoid_joint_speeds_heldout_30-34.json \\
        --variant floor3 results/variants/forward_speed_floor3_seeds024.json \\
                         results/variants/forward_speed_floor3_seeds13.json \\
                         results/pipeline/sinusoid_speed_floor3_heldout_30-34.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from train_primitives import headline, meets_target  # a sibling script: run this file as a script


def kept_figures(path: Path, primitive: str) -> dict[int, dict[str, Any]]:
    """Seed -> the kept primitive's test figures, from a train_primitives result or a pipeline's results.json."""
    text = path.read_text()
    if path.suffix != ".json":  # train_primitives.py's printed lines (a run still going, or a .jsonl)
        lines = [json.loads(line) for line in text.splitlines() if line.startswith('{"seed"')]
        return {int(r["seed"]): r["kept_eval"] for r in lines}
    data = json.loads(text)
    if "runs" in data:  # train_primitives.py
        return {int(r["seed"]): r["kept_eval"] for r in data["runs"]}
    if "seeds" in data and isinstance(data["seeds"], list):  # daisyd experiment pipeline
        return {int(s["seed"]): s[primitive] for s in data["seeds"]}
    raise ValueError(f"{path}: neither a train_primitives.py result nor a pipeline's results.json")


def fisher_one_sided(hits_a: int, n_a: int, hits_b: int, n_b: int) -> float:
    """P(B's hits >= hits_b) under the hypergeometric law with the margins fixed: the one-sided
    p-value of Fisher's exact test that B's share is no higher than A's."""
    total, hits = n_a + n_b, hits_a + hits_b
    denominator = math.comb(total, n_b)
    return sum(math.comb(hits, k) * math.comb(total - hits, n_b - k)
               for k in range(hits_b, min(hits, n_b) + 1)) / denominator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--primitive", choices=["forward", "turn"], default="forward")
    ap.add_argument("--variant", nargs="+", action="append", required=True, metavar="NAME FILE",
                    help="a setting's name and its result files (the first --variant is the baseline)")
    ap.add_argument("--json", action="store_true", help="print the comparison as JSON")
    args = ap.parse_args()
    variants: dict[str, dict[int, dict[str, Any]]] = {}
    for name, *files in args.variant:
        if not files:
            ap.error(f"--variant {name} names no result file")
        seeds: dict[int, dict[str, Any]] = {}
        for f in files:
            seeds.update(kept_figures(Path(f), args.primitive))
        variants[name] = seeds
    names = list(variants)
    every = sorted(set().union(*(set(v) for v in variants.values())))
    base = names[0]
    out: dict[str, Any] = {"primitive": args.primitive, "baseline": base, "seeds": every, "variants": {}}
    for name in names:
        runs = variants[name]
        met = {s: meets_target(args.primitive, e) for s, e in runs.items()}
        common = sorted(set(runs) & set(variants[base]))
        base_met = sum(meets_target(args.primitive, variants[base][s]) for s in common)
        here_met = sum(met[s] for s in common)
        worst = min(runs, key=lambda s: headline(args.primitive, runs[s]))
        out["variants"][name] = {
            "seeds": len(runs), "at_target": sum(met.values()),
            "missed": [s for s in sorted(runs) if not met[s]],
            "worst_seed": worst, "worst_headline": round(headline(args.primitive, runs[worst]), 4),
            "common_seeds": len(common),
            "p_no_higher_than_baseline": None if name == base or not common else
            round(fisher_one_sided(base_met, len(common), here_met, len(common)), 4),
            "per_seed": {s: {"headline": round(headline(args.primitive, runs[s]), 4), "met": met[s]}
                         for s in sorted(runs)},
        }
    if args.json:
        print(json.dumps(out, indent=1))
        return
    unit = "m/s" if args.primitive == "forward" else "rad/cycle"
    print(f"| seed | {' | '.join(names)} |")
    print("|---|" + "---|" * len(names))
    for s in every:
        cells = []
        for name in names:
            e, run = variants[name].get(s), out["variants"][name]["per_seed"].get(s)
            cells.append("" if e is None else f"{headline(args.primitive, e):.3f}" + ("" if run["met"] else " (miss)"))
        print(f"| {s} | {' | '.join(cells)} |")
    print()
    for name in names:
        v = out["variants"][name]
        p = v["p_no_higher_than_baseline"]
        print(f"{name}: at the target on {v['at_target']} of {v['seeds']} seeds; worst seed {v['worst_seed']} "
              f"({v['worst_headline']} {unit})" + ("" if p is None else
                                                   f"; p = {p} that it does no better than {base} "
                                                   f"(Fisher, one-sided, {v['common_seeds']} seeds)"))


if __name__ == "__main__":
    main()
