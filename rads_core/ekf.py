"""Extended Kalman filter for the sheath tip with delayed, missing and wrong measurements.

State ``x = [u (2), g (n_g), b (2)]``:

* ``u`` — the effective input in the configured parametrisation (``"curvature"``:
  ``c = kappa [cos phi, sin phi]`` [1/m], the default, or the paper's ``"arc"``:
  ``[phi rad, kappa 1/m]``);
* ``g`` — the increment-gain error ``G`` (``ekf.estimate_gain``): the plant realises
  ``(I + G) a`` for a commanded increment ``a``. Geometry mismatch scales the increments,
  tendon crosstalk mixes them, so ``G`` is a full 2x2 (``n_g = 4``) for the curvature vector
  and diagonal (``n_g = 2``) for ``[phi, kappa]`` (mixing an angle and a curvature is not a
  physical error there). Without it the error ``G a`` re-appears every step and a delayed
  measurement cannot correct the steps since its exposure;
* ``b`` — a slowly varying image-plane position bias [m] (backlash residue, what ``G``
  misses).

Process model (the paper's eq. 20 written in the input, ``a(k) = u(k+1) - u(k)``)::

    u(k+1) = u(k) + (I + G(k)) a(k) + w_u,  w_u ~ N(0, diag((s_a a)^2) + s_p^2 M M^T)
    g(k+1) = g(k) + w_g,                    w_g ~ N(0, s_g^2 I)
    b(k+1) = rho b(k) + w_b,                rho = exp(-T_s / tau_b),  w_b ~ N(0, s_b^2 I)

with ``s_a = ekf.process_std`` (fraction of the increment), ``s_p = ekf.tip_process_std``
(tip random walk [m] mapped into the input by ``M``, a Tikhonov-regularised inverse of the
lateral Jacobian of eq. 14), ``s_g = ekf.gain_std``, ``s_b = ekf.bias_std`` and
``tau_b = ekf.bias_time_constant``. Given ``a`` the model is linear in the state
(``F = [[I, A(a), 0], [0, I, 0], [0, 0, rho I]]``, ``A(a) = d(G a)/dg``). The bias is
Gauss-Markov (mean-reverting) so the split between ``u`` and ``b`` stays bounded although
only their sum is observed.

Measurement (eqs. 12 and 22, image-plane output of eq. 38)::

    y = f_xy(u) + b + e,   e ~ N(0, sigma^2 I),   H = [J_xy(u), 0, I_2]

with ``f = input_to_tip`` and ``J = input_jacobian`` of :mod:`rads_core.kinematics`.
Update in Joseph form ``P = (I - K H) P (I - K H)^T + K R K^T``, symmetrised, with a
Cholesky check and an eigenvalue repair that keeps ``P`` symmetric positive definite.
A measurement whose normalised innovation squared ``NIS = nu^T S^-1 nu`` exceeds
``ekf.gate_chi2`` (chi-square, 2 dof; 13.8 is p = 0.001) is rejected.

Delay. The measurement of a frame exposed at loop step ``j`` arrives ``~delay_frames``
steps later. The filter keeps a ring of priors ``x(i|i-1), P(i|i-1)``, increments ``a(i)``,
process noises ``Q(i)`` and the measurements fused at each step; :meth:`DelayedEkf.update`
fuses at step ``j`` and re-propagates ``j -> now`` (re-applying measurements fused in
between, so even out-of-order arrivals are exact). With ``compensate_delay=False`` the
measurement is fused at the present step as if it were current (the paper's setting,
for comparison). Missing measurement: simply do not call ``update`` (predict only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rads_core.config import EkfConfig
from rads_core.kinematics import SheathGeometry, input_jacobian, input_to_tip

__all__ = ["DelayedEkf", "EkfEstimate", "PARAMETRISATIONS"]

PARAMETRISATIONS = ("curvature", "arc")

_I2 = np.eye(2)


@dataclass(frozen=True)
class EkfEstimate:
    """Filter output at the present step.

    Attributes
    ----------
    p : ndarray (3,)
        Estimated tip ``[x, y, z]`` [m]: ``f(u) + [b_x, b_y, 0]``; ``p[2]`` (kinematic
        height) drives the axial stage.
    u : ndarray (2,)
        Estimated effective input (configured parametrisation).
    gain : ndarray (2, 2)
        Estimated increment gain ``I + G``: the plant realises ``gain @ a`` for a commanded
        ``a`` (identity when ``estimate_gain`` is off). A controller may use
        ``J_R @ gain`` as its input matrix.
    bias : ndarray (2,)
        Estimated image-plane bias [m].
    cov : ndarray (n, n)
        State covariance (SPD), order ``[u (2), g (n_g), b (2)]``.
    p_cov : ndarray (2, 2)
        Covariance of the estimated image-plane tip ``p[:2]`` [m^2].
    innovation : ndarray (2,)
        Innovation ``nu`` of the last measurement offered [m] (zeros if none yet).
    nis : float
        Its normalised innovation squared (nan if none yet).
    gated : bool
        The last measurement offered was rejected by the gate.
    reason : str
        Outcome of the last :meth:`DelayedEkf.update`: ``"none"`` (no measurement yet),
        ``"fused"``, ``"gated"``, ``"stale"`` (older than the history) or ``"non-finite"``.
    step : int
        Present step index ``k`` (incremented by :meth:`DelayedEkf.predict`).
    consecutive_gated : int
        Measurements rejected in a row (divergence watchdog input).
    """

    p: NDArray[np.float64]
    u: NDArray[np.float64]
    gain: NDArray[np.float64]
    bias: NDArray[np.float64]
    cov: NDArray[np.float64]
    p_cov: NDArray[np.float64]
    innovation: NDArray[np.float64]
    nis: float
    gated: bool
    reason: str
    step: int
    consecutive_gated: int


def _check_vec2(name: str, v: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(v, dtype=float)
    if arr.shape != (2,):
        raise ValueError(f"{name}: expected shape (2,), got {arr.shape}")
    return arr


class DelayedEkf:
    """EKF on ``[u, g, b]`` with delayed-measurement fusion (see module docstring).

    Parameters
    ----------
    ekf_cfg : EkfConfig
        Noise levels, gate, delay, history length, gain estimation.
    geom : SheathGeometry
        Model geometry for the kinematics.
    period : float
        Loop period ``T_s`` [s] (one :meth:`predict` per period).
    parametrisation : {"curvature", "arc"}
        Input parametrisation of ``u`` and of the increments ``a``.
    compensate_delay : bool or None
        Fuse at the exposure step (True) or as current (False); None takes
        ``ekf_cfg.compensate_delay``.
    u0 : array_like (2,), optional
        Initial input (default: straight, zeros).

    Notes
    -----
    Per cycle the loop calls :meth:`update` for a new frame (with the loop step at which it
    was exposed, ``round((t_exposure - t_start) / T_s)``), reads :meth:`estimate` (the
    present) for the MPC, and calls :meth:`predict` with the increment it commands.
    ``estimate().u`` is the *effective* input; the loop keeps its own commanded input
    (the filter's ``u`` moves with the measurements, the commands must not jump).

    Examples
    --------
    >>> ekf = DelayedEkf(cfg.ekf, geom, 0.04, "curvature")    # doctest: +SKIP
    >>> est = ekf.update(z_xy, exposure_step=ekf.step - 5)    # a delayed frame  # doctest: +SKIP
    >>> ekf.predict(a)                                          # after the MPC  # doctest: +SKIP
    """

    def __init__(
        self,
        ekf_cfg: EkfConfig,
        geom: SheathGeometry,
        period: float,
        parametrisation: str = "curvature",
        compensate_delay: bool | None = None,
        u0: ArrayLike | None = None,
    ) -> None:
        if not isinstance(ekf_cfg, EkfConfig):
            raise TypeError(f"ekf_cfg: expected EkfConfig, got {type(ekf_cfg).__name__}")
        if parametrisation not in PARAMETRISATIONS:
            raise ValueError(
                f"parametrisation: {parametrisation!r} is not one of {', '.join(PARAMETRISATIONS)}"
            )
        if not (math.isfinite(period) and period > 0.0):
            raise ValueError(f"period: must be a positive number of seconds, got {period!r}")
        self.cfg = ekf_cfg
        self.geom = geom
        self.period = float(period)
        self.parametrisation = parametrisation
        self.compensate_delay = (
            ekf_cfg.compensate_delay if compensate_delay is None else bool(compensate_delay)
        )
        if not ekf_cfg.estimate_gain:
            self.n_gain = 0
        else:
            self.n_gain = 4 if parametrisation == "curvature" else 2
        ng = self.n_gain
        n = 4 + ng
        self.n = n
        self._sg = slice(2, 2 + ng)
        self._sb = slice(2 + ng, n)
        self._rho = math.exp(-self.period / ekf_cfg.bias_time_constant)
        self._In = np.eye(n)
        self._R = (ekf_cfg.measurement_std**2) * _I2
        self._Qconst = np.zeros((n, n))
        self._Qconst[self._sg, self._sg] = (ekf_cfg.gain_std**2) * np.eye(ng)
        self._Qconst[self._sb, self._sb] = (ekf_cfg.bias_std**2) * _I2
        self._bias_var0 = ekf_cfg.bias_std**2 / max(1.0 - self._rho**2, 1e-12)
        self._F = np.eye(n)
        self._F[self._sb, self._sb] = self._rho * _I2
        self._H = np.zeros((2, n))
        self._H[:, self._sb] = _I2
        h = ekf_cfg.history_frames + 1
        self._h = h
        self._xs = np.zeros((h, n))
        self._Ps = np.zeros((h, n, n))
        self._as = np.zeros((h, 2))
        self._Qs = np.zeros((h, n, n))
        self._zs: list[list[NDArray[np.float64]]] = [[] for _ in range(h)]
        self.reset(u0)

    # ------------------------------------------------------------------ helpers
    def _kin(self, u: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        tip = np.asarray(input_to_tip(self.geom, u, self.parametrisation), dtype=float)
        jac = np.asarray(input_jacobian(self.geom, u, self.parametrisation), dtype=float)
        return tip, jac

    @staticmethod
    def _reg_inverse(j2: NDArray[np.float64]) -> NDArray[np.float64]:
        """Tikhonov-regularised inverse ``(J^T J + mu I)^-1 J^T`` of the 2x2 lateral Jacobian."""
        jtj = j2.T @ j2
        mu = 1e-6 * float(np.trace(jtj)) + 1e-30
        return np.asarray(np.linalg.solve(jtj + mu * _I2, j2.T), dtype=np.float64)

    def _set_floor(self, jac: NDArray[np.float64]) -> None:
        m = self._reg_inverse(jac[:2, :])
        s = self.cfg.tip_process_std
        self._Qu_floor = (s * s) * (m @ m.T)
        self._M = m

    def _gain_matrix(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        g = x[self._sg]
        if self.n_gain == 4:
            return _I2 + g.reshape(2, 2)
        if self.n_gain == 2:
            return _I2 + np.diag(g)
        return _I2.copy()

    def _transition(self, a: NDArray[np.float64]) -> NDArray[np.float64]:
        """``F(a)``: identity, ``d u / d g = A(a)``, ``rho`` on the bias."""
        F = self._F
        if self.n_gain == 4:
            F[0, 2], F[0, 3], F[1, 4], F[1, 5] = a[0], a[1], a[0], a[1]
        elif self.n_gain == 2:
            F[0, 2], F[1, 3] = a[0], a[1]
        return F

    def _propagate(
        self, x: NDArray[np.float64], P: NDArray[np.float64], a: NDArray[np.float64], Q: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        F = self._transition(a)
        x_new = F @ x
        x_new[:2] += a
        P_new = F @ P @ F.T + Q
        return x_new, 0.5 * (P_new + P_new.T)

    @staticmethod
    def _ensure_spd(P: NDArray[np.float64]) -> NDArray[np.float64]:
        P = 0.5 * (P + P.T)
        try:
            np.linalg.cholesky(P)
            return P
        except np.linalg.LinAlgError:
            w, v = np.linalg.eigh(P)
            floor = max(float(w.max()), 1e-30) * 1e-12
            w = np.maximum(w, floor)
            P = (v * w) @ v.T
            return 0.5 * (P + P.T)

    def _fuse(
        self, x: NDArray[np.float64], P: NDArray[np.float64], z: NDArray[np.float64], gate: bool
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float, bool]:
        """One measurement update; returns ``(x, P, nu, nis, accepted)``."""
        tip, jac = self._kin(x[:2])
        H = self._H
        H[:, :2] = jac[:2, :]
        nu = z - (tip[:2] + x[self._sb])
        PHt = P @ H.T
        S = H @ PHt + self._R
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        Sinv = np.array([[S[1, 1], -S[0, 1]], [-S[1, 0], S[0, 0]]]) / det
        nis = float(nu @ Sinv @ nu)
        if gate and not nis <= self.cfg.gate_chi2:
            return x, P, nu, nis, False
        K = PHt @ Sinv
        x = x + K @ nu
        IKH = self._In - K @ H
        P = IKH @ P @ IKH.T + K @ self._R @ K.T
        return x, self._ensure_spd(P), nu, nis, True

    # ------------------------------------------------------------------ API
    def reset(self, u0: ArrayLike | None = None, bias: ArrayLike | None = None) -> None:
        """Restart at step 0 with input ``u0`` (default zeros), zero gain error and ``bias``."""
        u = np.zeros(2) if u0 is None else _check_vec2("u0", u0)
        b = np.zeros(2) if bias is None else _check_vec2("bias", bias)
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(b))):
            raise ValueError(f"u0/bias: must be finite, got u0={u.tolist()} bias={b.tolist()}")
        _, jac = self._kin(u)
        self._set_floor(jac)
        s0 = self.cfg.initial_tip_std
        n = self.n
        P = np.zeros((n, n))
        P[:2, :2] = (s0 * s0) * (self._M @ self._M.T)
        # Keep the input block SPD where M is rank deficient (arc at kappa = 0).
        P[:2, :2] += 1e-6 * max(float(np.trace(P[:2, :2])), 1e-30) * _I2
        P[self._sg, self._sg] = (self.cfg.initial_gain_std**2) * np.eye(self.n_gain)
        P[self._sb, self._sb] = max(self._bias_var0, 1e-18) * _I2
        self.x = np.concatenate([u, np.zeros(self.n_gain), b])
        self.P = self._ensure_spd(P)
        self.step = 0
        self._zs = [[] for _ in range(self._h)]
        self._xs[0] = self.x
        self._Ps[0] = self.P
        self._last_nu = np.zeros(2)
        self._last_nis = math.nan
        self._last_gated = False
        self._reason = "none"
        self._consecutive_gated = 0
        self._cache: EkfEstimate | None = None

    def predict(self, a: ArrayLike) -> None:
        """Advance one period with the commanded increment ``a = u(k+1) - u(k)`` (eq. 20)."""
        a_arr = _check_vec2("a", a)
        if not np.all(np.isfinite(a_arr)):
            raise ValueError(f"a: increment must be finite, got {a_arr.tolist()}")
        self._set_floor(np.asarray(input_jacobian(self.geom, self.x[:2], self.parametrisation)))
        Q = self._Qconst.copy()
        sa = self.cfg.process_std
        Q[:2, :2] += self._Qu_floor
        Q[0, 0] += (sa * a_arr[0]) ** 2
        Q[1, 1] += (sa * a_arr[1]) ** 2
        k = self.step % self._h
        self._as[k] = a_arr
        self._Qs[k] = Q
        self.x, self.P = self._propagate(self.x, self.P, a_arr, Q)
        self.step += 1
        k1 = self.step % self._h
        self._xs[k1] = self.x
        self._Ps[k1] = self.P
        self._zs[k1] = []
        self._cache = None

    def update(self, z_xy: ArrayLike, exposure_step: int | None = None) -> EkfEstimate:
        """Fuse a tip measurement ``z_xy`` [m] (image plane) exposed at ``exposure_step``.

        Parameters
        ----------
        z_xy : array_like (2,)
            Measured tip ``(x, y)`` [m] in the base frame's image plane.
        exposure_step : int, optional
            Loop step at which the frame was exposed (default ``step - delay_frames``).
            Ignored when ``compensate_delay`` is False (fused as current).

        Returns
        -------
        EkfEstimate
            The present estimate; ``reason`` says whether it was fused, gated or stale.

        Raises
        ------
        ValueError
            Wrong shape, or ``exposure_step`` in the future.
        """
        z = _check_vec2("z_xy", z_xy)
        if not np.all(np.isfinite(z)):
            self._reason = "non-finite"
            self._cache = None
            return self.estimate()
        if not self.compensate_delay:
            j = self.step
        else:
            j = self.step - self.cfg.delay_frames if exposure_step is None else int(exposure_step)
        if j > self.step:
            raise ValueError(
                f"exposure_step: {j} is in the future (present step is {self.step})"
            )
        if j < 0 or j < self.step - self.cfg.history_frames:
            self._reason = "stale"
            self._cache = None
            return self.estimate()
        # Posterior at j from the stored prior and the measurements fused at j before.
        kj = j % self._h
        x, P = self._xs[kj], self._Ps[kj]
        for zo in self._zs[kj]:
            x, P, _, _, _ = self._fuse(x, P, zo, gate=False)
        x, P, nu, nis, ok = self._fuse(x, P, z, gate=True)
        self._last_nu, self._last_nis, self._last_gated = nu, nis, not ok
        self._cache = None
        if not ok:
            self._reason = "gated"
            self._consecutive_gated += 1
            return self.estimate()
        self._reason = "fused"
        self._consecutive_gated = 0
        self._zs[kj].append(z)
        # Re-propagate j -> present with the stored increments and process noises.
        for i in range(j, self.step):
            ki = i % self._h
            x, P = self._propagate(x, P, self._as[ki], self._Qs[ki])
            ki1 = (i + 1) % self._h
            self._xs[ki1] = x
            self._Ps[ki1] = P
            for zo in self._zs[ki1]:
                x, P, _, _, _ = self._fuse(x, P, zo, gate=False)
        self.x, self.P = x, P
        return self.estimate()

    def estimate(self) -> EkfEstimate:
        """The present estimate (cached until the next predict/update)."""
        if self._cache is not None:
            return self._cache
        u = self.x[:2].copy()
        b = self.x[self._sb].copy()
        tip, jac = self._kin(u)
        p = tip.copy()
        p[:2] += b
        H = self._H
        H[:, :2] = jac[:2, :]
        p_cov = H @ self.P @ H.T
        self._cache = EkfEstimate(
            p=p,
            u=u,
            gain=self._gain_matrix(self.x),
            bias=b,
            cov=self.P.copy(),
            p_cov=0.5 * (p_cov + p_cov.T),
            innovation=self._last_nu.copy(),
            nis=self._last_nis,
            gated=self._last_gated,
            reason=self._reason,
            step=self.step,
            consecutive_gated=self._consecutive_gated,
        )
        return self._cache
