"""The ``daisyd`` command line. Each sub-command lives in a module of :mod:`daisyd.commands`
that defines ``register(subparsers)``; the parser is assembled from whatever modules are there."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

import daisyd
import daisyd.commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="daisyd", description=__doc__.split("\n")[0] if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"daisyd {daisyd.__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(daisyd.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"daisyd.commands.{info.name}")
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError) as e:
        print(f"daisyd {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
