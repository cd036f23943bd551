"""Fuzz the daemon's API against its OpenAPI spec for longer than the test suite does, and print the figures.

A real ``daisyd serve --backend sim`` (reads behind the token, so the spec's security is exercised) in a
fresh data directory; schemathesis's engine runs every phase (examples, coverage, fuzzing, stateful) with
every check over HTTP, with the token. Printed as JSON: cases generated, per check how many were run and
how many failed, the distinct failures (check, operation, title), and the daemon's health afterwards.

    python benchmarks/api/fuzz.py --max-examples 300 --seed 0 > benchmarks/api/fuzz_result.json

The daemon's limit on wrong tokens is raised for the run (``auth_failures_per_minute``): schemathesis
sends wrong and missing credentials on purpose, and the 429s that would follow the tenth are not what
is being measured (tests/test_daemon_api.py checks the limit).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import schemathesis
from schemathesis.config import SchemathesisConfig
from schemathesis.engine import Status, events

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))

from test_daemon_support import Served, gait_library  # noqa: E402


def fuzz(max_examples: int, seed: int, phases: list[str], max_failures_listed: int = 50) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="daisyd-fuzz-") as tmp:
        data = Path(tmp)
        gait_library(data / "library")
        config = data / "daisyd.toml"
        config.write_text("[daemon]\nread_requires_token = true\nauth_failures_per_minute = 1000000\ncamera_hz = 2\n")
        with Served(data, config=config) as served:
            st_config = SchemathesisConfig.from_dict({
                "seed": seed,
                "headers": {"Authorization": f"Bearer {served.token}"},
                "generation": {"max-examples": max_examples},
                "phases": {name: {"enabled": name in phases} for name in ("examples", "coverage", "fuzzing",
                                                                          "stateful")},
                "request-timeout": 30,
                "cache": {"enabled": False},  # nothing left in the working directory
            })
            schema = schemathesis.openapi.from_url(f"{served.url}/openapi.json", config=st_config)
            operations = sum(1 for r in schema.get_all_operations() if r.ok())
            cases = 0
            checks: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
            failures: dict[tuple[str, str, str], int] = collections.Counter()
            examples: dict[tuple[str, str, str], str] = {}
            errors: list[str] = []
            per_phase: collections.Counter[str] = collections.Counter()
            started = time.monotonic()
            for event in schemathesis.engine.from_schema(schema).execute():
                if isinstance(event, events.ScenarioFinished):
                    cases += len(event.recorder.cases)
                    per_phase[str(event.phase.value if hasattr(event.phase, "value") else event.phase)] += len(
                        event.recorder.cases)
                    for nodes in event.recorder.checks.values():
                        for node in nodes:
                            checks[node.name]["run"] += 1
                            if node.status == Status.FAILURE:
                                checks[node.name]["failed"] += 1
                                title = node.failure_info.failure.title if node.failure_info is not None else ""
                                key = (node.name, event.recorder.label, title)
                                failures[key] += 1
                                if key not in examples and node.failure_info is not None:
                                    examples[key] = (node.failure_info.failure.message[:400] + " | "
                                                     + node.failure_info.code_sample[:400])
                elif isinstance(event, events.NonFatalError):
                    errors.append(f"{event.label}: {event.value!r}"[:300])
                elif isinstance(event, events.FatalError):
                    errors.append(f"fatal: {event.exception!r}"[:300])
            elapsed = time.monotonic() - started
            status, health = served.request("GET", "/api/health")
    listed = sorted(failures.items(), key=lambda kv: -kv[1])[:max_failures_listed]
    return {
        "schemathesis": schemathesis.__version__, "phases": phases, "max_examples": max_examples, "seed": seed,
        "operations": operations, "cases": cases, "cases_per_phase": dict(per_phase), "seconds": round(elapsed, 1),
        "checks": {name: {"run": c["run"], "failed": c["failed"]} for name, c in sorted(checks.items())},
        "distinct_failures": len(failures),
        "failures": [{"check": c, "operation": op, "title": t, "count": n, "example": examples.get((c, op, t), "")}
                     for (c, op, t), n in listed],
        "errors": errors[:20], "daemon_healthy_after": status == 200 and bool(health and health["healthy"]),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    parser.add_argument("--max-examples", type=int, default=300, help="per operation and phase (default 300)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--phases", default="examples,coverage,fuzzing,stateful")
    args = parser.parse_args()
    print(json.dumps(fuzz(args.max_examples, args.seed, args.phases.split(",")), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
