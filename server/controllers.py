"""The controllers the loop can run, behind one small interface.

``"mpc"``
    C's :class:`rads_core.mpc.TipMpc` (paper eqs. 20-49) on the EKF estimate with the full
    reference preview ``r(k+i) = r_AHV(k+i) + r_d(k+i)``, i = 1..N (eq. 25).
``"mpc-no-preview"``
    The same MPC, but the valve term of the reference is frozen at its current value over
    the horizon (``r(k+i) = r_AHV(k) + r_d(k+i)``): what the MPC does without the a-priori
    valve model. On the circle cases (no valve term) it equals ``"mpc"``.
``"pid"``
    A PID on the *measured* tip (the segmented position, delayed by the imaging latency),
    acting through the inverse differential kinematics: tip velocity
    ``v = K_p e + K_i integral(e) + K_d de/dt`` with ``e = r(t_exp) - z(t_exp)`` (the
    reference at the measurement's exposure time), saturated to the speed box, mapped to
    an input increment ``a = J_R^+ v T_s`` with the model Jacobian ``J_R`` (eq. 14) at the
    current input (damped least squares). Gains in ``[loop]`` (``pid_kp``, ``pid_ki``,
    ``pid_kd``); the defaults were tuned on the simulator (see ``rads experiment compare``).

The loop builds the reference preview; a controller only turns a :class:`ControlInput`
into a :class:`ControlOutput`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from rads_core.config import RadsConfig

__all__ = [
    "CONTROLLERS",
    "ControlInput",
    "ControlOutput",
    "Controller",
    "MpcController",
    "PidController",
    "make_controller",
]

CONTROLLERS = ("mpc", "mpc-no-preview", "pid")


@dataclass(frozen=True)
class ControlInput:
    """What a controller gets each cycle (SI).

    Attributes
    ----------
    t : float
        Loop time [s] of this cycle (step k).
    p : ndarray (3,)
        Estimated present tip (EKF) [m].
    u : ndarray (2,)
        Current input (last command) in the configured parametrisation.
    a_prev : ndarray (2,)
        Previous increment.
    reference : ndarray (N, 2)
        Preview r(k+1..k+N) [m] (valve term frozen for ``mpc-no-preview``).
    regions : list
        Forbidden :class:`rads_core.regions.ConvexRegion` objects.
    position_max, speed_max : float
        Active limits [m], [m/s].
    measured : ndarray (2,) or None
        Newest segmented tip [m] when a new one arrived this cycle.
    measured_reference : ndarray (2,) or None
        Reference at that measurement's exposure time [m].
    """

    t: float
    p: NDArray[np.float64]
    u: NDArray[np.float64]
    a_prev: NDArray[np.float64]
    reference: NDArray[np.float64]
    regions: list[Any]
    position_max: float
    speed_max: float
    measured: NDArray[np.float64] | None = None
    measured_reference: NDArray[np.float64] | None = None


@dataclass(frozen=True)
class ControlOutput:
    """What a controller returns.

    Attributes
    ----------
    a : ndarray (2,)
        Increment to apply now.
    u_next : ndarray (2,)
        ``u + a``.
    ok : bool
        Solved (False: ``a = 0``, hold).
    status : str
        Solver status text.
    predicted : ndarray (N, 2) or None
        Predicted tip path [m].
    slack_max : float
        Largest constraint slack used [m].
    solve_time : float
        Solver time [s].
    """

    a: NDArray[np.float64]
    u_next: NDArray[np.float64]
    ok: bool
    status: str
    predicted: NDArray[np.float64] | None = None
    slack_max: float = 0.0
    solve_time: float = 0.0


class Controller(Protocol):
    """A controller choice of the loop."""

    name: str
    #: Whether the loop should give the valve term of the reference over the horizon.
    preview: bool

    def compute(self, inp: ControlInput) -> ControlOutput:
        """One control step."""
        ...

    def set_limits(self, position_max: float, speed_max: float) -> None:
        """Active limits changed (never beyond the configuration)."""
        ...

    def reset(self) -> None:
        """Forget internal state (start, recovery)."""
        ...


class MpcController:
    """The MPC (``"mpc"`` or ``"mpc-no-preview"``): a thin adapter over ``TipMpc``.

    It plans in the estimator's *effective* input (``ControlInput.u`` is the EKF's ``u``,
    ``J_R`` is evaluated there), so its increment is the one the tip should see; the loop
    maps it to the command with the inverse of the EKF's increment gain.
    """

    #: The increment ``a`` is in the effective input space (see :class:`ControlOutput`).
    effective = True

    def __init__(self, cfg: RadsConfig, geom: Any, period: float, *, preview: bool = True) -> None:
        from rads_core.mpc import TipMpc

        self.name = "mpc" if preview else "mpc-no-preview"
        self.preview = preview and cfg.mpc.preview
        self.mpc = TipMpc(cfg.mpc, cfg.limits, geom, period)
        self.horizon = cfg.mpc.horizon

    def compute(self, inp: ControlInput) -> ControlOutput:
        """Solve the QP for this cycle (eq. 26 with constraints 23, 24 and the regions)."""
        from rads_core.mpc import MpcState

        res = self.mpc.solve(MpcState(p=inp.p, u=inp.u, a_prev=inp.a_prev), inp.reference,
                             inp.regions)
        return ControlOutput(
            a=np.asarray(res.a, dtype=float), u_next=np.asarray(res.u_next, dtype=float),
            ok=bool(res.ok), status=str(getattr(res.status, "value", res.status)),
            predicted=None if res.predicted is None else np.asarray(res.predicted, dtype=float),
            slack_max=float(res.slack_max), solve_time=float(res.solve_time),
        )

    def set_limits(self, position_max: float, speed_max: float) -> None:
        """Forward to ``TipMpc.set_limits``."""
        self.mpc.set_limits(position_max, speed_max)

    def reset(self) -> None:
        """Drop the warm start if the MPC offers it."""
        reset = getattr(self.mpc, "reset", None)
        if callable(reset):
            reset()


class PidController:
    """PID on the measured tip through the inverse differential kinematics (baseline).

    Parameters
    ----------
    cfg : RadsConfig
        Gains ``loop.pid_kp`` [1/s], ``loop.pid_ki`` [1/s^2], ``loop.pid_kd`` [1].
    geom : SheathGeometry
        Model geometry for the Jacobian (eq. 14).
    period : float
        T_s [s].
    """

    preview = False
    #: The increment is a commanded one (the baseline does not use the estimated gain).
    effective = False

    def __init__(self, cfg: RadsConfig, geom: Any, period: float) -> None:
        self.name = "pid"
        self.kp = float(cfg.loop.pid_kp)
        self.ki = float(cfg.loop.pid_ki)
        self.kd = float(cfg.loop.pid_kd)
        self.geom = geom
        self.period = float(period)
        self.parametrisation = cfg.mpc.parametrisation
        self.position_max = cfg.limits.position_max
        self.speed_max = cfg.limits.speed_max
        self.reset()

    def reset(self) -> None:
        """Zero the integrator and the derivative memory."""
        self._integral = np.zeros(2)
        self._e_prev: NDArray[np.float64] | None = None
        self._v = np.zeros(2)

    def set_limits(self, position_max: float, speed_max: float) -> None:
        """Active limits (the speed saturation uses them)."""
        self.position_max = position_max
        self.speed_max = speed_max

    def compute(self, inp: ControlInput) -> ControlOutput:
        """One PID step; keeps the last velocity between measurements."""
        from rads_core.kinematics import input_jacobian

        vmax = inp.speed_max
        if inp.measured is not None and inp.measured_reference is not None:
            e = np.asarray(inp.measured_reference, float) - np.asarray(inp.measured, float)
            de = np.zeros(2) if self._e_prev is None else (e - self._e_prev) / self.period
            self._e_prev = e
            v_unsat = self.kp * e + self.ki * (self._integral + e * self.period) + self.kd * de
            v = np.clip(v_unsat, -vmax, vmax)
            # conditional integration (anti-windup): integrate only when not saturated
            # in the direction of the error
            sat = (np.abs(v_unsat) > vmax) & (np.sign(v_unsat) == np.sign(e))
            self._integral = np.where(sat, self._integral, self._integral + e * self.period)
            self._v = v
        v = self._v
        J = np.asarray(input_jacobian(self.geom, inp.u, self.parametrisation), dtype=float)[:2, :]
        lam = 1e-8
        a = np.linalg.solve(J.T @ J + lam * np.eye(2), J.T @ (v * self.period))
        if not np.all(np.isfinite(a)):
            return ControlOutput(np.zeros(2), np.asarray(inp.u, float).copy(), False, "pid non-finite")
        return ControlOutput(a=a, u_next=np.asarray(inp.u, float) + a, ok=True, status="pid")


def make_controller(name: str, cfg: RadsConfig, geom: Any, period: float) -> Controller:
    """Build the controller called ``name`` (one of :data:`CONTROLLERS`).

    Raises
    ------
    ValueError
        Unknown name (the message lists the choices).
    """
    if name == "mpc":
        return MpcController(cfg, geom, period, preview=True)
    if name == "mpc-no-preview":
        return MpcController(cfg, geom, period, preview=False)
    if name == "pid":
        return PidController(cfg, geom, period)
    raise ValueError(f"controller: {name!r} is not one of {', '.join(CONTROLLERS)}")
