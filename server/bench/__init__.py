"""Benchmarks behind ``rads bench NAME``.

Each module here that defines ``register(subparsers)`` adds one ``rads bench`` subcommand;
``server.cli.bench`` discovers them. Benchmarks print figures; tests never assert timings.
"""
