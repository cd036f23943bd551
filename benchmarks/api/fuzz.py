"""Fuzz the daemon's API against its OpenAPI spec for longer than the test suite does, and print the figures.

A real ``daisyd serve --backend sim`` (reads behind the token, so the spec's security is exercised) in a
fresh data directory; schemathesis's engine runs every phase (examples, coverage, fuzzing, stateful) with
every check over HTTP, with the token, in two passes over the one daemon: the single-request phases, then
the stateful phase with the e-stop released and the robot enabled (the phases before leave it disabled or
e-stopped, and then every run whose links the stateful phase could follow is refused with 409). Printed as
JSON: cases generated and requests answered (per phase and per operation, with the statuses answered), per
check how many were run and how many failed, the distinct failures (check, operation, title) with a
reproduction, the issue's four targets, the daemon's health afterwards and what it wrote on stderr.

    python benchmarks/api/fuzz.py --max-examples 650 --stateful-examples 4500 --max-steps 10 --seed 0

``--max-examples`` bounds the fuzzing phase per operation (Hypothesis stops an operation sooner when it has
no new requests to make, as for the commands without parameters); ``--stateful-examples`` is the number of
stateful scenarios, each up to ``--max-steps`` requests along the spec's links (a run started, then read,
its recording fetched, resumed; a library version listed, then read; a keep-out zone added, then removed).
Progress goes to stderr every 1,000 cases; ``--partial FILE`` keeps the figures so far, every minute, and
``--max-seconds`` stops the engine and reports what ran, the single-request pass stopped at
``1 - --stateful-share`` of it so that the stateful pass always has its part; a run stopped from outside
(SIGTERM, Ctrl-C) stops its daemon and leaves the partial figures. ``--no-control-process`` puts the loop on
a thread of the daemon, for a machine too loaded for the control core to listen within its start timeout.

The stateful phase runs as many suites as it takes to reach ``--stateful-examples`` scenarios (or its time):
Hypothesis replays the choices of earlier scenarios as the prefix of new ones, and the daemon answers them
differently the second time (a run in progress, a zone added, the e-stop pressed by an earlier scenario), so
a suite ends with ``FlakyStrategyDefinition`` ("Inconsistent data generation") after a few dozen scenarios,
which schemathesis 4.32 counts as a clean end of the suite, not an error. It starts the next suite, with the
next seed, only under a time limit (``max-time``), which this script therefore always sets for that pass
(a week when ``--max-seconds`` is not given) and stops the engine once the scenarios asked for have run.
Every request's latency is kept per operation (``latency_s``), with the stateful suites and their scenarios.

``positive_data_acceptance`` is replaced by :func:`valid_request_refused_without_reason`: a schema-valid
request the daemon refuses for a reason the spec documents, a 422 whose ``detail`` is the route's sentence
(``InvalidRequest``'s string form, "the reason a valid request cannot be done here": outside the configured
area, a primitive the library does not hold, a keep-out zone over the robot), is counted apart, not as a
failure; one answered with the list of fields that failed validation (the schema allowing what the
server's validation does not) or any other 4xx but 401, 403, 404, 409 and 429 fails.

The daemon's limit on wrong tokens is raised for the run (``auth_failures_per_minute``): schemathesis
sends wrong and missing credentials on purpose, and the 429s that would follow the tenth are not what
is being measured (tests/test_daemon_api.py checks the limit).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any

import numpy as np
import schemathesis
from schemathesis.config import SchemathesisConfig
from schemathesis.core.result import Ok
from schemathesis.engine import Status, events
from schemathesis.engine.run import PhaseName
from schemathesis.specs.openapi.checks import is_unexpected_http_status_case

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))

from test_daemon_support import Served, gait_library  # noqa: E402

#: The checks behind the issue's four targets.
SERVER_ERROR, UNDOCUMENTED_STATUS, SCHEMA_VIOLATION, VALID_REJECTED = (
    "not_a_server_error", "status_code_conformance", "response_schema_conformance",
    "valid_request_refused_without_reason")
#: What ``positive_data_acceptance`` lets a schema-valid request be answered by default: credentials and state.
ACCEPTABLE_REFUSALS = frozenset({401, 403, 404, 409, 429})
#: The stateful pass's time limit when the run has none (schemathesis runs its suites again only under one);
#: the pass ends when its scenarios have run.
STATEFUL_UNBOUNDED_S = 7 * 24 * 3600.0


def drain(stream: IO[str] | None, into: collections.deque[str]) -> threading.Thread:
    """Read a daemon's pipe on a thread (a full pipe would stop the daemon mid-write), keeping its last lines."""

    def run() -> None:
        if stream is not None:
            for line in stream:
                into.append(line.rstrip("\n"))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def answering(served: Served, timeout: float, stderr: collections.deque[str]) -> None:
    """Wait for the daemon's API to answer ``/api/health`` at all: on a loaded machine the loop may be late
    enough to be reported unhealthy (503), which is no reason not to fuzz the API."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if served.proc.poll() is not None:
            time.sleep(1.0)  # the rest of its stderr
            raise RuntimeError(f"daisyd serve exited {served.proc.returncode}: " + "\n".join(list(stderr)[-15:]))
        try:
            status, _ = served.request("GET", "/api/health")
        except OSError:  # not listening yet (URLError is an OSError)
            status = 0
        if status in (200, 503) and (served.data_dir / "token").exists():
            served.token = (served.data_dir / "token").read_text().strip()
            return
        time.sleep(0.5)
    raise TimeoutError(f"daisyd serve did not answer within {timeout:g} s")


def start(data: Path, config: Path, ready_timeout: float, stderr_tail: collections.deque[str],
          run: dict[str, Any], attempts: int = 3) -> tuple[Served, list[threading.Thread]]:
    """``daisyd serve --backend sim`` on ``data``, answering; started again (up to ``attempts`` times) if it
    exits while starting, as it does when its control core is not listening within the client's start
    timeout on a loaded machine (the next start attaches to that core). The failed starts are kept in
    ``run["failed_starts"]``."""
    for attempt in range(1, attempts + 1):
        served = Served(data, "--backend", "sim", config=config)
        readers = [drain(served.proc.stdout, collections.deque(maxlen=20)), drain(served.proc.stderr, stderr_tail)]
        try:
            answering(served, ready_timeout, stderr_tail)
            return served, readers
        except RuntimeError as e:
            run.setdefault("failed_starts", []).append(str(e)[-600:])
            if attempt == attempts:
                raise
        except BaseException:
            served.terminate()
            raise
    raise AssertionError("unreachable")


def documented_refusal(response: Any) -> bool:
    """A 422 whose ``detail`` is the route's sentence saying why the (schema-valid) request cannot be done."""
    if response is None or response.status_code != 422:
        return False
    try:
        body = json.loads(response.content)
    except (ValueError, UnicodeDecodeError):
        return False
    return isinstance(body, dict) and isinstance(body.get("detail"), str) and bool(body["detail"])


def refused_without_reason(response: Any, case: Any) -> bool | None:
    """For a schema-valid request (a positive case, not one of the coverage phase's request-shape probes):
    whether it was refused with no reason the spec documents. None for the cases this does not judge."""
    if case.meta is None or not case.meta.generation.mode.is_positive or is_unexpected_http_status_case(case):
        return None
    status = response.status_code
    if status < 400 or status >= 500 or status in ACCEPTABLE_REFUSALS:
        return False
    return not documented_refusal(response)


@schemathesis.check
def valid_request_refused_without_reason(ctx: Any, response: Any, case: Any) -> bool | None:
    """schemathesis's ``positive_data_acceptance`` less the refusals the spec documents: a schema-valid request
    answered with a 4xx other than 401, 403, 404, 409 and 429 fails, unless it is a 422 whose ``detail`` is the
    route's sentence. (The built-in check, off for the run, fails on those too, and the stateful phase ends at
    its first failure: it stopped after 395 cases when the built-in check was on.)"""
    if refused_without_reason(response, case):
        raise AssertionError(f"schema-valid request refused with {response.status_code} and no documented reason: "
                             f"{response.content[:300].decode(errors='replace')}")
    return None


class Tally:
    """What the engine's finished scenarios add up to, and the figures made from it at any moment."""

    def __init__(self, operations: list[str]) -> None:
        self.operations = operations
        self.cases = self.requests = 0
        self.per_phase: collections.Counter[str] = collections.Counter()
        self.per_operation: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
        self.statuses: collections.Counter[int] = collections.Counter()
        self.checks: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
        self.failures: collections.Counter[tuple[str, str, str]] = collections.Counter()
        self.examples: dict[tuple[str, str, str], str] = {}
        self.refused_with_reason = 0  # schema-valid requests refused with a documented 422
        self.refused_with_reason_examples: list[str] = []
        self.errors: list[str] = []
        self.latencies: dict[str, list[float]] = collections.defaultdict(list)  # per operation, s
        self.scenarios: collections.Counter[str] = collections.Counter()  # per phase, those that sent a request
        self.suites: list[int] = []  # stateful suites: scenarios each

    def scenario(self, event: events.ScenarioFinished) -> None:
        recorder = event.recorder
        phase = str(event.phase.value if hasattr(event.phase, "value") else event.phase)
        self.cases += len(recorder.cases)
        self.per_phase[phase] += len(recorder.cases)
        if recorder.cases:
            self.scenarios[phase] += 1
            if phase == "stateful" and self.suites:
                self.suites[-1] += 1
        for case_id, node in recorder.cases.items():
            label = node.value.operation.label
            self.per_operation[label]["cases"] += 1
            interaction = recorder.interactions.get(case_id)
            if interaction is not None and interaction.response is not None:
                response = interaction.response
                self.requests += 1
                self.statuses[response.status_code] += 1
                self.per_operation[label][str(response.status_code)] += 1
                self.latencies[label].append(response.elapsed)
                if refused_without_reason(response, node.value) is False and documented_refusal(response):
                    self.refused_with_reason += 1
                    if len(self.refused_with_reason_examples) < 12:
                        self.refused_with_reason_examples.append(
                            f"{label} -> {response.status_code} {response.content[:200].decode(errors='replace')}")
        for case_id, nodes in recorder.checks.items():
            for check in nodes:
                self.checks[check.name]["run"] += 1
                if check.status == Status.FAILURE:
                    self.failed(recorder, case_id, check)

    def failed(self, recorder: Any, case_id: str, check: Any) -> None:
        self.checks[check.name]["failed"] += 1
        case_node = recorder.cases.get(case_id)
        label = case_node.value.operation.label if case_node is not None else recorder.label
        info = check.failure_info
        key = (check.name, label, info.failure.title if info is not None else "")
        self.failures[key] += 1
        if key not in self.examples and info is not None:
            self.examples[key] = info.failure.message[:400] + " | " + info.code_sample[:600]

    def figures(self, max_failures_listed: int = 50) -> dict[str, Any]:
        listed = sorted(self.failures.items(), key=lambda kv: -kv[1])[:max_failures_listed]
        return {
            "operations": len(self.operations),
            "operations_without_cases": [op for op in self.operations if self.per_operation[op]["cases"] == 0],
            "cases": self.cases, "requests_answered": self.requests, "cases_per_phase": dict(self.per_phase),
            "targets": {
                "server_errors": self.checks[SERVER_ERROR]["failed"],
                "responses_5xx": sum(n for s, n in self.statuses.items() if s >= 500),
                "undocumented_status_codes": self.checks[UNDOCUMENTED_STATUS]["failed"],
                "responses_violating_their_schema": self.checks[SCHEMA_VIOLATION]["failed"],
                "schema_valid_refused_without_documented_reason": self.checks[VALID_REJECTED]["failed"],
                "schema_valid_refused_with_documented_reason": self.refused_with_reason,
            },
            "schema_valid_refused_with_documented_reason_examples": self.refused_with_reason_examples,
            "statuses": {str(s): n for s, n in sorted(self.statuses.items())},
            "per_operation": {op: dict(sorted(self.per_operation[op].items())) for op in self.operations},
            "checks": {name: {"run": c["run"], "failed": c["failed"]} for name, c in sorted(self.checks.items())},
            "distinct_failures": len(self.failures),
            "failures": [{"check": c, "operation": op, "title": t, "count": n,
                          "example": self.examples.get((c, op, t), "")} for (c, op, t), n in listed],
            "latency_s": self.latency(),
            "stateful_scenarios": self.scenarios["stateful"], "stateful_suites": len(self.suites),
            "stateful_scenarios_per_suite": _spread([float(n) for n in self.suites]),
            "errors": self.errors[:20],
        }

    def latency(self) -> dict[str, Any]:
        """Seconds from request to answer as schemathesis timed them: per operation, and the sum over all
        (set against the run's wall time, what the rest of it went to: generating, checking, waiting)."""
        every = [t for times in self.latencies.values() for t in times]
        return {"all": {**_spread(every), "sum": round(sum(every), 1)},
                "per_operation": {op: {**_spread(times), "sum": round(sum(times), 2)}
                                  for op, times in sorted(self.latencies.items(), key=lambda kv: -sum(kv[1]))}}


def _spread(values: list[float]) -> dict[str, float | int]:
    """Count, mean, median, 95th percentile and largest of ``values``."""
    if not values:
        return {"n": 0}
    a = np.asarray(values, dtype=float)
    p50, p95 = np.percentile(a, [50, 95], method="higher")
    return {"n": int(a.size), "mean": round(float(a.mean()), 4), "p50": round(float(p50), 4),
            "p95": round(float(p95), 4), "max": round(float(a.max()), 4)}


def fuzz(max_examples: int, stateful_examples: int, max_steps: int | None, seed: int, phases: list[str],
         ready_timeout: float = 180.0, max_seconds: float | None = None, partial: Path | None = None,
         stateful_share: float = 0.5, control_process: bool = True) -> dict[str, Any]:
    """Run the engine against a fresh daemon; the figures (also written to ``partial`` every minute, so that
    a run cut short leaves them). Past ``max_seconds`` the engine is stopped and the figures say so; with the
    stateful phase among ``phases``, the single-request pass is stopped sooner, at ``1 - stateful_share`` of
    ``max_seconds``, so that the stateful pass has the rest (on a slow machine the first pass alone would
    outlast any limit)."""
    run: dict[str, Any] = {"schemathesis": schemathesis.__version__, "phases": phases, "max_examples": max_examples,
                           "stateful_examples": stateful_examples, "max_steps": max_steps, "seed": seed,
                           "max_seconds": max_seconds, "stateful_share": stateful_share,
                           "control_process": control_process}
    stderr_tail: collections.deque[str] = collections.deque(maxlen=200)
    with tempfile.TemporaryDirectory(prefix="daisyd-fuzz-") as tmp:
        data = Path(tmp)
        gait_library(data / "library")
        config = data / "daisyd.toml"
        config.write_text("[daemon]\nread_requires_token = true\nauth_failures_per_minute = 1000000\ncamera_hz = 2\n"
                          f"control_process = {str(control_process).lower()}\n")
        served, readers = start(data, config, ready_timeout, stderr_tail, run)
        try:
            stateful: dict[str, Any] = {"generation": {"max-examples": stateful_examples}}
            if max_steps is not None:
                stateful["max-steps"] = max_steps

            def settings_for(enabled: set[str], max_time: float | None) -> SchemathesisConfig:
                return SchemathesisConfig.from_dict({
                    "seed": seed,
                    # Under a time limit the engine runs the fuzzing and stateful phases again (a new seed each
                    # time) until it is spent; without one it runs each once. The stateful phase needs that: each
                    # of its suites ends at the first scenario Hypothesis cannot replay as it drew it (module
                    # docstring), a few dozen scenarios in.
                    **({"max-time": max(1, math.ceil(max_time))} if max_time is not None else {}),
                    "headers": {"Authorization": f"Bearer {served.token}"},
                    "generation": {"max-examples": max_examples},
                    "phases": {"examples": {"enabled": "examples" in enabled},
                               "coverage": {"enabled": "coverage" in enabled},
                               "fuzzing": {"enabled": "fuzzing" in enabled},
                               "stateful": {**stateful, "enabled": "stateful" in enabled}},
                    # Longer than the daemon's longest wait (a stop waits up to 30 s for its run to end): after two
                    # timeouts schemathesis cuts an operation's to 4 times its slowest answer, then stops sending it.
                    "request-timeout": 60,
                    "cache": {"enabled": False},  # nothing left in the working directory
                    # valid_request_refused_without_reason instead (above)
                    "checks": {"positive_data_acceptance": {"enabled": False}},
                })

            # Two passes over one daemon: the single-request phases, then the stateful one with the robot enabled
            # (the phases before leave it disabled or e-stopped, and then every run it could follow the links of is
            # refused with 409). The spec is built on its first request: on a loaded machine that takes longer
            # than the default 10 s.
            passes = [p for p in ({"examples", "coverage", "fuzzing"} & set(phases), {"stateful"} & set(phases)) if p]
            tally: Tally | None = None
            started = last_written = time.monotonic()
            next_report = 1000
            stopped_at_limit = False
            stopped_passes: list[str] = []
            stopped_at_count = False
            for enabled in passes:
                limit = max_seconds
                if max_seconds is not None and enabled != {"stateful"} and len(passes) > 1:
                    limit = max_seconds * (1.0 - stateful_share)
                budget = None if limit is None else limit - (time.monotonic() - started)
                if enabled == {"stateful"} and budget is None:
                    budget = STATEFUL_UNBOUNDED_S  # suites again and again, until the scenarios asked for have run
                schema = schemathesis.openapi.from_url(f"{served.url}/openapi.json",
                                                       config=settings_for(enabled, budget), timeout=300)
                if tally is None:
                    tally = Tally(sorted(r.ok().label for r in schema.get_all_operations() if isinstance(r, Ok)))
                if enabled == {"stateful"}:
                    run["before_stateful"] = [served.request("POST", path, token=served.token)[0]
                                              for path in ("/api/estop/reset", "/api/enable")]
                if stopped_at_limit:
                    break
                pass_stopped = False
                pass_started = time.monotonic()
                engine = schemathesis.engine.from_schema(schema).execute()
                for event in engine:
                    if isinstance(event, events.SuiteStarted) and event.phase == PhaseName.STATEFUL_TESTING:
                        tally.suites.append(0)
                    elif isinstance(event, events.ScenarioFinished):
                        tally.scenario(event)
                        if (event.phase == PhaseName.STATEFUL_TESTING and not stopped_at_count
                                and tally.scenarios["stateful"] >= stateful_examples):
                            stopped_at_count = True
                            engine.stop()  # the scenarios asked for have run
                    elif isinstance(event, events.EngineFinished):
                        run.setdefault("passes", []).append({
                            "phases": sorted(enabled), "seconds": round(time.monotonic() - pass_started, 1),
                            "engine_max_time": None if budget is None else math.ceil(budget),
                            "stop_reason": str(getattr(event.stop_reason, "value", event.stop_reason))})
                    elif isinstance(event, events.NonFatalError):
                        tally.errors.append(f"{event.label}: {event.value!r}"[:300])
                    elif isinstance(event, events.FatalError):
                        tally.errors.append(f"fatal: {event.exception!r}"[:300])
                    now = time.monotonic()
                    if tally.cases >= next_report:
                        print(f"fuzz: {tally.cases} cases {dict(tally.per_phase)} in {now - started:.0f} s",
                              file=sys.stderr, flush=True)
                        next_report = (tally.cases // 1000 + 1) * 1000
                    if partial is not None and now - last_written > 60:
                        partial.write_text(json.dumps({**run, "partial": True, "seconds": round(now - started, 1),
                                                       **tally.figures()}, indent=2))
                        last_written = now
                    if limit is not None and now - started > limit and not pass_stopped:
                        pass_stopped = True
                        stopped_at_limit = limit == max_seconds
                        stopped_passes.append(",".join(sorted(enabled)))
                        engine.stop()  # the scenarios under way finish and are counted; then the stream ends
            assert tally is not None, "no phase to run"
            elapsed = time.monotonic() - started
            status, health = served.request("GET", "/api/health")
        finally:
            served.terminate()
            for reader in readers:
                reader.join(timeout=5)
    return {**run, "seconds": round(elapsed, 1), "stopped_at_time_limit": stopped_at_limit,
            "stateful_stopped_at_its_scenarios": stopped_at_count,
            "passes_stopped_at_their_limit": stopped_passes, **tally.figures(),
            "daemon_healthy_after": status == 200 and bool(health and health["healthy"]),
            "daemon_health_after": health,
            # Paths relative to the repository and the data directory, so that the figures can be kept.
            "daemon_stderr_tail": [line.replace(str(REPO) + "/", "").replace(tmp, "DATA_DIR")
                                   for line in list(stderr_tail)[-20:]]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    parser.add_argument("--max-examples", type=int, default=300,
                        help="fuzzing phase: cases per operation at most (default 300)")
    parser.add_argument("--stateful-examples", type=int, default=None,
                        help="stateful phase: scenarios (default: --max-examples)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stateful phase: requests per scenario at most (default: schemathesis's, 6)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--phases", default="examples,coverage,fuzzing,stateful")
    parser.add_argument("--ready-timeout", type=float, default=180.0,
                        help="seconds the daemon may take to become healthy (a loaded machine is slow)")
    parser.add_argument("--max-seconds", type=float, default=None,
                        help="stop the engine after this long and report what ran (stopped_at_time_limit)")
    parser.add_argument("--stateful-share", type=float, default=0.5,
                        help="with --max-seconds: the part of it kept for the stateful pass (default 0.5)")
    parser.add_argument("--no-control-process", dest="control_process", action="store_false",
                        help="the loop on a thread of the daemon (on a machine too loaded for the control core to "
                             "listen within its start timeout)")
    parser.add_argument("--partial", type=Path, default=None,
                        help="write the figures so far to this file every minute")
    args = parser.parse_args()
    # A SIGTERM (a run stopped from outside) unwinds like Ctrl-C, so that the daemon it started is stopped too.
    signal.signal(signal.SIGTERM, lambda sig, frame: sys.exit(128 + sig))
    stateful = args.stateful_examples if args.stateful_examples is not None else args.max_examples
    print(json.dumps(fuzz(args.max_examples, stateful, args.max_steps, args.seed, args.phases.split(","),
                          args.ready_timeout, args.max_seconds, args.partial, args.stateful_share,
                          args.control_process), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
