"""``rads bench ...``: reproducible benchmark commands (discovered from ``server.bench``)."""

from __future__ import annotations

import argparse

import server.bench as bench_pkg
from server.cli._common import register_modules


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads bench`` and one subcommand per module of :mod:`server.bench`."""
    p = sub.add_parser("bench", help="run a benchmark and print its figures")
    bsub = p.add_subparsers(dest="bench_command", metavar="BENCHMARK")
    register_modules(bench_pkg, bsub)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1])
