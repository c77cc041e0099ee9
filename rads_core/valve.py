"""Aortic heart valve (AHV) motion model, eqs. (31)-(32), Table 1, and its fitting.

The annulus motion in the image plane is a two-term Fourier series per axis,

    f_*(t) = a0 + a1 cos(w t) + b1 sin(w t) + a2 cos(2 w t) + b2 sin(2 w t),   (31)-(32)

with ``t = k / S_r`` [s] and one common frequency ``w = (w_x + w_y) / 2`` [rad/s]; the
heart rate is ``H_r = 60 w / (2 pi)`` BPM. Table 1 (millimetres) is the default, kept in
``ValveConfig`` in metres. Velocity and acceleration are analytic derivatives.

:func:`fit_valve_model` estimates ``w`` and all ten coefficients from annotated samples
(the manual segmentation of a pre-operative sequence) by nonlinear least squares, as the
paper's fit of Table 1 (R^2 = 0.86 / 0.97).

Units: SI inside (m, s, rad/s); coefficient order ``(a0, a1, b1, a2, b2)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from rads_core.config import ValveConfig

__all__ = [
    "ValveModel",
    "ValveSummary",
    "ValveFit",
    "ValveFitError",
    "fit_valve_model",
    "MIN_SAMPLES",
]

FloatArray = NDArray[np.float64]

#: Fewest samples accepted by :func:`fit_valve_model` (11 unknowns + 1).
MIN_SAMPLES = 12


class ValveFitError(ValueError):
    """The samples cannot be fitted (too few, bad time axis, NaNs, wrong shape, ...)."""


def _coefs(name: str, value: ArrayLike) -> FloatArray:
    arr = np.array(value, dtype=float).reshape(-1) if np.ndim(value) else np.array([value], float)
    if arr.shape != (5,):
        raise ValueError(f"ValveModel.{name}: expected 5 coefficients (a0, a1, b1, a2, b2), got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"ValveModel.{name}: coefficients must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class ValveSummary:
    """Ranges and peak derivatives of a valve model over one cycle (DESIGN.md section 3).

    Attributes
    ----------
    x_range, y_range : tuple of float
        ``(min, max)`` position [m].
    peak_speed : ndarray, shape (2,)
        ``max |df/dt|`` per axis [m/s].
    peak_acceleration : ndarray, shape (2,)
        ``max |d2f/dt2|`` per axis [m/s^2].
    """

    x_range: tuple[float, float]
    y_range: tuple[float, float]
    peak_speed: FloatArray
    peak_acceleration: FloatArray


@dataclass(frozen=True, eq=False)
class ValveModel:
    """Two-term Fourier model of the AHV motion, eqs. (31)-(32).

    Parameters
    ----------
    x_coefficients, y_coefficients : array_like, shape (5,)
        ``(a0, a1, b1, a2, b2)`` of ``f_x`` and ``f_y`` [m].
    omega : float
        Common angular frequency [rad/s] (``(w_x + w_y)/2`` for Table 1).

    Raises
    ------
    ValueError
        Wrong coefficient count, non-finite values or ``omega <= 0``.
    """

    x_coefficients: FloatArray
    y_coefficients: FloatArray
    omega: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_coefficients", _coefs("x_coefficients", self.x_coefficients))
        object.__setattr__(self, "y_coefficients", _coefs("y_coefficients", self.y_coefficients))
        w = float(self.omega)
        if not math.isfinite(w) or w <= 0.0:
            raise ValueError(f"ValveModel.omega: expected a finite value > 0 rad/s, got {self.omega!r}")
        object.__setattr__(self, "omega", w)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ValveModel):
            return NotImplemented
        return (
            self.omega == other.omega
            and bool(np.array_equal(self.x_coefficients, other.x_coefficients))
            and bool(np.array_equal(self.y_coefficients, other.y_coefficients))
        )

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def from_config(cls, cfg: ValveConfig) -> ValveModel:
        """Model of the ``[valve]`` section: ``omega = (omega_x + omega_y) / 2`` (section 2.3.3)."""
        return cls(
            np.asarray(cfg.x_coefficients, dtype=float),
            np.asarray(cfg.y_coefficients, dtype=float),
            0.5 * (cfg.omega_x + cfg.omega_y),
        )

    def to_config(self) -> ValveConfig:
        """The ``[valve]`` section reproducing this model (``omega_x = omega_y = omega``)."""
        from rads_core.config import ValveConfig

        return ValveConfig(
            x_coefficients=tuple(float(v) for v in self.x_coefficients),
            y_coefficients=tuple(float(v) for v in self.y_coefficients),
            omega_x=self.omega,
            omega_y=self.omega,
        )

    @property
    def coefficients(self) -> FloatArray:
        """Coefficients as an array of shape (5, 2): column 0 is x, column 1 is y [m]."""
        return np.stack([self.x_coefficients, self.y_coefficients], axis=-1)

    @property
    def heart_rate_bpm(self) -> float:
        """Heart rate ``H_r = 60 omega / (2 pi)`` [beats/min] (section 2.3.3)."""
        return 60.0 * self.omega / (2.0 * math.pi)

    @property
    def period(self) -> float:
        """Cycle length ``2 pi / omega`` [s]."""
        return 2.0 * math.pi / self.omega

    def _basis(self, t: ArrayLike, order: int) -> FloatArray:
        """Derivative ``order`` of ``[1, cos wt, sin wt, cos 2wt, sin 2wt]``, shape (..., 5)."""
        ta = np.asarray(t, dtype=float)
        w = self.omega
        wt = w * ta
        c1, s1, c2, s2 = np.cos(wt), np.sin(wt), np.cos(2 * wt), np.sin(2 * wt)
        const = np.ones_like(ta) if order == 0 else np.zeros_like(ta)
        if order == 0:
            cols = [const, c1, s1, c2, s2]
        elif order == 1:
            cols = [const, -w * s1, w * c1, -2 * w * s2, 2 * w * c2]
        elif order == 2:
            cols = [const, -w * w * c1, -w * w * s1, -4 * w * w * c2, -4 * w * w * s2]
        else:  # pragma: no cover - internal
            raise ValueError(f"order {order} not supported")
        return np.stack(cols, axis=-1)

    def position(self, t: ArrayLike) -> FloatArray:
        """Valve position ``[f_x, f_y]`` at times ``t``, eqs. (31)-(32).

        Parameters
        ----------
        t : array_like, shape (...)
            Time [s] (``t = k / S_r``).

        Returns
        -------
        ndarray, shape (..., 2)
            Position [m].
        """
        return self._basis(t, 0) @ self.coefficients

    def velocity(self, t: ArrayLike) -> FloatArray:
        """Analytic time derivative of eqs. (31)-(32): shape (..., 2) [m/s]."""
        return self._basis(t, 1) @ self.coefficients

    def acceleration(self, t: ArrayLike) -> FloatArray:
        """Analytic second time derivative of eqs. (31)-(32): shape (..., 2) [m/s^2]."""
        return self._basis(t, 2) @ self.coefficients

    def summary(self, samples: int = 20_000) -> ValveSummary:
        """Ranges, peak speed and peak acceleration over one cycle (dense sampling).

        Parameters
        ----------
        samples : int, optional
            Samples per cycle (relative error of the extrema ~ ``(2 pi / samples)**2``).

        Returns
        -------
        ValveSummary
        """
        t = np.linspace(0.0, self.period, samples, endpoint=False)
        p = self.position(t)
        v = np.abs(self.velocity(t)).max(axis=0)
        a = np.abs(self.acceleration(t)).max(axis=0)
        return ValveSummary(
            x_range=(float(p[:, 0].min()), float(p[:, 0].max())),
            y_range=(float(p[:, 1].min()), float(p[:, 1].max())),
            peak_speed=v,
            peak_acceleration=a,
        )


@dataclass(frozen=True, eq=False)
class ValveFit:
    """Result of :func:`fit_valve_model`.

    Attributes
    ----------
    model : ValveModel
        Joint fit (one common omega, eqs. 31-32) with time measured as in the input.
    r2 : ndarray, shape (2,)
        Coefficient of determination ``1 - SS_res / SS_tot`` of ``model`` per axis (x, y).
    heart_rate_bpm : float
        ``60 omega / (2 pi)``.
    omega_axes : ndarray, shape (2,)
        Frequencies ``(omega_x, omega_y)`` of separate per-axis fits [rad/s] (as Table 1).
    rmse : ndarray, shape (2,)
        Root-mean-square residual of ``model`` per axis [m].
    n_samples : int
        Number of samples used.
    time_span : float
        ``t[-1] - t[0]`` [s].
    residuals : ndarray, shape (n, 2)
        ``model.position(t) - xy`` [m].
    """

    model: ValveModel
    r2: FloatArray
    heart_rate_bpm: float
    omega_axes: FloatArray
    rmse: FloatArray
    n_samples: int
    time_span: float
    residuals: FloatArray = field(repr=False)

    def to_config(self) -> ValveConfig:
        """``[valve]`` section of the fitted model (``omega_x = omega_y = omega``)."""
        return self.model.to_config()


# --------------------------------------------------------------------------------------
# fitting


def _design(t: FloatArray, w: FloatArray) -> FloatArray:
    """Basis ``[1, cos wt, sin wt, cos 2wt, sin 2wt]`` for a batch of omegas: (M, n, 5)."""
    wt = w[:, None] * t[None, :]
    return np.stack(
        [np.ones_like(wt), np.cos(wt), np.sin(wt), np.cos(2 * wt), np.sin(2 * wt)], axis=-1
    )


def _scan(t: FloatArray, y: FloatArray, grid: FloatArray) -> FloatArray:
    """Residual sum of squares of the best linear fit at each grid omega ("harmonic periodogram").

    For fixed ``omega`` eqs. (31)-(32) are linear in the coefficients, so the least-squares
    residual is ``|y|^2 - y^T A (A^T A)^-1 A^T y`` summed over the columns of ``y`` (n, k).
    """
    out = np.empty(grid.size)
    chunk = max(1, int(2_000_000 // (5 * t.size)))
    yy = float(np.sum(y * y))
    for start in range(0, grid.size, chunk):
        w = grid[start : start + chunk]
        a = _design(t, w)
        ata = np.einsum("mni,mnj->mij", a, a)
        aty = np.einsum("mni,nk->mik", a, y)
        ata += np.eye(5) * (1e-12 * np.trace(ata, axis1=1, axis2=2)[:, None, None])
        coef = np.linalg.solve(ata, aty)
        out[start : start + chunk] = yy - np.einsum("mik,mik->m", aty, coef)
    return out


def _residual_fun(
    t: FloatArray, y: FloatArray
) -> tuple[Callable[[FloatArray], FloatArray], Callable[[FloatArray], FloatArray]]:
    """Residuals and Jacobian for params ``[w, c_0 (5,), ..., c_{k-1} (5,)]``, ``y`` (n, k)."""
    k = y.shape[1]

    def res(p: FloatArray) -> FloatArray:
        a = _design(t, p[:1])[0]
        coef = p[1:].reshape(k, 5).T
        return (a @ coef - y).T.reshape(-1)

    def jac(p: FloatArray) -> FloatArray:
        w = p[0]
        wt = w * t
        s1, c1, s2, c2 = np.sin(wt), np.cos(wt), np.sin(2 * wt), np.cos(2 * wt)
        a = _design(t, p[:1])[0]
        coef = p[1:].reshape(k, 5)
        out = np.zeros((k * t.size, 1 + 5 * k))
        for j in range(k):
            _, a1, b1, a2, b2 = coef[j]
            rows = slice(j * t.size, (j + 1) * t.size)
            out[rows, 0] = t * (-a1 * s1 + b1 * c1) + 2 * t * (-a2 * s2 + b2 * c2)
            out[rows, 1 + 5 * j : 6 + 5 * j] = a
        return out

    return res, jac


def _linear_coefs(t: FloatArray, y: FloatArray, w: float) -> FloatArray:
    a = _design(t, np.array([w]))[0]
    sol, *_ = np.linalg.lstsq(a, y, rcond=None)
    return np.asarray(sol)


def _refine(t: FloatArray, y: FloatArray, w0: float, bounds: tuple[float, float]) -> tuple[float, FloatArray, float]:
    from scipy.optimize import least_squares

    coef0 = _linear_coefs(t, y, w0)  # (5, k)
    p0 = np.concatenate([[w0], coef0.T.reshape(-1)])
    lo = np.full(p0.size, -np.inf)
    hi = np.full(p0.size, np.inf)
    lo[0], hi[0] = bounds
    p0[0] = min(max(p0[0], bounds[0]), bounds[1])
    res, jac = _residual_fun(t, y)
    sol = least_squares(res, p0, jac=jac, bounds=(lo, hi), x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return float(sol.x[0]), sol.x[1:].reshape(y.shape[1], 5).T, float(2.0 * sol.cost)


def _shift_time(coef: FloatArray, w: float, t0: float) -> FloatArray:
    """Coefficients in absolute time from coefficients in ``tau = t - t0`` (rows a0,a1,b1,a2,b2)."""
    out = coef.copy()
    for h, (ia, ib) in ((1, (1, 2)), (2, (3, 4))):
        c, s = math.cos(h * w * t0), math.sin(h * w * t0)
        a, b = coef[ia], coef[ib]
        out[ia] = a * c - b * s
        out[ib] = a * s + b * c
    return out


def _check_samples(t: ArrayLike, xy: ArrayLike) -> tuple[FloatArray, FloatArray]:
    try:
        ta = np.asarray(t, dtype=float)
        pa = np.asarray(xy, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValveFitError(f"samples must be numeric arrays: {exc}") from exc
    if ta.ndim != 1:
        raise ValveFitError(f"t: expected shape (n,), got {ta.shape}")
    if pa.ndim != 2 or pa.shape[1] != 2:
        raise ValveFitError(f"xy: expected shape (n, 2), got {pa.shape}")
    if pa.shape[0] != ta.shape[0]:
        raise ValveFitError(f"t has {ta.shape[0]} samples but xy has {pa.shape[0]}")
    if ta.size < MIN_SAMPLES:
        raise ValveFitError(f"too few samples: {ta.size} (need at least {MIN_SAMPLES} for 11 unknowns)")
    for name, arr in (("t", ta), ("xy", pa)):
        bad = ~np.isfinite(arr)
        if np.any(bad):
            row = int(np.flatnonzero(bad.any(axis=-1) if arr.ndim == 2 else bad)[0])
            raise ValveFitError(f"{name}: {int(bad.sum())} NaN/inf value(s), first in sample {row}")
    dt = np.diff(ta)
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0])
        raise ValveFitError(
            f"t must be strictly increasing: t[{i + 1}] = {ta[i + 1]!r} s after t[{i}] = {ta[i]!r} s"
        )
    for j, axis in enumerate("xy"):
        if np.ptp(pa[:, j]) == 0.0:
            raise ValveFitError(f"{axis}: samples do not vary (R^2 undefined)")
    return ta, pa


def fit_valve_model(
    t: ArrayLike,
    xy: ArrayLike,
    *,
    rate_bounds_bpm: tuple[float, float] = (20.0, 300.0),
    oversample: float = 10.0,
) -> ValveFit:
    """Fit eqs. (31)-(32) (omega and all ten coefficients) to annotated valve samples.

    Method
    ------
    1. Time is centred (``tau = t - t_mid``) for conditioning.
    2. Initial omega: a *harmonic periodogram* -- for each omega on a grid (spacing
       ``2 pi / (oversample * span)``) the coefficients are linear, so the residual of the
       best two-harmonic fit of both axes is computed in closed form; the grid minimum
       picks the fundamental (not a harmonic or sub-harmonic, since the model holds both
       harmonics).
    3. Nonlinear least squares (``scipy.optimize.least_squares``, trust region, analytic
       Jacobian) over ``[omega, x coefficients, y coefficients]`` from the three best grid
       minima; the lowest residual wins. Per-axis fits (``omega_x``, ``omega_y`` as in
       Table 1) start from the joint omega.
    4. Coefficients are rotated back to the input's time origin.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times [s], strictly increasing (need not be uniform).
    xy : array_like, shape (n, 2)
        Valve positions [m].
    rate_bounds_bpm : tuple of float, optional
        Heart-rate search band [BPM]; further limited to at least one cycle in the data
        and the second harmonic below the Nyquist rate of the median sample spacing.
    oversample : float, optional
        Grid oversampling of the initial scan.

    Returns
    -------
    ValveFit

    Raises
    ------
    ValveFitError
        Wrong shapes, fewer than :data:`MIN_SAMPLES` samples, NaN/inf, non-increasing
        time, constant data, or a time span / sampling rate that leaves no admissible
        frequency in ``rate_bounds_bpm``.
    """
    ta, pa = _check_samples(t, xy)
    lo_bpm, hi_bpm = rate_bounds_bpm
    if not (0 < lo_bpm < hi_bpm) or not math.isfinite(hi_bpm):
        raise ValveFitError(f"rate_bounds_bpm: expected 0 < low < high, got {rate_bounds_bpm!r}")
    span = float(ta[-1] - ta[0])
    dt = float(np.median(np.diff(ta)))
    w_lo = max(lo_bpm * 2 * math.pi / 60.0, 2 * math.pi / span)
    w_hi = min(hi_bpm * 2 * math.pi / 60.0, 0.98 * 0.5 * math.pi / dt)
    if w_hi <= w_lo:
        raise ValveFitError(
            f"no admissible heart rate: {span:.3g} s of data sampled every {dt:.3g} s allows "
            f"{w_lo * 60 / (2 * math.pi):.1f}..{w_hi * 60 / (2 * math.pi):.1f} BPM, "
            f"outside the search band {lo_bpm:g}..{hi_bpm:g} BPM"
        )
    t_mid = 0.5 * (ta[0] + ta[-1])
    tau = ta - t_mid
    step = 2 * math.pi / (oversample * span)
    grid = np.linspace(w_lo, w_hi, max(3, int(math.ceil((w_hi - w_lo) / step)) + 1))
    ss = _scan(tau, pa, grid)
    interior = np.flatnonzero(
        np.r_[True, ss[1:] <= ss[:-1]] & np.r_[ss[:-1] <= ss[1:], True]
    )
    starts = interior[np.argsort(ss[interior])][:3]
    best: tuple[float, FloatArray, float] | None = None
    for i in starts:
        cand = _refine(tau, pa, float(grid[i]), (w_lo, w_hi))
        if best is None or cand[2] < best[2]:
            best = cand
    assert best is not None
    w, coef_tau, _ = best
    omega_axes = np.array([_refine(tau, pa[:, j : j + 1], w, (w_lo, w_hi))[0] for j in range(2)])
    coef = _shift_time(coef_tau, w, t_mid)
    model = ValveModel(coef[:, 0], coef[:, 1], w)
    resid = model.position(ta) - pa
    ss_res = np.sum(resid**2, axis=0)
    ss_tot = np.sum((pa - pa.mean(axis=0)) ** 2, axis=0)
    return ValveFit(
        model=model,
        r2=1.0 - ss_res / ss_tot,
        heart_rate_bpm=model.heart_rate_bpm,
        omega_axes=omega_axes,
        rmse=np.sqrt(ss_res / ta.size),
        n_samples=int(ta.size),
        time_span=span,
        residuals=resid,
    )
