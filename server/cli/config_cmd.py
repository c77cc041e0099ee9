"""``rads config show``: print the full effective configuration as TOML."""

from __future__ import annotations

import argparse

from rads_core.config import dumps

from ._common import add_config_argument, guarded, load_config


@guarded
def _show(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    print(dumps(cfg, comments=not args.bare), end="")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads config``."""
    p = sub.add_parser("config", help="show the effective configuration")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION")
    show = csub.add_parser("show", help="print the effective configuration as TOML")
    add_config_argument(show)
    show.add_argument("--bare", action="store_true", help="omit the comments")
    show.set_defaults(func=_show)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1])
