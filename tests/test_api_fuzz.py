"""The API against its own OpenAPI spec: schemathesis generates requests for every operation, valid and
invalid, and sends them in process to the app on the simulated Daisy (the real lifespan: the loop thread,
the SQLite file), with reads needing the token. Every answer must be no server error, of a status the spec
declares for that operation, and of the body schema it declares for that status.

The stateful part follows the spec's links from one answer to the next request (a run started, then read,
its recording asked for, resumed; a library version listed, then read; a keep-out zone added, then removed).

Bounded (``DAISYD_FUZZ_EXAMPLES`` cases per operation, ``DAISYD_FUZZ_SCENARIOS`` linked sequences of up to 6
requests; the Hypothesis deadline off, as the loop shares the cores) so that it adds under a minute to the
suite; ``benchmarks/api/fuzz.py`` runs the same checks, and schemathesis's others, for far longer against a
real ``daisyd serve``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.config import SchemathesisConfig
from schemathesis.specs.openapi.checks import response_schema_conformance, status_code_conformance
from test_daemon_support import gait_library

from daisyd.daemon.app import create_app, openapi_spec
from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon

FUZZ_EXAMPLES = int(os.environ.get("DAISYD_FUZZ_EXAMPLES", "12"))
FUZZ_SCENARIOS = int(os.environ.get("DAISYD_FUZZ_SCENARIOS", "10"))
CHECKS = [not_a_server_error, status_code_conformance, response_schema_conformance]


class Served:
    """The ASGI app the cases are sent to, made by the module's fixture: the schema is read at import
    (from :func:`openapi_spec`), the daemon behind it only starts when the tests run. Its lifespan is
    the fixture's (one start and one stop for the module), not schemathesis's, which ends it after each
    operation's test while a daemon starts only once."""

    app: Any = None
    token = ""

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "lifespan":
            while True:
                message = await receive()
                if message["type"] == "lifespan.startup":
                    await send({"type": "lifespan.startup.complete"})
                elif message["type"] == "lifespan.shutdown":
                    await send({"type": "lifespan.shutdown.complete"})
                    return
        await self.app(scope, receive, send)


SERVED = Served()
schema = schemathesis.openapi.from_dict(openapi_spec(), config=SchemathesisConfig.from_dict({
    "generation": {"max-examples": FUZZ_EXAMPLES},
    "cache": {"enabled": False},
}))
schema.app = SERVED


@pytest.fixture(scope="module", autouse=True)
def daemon() -> Iterator[Daemon]:
    with tempfile.TemporaryDirectory(prefix="daisyd-fuzz-") as tmp:
        data = Path(tmp)
        gait_library(data / "library", fit_cycles=0)
        config = load_config(None, data_dir=str(data), camera_hz=0.0, allowed_hosts=["testserver"],
                             read_requires_token=True)
        d = Daemon(config)
        app = create_app(d)
        with TestClient(app):  # the lifespan: the loop runs until the module's tests are done
            SERVED.app, SERVED.token = app, d.token
            yield d


@schema.parametrize()
@settings(deadline=None, suppress_health_check=list(HealthCheck))
def test_every_operation_keeps_its_contract(case: Any) -> None:
    case.call_and_validate(checks=CHECKS, headers={"Authorization": f"Bearer {SERVED.token}"})


class Workflows(schema.as_state_machine()):  # type: ignore[misc]
    """Sequences of requests along the spec's links, each answer held to the same checks."""

    def get_call_kwargs(self, case: Any) -> dict[str, Any]:
        return {"headers": {"Authorization": f"Bearer {SERVED.token}"}}

    def validate_response(self, response: Any, case: Any, additional_checks: Any = None, **kwargs: Any) -> None:
        case.validate_response(response, checks=CHECKS)


TestWorkflows = Workflows.TestCase
TestWorkflows.settings = settings(max_examples=FUZZ_SCENARIOS, stateful_step_count=6, deadline=None,
                                  suppress_health_check=list(HealthCheck))
