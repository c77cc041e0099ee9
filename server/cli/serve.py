"""``rads serve``: the operator console (control loop + REST/WebSocket API + 3D console)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any

from server.cli._common import CliError, add_config_argument, guarded, load_config

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads serve``."""
    p = sub.add_parser(
        "serve",
        help="run the operator console (control loop, REST API, 3D console)",
        description=(
            "Run the control loop, the REST/WebSocket API with the browser dashboard and the "
            "viser 3D console in one process. State-changing requests need the access token "
            "(RADS_TOKEN, or a random one printed at start). Ctrl-C disables the motors and exits."
        ),
    )
    p.add_argument("--backend", default="sim", metavar="NAME",
                   help="sim (default: embedded simulator), fake-serial or serial")
    add_config_argument(p)
    p.add_argument("--host", default=None, help="bind address (default: [server].host, 127.0.0.1)")
    p.add_argument("--api-port", type=int, default=None,
                   help="REST API + dashboard port (default: [server].api_port, 8000)")
    p.add_argument("--console-port", type=int, default=None,
                   help="viser 3D console port (default: [server].console_port, 8080)")
    p.add_argument("--no-console", action="store_true", help="do not start the 3D console")
    p.add_argument("--seed", type=int, default=None, help="simulator seed (default: [plant].seed)")
    p.add_argument("--record", action="store_true",
                   help="record the session to [recording].directory (also when [recording].enabled)")
    p.add_argument("--no-realtime", action="store_true",
                   help="do not raise the loop thread's priority (SCHED_FIFO when permitted)")
    p.set_defaults(func=guarded(_serve))


def _check_port(name: str, value: int) -> int:
    if not 0 <= value <= 65535:
        raise CliError(f"--{name}: {value} is not a TCP port (0..65535)")
    return value


def _serve(args: argparse.Namespace) -> int:
    """Run until Ctrl-C / SIGTERM."""
    from server import backends
    from server.service import ConsoleProcess, PortInUseError, build_service, resolve_token

    cfg = load_config(args.config)
    if args.backend not in backends.BUILDERS:
        raise CliError(
            f"--backend: {args.backend!r} is not available (known: {', '.join(backends.BUILDERS)})"
        )
    host = args.host or cfg.server.host
    api_port = _check_port("api-port", args.api_port if args.api_port is not None else cfg.server.api_port)
    console_port = _check_port(
        "console-port", args.console_port if args.console_port is not None else cfg.server.console_port
    )
    try:
        token, generated = resolve_token()
    except ValueError as exc:
        raise CliError(str(exc)) from None
    recorder = None
    if args.record or cfg.recording.enabled:
        from server.recording.writer import open_session_recorder

        try:
            recorder = open_session_recorder(cfg, prefix="serve", force=True,
                                             metadata={"backend": args.backend})
        except OSError as exc:
            raise CliError(f"cannot open a recording in {cfg.recording.directory}: {exc}") from None
    try:
        service, backend = build_service(cfg, args.backend, seed=args.seed, recorder=recorder)
    except (OSError, ValueError, RuntimeError) as exc:
        if recorder is not None:
            recorder.close()
        raise CliError(f"cannot open the {args.backend} backend: {exc}") from None

    def close_devices() -> None:
        backend.close()
        if recorder is not None:
            recorder.close()

    proc = ConsoleProcess(service, cfg, token=token, host=host, api_port=api_port,
                          console_port=console_port, console=not args.no_console,
                          on_close=close_devices, realtime=not args.no_realtime)
    try:
        proc.start()
    except PortInUseError as exc:
        raise CliError(str(exc)) from None

    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(f"RADS console ({args.backend} backend) running", flush=True)
        print(f"  dashboard : {proc.api_url}/", flush=True)
        print(f"  API docs  : {proc.api_url}/docs", flush=True)
        if proc.console_url:
            print(f"  3D console: {proc.console_url}", flush=True)
        source = "generated" if generated else "from RADS_TOKEN"
        if proc.igtl is not None:
            print(f"  OpenIGTLink: {cfg.igtl.host}:{proc.igtl.port} "
                  f"({cfg.igtl.tip_device}, {cfg.igtl.image_device})", flush=True)
        print(f"  access token ({source}): {token}", flush=True)
        print(f"  scheduling: {proc.priority_note}", flush=True)
        if recorder is not None:
            print(f"  recording : {getattr(recorder, 'path', cfg.recording.directory)}", flush=True)
        print("Press Ctrl-C to disable the motors and stop.", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        print("stopping: motors disabled first ...", file=sys.stderr, flush=True)
        proc.stop()
        for s, h in old.items():
            signal.signal(s, h)
        print("stopped", file=sys.stderr, flush=True)
    return 0
