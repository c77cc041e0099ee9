"""Safety supervisor: the one state machine of the control loop, its watchdogs and the
last-line clamp of every command before the drives (issue 7).

States and transitions
----------------------
========== ========================================= ==========================================
from       to (cause)                                 how it is left
========== ========================================= ==========================================
idle       tracking (``start``)                       drives enabled, control starts
tracking   hold (``operator``)                        ``Start``
tracking   hold (``lost_tip``: no tip in              ``recover_frames`` good frames in a row
           ``lost_frames_hold`` consecutive frames)   (or ``Start`` when ``stay_held``)
tracking   hold (``frame_timeout``: no new frame      the same good-frame recovery
           for ``frame_timeout`` s; ``frame_time_
           backwards``)
tracking   hold (``overrun``: ``overruns_hold``       ``recover_frames`` cycles without overrun
           overruns in a row, real-time clock only)
tracking   hold (``divergence``: ``divergence_frames`` the loop re-anchors the estimator on the
           measurements in a row rejected by the     next measurement (motors are still), then
           EKF gate)                                  ``recover_frames`` good frames
tracking   hold (``non_finite``, ``qp_failure``)      ``Start`` (the estimator is re-initialised)
any        estop (``estop``)                          ``Reset`` -> idle
any        fault (``drive``, ``following_error``,     ``Reset`` -> idle
           ``exception``)
estop,     idle (``reset``)                           ``Start``
fault
========== ========================================= ==========================================

In ``hold`` the motors keep their last position (no new setpoint, valve compensation
paused), the segmentation and the estimator keep running so the watchdogs can see the tip
come back. In ``estop`` and ``fault`` the drives are disabled. Every transition is a
:class:`Transition` with time, cycle and cause in :attr:`Supervisor.transitions`.

The clamp (:class:`SafetyClamp`) is the last line before the drives: whatever the
controller produced, the commanded tip (forward kinematics of the commanded input plus the
estimator's current model offset) is kept inside the tip box, within the tip-speed limit
per axis relative to the previous command, and outside every forbidden region; each
intervention is counted by kind.
"""

from __future__ import annotations

import collections
import enum
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rads_core.config import SupervisorConfig

from .commands import CommandError, EStop, Hold, Reset, Start

__all__ = [
    "Mode",
    "Transition",
    "Observation",
    "Supervisor",
    "check_mode_command",
    "SafetyClamp",
    "ClampResult",
    "AUTO_RECOVER",
]


_log = logging.getLogger("rads.supervisor")


class Mode(enum.StrEnum):
    """Supervisor state."""

    IDLE = "idle"
    TRACKING = "tracking"
    HOLD = "hold"
    ESTOP = "estop"
    FAULT = "fault"

    def __str__(self) -> str:
        return self.value


#: Hold causes that clear by themselves once the condition is gone.
AUTO_RECOVER = frozenset({"lost_tip", "frame_timeout", "frame_time_backwards", "overrun",
                          "divergence"})


@dataclass(frozen=True)
class Transition:
    """One logged state change."""

    t: float
    cycle: int
    source: str
    target: str
    cause: str
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict."""
        return {"t": self.t, "cycle": self.cycle, "from": self.source, "to": self.target,
                "cause": self.cause, "message": self.message}


@dataclass
class Observation:
    """What the loop saw in one cycle, fed to :meth:`Supervisor.observe`.

    Attributes
    ----------
    new_frame : bool
        A frame with a new index arrived this cycle.
    frame_age : float or None
        Time since the last new frame arrived [s] (None before the first frame).
    frame_backwards : bool
        The new frame's exposure time is earlier than the previous frame's.
    tip_found : bool or None
        Segmentation found the tip in the new frame (None without a new frame).
    gated : bool or None
        The estimator rejected the measurement as an outlier (None: no measurement).
    overrun : bool
        The previous cycle overran its deadline (real-time clock only).
    finite : bool
        Estimate and command are finite.
    """

    new_frame: bool = False
    frame_age: float | None = None
    frame_backwards: bool = False
    tip_found: bool | None = None
    gated: bool | None = None
    overrun: bool = False
    finite: bool = True


def check_mode_command(mode: Mode, cmd: Any) -> None:
    """Raise :class:`CommandError` when a mode command is not allowed in ``mode``.

    ``EStop`` is always allowed; ``Start`` from idle/hold/tracking; ``Hold`` from
    tracking/hold; ``Reset`` from estop/fault/idle.
    """
    if isinstance(cmd, EStop):
        return
    if isinstance(cmd, Start):
        if mode in (Mode.ESTOP, Mode.FAULT):
            raise CommandError("", f"cannot start from {mode.value}: reset first")
        return
    if isinstance(cmd, Hold):
        if mode not in (Mode.TRACKING, Mode.HOLD):
            raise CommandError("", f"cannot hold from {mode.value}: not tracking")
        return
    if isinstance(cmd, Reset):
        if mode in (Mode.TRACKING, Mode.HOLD):
            raise CommandError("", f"reset only leaves estop or fault (mode is {mode.value}); use hold")
        return
    raise CommandError("", f"not a mode command: {type(cmd).__name__}")


@dataclass
class _Counters:
    lost: int = 0
    good: int = 0
    gated: int = 0
    overruns: int = 0
    clean_cycles: int = 0
    qp_failures: int = 0


class Supervisor:
    """The state machine with its watchdogs (thresholds from ``[supervisor]``).

    Parameters
    ----------
    cfg : SupervisorConfig
        Thresholds.
    history : int
        Number of transitions kept in :attr:`transitions`.

    Notes
    -----
    Not thread-safe: only the loop thread calls it. Readers get :meth:`state` copies
    through the loop's snapshot.
    """

    def __init__(self, cfg: SupervisorConfig, history: int = 200) -> None:
        self.cfg = cfg
        self.mode = Mode.IDLE
        self.hold_reason: str | None = None
        self.fault_message: str | None = None
        self.transitions: collections.deque[Transition] = collections.deque(maxlen=history)
        self.transition_count = 0
        self._c = _Counters()
        self._t = 0.0
        self._cycle = 0

    # --- transitions ---------------------------------------------------------------

    def _go(self, target: Mode, cause: str, message: str = "") -> Transition:
        tr = Transition(self._t, self._cycle, self.mode.value, target.value, cause, message)
        self.transitions.append(tr)
        level = logging.WARNING if target in (Mode.FAULT, Mode.ESTOP, Mode.HOLD) else logging.INFO
        _log.log(level, "t=%.3f cycle %d: %s -> %s (%s) %s", tr.t, tr.cycle, tr.source,
                 tr.target, cause, message)
        self.transition_count += 1
        self.mode = target
        self.hold_reason = cause if target is Mode.HOLD else None
        if target is Mode.FAULT:
            self.fault_message = message or cause
        self._c = _Counters()
        return tr

    def set_time(self, t: float, cycle: int) -> None:
        """Time and cycle stamped on the next transitions."""
        self._t = t
        self._cycle = cycle

    def command(self, cmd: Any) -> Transition | None:
        """Apply a mode command at the cycle boundary; re-checks it (state may have moved).

        Raises
        ------
        CommandError
            The command is not allowed in the current mode (nothing changes).
        """
        check_mode_command(self.mode, cmd)
        src = getattr(cmd, "source", "operator")
        if isinstance(cmd, EStop):
            if self.mode is Mode.ESTOP:
                return None
            return self._go(Mode.ESTOP, "estop", f"from {src}")
        if isinstance(cmd, Start):
            if self.mode is Mode.TRACKING:
                return None
            return self._go(Mode.TRACKING, "start", f"from {src}")
        if isinstance(cmd, Hold):
            if self.mode is Mode.HOLD and self.hold_reason == "operator":
                return None
            return self._go(Mode.HOLD, "operator", f"from {src}")
        if isinstance(cmd, Reset):
            if self.mode is Mode.IDLE:
                return None
            self.fault_message = None
            return self._go(Mode.IDLE, "reset", f"from {src}")
        return None

    def fault(self, cause: str, message: str) -> Transition | None:
        """Enter ``fault`` (drive problem, exception in a cycle); idempotent while faulted."""
        if self.mode is Mode.FAULT:
            return None
        return self._go(Mode.FAULT, cause, message)

    def hold(self, cause: str, message: str = "") -> Transition | None:
        """Enter ``hold`` from ``tracking`` (no-op in other modes)."""
        if self.mode is not Mode.TRACKING:
            return None
        return self._go(Mode.HOLD, cause, message)

    # --- watchdogs -----------------------------------------------------------------

    def observe(self, obs: Observation) -> Transition | None:
        """Run the watchdogs on one cycle's observation; returns a transition if any.

        Called after measurement processing and (in tracking) after the controller.
        """
        cfg, c = self.cfg, self._c
        if self.mode not in (Mode.TRACKING, Mode.HOLD):
            return None
        # counters
        if obs.new_frame:
            if obs.tip_found and not obs.gated:
                c.good += 1
                c.lost = 0
            else:
                c.good = 0
                c.lost += 1
            if obs.gated:
                c.gated += 1
            elif obs.tip_found:
                c.gated = 0
        if obs.overrun:
            c.overruns += 1
            c.clean_cycles = 0
        else:
            c.overruns = 0
            c.clean_cycles += 1

        if self.mode is Mode.TRACKING:
            if not obs.finite:
                return self._go(Mode.HOLD, "non_finite", "NaN or inf in the estimate or command")
            if obs.frame_backwards:
                return self._go(Mode.HOLD, "frame_time_backwards", "frame exposure time went backwards")
            if obs.frame_age is not None and obs.frame_age > cfg.frame_timeout:
                return self._go(Mode.HOLD, "frame_timeout", f"no new frame for {obs.frame_age:.3f} s")
            if c.gated >= cfg.divergence_frames:
                return self._go(Mode.HOLD, "divergence",
                                f"{c.gated} consecutive measurements rejected by the gate")
            if c.lost >= cfg.lost_frames_hold:
                return self._go(Mode.HOLD, "lost_tip", f"tip not found in {c.lost} consecutive frames")
            if c.overruns >= cfg.overruns_hold:
                return self._go(Mode.HOLD, "overrun", f"{c.overruns} loop overruns in a row")
            return None

        # HOLD: automatic recovery for the transient causes
        reason = self.hold_reason
        if reason not in AUTO_RECOVER:
            return None
        if reason == "lost_tip" and cfg.stay_held:
            return None
        if reason == "overrun":
            if c.clean_cycles >= cfg.recover_frames:
                return self._go(Mode.TRACKING, "recovered", "no overrun for "
                                f"{c.clean_cycles} cycles")
            return None
        frame_ok = obs.frame_age is None or obs.frame_age <= cfg.frame_timeout
        if c.good >= cfg.recover_frames and frame_ok and obs.finite:
            return self._go(Mode.TRACKING, "recovered", f"{c.good} good frames after {reason}")
        return None

    def observe_control(self, qp_ok: bool, finite: bool) -> Transition | None:
        """Watchdogs on the controller output (called in ``tracking`` after the controller).

        A non-finite increment holds at once; ``qp_failures_hold`` failed solves in a row
        hold (each failed solve already means ``a = 0``: the command is kept).
        """
        if self.mode is not Mode.TRACKING:
            return None
        c = self._c
        if not finite:
            return self._go(Mode.HOLD, "non_finite", "NaN or inf in the controller output")
        if qp_ok:
            c.qp_failures = 0
            return None
        c.qp_failures += 1
        if c.qp_failures >= self.cfg.qp_failures_hold:
            return self._go(Mode.HOLD, "qp_failure", f"{c.qp_failures} QP failures in a row")
        return None

    def state(self) -> dict[str, Any]:
        """JSON-able summary (mode, hold reason, fault message, recent transitions)."""
        return {
            "mode": self.mode.value,
            "hold_reason": self.hold_reason,
            "fault": self.fault_message,
            "transitions": [tr.to_dict() for tr in self.transitions],
        }


# --------------------------------------------------------------------------------------
# Last-line clamp
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClampResult:
    """Outcome of :meth:`SafetyClamp.apply`.

    Attributes
    ----------
    u : ndarray (2,)
        Input to send (equal to the request when nothing was clamped).
    p_cmd : ndarray (2,)
        Commanded tip (x, y) [m] after the clamp (kinematics + model offset).
    kinds : tuple of str
        What was clamped: ``"box"``, ``"speed"``, ``"region"``, ``"unreachable"``.
    """

    u: NDArray[np.float64]
    p_cmd: NDArray[np.float64]
    kinds: tuple[str, ...] = ()

    @property
    def clamped(self) -> bool:
        """Whether anything was changed."""
        return bool(self.kinds)


def _nearest_outside(verts: NDArray[np.float64], p: NDArray[np.float64], margin: float) -> NDArray[np.float64]:
    """Nearest point to ``p`` on the boundary of the convex polygon, pushed out by margin."""
    a = verts
    b = np.roll(verts, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    q = a + t[:, None] * ab
    d = np.linalg.norm(q - p, axis=1)
    i = int(np.argmin(d))
    # outward normal of edge i (polygon orientation independent)
    n = np.array([ab[i, 1], -ab[i, 0]])
    n /= np.linalg.norm(n)
    centroid = verts.mean(axis=0)
    if np.dot(n, q[i] - centroid) < 0:
        n = -n
    return q[i] + margin * n


def _inside(verts: NDArray[np.float64], p: NDArray[np.float64], tol: float) -> bool:
    """True when ``p`` is inside the convex polygon deeper than ``tol`` [m]."""
    a = verts
    b = np.roll(verts, -1, axis=0)
    ab = b - a
    n = np.column_stack([ab[:, 1], -ab[:, 0]])
    n /= np.linalg.norm(n, axis=1)[:, None]
    centroid = verts.mean(axis=0)
    sign = np.sign(np.einsum("ij,ij->i", n, centroid - a))
    n = n * (-sign)[:, None]  # outward
    s = np.einsum("ij,ij->i", n, p - a)  # > 0 outside that edge
    return bool(np.all(s < -tol))


@dataclass
class SafetyClamp:
    """Last-line clamp of every command (issue 7): tip box, tip speed, forbidden regions.

    The commanded tip is ``p_cmd = f(u) + offset`` with ``f`` the model forward kinematics
    (eq. 12, via ``rads_core.kinematics.input_to_tip``) and ``offset`` the estimator's
    current difference between its estimated tip and ``f`` of its estimated input (the
    bias the EKF learned), so the check is on the best prediction of where the tip goes.

    Parameters
    ----------
    geom : rads_core.kinematics.SheathGeometry
        Model geometry.
    parametrisation : str
        Input parametrisation (``"curvature"`` or ``"arc"``).
    period : float
        Control period T_s [s].
    speed_tolerance : float
        Relative slack on the speed limit before clamping (the MPC imposes the limit on
        the linearisation J_R a; the exact kinematics differ slightly).
    position_tolerance : float
        Slack [m] on the box and region checks before clamping.
    """

    geom: Any
    parametrisation: str
    period: float
    speed_tolerance: float = 0.05
    position_tolerance: float = 2e-5
    counts: dict[str, int] = field(default_factory=lambda: {
        "box": 0, "speed": 0, "region": 0, "unreachable": 0, "total": 0})

    def tip(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Model tip (x, y) [m] of input ``u``."""
        from rads_core.kinematics import input_to_tip

        return np.asarray(input_to_tip(self.geom, np.asarray(u, float), self.parametrisation),
                          dtype=float)[:2]

    def apply(
        self,
        u_cmd: NDArray[np.float64],
        u_prev: NDArray[np.float64],
        offset: NDArray[np.float64],
        regions: list[NDArray[np.float64]],
        position_max: float,
        speed_max: float,
    ) -> ClampResult:
        """Clamp the requested input ``u_cmd`` given the previous command ``u_prev``.

        Returns the input to send, the commanded tip and which limits acted.
        """
        from rads_core.kinematics import input_from_tip

        off = np.asarray(offset, dtype=float)[:2]
        p_prev = self.tip(u_prev) + off
        p = self.tip(u_cmd) + off
        kinds: list[str] = []
        if not np.all(np.isfinite(p)):
            return ClampResult(np.asarray(u_prev, float).copy(), p_prev, ("unreachable",))
        # speed, per axis, relative to the previous command
        dmax = speed_max * self.period * (1.0 + self.speed_tolerance)
        d = p - p_prev
        if np.any(np.abs(d) > dmax):
            lim = speed_max * self.period
            p = p_prev + np.clip(d, -lim, lim)
            kinds.append("speed")
        # box
        box = position_max + self.position_tolerance
        if np.any(np.abs(p) > box):
            p = np.clip(p, -position_max, position_max)
            kinds.append("box")
        # regions: project onto the nearest boundary point; if that leaves the speed box
        # or the tip box (or touches another region), stop instead where the straight move
        # from the previous command enters the first region (feasible: that segment lies in
        # the convex speed and tip boxes and, before the entry, outside every region).
        tol = self.position_tolerance
        if any(_inside(v, p, tol) for v in regions):
            kinds.append("region")
            target = p
            q = p
            for v in regions:
                if _inside(v, q, tol):
                    q = _nearest_outside(v, q, 0.0)
            ok = (not any(_inside(v, q, tol) for v in regions)
                  and np.all(np.abs(q - p_prev) <= dmax)
                  and np.all(np.abs(q) <= box))
            if ok:
                p = q
            elif any(_inside(v, p_prev, tol) for v in regions):
                p = p_prev  # already inside (should not happen): do not move
            else:
                lo, hi = 0.0, 1.0  # lo: outside, hi: inside
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    if any(_inside(v, p_prev + mid * (target - p_prev), tol) for v in regions):
                        hi = mid
                    else:
                        lo = mid
                p = p_prev + lo * (target - p_prev)
        if not kinds:
            return ClampResult(np.asarray(u_cmd, float).copy(), p, ())
        try:
            u = np.asarray(input_from_tip(self.geom, p - off, self.parametrisation), dtype=float)
            if not np.all(np.isfinite(u)):
                raise ValueError("non-finite inverse kinematics")
        except Exception:  # noqa: BLE001 - any IK failure means: do not move
            u = np.asarray(u_prev, float).copy()
            p = p_prev
            kinds.append("unreachable")
        for k in kinds:
            self.counts[k] = self.counts.get(k, 0) + 1
        self.counts["total"] += 1
        return ClampResult(u, p, tuple(kinds))


def finite(*arrays: Any) -> bool:
    """True when every value of every array is finite."""
    for a in arrays:
        if a is None:
            continue
        arr = np.asarray(a, dtype=float)
        if not np.all(np.isfinite(arr)):
            return False
    return True

