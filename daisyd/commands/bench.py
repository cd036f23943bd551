"""``daisyd bench NAME``: benchmarks that print their figures. Each lives in a module of
:mod:`daisyd.bench` that defines ``register(subparsers)``."""

from __future__ import annotations

import argparse
import importlib
import pkgutil

import daisyd.bench


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="run a benchmark and print its figures")
    inner = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for info in sorted(pkgutil.iter_modules(daisyd.bench.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):  # helpers the benchmarks share, not benchmarks
            importlib.import_module(f"daisyd.bench.{info.name}").register(inner)
