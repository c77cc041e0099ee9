"""``rads bench ...``: reproducible benchmark commands (discovered from ``server.bench``)."""

from __future__ import annotations

import argparse
import importlib
import pkgutil

import server.bench as bench_pkg


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads bench`` and one subcommand per module of :mod:`server.bench`."""
    p = sub.add_parser("bench", help="run a benchmark and print its figures")
    bsub = p.add_subparsers(dest="bench_command", metavar="BENCHMARK")
    for info in sorted(pkgutil.iter_modules(bench_pkg.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{bench_pkg.__name__}.{info.name}")
        reg = getattr(module, "register", None)
        if reg is not None:
            reg(bsub)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1])
