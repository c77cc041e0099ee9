"""Helpers shared by the CLI commands: ``--config`` loading and clean error exits."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from pathlib import Path
from types import ModuleType

from rads_core.config import ConfigError, RadsConfig, loads


class CliError(Exception):
    """An error to report on stderr as ``rads: error: ...`` with exit code 2."""


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    """Add the common ``--config FILE`` option."""
    parser.add_argument(
        "--config", metavar="FILE", type=Path, default=None,
        help="TOML configuration file (SI units; see `rads config show`)",
    )


def register_modules(package: ModuleType, subparsers: argparse._SubParsersAction) -> None:
    """Call ``register(subparsers)`` of every module of ``package``, in name order.

    Modules whose name starts with ``_`` and modules without ``register`` are skipped; this is
    how ``rads`` finds its commands (:mod:`server.cli`) and ``rads bench`` its benchmarks
    (:mod:`server.bench`).
    """
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{package.__name__}.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(subparsers)


def load_config(path: Path | None) -> RadsConfig:
    """Load the configuration from ``path`` (defaults when None); CliError on failure."""
    if path is None:
        return RadsConfig()
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CliError(f"cannot read config file {path}: {exc.strerror}") from exc
    try:
        return loads(text)
    except ConfigError as exc:
        raise CliError(f"invalid config {path}: {exc}") from exc


def fail(message: str) -> int:
    """Print ``rads: error: message`` on stderr and return exit code 2."""
    print(f"rads: error: {message}", file=sys.stderr)
    return 2


def guarded(func):  # type: ignore[no-untyped-def]
    """Wrap a command so CliError/ConfigError become a clean message and exit code 2."""

    def run(args: argparse.Namespace) -> int:
        try:
            return int(func(args) or 0)
        except (CliError, ConfigError) as exc:
            return fail(str(exc))

    run.__doc__ = func.__doc__
    return run
