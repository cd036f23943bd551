"""The README's API table against the OpenAPI spec: every operation is listed, nothing listed is gone, and
every status code a row names is one its operations declare."""

from __future__ import annotations

import re
from pathlib import Path

from daisyd.daemon.app import openapi_spec

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_rows() -> list[tuple[set[tuple[str, str]], str]]:
    """Each row of the Daemon section's route table: the ``(METHOD, /path)`` of its first column, and its
    second column."""
    section = README.read_text().split("\n## Daemon\n", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        if line.startswith("| `"):
            first, what = line.split("|")[1:3]
            rows.append(({(m, p) for m, p in re.findall(r"`(GET|POST|PUT|PATCH|DELETE) (/[^`\s]*)`", first)}, what))
    return rows


def readme_routes() -> set[tuple[str, str]]:
    """``(METHOD, /path)`` of every route in the first column of the Daemon section's table."""
    return {route for routes, _ in readme_rows() for route in routes}


def test_the_readme_lists_every_operation_of_the_spec_and_no_other() -> None:
    spec = {(method.upper(), path) for path, item in openapi_spec()["paths"].items() for method in item}
    listed = readme_routes()
    assert len(listed) > 20
    assert spec - listed == set(), f"in the spec, not in the README: {sorted(spec - listed)}"
    assert listed - spec == set(), f"in the README, not in the spec: {sorted(listed - spec)}"


def test_every_status_the_readme_s_table_names_is_declared_by_the_row_s_operations() -> None:
    paths = openapi_spec()["paths"]
    for routes, what in readme_rows():
        declared = {code for method, path in routes for code in paths[path][method.lower()]["responses"]}
        named = set(re.findall(r"\b(20[0-4]|4\d\d|5\d\d)\b", what))
        assert named <= declared, (sorted(routes), sorted(named - declared))
