"""``daisyd bench sim`` without and with ``--record``, for two trees of the source side by side in one run
(each run alternating: before off, before on, after off, after on), so that a change to the recorder is
measured against the code before it under the same load. Prints the medians and each tree's on / off ratio
(the median over the rounds of each round's ratio) as JSON.

    mkdir /tmp/before && git archive REV daisyd | tar -x -C /tmp/before
    .venv/bin/python benchmarks/recording/sim_side_by_side.py --before /tmp/before --rounds 6
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]


def bench(tree: Path, seconds: float, record: Path | None) -> tuple[float, float]:
    args = [sys.executable, "-m", "daisyd", "bench", "sim", "--seconds", str(seconds), "--json"]
    if record is not None:
        args += ["--record", str(record)]
    # -m finds the package in the working directory first: the tree's own daisyd.
    out = subprocess.run(args, capture_output=True, text=True, check=True, cwd=tree,
                         env={**os.environ, "PYTHONPATH": str(tree)})
    f = json.loads(out.stdout.strip().splitlines()[-1])
    return float(f["steps_per_s"]), float(f["cpu_steps_per_s"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--before", type=Path, required=True, help="a tree holding the daisyd package before")
    parser.add_argument("--after", type=Path, default=REPO, help="the tree after (default: this checkout)")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--sim-seconds", type=float, default=60.0)
    args = parser.parse_args()
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    runs: dict[str, list[tuple[float, float]]] = {f"{t}_{c}": [] for t in trees for c in ("off", "on")}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name, tree in trees.items():
                runs[f"{name}_off"].append(bench(tree, args.sim_seconds, None))
                runs[f"{name}_on"].append(bench(tree, args.sim_seconds, Path(tmp) / f"{name}{r}.mcap"))
            print(f"round {r + 1}: " + ", ".join(f"{k} {v[-1][0]:.0f}" for k, v in runs.items()) + " steps/s",
                  file=sys.stderr)
    summary: dict[str, Any] = {"rounds": args.rounds, "sim_seconds": args.sim_seconds}
    for name in trees:
        off, on = runs[f"{name}_off"], runs[f"{name}_on"]
        summary[name] = {
            "off": {"steps_per_s": statistics.median(x[0] for x in off),
                    "cpu_steps_per_s": statistics.median(x[1] for x in off)},
            "on": {"steps_per_s": statistics.median(x[0] for x in on),
                   "cpu_steps_per_s": statistics.median(x[1] for x in on)},
            "ratio": {"steps_per_s": round(statistics.median(b[0] / a[0] for a, b in zip(off, on, strict=True)), 3),
                      "cpu_steps_per_s": round(statistics.median(b[1] / a[1] for a, b in zip(off, on, strict=True)),
                                               3)}}
    print(json.dumps({**summary, "runs": runs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
