"""The README's API table against the OpenAPI spec: every operation is listed, and nothing listed is gone."""

from __future__ import annotations

import re
from pathlib import Path

from daisyd.daemon.app import openapi_spec

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_routes() -> set[tuple[str, str]]:
    """``(METHOD, /path)`` of every route in the first column of the Daemon section's table."""
    section = README.read_text().split("\n## Daemon\n", 1)[1].split("\n## ", 1)[0]
    routes: set[tuple[str, str]] = set()
    for line in section.splitlines():
        if line.startswith("| `"):
            first = line.split("|")[1]
            routes |= {(m, p) for m, p in re.findall(r"`(GET|POST|PUT|PATCH|DELETE) (/[^`\s]*)`", first)}
    return routes


def test_the_readme_lists_every_operation_of_the_spec_and_no_other() -> None:
    spec = {(method.upper(), path) for path, item in openapi_spec()["paths"].items() for method in item}
    listed = readme_routes()
    assert len(listed) > 20
    assert spec - listed == set(), f"in the spec, not in the README: {sorted(spec - listed)}"
    assert listed - spec == set(), f"in the README, not in the spec: {sorted(listed - spec)}"
