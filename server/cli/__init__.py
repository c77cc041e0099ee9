"""The ``rads`` command line.

Each module in this package that defines ``register(subparsers)`` adds its subcommands;
``main`` discovers them, so a capability adds a command by adding a module. A subcommand
sets ``func`` (``args -> int`` exit code) on its parser via ``set_defaults``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from server.cli._common import register_modules


def build_parser() -> argparse.ArgumentParser:
    """Build the ``rads`` argument parser from every command module of this package."""
    parser = argparse.ArgumentParser(
        prog="rads",
        description="RADS: ultrasound-guided MPC of a robotically actuated delivery sheath.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    register_modules(sys.modules[__name__], sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rads`` console script; returns the exit code."""
    if not sys.stderr.isatty():
        # progress bars only for a person at a terminal, not in logs or captured output
        os.environ.setdefault("TQDM_DISABLE", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
