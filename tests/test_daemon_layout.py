"""The daemon package's import direction: the API (``app.py`` and the routers) sits on top; the service,
jobs, loop, configuration and the control core's client below it never import it back (the routers take
their dependencies from ``deps.py``, not from ``app.py``)."""

from __future__ import annotations

import ast
from pathlib import Path

DAISYD = Path(__file__).resolve().parents[1] / "daisyd"
API = ("daisyd.daemon.app", "daisyd.daemon.routers")


def imported(path: Path) -> set[str]:
    """Every module ``path`` imports, at its top or inside a function."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_nothing_below_the_api_imports_it() -> None:
    below = [p for p in (DAISYD / "daemon").rglob("*.py") if p.name != "app.py" and "routers" not in p.parts]
    below += list((DAISYD / "core").rglob("*.py"))
    assert len(below) > 10
    offenders = {str(p.relative_to(DAISYD)): sorted(n for n in imported(p) if n.startswith(API)) for p in below}
    assert {p: names for p, names in offenders.items() if names} == {}


def test_the_routers_take_their_dependencies_from_deps_not_from_the_app() -> None:
    for path in (DAISYD / "daemon" / "routers").glob("*.py"):
        assert not any(n.startswith("daisyd.daemon.app") for n in imported(path)), path.name
