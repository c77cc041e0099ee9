"""Process wiring of ``rads serve``: control loop thread + uvicorn (one worker) + viser.

One process, three parts (DESIGN.md section 7):

* the control loop thread (:class:`server.loop.ControlService`),
* FastAPI on uvicorn with a single worker in its own thread, on a socket this module binds
  itself — so a taken port is refused with a clear message before anything starts,
* the viser 3D console (:class:`console.app.Console3D`) on its own port, also refused
  when taken (viser on its own would silently move to the next free port).

Shutdown order (Ctrl-C / SIGTERM / :meth:`ConsoleProcess.stop`): the motors are disabled
first (an e-stop through the command layer, then ``actuators.disable()`` directly), then
the loop thread stops, then the web servers, then the backend is closed.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from rads_core.config import RadsConfig
from server.api.auth import generate_token

__all__ = [
    "PortInUseError", "ConsoleProcess", "resolve_token", "bind_socket", "build_service",
    "prioritise_loop",
]

LOOP_THREAD_NAME = "rads-control-loop"
GIL_SWITCH_INTERVAL = 0.0005
"""Seconds a thread may hold the GIL before it must offer it (CPython default 0.005)."""


def prioritise_loop(priority: int = 50) -> str:
    """Give the control-loop thread real-time scheduling and shorten the GIL switch interval.

    The loop shares the GIL with uvicorn and viser; with the default 5 ms switch interval
    a busy web thread can delay a cycle start by several milliseconds. This sets
    ``sys.setswitchinterval(0.5 ms)`` for the process, freezes the objects of the start-up
    (:func:`gc.freeze`, so a full collection no longer pauses for long), makes OpenCV and
    OpenBLAS single-threaded (no waiting for lower-priority workers) and, when permitted (root or
    ``CAP_SYS_NICE``), ``SCHED_FIFO`` at ``priority`` for the thread named
    ``rads-control-loop``, else a nice value of -10, else nothing.

    Returns
    -------
    str
        What was applied (for the start-up message).
    """
    import gc
    import sys

    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    # A full (generation 2) collection scans every live object while holding the GIL: with
    # viser, FastAPI and the loop loaded that took hundreds of ms. Freeze what exists after
    # start-up (it is never collected) so later full passes only scan newer objects.
    gc.collect()
    gc.freeze()
    # Worker threads of OpenCV and OpenBLAS would run parallel sections of a cycle at a
    # lower priority than the loop (the cycle then waits for a preempted worker): run them
    # in the calling thread. The loop's matrices are small; nothing is lost.
    _single_threaded_math()
    helpers = _raise_helper_threads()
    thread = next((t for t in threading.enumerate() if t.name == LOOP_THREAD_NAME), None)
    if thread is None or thread.native_id is None:
        return "GIL switch interval 0.5 ms (loop thread not found)"
    tid = thread.native_id
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        return f"loop thread SCHED_FIFO {priority}, {helpers}, GIL switch interval 0.5 ms"
    except (AttributeError, PermissionError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, tid, -10)
        return f"loop thread nice -10, {helpers}, GIL switch interval 0.5 ms"
    except (AttributeError, PermissionError, OSError):
        return "GIL switch interval 0.5 ms (no permission to raise the loop priority)"


def _single_threaded_math() -> None:
    """``cv2.setNumThreads(0)`` and OpenBLAS (numpy's bundled copy) to one thread; best effort."""
    import ctypes

    try:
        import cv2

        cv2.setNumThreads(0)
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        pass
    try:
        with open("/proc/self/maps") as f:
            libs = {line.split()[-1] for line in f if "openblas" in line.lower() and ".so" in line}
    except OSError:
        return
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(ctypes.c_int(1))
                break


def _raise_helper_threads(rr_priority: int = 10, nice: int = -5) -> str:
    """Raise the CPU priority of this process's other threads (not the main thread).

    A web or console thread that holds the GIL and is preempted by another process would
    stall the loop (priority inversion through the GIL). They get ``SCHED_RR`` at a low
    real-time priority (below the loop's), else nice -5; threads they create later inherit
    it. The main thread keeps its priority so subprocesses it starts (for example browsers
    in a benchmark) do not inherit it. Best effort; returns what was applied.
    """
    main = threading.main_thread().native_id
    try:
        tids = [int(x) for x in os.listdir("/proc/self/task")]
    except OSError:
        return "helper threads unchanged"
    applied = "helper threads unchanged"
    for tid in tids:
        if tid == main:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(rr_priority))
            applied = f"web/console threads SCHED_RR {rr_priority}"
            continue
        except (AttributeError, PermissionError, OSError):
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
            applied = f"web/console threads nice {nice}"
        except (PermissionError, OSError):
            break
    return applied


class PortInUseError(RuntimeError):
    """A port ``rads serve`` needs is already taken; the message names it."""


def resolve_token(env: dict[str, str] | None = None) -> tuple[str, bool]:
    """The access token: ``RADS_TOKEN`` if set (>= 8 chars), else a new random one.

    Returns
    -------
    (token, generated)
        ``generated`` is True when the token was made up now (print it for the user).

    Raises
    ------
    ValueError
        ``RADS_TOKEN`` is set but shorter than 8 characters.
    """
    env = os.environ if env is None else env  # type: ignore[assignment]
    value = env.get("RADS_TOKEN")  # type: ignore[union-attr]
    if value is not None and value != "":
        if len(value) < 8:
            raise ValueError("RADS_TOKEN: must be at least 8 characters long")
        return value, False
    return generate_token(), True


def bind_socket(host: str, port: int, what: str) -> socket.socket:
    """A listening TCP socket on ``(host, port)`` or :class:`PortInUseError` naming ``what``."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise PortInUseError(
            f"{what} port {port} on {host} is not available ({exc.strerror or exc}); "
            f"is another rads serve running? choose another with --{what.replace(' ', '-')}-port"
        ) from None
    # Accepted connections inherit TCP_NODELAY: without it a response written in two
    # segments waits for the client's delayed ACK (~40 ms per request).
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def build_service(
    cfg: RadsConfig, backend: str = "sim", *, clock: Any = None, seed: int | None = None,
    controller: str = "mpc", recorder: Any = None,
) -> tuple[Any, Any]:
    """A :class:`server.loop.ControlService` on the backend called ``backend``.

    Parameters
    ----------
    cfg : RadsConfig
        Configuration.
    backend : str
        A name of :data:`server.backends.BUILDERS` (``sim``, ``fake-serial``, ``serial``).
    clock : Clock, optional
        Default: the real :class:`server.clock.MonotonicClock`.
    seed : int, optional
        Simulator seed.
    controller : str
        Controller name of the loop.
    recorder : SessionRecorder, optional
        Session recorder (engineer G's :mod:`server.recording`), called once per cycle.

    Returns
    -------
    (service, backend)
        The service is not started; close the backend after stopping it.
    """
    from server import backends
    from server.clock import MonotonicClock
    from server.loop import ControlService

    clock = clock if clock is not None else MonotonicClock()
    be = backends.build_backend(backend, cfg, clock, seed)
    try:
        service = ControlService(cfg, be.actuators, be.frames, clock=clock, beats=be.beats,
                                 truth=be.truth, controller=controller, recorder=recorder)
    except BaseException:
        be.close()
        raise
    return service, be


class ConsoleProcess:
    """The running console: loop + REST/WebSocket API + 3D console.

    Parameters
    ----------
    service : server.loop.ControlService
        The control service (not yet started).
    cfg : RadsConfig
        Configuration.
    token : str
        Access token for state-changing requests.
    host : str
        Bind address of both servers.
    api_port, console_port : int
        Ports (0: any free port).
    console : bool
        Start the viser console.
    on_close : callable, optional
        Called last on shutdown (e.g. close the backend's devices).
    realtime : bool
        Raise the loop thread's priority and shorten the GIL switch interval
        (:func:`prioritise_loop`).
    """

    def __init__(
        self,
        service: Any,
        cfg: RadsConfig,
        *,
        token: str,
        host: str = "127.0.0.1",
        api_port: int = 8000,
        console_port: int = 8080,
        console: bool = True,
        on_close: Callable[[], None] | None = None,
        realtime: bool = True,
    ) -> None:
        self.service = service
        self.cfg = cfg
        self.token = token
        self.host = host
        self.api_port = int(api_port)
        self.console_port = int(console_port)
        self.with_console = bool(console)
        self.on_close = on_close
        self.realtime = bool(realtime)
        self.priority_note = "default scheduling"
        self.console: Any = None
        self.igtl: Any = None
        self._uvicorn: Any = None
        self._api_thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._stopped = False
        self._lock = threading.Lock()

    @property
    def api_url(self) -> str:
        """Base URL of the REST API and dashboard."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.api_port}"

    @property
    def console_url(self) -> str | None:
        """URL of the 3D console (None when it is off)."""
        return None if self.console is None else self.console.url

    def start(self) -> None:
        """Bind the ports, start the console, the loop and the API; raise PortInUseError."""
        import uvicorn

        from console.app import Console3D, ConsolePortInUse
        from server.api import create_app

        self._sock = bind_socket(self.host, self.api_port, "api")
        self.api_port = self._sock.getsockname()[1]
        try:
            if self.with_console:
                if self.console_port != 0 and self.console_port == self.api_port:
                    raise PortInUseError(f"console port {self.console_port} equals the api port")
                self.console = Console3D(self.service, self.cfg, host=self.host,
                                         port=self.console_port, token=self.token)
                try:
                    self.console_port = self.console.start()
                except ConsolePortInUse as exc:
                    self.console = None
                    raise PortInUseError(str(exc)) from None
            from server.igtl import IgtlError, attach_igtl

            # OpenIGTLink bridge (off unless [igtl] enabled); never blocks the loop
            try:
                self.igtl = attach_igtl(self.cfg, self.service)
            except IgtlError as exc:
                raise PortInUseError(str(exc)) from None
            app = create_app(self.service, token=self.token, cfg=self.cfg,
                             console_url=self.console_url)
            config = uvicorn.Config(
                app, log_level="warning", access_log=False, lifespan="off", workers=1,
                timeout_graceful_shutdown=2, ws_ping_interval=None,
            )
            self._uvicorn = uvicorn.Server(config)
            self.service.start()
            self._api_thread = threading.Thread(
                target=self._uvicorn.run, kwargs={"sockets": [self._sock]},
                name="rads-api", daemon=True,
            )
            self._api_thread.start()
            deadline = time.monotonic() + 10.0
            while not self._uvicorn.started and time.monotonic() < deadline:
                if not self._api_thread.is_alive():
                    raise RuntimeError("the API server stopped during start-up")
                time.sleep(0.02)
            if self.realtime:
                # after every server thread exists: they all get the helper priority, and
                # the threads they start later inherit it
                self.priority_note = prioritise_loop()
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        """Disable the motors first, then stop the loop, the servers and the backend."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
        self._disable_motors()
        try:
            self.service.stop()
        except Exception:  # noqa: BLE001 - shutdown must go on
            pass
        try:
            self.service.actuators.disable()
        except Exception:  # noqa: BLE001
            pass
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
        if self._api_thread is not None:
            self._api_thread.join(timeout=5.0)
        if self._sock is not None:
            self._sock.close()
        if self.console is not None:
            self.console.stop()
        if self.igtl is not None:
            try:
                self.igtl.close()
            except Exception:  # noqa: BLE001
                pass
        if hasattr(self.service, "close"):
            try:
                self.service.close()
            except Exception:  # noqa: BLE001
                pass
        if self.on_close is not None:
            self.on_close()

    def _disable_motors(self) -> None:
        """E-stop through the command layer and wait one or two cycles, then disable."""
        from server import commands as cmds

        try:
            if getattr(self.service, "running", False):
                self.service.submit(cmds.EStop(source="shutdown"))
                deadline = time.monotonic() + 3 * float(self.cfg.loop.period) + 0.2
                while time.monotonic() < deadline:
                    if str(self.service.snapshot().mode) in ("estop", "fault"):
                        break
                    time.sleep(0.005)
        except Exception:  # noqa: BLE001
            pass
        try:
            self.service.actuators.disable()
        except Exception:  # noqa: BLE001
            pass
