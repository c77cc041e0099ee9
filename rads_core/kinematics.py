"""Sheath kinematics: pulleys <-> arc parameters <-> tip position (paper section 2.1).

The steerable section of the sheath is a constant-curvature arc of length ``ell``
followed by a rigid link ``l_t``. Two antagonistic tendon pairs, each pulled by a
pulley of radius ``r_p``, sit at distance ``d_b`` from the backbone.

Maps implemented (equation numbers of Vrooijink et al., IJRR 2017; corrections from
``DESIGN.md`` section 2):

* actuator -> configuration space, eqs. (1)-(6) (eq. (4) as printed is garbled; we use
  eqs. (5)-(6)): ``phi = atan2(psi_y, psi_x)``,
  ``kappa = r_p * hypot(psi_x, psi_y) / (ell * d_b)``; equivalently
  ``psi = (ell * d_b / r_p) * kappa * [cos phi, sin phi]`` so ``+psi_x`` bends to ``+x``.
* configuration -> task space, eqs. (7)-(12): ``H_t^0 = H_i^0 . H_t^i`` (the paper writes
  the product the other way round), tip position
  ``rho(kappa) = (1 - cos(kappa ell)) / kappa + l_t sin(kappa ell)`` (lateral offset) and
  ``z = sin(kappa ell) / kappa + l_t cos(kappa ell)`` (along the shaft).
* differential kinematics, eqs. (13)-(14), in ``u = [phi, kappa]``, and the
  singularity-free *curvature vector* parametrisation ``c = kappa [cos phi, sin phi]``
  (linear in the pulley angles) with its own Jacobian.
* inverse kinematics for a lateral tip position: a vectorised, bracketed (safeguarded)
  Newton solve of ``rho(kappa) = |r|`` on ``[0, kappa_max]`` where ``rho`` is strictly
  increasing; Algorithm 1 of the paper is kept as :func:`arc_from_tip_algorithm1`.

Every trigonometric ratio is written through the even, entire functions
``S(q) = sin(theta)/theta`` and ``V(q) = (1 - cos theta)/theta**2`` of
``q = theta**2 = (kappa ell)**2`` (the paper's sinc/verc, eqs. 8-9), evaluated with a
Taylor series for small ``q``. Hence kappa = 0 is exact, not a special case, and the
Jacobians are exact and smooth there too.

Frames: base frame ``Psi_0`` with ``z`` along the straight shaft; straight sheath tip at
``(0, 0, ell + l_t)``. Units: metres, radians, 1/m. All functions broadcast over any
leading batch shape.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Literal, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from rads_core.config import GeometryConfig

__all__ = [
    "SheathGeometry",
    "UnreachableError",
    "Algorithm1DivergedError",
    "PARAMETRISATIONS",
    "arc_from_pulleys",
    "pulleys_from_arc",
    "tendon_lengths",
    "tip_pose",
    "tip_position",
    "lateral_offset",
    "arc_from_tip",
    "arc_from_tip_algorithm1",
    "jacobian",
    "curvature_from_arc",
    "arc_from_curvature",
    "tip_position_curvature",
    "jacobian_curvature",
    "pulleys_from_curvature",
    "curvature_from_pulleys",
    "curvature_from_tip",
    "input_to_tip",
    "input_jacobian",
    "input_to_pulleys",
    "input_from_pulleys",
    "input_from_tip",
]

FloatArray = NDArray[np.float64]
Parametrisation = Literal["curvature", "arc"]
PARAMETRISATIONS: tuple[str, ...] = ("curvature", "arc")

# Below this q = theta**2 the kernels use their Taylor series (theta < 0.5 rad). With
# 12 terms the truncation error is far below double precision there; above it the
# closed forms have at most ~1e-14 relative cancellation error.
_Q_SERIES = 0.25
_N_TERMS = 12


class UnreachableError(ValueError):
    """A requested tip position lies outside the sheath's reachable lateral workspace."""


class Algorithm1DivergedError(RuntimeError):
    """The paper's fixed-gain Algorithm 1 did not converge (gain unsuitable for the geometry)."""


@dataclass(frozen=True)
class SheathGeometry:
    """Geometry of the steerable sheath (paper Fig. 2; defaults DESIGN.md section 5).

    Parameters
    ----------
    arc_length : float
        Length ``ell`` of the constant-curvature bending section [m].
    link_length : float
        Length ``l_t`` of the rigid tip link [m] (may be 0).
    tendon_offset : float
        Distance ``d_b`` of the tendons from the backbone [m].
    pulley_radius : float
        Radius ``r_p`` of both pulleys [m].

    Raises
    ------
    ValueError
        If a length is non-finite or not positive (``link_length`` may be 0).
    """

    arc_length: float = 0.020
    link_length: float = 0.005
    tendon_offset: float = 0.002
    pulley_radius: float = 0.005

    def __post_init__(self) -> None:
        for name in ("arc_length", "link_length", "tendon_offset", "pulley_radius"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
                raise ValueError(f"SheathGeometry.{name}: expected a number, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(f"SheathGeometry.{name}: value {value!r} is not finite")
            if value < 0.0 or (value == 0.0 and name != "link_length"):
                raise ValueError(
                    f"SheathGeometry.{name}: value {value!r} must be "
                    + (">= 0" if name == "link_length" else "> 0")
                )
            object.__setattr__(self, name, value)

    @classmethod
    def from_config(cls, cfg: GeometryConfig) -> SheathGeometry:
        """Build from the ``[geometry]`` configuration section (metres)."""
        return cls(
            arc_length=cfg.arc_length,
            link_length=cfg.link_length,
            tendon_offset=cfg.tendon_offset,
            pulley_radius=cfg.pulley_radius,
        )

    @property
    def pulley_gain(self) -> float:
        """``ell * d_b / r_p`` [m]: pulley angle per unit curvature, eqs. (5)-(6)."""
        return self.arc_length * self.tendon_offset / self.pulley_radius

    @property
    def straight_length(self) -> float:
        """``ell + l_t`` [m]: tip height ``z`` of the straight sheath."""
        return self.arc_length + self.link_length

    @cached_property
    def max_bend_angle(self) -> float:
        """Bend angle ``theta* = kappa_max * ell`` [rad] of the largest lateral offset.

        ``rho`` (eq. 12) is strictly increasing on ``[0, theta*]``: ``theta*`` is the unique
        root in ``(0, pi)`` of ``d rho / d theta = ell (theta sin theta - 1 + cos theta) /
        theta**2 + l_t cos theta`` (positive at 0, negative at pi, decreasing between).
        """
        from scipy.optimize import brentq

        ell, lt = self.arc_length, self.link_length

        def drho(theta: float) -> float:
            return ell * (theta * math.sin(theta) - 1.0 + math.cos(theta)) / theta**2 + lt * math.cos(theta)

        return float(brentq(drho, 1e-6, math.pi, xtol=1e-15, rtol=4 * np.finfo(float).eps))

    @property
    def max_curvature(self) -> float:
        """``kappa_max = theta* / ell`` [1/m]: end of the monotonic workspace."""
        return self.max_bend_angle / self.arc_length

    @cached_property
    def reachable_radius(self) -> float:
        """Largest lateral tip offset ``rho(kappa_max)`` [m] (eq. 12)."""
        return float(lateral_offset(self, self.max_curvature))


# --------------------------------------------------------------------------------------
# kernels in q = theta**2 (sinc/verc of eqs. 8-9 and their q-derivatives)


def _series_coefs(offset: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    coef = tuple((-1.0) ** n / math.factorial(2 * n + offset) for n in range(_N_TERMS))
    return coef, tuple(n * coef[n] for n in range(1, _N_TERMS))


_S_COEF, _DS_COEF = _series_coefs(1)  # sin(t)/t = sum (-q)^n / (2n+1)!
_V_COEF, _DV_COEF = _series_coefs(2)  # (1-cos t)/t^2 = sum (-q)^n / (2n+2)!


def _horner(coef: tuple[float, ...], q: FloatArray) -> FloatArray:
    val = np.full_like(q, coef[-1])
    for c in reversed(coef[:-1]):
        val = val * q + c
    return val


def _horner_f(coef: tuple[float, ...], q: float) -> float:
    val = coef[-1]
    for c in reversed(coef[:-1]):
        val = val * q + c
    return val


def _kernels_scalar(q: float) -> tuple[float, float, float, float, float]:
    """Scalar fast path of :func:`_kernels` (same formulas, Python floats)."""
    if q < _Q_SERIES:
        v = _horner_f(_V_COEF, q)
        return _horner_f(_S_COEF, q), _horner_f(_DS_COEF, q), v, _horner_f(_DV_COEF, q), 1.0 - q * v
    theta = math.sqrt(q)
    s = math.sin(theta) / theta
    c = math.cos(theta)
    v = 2.0 * math.sin(0.5 * theta) ** 2 / q
    return s, (c - s) / (2.0 * q), v, (0.5 * s - v) / q, c


def _kernels(q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Return ``S, dS/dq, V, dV/dq, C`` at ``q = theta**2 >= 0``.

    ``S = sin(theta)/theta`` (sinc, eq. 8), ``V = (1 - cos theta)/theta**2`` (verc/theta,
    eq. 9), ``C = cos theta``; all even in theta, hence smooth functions of q.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim == 0:
        return tuple(np.float64(v) for v in _kernels_scalar(float(q)))  # type: ignore[return-value]
    small = q < _Q_SERIES
    qs = np.where(small, q, 0.0)
    s_ser, ds_ser = _horner(_S_COEF, qs), _horner(_DS_COEF, qs)
    v_ser, dv_ser = _horner(_V_COEF, qs), _horner(_DV_COEF, qs)
    ql = np.where(small, 1.0, q)
    theta = np.sqrt(ql)
    s_cl = np.sin(theta) / theta
    c_cl = np.cos(theta)
    v_cl = 2.0 * np.sin(0.5 * theta) ** 2 / ql
    ds_cl = (c_cl - s_cl) / (2.0 * ql)
    dv_cl = (0.5 * s_cl - v_cl) / ql
    s = np.where(small, s_ser, s_cl)
    v = np.where(small, v_ser, v_cl)
    ds = np.where(small, ds_ser, ds_cl)
    dv = np.where(small, dv_ser, dv_cl)
    c = np.where(small, 1.0 - q * v_ser, c_cl)
    return s, ds, v, dv, c


def _radial(geom: SheathGeometry, kappa2: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Radial profile as functions of ``kappa**2``.

    Returns ``g, dg, z, dz`` with ``rho(kappa) = kappa * g(kappa**2)`` and
    ``z(kappa) = z(kappa**2)`` (eq. 12), and their derivatives with respect to
    ``kappa**2``: ``g = ell**2 V + l_t ell S``, ``z = ell S + l_t C``.
    """
    ell, lt = geom.arc_length, geom.link_length
    e2 = ell * ell
    s, ds, v, dv, c = _kernels(kappa2 * e2)
    g = e2 * v + lt * ell * s
    dg = e2 * (e2 * dv + lt * ell * ds)  # d/d(kappa^2) = ell^2 d/dq
    z = ell * s + lt * c
    dz = e2 * (ell * ds - 0.5 * lt * s)  # dC/dq = -S/2
    return g, dg, z, dz


def _f(x: ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=float)


def _check_finite(name: str, a: FloatArray) -> None:
    if not np.all(np.isfinite(a)):
        bad = np.flatnonzero(~np.isfinite(a.ravel()))
        raise ValueError(
            f"{name}: {bad.size} non-finite value(s), first at flat index {bad[0]}: "
            f"{a.ravel()[bad[0]]!r}"
        )


def _check_last2(name: str, u: FloatArray) -> None:
    if u.ndim < 1 or u.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (..., 2), got {u.shape}")


# --------------------------------------------------------------------------------------
# actuator space <-> configuration space, eqs. (1)-(6)


def arc_from_pulleys(geom: SheathGeometry, psi_x: ArrayLike, psi_y: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Arc parameters from pulley angles, eqs. (5)-(6).

    ``phi = atan2(psi_y, psi_x)``, ``kappa = r_p sqrt(psi_x**2 + psi_y**2) / (ell d_b)``.

    Parameters
    ----------
    geom : SheathGeometry
    psi_x, psi_y : array_like, shape (...)
        Pulley angles [rad] (broadcast together).

    Returns
    -------
    phi : ndarray, shape (...)
        Arc plane angle [rad] in ``(-pi, pi]``; 0 for the straight sheath.
    kappa : ndarray, shape (...)
        Curvature [1/m], ``>= 0``.
    """
    px, py = np.broadcast_arrays(_f(psi_x), _f(psi_y))
    phi = np.arctan2(py, px)
    kappa = np.hypot(px, py) / geom.pulley_gain
    return phi, kappa


def pulleys_from_arc(geom: SheathGeometry, phi: ArrayLike, kappa: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Pulley angles from arc parameters, inverse of eqs. (5)-(6).

    ``psi = (ell d_b / r_p) kappa [cos phi, sin phi]``.

    Parameters
    ----------
    geom : SheathGeometry
    phi : array_like, shape (...)
        Arc plane angle [rad].
    kappa : array_like, shape (...)
        Curvature [1/m] (a negative value bends towards ``phi + pi``).

    Returns
    -------
    psi_x, psi_y : ndarray, shape (...)
        Pulley angles [rad].
    """
    phi_a, kappa_a = np.broadcast_arrays(_f(phi), _f(kappa))
    k = geom.pulley_gain * kappa_a
    return k * np.cos(phi_a), k * np.sin(phi_a)


def tendon_lengths(geom: SheathGeometry, psi_x: ArrayLike, psi_y: ArrayLike) -> FloatArray:
    """The four tendon lengths from the pulley angles, eq. (1) with ``delta = r_p psi``.

    ``l_1 = ell - r_p psi_x``, ``l_2 = ell - r_p psi_y``, ``l_3 = ell + r_p psi_x``,
    ``l_4 = ell + r_p psi_y`` (paper section 2.1.1); their mean is ``ell`` (eq. 2).

    Parameters
    ----------
    geom : SheathGeometry
    psi_x, psi_y : array_like, shape (...)
        Pulley angles [rad].

    Returns
    -------
    ndarray, shape (..., 4)
        Tendon lengths ``[l_1, l_2, l_3, l_4]`` [m].
    """
    px, py = np.broadcast_arrays(_f(psi_x), _f(psi_y))
    ell, rp = geom.arc_length, geom.pulley_radius
    return np.stack([ell - rp * px, ell - rp * py, ell + rp * px, ell + rp * py], axis=-1)


# --------------------------------------------------------------------------------------
# forward kinematics, eqs. (7)-(12)


def lateral_offset(geom: SheathGeometry, kappa: ArrayLike) -> FloatArray:
    """Lateral tip offset ``rho(kappa) = (1 - cos kappa ell)/kappa + l_t sin kappa ell``, eq. (12).

    Parameters
    ----------
    geom : SheathGeometry
    kappa : array_like, shape (...)
        Curvature [1/m].

    Returns
    -------
    ndarray, shape (...)
        Signed offset [m] (odd in kappa; exact 0 at kappa = 0).
    """
    k = _f(kappa)
    g, _, _, _ = _radial(geom, k * k)
    return k * g


def tip_pose(
    geom: SheathGeometry, phi: ArrayLike, kappa: ArrayLike, *, twist_free: bool = False
) -> FloatArray:
    """Homogeneous tip pose ``H_t^0 = H_i^0 . H_t^i``, eqs. (7)-(10).

    ``H_i^0`` (eq. 7) maps the arc's end frame to the base, written with sinc/verc
    (eqs. 8-9); ``H_t^i`` (eq. 10) translates by ``l_t`` along the local z axis.

    Parameters
    ----------
    geom : SheathGeometry
    phi, kappa : array_like, shape (...)
        Arc plane angle [rad] and curvature [1/m].
    twist_free : bool, optional
        False (default): the rotation of eq. (7), ``R = Rz(phi) Ry(kappa ell)``, whose tip
        x axis lies in the bending plane (at kappa = 0 it still depends on phi).
        True: ``Rz(phi) Ry(kappa ell) Rz(-phi)``, continuous in the curvature vector.
        The position column is the same either way.

    Returns
    -------
    ndarray, shape (..., 4, 4)
        Tip pose in the base frame (translation in metres).
    """
    phi_a, k = np.broadcast_arrays(_f(phi), _f(kappa))
    theta = k * geom.arc_length
    cp, sp = np.cos(phi_a), np.sin(phi_a)
    ct, st = np.cos(theta), np.sin(theta)
    rot = np.empty(phi_a.shape + (3, 3))
    rot[..., 0, 0] = cp * ct
    rot[..., 0, 1] = -sp
    rot[..., 0, 2] = cp * st
    rot[..., 1, 0] = sp * ct
    rot[..., 1, 1] = cp
    rot[..., 1, 2] = sp * st
    rot[..., 2, 0] = -st
    rot[..., 2, 1] = 0.0
    rot[..., 2, 2] = ct
    if twist_free:
        rz_inv = np.zeros(phi_a.shape + (3, 3))
        rz_inv[..., 0, 0] = cp
        rz_inv[..., 0, 1] = sp
        rz_inv[..., 1, 0] = -sp
        rz_inv[..., 1, 1] = cp
        rz_inv[..., 2, 2] = 1.0
        rot = rot @ rz_inv
    out = np.zeros(phi_a.shape + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = tip_position(geom, phi_a, k)
    out[..., 3, 3] = 1.0
    return out


def tip_position(geom: SheathGeometry, phi: ArrayLike, kappa: ArrayLike) -> FloatArray:
    """Tip position in the base frame, eq. (12) (exact at kappa = 0).

    ``p = [cos phi rho, sin phi rho, sin(kappa ell)/kappa + l_t cos(kappa ell)]`` with
    ``rho = (1 - cos kappa ell)/kappa + l_t sin kappa ell``.

    Parameters
    ----------
    geom : SheathGeometry
    phi, kappa : array_like, shape (...)
        Arc plane angle [rad] and curvature [1/m].

    Returns
    -------
    ndarray, shape (..., 3)
        ``[x, y, z]`` [m]; straight sheath: ``[0, 0, ell + l_t]``.
    """
    phi_a, k = np.broadcast_arrays(_f(phi), _f(kappa))
    g, _, z, _ = _radial(geom, k * k)
    rho = k * g
    return np.stack([np.cos(phi_a) * rho, np.sin(phi_a) * rho, z], axis=-1)


def jacobian(geom: SheathGeometry, phi: ArrayLike, kappa: ArrayLike) -> FloatArray:
    """Jacobian ``J_R = d p / d u`` in ``u = [phi, kappa]``, eq. (14).

    ``dp/dphi = [-sin phi rho, cos phi rho, 0]``,
    ``dp/dkappa = [cos phi rho', sin phi rho', z']`` with ``rho' = g + 2 kappa**2 g'`` and
    ``z' = 2 kappa dz/d(kappa**2)``; exact and continuous at kappa = 0, where the phi
    column vanishes (the parametrisation is singular there; see
    :func:`jacobian_curvature`).

    Parameters
    ----------
    geom : SheathGeometry
    phi, kappa : array_like, shape (...)

    Returns
    -------
    ndarray, shape (..., 3, 2)
        Columns ``[d p/d phi [m/rad], d p/d kappa [m^2]]``.
    """
    phi_a, k = np.broadcast_arrays(_f(phi), _f(kappa))
    k2 = k * k
    g, dg, _, dz = _radial(geom, k2)
    rho = k * g
    drho = g + 2.0 * k2 * dg
    cp, sp = np.cos(phi_a), np.sin(phi_a)
    jac = np.zeros(phi_a.shape + (3, 2))
    jac[..., 0, 0] = -sp * rho
    jac[..., 1, 0] = cp * rho
    jac[..., 0, 1] = cp * drho
    jac[..., 1, 1] = sp * drho
    jac[..., 2, 1] = 2.0 * k * dz
    return jac


# --------------------------------------------------------------------------------------
# inverse kinematics


def arc_from_tip(
    geom: SheathGeometry,
    x: ArrayLike,
    y: ArrayLike,
    *,
    tol: float = 1e-15,
    max_iter: int = 100,
) -> tuple[FloatArray, FloatArray]:
    """Arc parameters that put the tip at lateral position ``(x, y)`` (section 2.1.2).

    ``phi = atan2(y, x)`` (eq. 11, quadrant-correct), then ``rho(kappa) = hypot(x, y)``
    (eq. 12) is solved for ``kappa`` in ``[0, kappa_max]``, where ``rho`` is strictly
    increasing (see :attr:`SheathGeometry.max_bend_angle`), by a vectorised safeguarded
    Newton iteration: a Newton step from the small-angle guess
    ``kappa0 = r / (ell**2/2 + l_t ell)``, replaced by bisection whenever it leaves the
    current bracket. This replaces the fixed-gain Algorithm 1 (DESIGN.md section 2).

    Parameters
    ----------
    geom : SheathGeometry
    x, y : array_like, shape (...)
        Target lateral tip position in the base frame [m].
    tol : float, optional
        Residual tolerance on ``rho`` [m].
    max_iter : int, optional
        Iteration cap (bisection alone would need ~60).

    Returns
    -------
    phi : ndarray, shape (...)
        Arc plane angle [rad] (0 at the origin).
    kappa : ndarray, shape (...)
        Curvature [1/m] in ``[0, kappa_max]``.

    Raises
    ------
    UnreachableError
        If ``hypot(x, y)`` exceeds :attr:`SheathGeometry.reachable_radius`; the message
        names the first offending target and the reachable radius.
    ValueError
        If an input is non-finite.
    """
    xa, ya = np.broadcast_arrays(_f(x), _f(y))
    _check_finite("arc_from_tip x", xa)
    _check_finite("arc_from_tip y", ya)
    r = np.hypot(xa, ya)
    r_max = geom.reachable_radius
    k_max = geom.max_curvature
    over = r > r_max * (1.0 + 1e-12)
    if np.any(over):
        idx = int(np.flatnonzero(over.ravel())[0])
        raise UnreachableError(
            f"tip target (x={xa.ravel()[idx] * 1e3:.4f} mm, y={ya.ravel()[idx] * 1e3:.4f} mm) "
            f"is {r.ravel()[idx] * 1e3:.4f} mm from the axis, beyond the reachable radius "
            f"{r_max * 1e3:.4f} mm (bend angle {geom.max_bend_angle:.4f} rad)"
            + (f"; {int(over.sum())} of {over.size} targets unreachable" if over.size > 1 else "")
        )
    r = np.minimum(r, r_max)
    phi = np.where(r > 0.0, np.arctan2(ya, xa), 0.0)
    ell, lt = geom.arc_length, geom.link_length
    if r.ndim == 0:
        return phi, np.float64(_solve_kappa_scalar(geom, float(r), tol, max_iter))  # type: ignore[return-value]
    lo = np.zeros_like(r)
    hi = np.full_like(r, k_max)
    k = np.clip(r / (0.5 * ell * ell + lt * ell), 0.0, k_max)
    for _ in range(max_iter):
        k2 = k * k
        g, dg, _, _ = _radial(geom, k2)
        f = k * g - r
        if np.all(np.abs(f) <= tol):
            break
        lo = np.where(f < 0.0, k, lo)
        hi = np.where(f > 0.0, k, hi)
        drho = g + 2.0 * k2 * dg
        with np.errstate(divide="ignore", invalid="ignore"):
            k_new = k - f / drho
        bad = ~np.isfinite(k_new) | (k_new <= lo) | (k_new >= hi)
        k_new = np.where(bad, 0.5 * (lo + hi), k_new)
        k = np.where(np.abs(f) <= tol, k, k_new)
    return phi, k


def _solve_kappa_scalar(geom: SheathGeometry, r: float, tol: float, max_iter: int) -> float:
    """Scalar fast path of the safeguarded Newton solve in :func:`arc_from_tip`."""
    ell, lt = geom.arc_length, geom.link_length
    e2 = ell * ell
    lo, hi = 0.0, geom.max_curvature
    k = min(max(r / (0.5 * e2 + lt * ell), 0.0), hi)
    for _ in range(max_iter):
        s, ds, v, dv, _ = _kernels_scalar(k * k * e2)
        g = e2 * v + lt * ell * s
        f = k * g - r
        if abs(f) <= tol:
            break
        if f < 0.0:
            lo = k
        else:
            hi = k
        drho = g + 2.0 * k * k * e2 * (e2 * dv + lt * ell * ds)
        k_new = k - f / drho if drho > 0.0 else math.nan
        k = k_new if lo < k_new < hi else 0.5 * (lo + hi)
    return k


def arc_from_tip_algorithm1(
    geom: SheathGeometry,
    x: float,
    y: float,
    *,
    gain: float = 4450.0,
    tol: float = 1e-12,
    max_iter: int = 10_000,
) -> tuple[float, float]:
    """Paper's Algorithm 1 (fixed-gain curvature iteration), kept as a reference.

    Steps: ``phi = atan2(y, x)``; ``tan(theta) = |r| / (ell + l_t)``;
    ``kappa = 2 tan(theta) / (ell + l_t)``; repeat
    ``kappa <- kappa + G (|r| - rho(kappa))`` until ``||r| - rho(kappa)| <= tol``.
    The printed error ``e = |r_hat| - |r|`` has the sign that diverges; we use the
    converging sign. ``G = 4450`` [1/m^2] was tuned for the authors' device: the
    iteration converges only when ``0 < G rho'(kappa) < 2`` near the solution (for the
    defaults ``G rho'(0) = 1.34``); use :func:`arc_from_tip` in production.

    Parameters
    ----------
    geom : SheathGeometry
    x, y : float
        Target lateral tip position [m].
    gain : float, optional
        Feedback gain ``G`` [1/m^2].
    tol : float, optional
        Tolerance ``eps_th`` on the lateral error [m].
    max_iter : int, optional
        Iteration cap.

    Returns
    -------
    phi, kappa : float
        Arc plane angle [rad] and curvature [1/m].

    Raises
    ------
    Algorithm1DivergedError
        If the iteration does not reach ``tol`` within ``max_iter`` steps.
    """
    r = math.hypot(x, y)
    phi = math.atan2(y, x) if r > 0.0 else 0.0
    length = geom.straight_length
    kappa = 2.0 * (r / length) / length
    err = math.inf
    for _ in range(max_iter):
        err = r - float(lateral_offset(geom, kappa))
        if not math.isfinite(err):
            break
        if abs(err) <= tol:
            return phi, kappa
        kappa += gain * err
    raise Algorithm1DivergedError(
        f"Algorithm 1 with G={gain:g} did not converge for target r={r * 1e3:.4f} mm "
        f"(last error {err:.3e} m after {max_iter} iterations); use arc_from_tip"
    )


# --------------------------------------------------------------------------------------
# curvature-vector parametrisation c = kappa [cos phi, sin phi]


def curvature_from_arc(phi: ArrayLike, kappa: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Curvature vector ``c = kappa [cos phi, sin phi]`` [1/m] from arc parameters.

    Parameters
    ----------
    phi, kappa : array_like, shape (...)
        Arc plane angle [rad], curvature [1/m].

    Returns
    -------
    cx, cy : ndarray, shape (...)
        Curvature vector components [1/m].
    """
    phi_a, k = np.broadcast_arrays(_f(phi), _f(kappa))
    return k * np.cos(phi_a), k * np.sin(phi_a)


def arc_from_curvature(cx: ArrayLike, cy: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Arc parameters from the curvature vector: ``phi = atan2(cy, cx)``, ``kappa = |c|``.

    Parameters
    ----------
    cx, cy : array_like, shape (...)
        Curvature vector [1/m].

    Returns
    -------
    phi : ndarray, shape (...)
        [rad] in ``(-pi, pi]`` (0 when c = 0).
    kappa : ndarray, shape (...)
        [1/m], ``>= 0``.
    """
    a, b = np.broadcast_arrays(_f(cx), _f(cy))
    return np.arctan2(b, a), np.hypot(a, b)


def tip_position_curvature(geom: SheathGeometry, cx: ArrayLike, cy: ArrayLike) -> FloatArray:
    """Tip position from the curvature vector, eq. (12) rewritten in ``c``.

    ``p = [cx g(|c|^2), cy g(|c|^2), z(|c|^2)]`` with ``g = rho/kappa``; smooth
    (entire) in ``c``, exact at ``c = 0``.

    Parameters
    ----------
    geom : SheathGeometry
    cx, cy : array_like, shape (...)
        Curvature vector [1/m].

    Returns
    -------
    ndarray, shape (..., 3)
        Tip position [m].
    """
    a, b = np.broadcast_arrays(_f(cx), _f(cy))
    g, _, z, _ = _radial(geom, a * a + b * b)
    return np.stack([a * g, b * g, z], axis=-1)


def jacobian_curvature(geom: SheathGeometry, cx: ArrayLike, cy: ArrayLike) -> FloatArray:
    """Jacobian ``d p / d c`` of the curvature-vector parametrisation (eq. 14 analogue).

    With ``s = |c|^2``: ``dp_x/dc_j = g delta_xj + 2 c_x c_j g'(s)``, likewise for y, and
    ``dp_z/dc_j = 2 c_j z'(s)``. At ``c = 0`` it equals ``g(0) I`` in the lateral rows
    (``g(0) = ell**2/2 + l_t ell``): full rank, no singularity.

    Parameters
    ----------
    geom : SheathGeometry
    cx, cy : array_like, shape (...)
        Curvature vector [1/m].

    Returns
    -------
    ndarray, shape (..., 3, 2)
        ``d[x, y, z] / d[cx, cy]`` [m^2].
    """
    a, b = np.broadcast_arrays(_f(cx), _f(cy))
    g, dg, _, dz = _radial(geom, a * a + b * b)
    jac = np.empty(a.shape + (3, 2))
    jac[..., 0, 0] = g + 2.0 * a * a * dg
    jac[..., 0, 1] = 2.0 * a * b * dg
    jac[..., 1, 0] = jac[..., 0, 1]
    jac[..., 1, 1] = g + 2.0 * b * b * dg
    jac[..., 2, 0] = 2.0 * a * dz
    jac[..., 2, 1] = 2.0 * b * dz
    return jac


def pulleys_from_curvature(geom: SheathGeometry, cx: ArrayLike, cy: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Pulley angles ``psi = (ell d_b / r_p) c`` [rad] (eqs. 5-6; linear).

    Parameters
    ----------
    geom : SheathGeometry
    cx, cy : array_like, shape (...)
        Curvature vector [1/m].

    Returns
    -------
    psi_x, psi_y : ndarray, shape (...)
    """
    a, b = np.broadcast_arrays(_f(cx), _f(cy))
    return geom.pulley_gain * a, geom.pulley_gain * b


def curvature_from_pulleys(geom: SheathGeometry, psi_x: ArrayLike, psi_y: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Curvature vector ``c = r_p psi / (ell d_b)`` [1/m] (eqs. 5-6; linear).

    Parameters
    ----------
    geom : SheathGeometry
    psi_x, psi_y : array_like, shape (...)
        Pulley angles [rad].

    Returns
    -------
    cx, cy : ndarray, shape (...)
    """
    a, b = np.broadcast_arrays(_f(psi_x), _f(psi_y))
    return a / geom.pulley_gain, b / geom.pulley_gain


def curvature_from_tip(geom: SheathGeometry, x: ArrayLike, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Curvature vector that puts the tip at lateral position ``(x, y)`` [m].

    Inverse of :func:`tip_position_curvature` (lateral part); ``c = kappa r / |r|`` with
    ``kappa`` from :func:`arc_from_tip`; ``c = 0`` at the origin.

    Parameters
    ----------
    geom : SheathGeometry
    x, y : array_like, shape (...)
        Lateral tip target [m].

    Returns
    -------
    cx, cy : ndarray, shape (...)
        Curvature vector [1/m].

    Raises
    ------
    UnreachableError
        Beyond :attr:`SheathGeometry.reachable_radius`.
    """
    phi, kappa = arc_from_tip(geom, x, y)
    return curvature_from_arc(phi, kappa)


# --------------------------------------------------------------------------------------
# generic helpers: u is (..., 2) in the chosen parametrisation


def _check_param(parametrisation: str) -> None:
    if parametrisation not in PARAMETRISATIONS:
        raise ValueError(
            f"parametrisation: {parametrisation!r} is not one of {', '.join(PARAMETRISATIONS)}"
        )


_R = TypeVar("_R")
_PairFn = Callable[[SheathGeometry, FloatArray, FloatArray], _R]


def _dispatch(
    geom: SheathGeometry,
    name: str,
    value: ArrayLike,
    parametrisation: str,
    curvature_fn: _PairFn[_R],
    arc_fn: _PairFn[_R],
) -> _R:
    """Validate ``parametrisation`` and ``value`` (shape (..., 2), called ``name`` in
    errors), then apply ``curvature_fn`` or ``arc_fn`` to its two trailing components."""
    _check_param(parametrisation)
    va = _f(value)
    _check_last2(name, va)
    fn = curvature_fn if parametrisation == "curvature" else arc_fn
    return fn(geom, va[..., 0], va[..., 1])


def _stack(pair: tuple[FloatArray, FloatArray]) -> FloatArray:
    return np.stack(pair, axis=-1)


def input_to_tip(geom: SheathGeometry, u: ArrayLike, parametrisation: str = "curvature") -> FloatArray:
    """Tip position from the control input ``u`` (eq. 12).

    Parameters
    ----------
    geom : SheathGeometry
    u : array_like, shape (..., 2)
        ``[cx, cy]`` [1/m] for ``"curvature"`` or ``[phi, kappa]`` [rad, 1/m] for ``"arc"``.
    parametrisation : {"curvature", "arc"}

    Returns
    -------
    ndarray, shape (..., 3)
        Tip position [m].
    """
    return _dispatch(geom, "u", u, parametrisation, tip_position_curvature, tip_position)


def input_jacobian(geom: SheathGeometry, u: ArrayLike, parametrisation: str = "curvature") -> FloatArray:
    """Jacobian ``d p / d u`` of :func:`input_to_tip` (eq. 14 or its curvature analogue).

    Parameters
    ----------
    geom : SheathGeometry
    u : array_like, shape (..., 2)
    parametrisation : {"curvature", "arc"}

    Returns
    -------
    ndarray, shape (..., 3, 2)
    """
    return _dispatch(geom, "u", u, parametrisation, jacobian_curvature, jacobian)


def input_to_pulleys(geom: SheathGeometry, u: ArrayLike, parametrisation: str = "curvature") -> FloatArray:
    """Pulley angles ``[psi_x, psi_y]`` [rad] from the input ``u`` (eqs. 5-6).

    Parameters
    ----------
    geom : SheathGeometry
    u : array_like, shape (..., 2)
    parametrisation : {"curvature", "arc"}

    Returns
    -------
    ndarray, shape (..., 2)
    """
    return _stack(_dispatch(geom, "u", u, parametrisation, pulleys_from_curvature, pulleys_from_arc))


def input_from_pulleys(geom: SheathGeometry, psi: ArrayLike, parametrisation: str = "curvature") -> FloatArray:
    """Input ``u`` from pulley angles ``psi = [psi_x, psi_y]`` [rad] (eqs. 5-6).

    Parameters
    ----------
    geom : SheathGeometry
    psi : array_like, shape (..., 2)
    parametrisation : {"curvature", "arc"}

    Returns
    -------
    ndarray, shape (..., 2)
        ``[cx, cy]`` or ``[phi, kappa]`` (``kappa >= 0``).
    """
    return _stack(_dispatch(geom, "psi", psi, parametrisation, curvature_from_pulleys, arc_from_pulleys))


def input_from_tip(geom: SheathGeometry, xy: ArrayLike, parametrisation: str = "curvature") -> FloatArray:
    """Input ``u`` that puts the tip at lateral position ``xy`` [m] (inverse kinematics).

    Parameters
    ----------
    geom : SheathGeometry
    xy : array_like, shape (..., 2)
        Lateral tip target [m] (a trailing z component is not accepted).
    parametrisation : {"curvature", "arc"}

    Returns
    -------
    ndarray, shape (..., 2)

    Raises
    ------
    UnreachableError
        Beyond :attr:`SheathGeometry.reachable_radius`.
    """
    return _stack(_dispatch(geom, "xy", xy, parametrisation, curvature_from_tip, arc_from_tip))
