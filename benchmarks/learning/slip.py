"""Do the learned forward primitives slide? Foot slip of the forward primitive of each given library
(and of the hand-written tripod gait, for scale) at the test cycle period, in the simulator.

    .venv/bin/python benchmarks/learning/slip.py sinusoid=/tmp/deflib nn=/tmp/bench_nn/seed0 \
        --out benchmarks/learning/results/slip.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from daisyd.gaits import tripod_forward
from daisyd.learning.evaluate import evaluate_primitive, measure_slip
from daisyd.library import FORWARD, PrimitiveLibrary
from daisyd.primitives import Primitive


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("libraries", nargs="+", metavar="LABEL=DIR")
    ap.add_argument("--period", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    prims: dict[str, Primitive] = {"hand-written tripod (reference)": tripod_forward()}
    for item in args.libraries:
        label, _, directory = item.partition("=")
        prims[label] = PrimitiveLibrary.load(directory)[FORWARD]
    rows = []
    for label, prim in prims.items():
        slip = measure_slip(prim, args.period, cycles=5)
        ev = evaluate_primitive(prim, args.period, cycles=10)
        row = {"primitive": label, **slip.to_json(),
               "slip_per_metre_walked": round(slip.slip_m_per_cycle / max(abs(slip.speed_m_s) * args.period, 1e-6), 2),
               "eval": ev.to_json()}
        print(json.dumps(row), flush=True)
        rows.append(row)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
