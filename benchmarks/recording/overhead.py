"""Recording's overhead, side by side in one run: ``daisyd bench ws --json`` with the daemon's run recordings off
and on, and ``daisyd bench sim --json`` without and with ``--record``, alternating (off, on, off, on, ...) so that
the machine's load falls on both alike. Prints each run's figures and the ratios (on / off) of the medians as JSON.

    .venv/bin/python benchmarks/recording/overhead.py --rounds 3 --ws-seconds 20 --sim-seconds 10
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

WS_KEYS = ("loop_p50_period_error_ms", "loop_p99_period_error_ms", "loop_max_period_error_ms", "rest_p99_ms",
           "readers_min_rate_hz")
SIM_KEYS = ("steps_per_s", "cpu_steps_per_s")


def daisyd(*args: str) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-m", "daisyd", *args, "--json"], capture_output=True, text=True, check=True)
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--ws-seconds", type=float, default=20.0)
    parser.add_argument("--sim-seconds", type=float, default=10.0)
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--only", choices=("ws", "sim"), default=None, help="run one of the two benchmarks")
    args = parser.parse_args()
    runs: dict[str, list[dict[str, Any]]] = {"ws_off": [], "ws_on": [], "sim_off": [], "sim_on": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            if args.only != "sim":
                ws = ["bench", "ws", "--seconds", str(args.ws_seconds), "--clients", str(args.clients)]
                runs["ws_off"].append(daisyd(*ws))
                runs["ws_on"].append(daisyd(*ws, "--record-runs"))
                print(f"round {r + 1}: ws p99 {runs['ws_off'][-1]['loop_p99_period_error_ms']} / "
                      f"{runs['ws_on'][-1]['loop_p99_period_error_ms']} ms (off / on)", file=sys.stderr)
            if args.only != "ws":
                sim = ["bench", "sim", "--seconds", str(args.sim_seconds)]
                runs["sim_off"].append(daisyd(*sim))
                runs["sim_on"].append(daisyd(*sim, "--record", str(Path(tmp) / f"sim{r}.mcap")))
                print(f"round {r + 1}: sim {runs['sim_off'][-1]['steps_per_s']} / "
                      f"{runs['sim_on'][-1]['steps_per_s']} steps/s (off / on)", file=sys.stderr)

    def medians(kind: str, keys: tuple[str, ...]) -> dict[str, float]:
        return {k: statistics.median(float(f[k]) for f in runs[kind]) for k in keys} if runs[kind] else {}

    def pair_ratios(kind: str, keys: tuple[str, ...]) -> dict[str, float | None]:
        # Each round's on / off, then their median: a load that drifts over the run moves both of a pair.
        off, on = runs[f"{kind}_off"], runs[f"{kind}_on"]
        return {k: round(statistics.median(float(b[k]) / float(a[k]) for a, b in zip(off, on, strict=True)), 3)
                if off and all(float(a[k]) for a in off) else None for k in keys}

    ws_off, ws_on = medians("ws_off", WS_KEYS), medians("ws_on", WS_KEYS)
    sim_off, sim_on = medians("sim_off", SIM_KEYS), medians("sim_on", SIM_KEYS)
    summary = {
        "rounds": args.rounds, "ws_seconds": args.ws_seconds, "sim_seconds": args.sim_seconds,
        "ws_off": ws_off, "ws_on": ws_on,
        "ws_ratio": {k: round(ws_on[k] / ws_off[k], 3) if ws_off.get(k) else None for k in ws_on},
        "ws_pair_ratio": pair_ratios("ws", WS_KEYS) if ws_on else {},
        "sim_off": sim_off, "sim_on": sim_on,
        "sim_ratio": {k: round(sim_on[k] / sim_off[k], 3) for k in sim_on},
        "sim_pair_ratio": pair_ratios("sim", SIM_KEYS) if sim_on else {},
        "runs": runs,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
