"""Backlash (hysteresis) compensation of the pulleys, eq. (50), and its identification.

Backlash model (paper section 2.3.5; Reilink et al. 2013): between each motor/pulley
angle ``psi_m`` and the angle that actually drives the tendons, ``psi_e``, there is a
play. In *positive contact* (motor moving up) ``psi_e = psi_m - alpha+``, in *negative
contact* ``psi_e = psi_m - alpha-`` (``alpha- <= alpha+`` are the contact positions);
in between (*free mode*) ``psi_e`` does not move. This is the play operator
:func:`backlash_play`.

Compensation, eq. (50): ``dc = dpsi + f(dpsi)`` with
``f(dpsi_k) = sign(dpsi_k) (alpha+ - alpha-)`` when the direction changes, else 0. In
absolute form (what :class:`BacklashCompensator` does) the motor is commanded to
``psi_cmd + alpha+`` while moving up and ``psi_cmd + alpha-`` while moving down, so
``psi_e = psi_cmd`` in contact; a reversal changes the offset by exactly
``sign(dpsi) (alpha+ - alpha-)``, i.e. eq. (50).

Direction detection (DESIGN.md section 2, "avoid chatter"): hysteresis in *position*.
The direction switches once the command has moved more than ``reversal_deadband`` rad
back from its last extreme (running max while up, running min while down), whatever its
speed; a command dithering within the deadband never toggles the motor by the full play
width, and a slow reversal is followed with a lag of at most the deadband. An optional
velocity threshold (kept for backward compatibility, default 0) additionally requires
the step's commanded speed to exceed it; a positive threshold lets slow reversals creep
through the play, so it is off by default.

Units: rad, s. Arrays broadcast over the pulley axis (normally 2: ``psi_x, psi_y``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from rads_core.config import HysteresisConfig

__all__ = [
    "BacklashCompensator",
    "BacklashEstimate",
    "BacklashIdentificationError",
    "backlash_play",
    "identify_backlash",
]

FloatArray = NDArray[np.float64]


class BacklashIdentificationError(ValueError):
    """A pulley sweep cannot identify the backlash (shape, NaN, no reversal, ...)."""


def _vec(name: str, value: ArrayLike) -> FloatArray:
    arr = np.atleast_1d(np.asarray(value, dtype=float)).copy()
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a scalar or shape (n_pulleys,), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: values must be finite, got {arr.tolist()}")
    return arr


class BacklashCompensator:
    """Stateful backlash compensator of eq. (50) with a position-hysteresis direction detector.

    Eq. (50): the motor increment is ``dc_k = dpsi_k + f(dpsi_k)`` with
    ``f(dpsi_k) = sign(dpsi_k) (alpha+ - alpha-)`` on a change of pulley direction, else
    0. In absolute form the motor is commanded to ``psi_cmd + alpha+`` while the accepted
    direction is up and ``psi_cmd + alpha-`` while it is down, so the tendon-side angle
    behind the play (:func:`backlash_play`) equals ``psi_cmd`` in contact.

    Direction rule (per pulley; Schmitt trigger in *position*, DESIGN.md section 2):
    while the accepted direction is up, the detector tracks the running maximum
    ``psi_ext`` of the command since the last switch; it switches to down on the first
    call where

    - ``psi_ext - psi_cmd > reversal_deadband`` (the command has moved back more than the
      deadband from its last extreme, at whatever speed), **and**
    - ``-dpsi > velocity_threshold * dt`` (the step itself goes down faster than the
      optional velocity threshold; with the default 0 this only says "the step goes
      down"),

    and symmetrically (running minimum) for down -> up. On a switch the extreme restarts
    at the present command.

    Parameters
    ----------
    alpha_plus, alpha_minus : array_like, shape () or (n_pulleys,)
        Positive and negative contact positions [rad], ``alpha_minus <= alpha_plus``.
    velocity_threshold : float
        Optional gate [rad/s] >= 0: a switch also needs the commanded pulley speed of that
        step, in the new direction, to exceed it. Kept for backward compatibility; 0 turns
        it off. A positive value lets slow reversals creep through the play (the old side's
        offset is kept until the command moves fast enough), and the late switch then jumps
        the tip: prefer ``reversal_deadband`` for chatter protection.
    reversal_deadband : float, optional
        Position hysteresis [rad] >= 0 of the direction detector (default 0: every
        reversal of the command switches, the exact inverse of the play). A command
        dithering with a peak-to-peak span <= ``reversal_deadband`` never toggles the
        direction (no chatter of the motor by the full play width); a genuine reversal
        switches once the command is more than ``reversal_deadband`` back from its
        extreme, so the tendon side behind the play lags the command by at most
        ``reversal_deadband`` (then it is exact again). Choose a small fraction of the
        play width ``alpha+ - alpha-``.

    Notes
    -----
    Before the first accepted motion the offset is the centre of the play,
    ``(alpha+ + alpha-)/2`` (the direction is unknown); the detector then tracks the
    command's range and accepts the first direction once the command is more than
    ``reversal_deadband`` away from the opposite end of that range (same speed gate); the
    offset moves to the matching contact (half the width). After that every accepted
    reversal adds ``sign(dpsi) (alpha+ - alpha-)`` as in eq. (50). With
    ``reversal_deadband = 0`` the rule reduces to the plain speed threshold: a step with
    ``|dpsi| > velocity_threshold * dt`` against the current direction switches it.

    Examples
    --------
    >>> comp = BacklashCompensator([0.02, 0.03], [-0.02, -0.01], 0.05)
    >>> comp.apply([0.0, 0.0], 0.04).round(6).tolist()  # direction unknown: centre of the play
    [0.0, 0.01]
    >>> comp.apply([0.1, -0.1], 0.04).round(6).tolist()  # moving up / down: alpha+ / alpha-
    [0.12, -0.11]
    >>> db = BacklashCompensator(0.02, -0.02, 0.0, reversal_deadband=0.004)
    >>> [round(float(db.apply([c], 0.04)[0]), 6) for c in (0.0, 0.1, 0.097, 0.1, 0.095)]
    [0.0, 0.12, 0.117, 0.12, 0.075]
    """

    def __init__(
        self,
        alpha_plus: ArrayLike,
        alpha_minus: ArrayLike,
        velocity_threshold: float,
        reversal_deadband: float = 0.0,
    ) -> None:
        ap = _vec("alpha_plus", alpha_plus)
        am = _vec("alpha_minus", alpha_minus)
        ap, am = np.broadcast_arrays(ap, am)
        if np.any(am > ap):
            i = int(np.flatnonzero(am > ap)[0])
            raise ValueError(
                f"alpha_minus must be <= alpha_plus (pulley {i}: alpha_minus={am[i]!r} rad, "
                f"alpha_plus={ap[i]!r} rad)"
            )
        thr = float(velocity_threshold)
        if not np.isfinite(thr) or thr < 0:
            raise ValueError(f"velocity_threshold: expected a finite value >= 0 rad/s, got {velocity_threshold!r}")
        band = float(reversal_deadband)
        if not np.isfinite(band) or band < 0:
            raise ValueError(f"reversal_deadband: expected a finite value >= 0 rad, got {reversal_deadband!r}")
        self.alpha_plus: FloatArray = ap.copy()
        self.alpha_minus: FloatArray = am.copy()
        self.velocity_threshold = thr
        self.reversal_deadband = band
        self._prev: FloatArray | None = None
        self._direction = np.zeros(ap.shape)
        self._hi = np.zeros(ap.shape)  # running max of the command since the last switch
        self._lo = np.zeros(ap.shape)  # running min of the command since the last switch

    @classmethod
    def from_config(cls, cfg: HysteresisConfig) -> BacklashCompensator:
        """Two-pulley compensator from ``[hysteresis]``; ``enabled = false`` gives a pass-through."""
        if not cfg.enabled:
            return cls([0.0, 0.0], [0.0, 0.0], cfg.velocity_threshold, cfg.reversal_deadband)
        return cls(cfg.alpha_plus, cfg.alpha_minus, cfg.velocity_threshold, cfg.reversal_deadband)

    @property
    def width(self) -> FloatArray:
        """Play width ``alpha+ - alpha-`` [rad], shape (n_pulleys,)."""
        return self.alpha_plus - self.alpha_minus

    @property
    def direction(self) -> FloatArray:
        """Current accepted direction per pulley: +1, -1, or 0 (not yet known)."""
        return self._direction.copy()

    @property
    def extreme(self) -> FloatArray:
        """Command extreme the reversal deadband is measured from [rad], shape (n_pulleys,).

        The running maximum of the command since the last switch while moving up, the
        running minimum while moving down; NaN while the direction is unknown.
        """
        return np.where(self._direction > 0, self._hi, np.where(self._direction < 0, self._lo, np.nan))

    @property
    def offset(self) -> FloatArray:
        """Current compensation offset ``psi_out - psi_cmd`` [rad], shape (n_pulleys,)."""
        centre = 0.5 * (self.alpha_plus + self.alpha_minus)
        return np.where(self._direction > 0, self.alpha_plus, np.where(self._direction < 0, self.alpha_minus, centre))

    def reset(self) -> None:
        """Forget the previous command and direction (e.g. after a re-home or an E-stop)."""
        self._prev = None
        self._direction = np.zeros(self.alpha_plus.shape)
        self._hi = np.zeros(self.alpha_plus.shape)
        self._lo = np.zeros(self.alpha_plus.shape)

    def apply(self, psi_cmd: ArrayLike, dt: float) -> FloatArray:
        """Compensated motor angles for the desired pulley angles, eq. (50).

        Parameters
        ----------
        psi_cmd : array_like, shape (n_pulleys,)
            Desired effective (tendon-side) pulley angles this cycle [rad].
        dt : float
            Time since the previous call [s] (> 0), used for the velocity threshold.

        Returns
        -------
        ndarray, shape (n_pulleys,)
            Motor angles to command [rad]: ``psi_cmd + alpha+`` while the accepted
            direction is up, ``psi_cmd + alpha-`` while it is down (centre of the play
            while unknown). The direction switches by the deadband rule of the class
            docstring.

        Raises
        ------
        ValueError
            Wrong shape, non-finite command or ``dt <= 0``.
        """
        cmd = np.asarray(psi_cmd, dtype=float)
        if cmd.shape != self.alpha_plus.shape:
            raise ValueError(f"psi_cmd: expected shape {self.alpha_plus.shape}, got {cmd.shape}")
        if not np.all(np.isfinite(cmd)):
            raise ValueError(f"psi_cmd: values must be finite, got {cmd.tolist()}")
        if not dt > 0 or not np.isfinite(dt):
            raise ValueError(f"dt: expected a finite value > 0 s, got {dt!r}")
        if self._prev is None:
            self._hi = cmd.copy()
            self._lo = cmd.copy()
        else:
            dpsi = cmd - self._prev
            step = self.velocity_threshold * dt
            hi = np.maximum(self._hi, cmd)
            lo = np.minimum(self._lo, cmd)
            d = self._direction
            # d >= 0 may switch down (from up, or the first move), d <= 0 may switch up;
            # the speed gates make the two exclusive (dpsi < -step <= 0 < step < dpsi)
            down = (d >= 0) & (hi - cmd > self.reversal_deadband) & (-dpsi > step)
            up = (d <= 0) & (cmd - lo > self.reversal_deadband) & (dpsi > step)
            self._direction = np.where(down, -1.0, np.where(up, 1.0, d))
            switched = down | up
            self._hi = np.where(switched, cmd, hi)
            self._lo = np.where(switched, cmd, lo)
        self._prev = cmd.copy()
        return cmd + self.offset


def backlash_play(
    psi_motor: ArrayLike,
    alpha_plus: ArrayLike,
    alpha_minus: ArrayLike,
    initial: ArrayLike | None = None,
) -> FloatArray:
    """Effective pulley angle behind a backlash (play operator) for a motor trajectory.

    ``psi_e[k] = clip(psi_e[k-1], psi_m[k] - alpha+, psi_m[k] - alpha-)`` -- positive
    contact ``psi_e = psi_m - alpha+``, negative contact ``psi_e = psi_m - alpha-``, free
    in between (the hysteresis the compensator of eq. 50 cancels).

    Parameters
    ----------
    psi_motor : array_like, shape (n, ...)
        Motor angles over time [rad]; trailing axes broadcast with the alphas.
    alpha_plus, alpha_minus : array_like, broadcastable to ``psi_motor[0]``
        Contact positions [rad], ``alpha_minus <= alpha_plus``.
    initial : array_like, optional
        ``psi_e`` before the first sample (default: centre of the play,
        ``psi_m[0] - (alpha+ + alpha-)/2``).

    Returns
    -------
    ndarray, shape (n, ...)
        Effective angles [rad].
    """
    pm = np.asarray(psi_motor, dtype=float)
    ap = np.asarray(alpha_plus, dtype=float)
    am = np.asarray(alpha_minus, dtype=float)
    lo_all = pm - ap
    hi_all = pm - am
    out = np.empty(np.broadcast_shapes(pm.shape, (1,) + ap.shape, (1,) + am.shape))
    state = pm[0] - 0.5 * (ap + am) if initial is None else np.asarray(initial, dtype=float)
    state = np.broadcast_to(state, out.shape[1:]).astype(float)
    for k in range(pm.shape[0]):
        state = np.minimum(np.maximum(state, lo_all[k]), hi_all[k])
        out[k] = state
    return out


@dataclass(frozen=True, eq=False)
class BacklashEstimate:
    """Result of :func:`identify_backlash` (per pulley).

    Attributes
    ----------
    alpha_plus, alpha_minus : ndarray, shape (n_pulleys,)
        Estimated contact positions [rad].
    width : ndarray, shape (n_pulleys,)
        ``alpha_plus - alpha_minus`` [rad].
    rms_residual : ndarray, shape (n_pulleys,)
        RMS of the tip residual of the fitted play + polynomial model [m].
    rms_residual_no_backlash : ndarray, shape (n_pulleys,)
        Same without play (``alpha = 0``), to judge how much the play explains [m].
    reversals : ndarray of int, shape (n_pulleys,)
        Direction reversals of the sweep used.
    """

    alpha_plus: FloatArray
    alpha_minus: FloatArray
    width: FloatArray
    rms_residual: FloatArray
    rms_residual_no_backlash: FloatArray
    reversals: NDArray[np.int_]

    def as_config(self) -> dict[str, Any]:
        """Values for the ``[hysteresis]`` section (``replace(cfg, hysteresis=...)``)."""
        return {
            "alpha_plus": tuple(float(v) for v in self.alpha_plus),
            "alpha_minus": tuple(float(v) for v in self.alpha_minus),
        }


def _count_reversals(psi: FloatArray, eps: float) -> int:
    """Direction reversals of ``psi`` ignoring moves smaller than ``eps`` (noise)."""
    direction = 0
    anchor = psi[0]
    count = 0
    for v in psi[1:]:
        d = v - anchor
        if direction >= 0 and d < -eps:
            count += direction > 0
            direction, anchor = -1, v
        elif direction <= 0 and d > eps:
            count += direction < 0
            direction, anchor = 1, v
        elif (direction > 0 and v > anchor) or (direction < 0 and v < anchor):
            anchor = v
    return count


def _sse_batch(psi: FloatArray, tip: FloatArray, centre: FloatArray, width: FloatArray, scale: float, degree: int) -> FloatArray:
    """Residual sum of squares of tip ~ poly(psi_e) for candidate plays (variable projection)."""
    ap = centre + 0.5 * width
    am = centre - 0.5 * width
    pe = backlash_play(psi[:, None], ap, am) / scale  # (n, M)
    basis = np.stack([pe**p for p in range(1, degree + 1)], axis=-1)  # (n, M, d)
    ata = np.einsum("nmi,nmj->mij", basis, basis)
    aty = np.einsum("nmi,n->mi", basis, tip)
    ata += np.eye(degree) * 1e-12 * np.trace(ata, axis1=1, axis2=2)[:, None, None]
    coef = np.linalg.solve(ata, aty[..., None])[..., 0]
    return np.asarray(np.sum(tip * tip) - np.einsum("mi,mi->m", aty, coef))


def _identify_one(psi: FloatArray, tip: FloatArray, degree: int, rounds: int) -> tuple[float, float, float, float]:
    span = float(np.ptp(psi))
    c_lo, c_hi = -0.25 * span, 0.25 * span
    w_lo, w_hi = 0.0, 0.5 * span
    n_grid = 41
    best_c, best_w = 0.0, 0.0
    for _ in range(rounds):
        cs = np.linspace(c_lo, c_hi, n_grid)
        ws = np.linspace(w_lo, w_hi, n_grid)
        cc, ww = np.meshgrid(cs, ws, indexing="ij")
        sse = _sse_batch(psi, tip, cc.ravel(), ww.ravel(), span, degree)
        i = int(np.argmin(sse))
        best_c, best_w = float(cc.ravel()[i]), float(ww.ravel()[i])
        dc = 2.0 * (cs[1] - cs[0])
        dw = 2.0 * (ws[1] - ws[0])
        c_lo, c_hi = best_c - dc, best_c + dc
        w_lo, w_hi = max(0.0, best_w - dw), best_w + dw
        n_grid = 21
    sse_best = float(_sse_batch(psi, tip, np.array([best_c]), np.array([best_w]), span, degree)[0])
    sse_zero = float(_sse_batch(psi, tip, np.array([0.0]), np.array([0.0]), span, degree)[0])
    n = psi.size
    return best_c + 0.5 * best_w, best_c - 0.5 * best_w, np.sqrt(max(sse_best, 0.0) / n), np.sqrt(max(sse_zero, 0.0) / n)


def identify_backlash(
    psi: ArrayLike,
    tip: ArrayLike,
    *,
    degree: int = 3,
    rounds: int = 6,
    min_reversals: int = 2,
) -> BacklashEstimate:
    """Estimate the contact positions alpha+ / alpha- from a pulley sweep (for eq. 50).

    Calibration protocol: with the compensation disabled, sweep one pulley back and
    forth (e.g. a slow triangle over a few tenths of a radian, at least two reversals)
    while recording the motor angle and the tip position from the ultrasound image
    (tip coordinate ``j`` for pulley ``j``: ``+psi_x`` bends to ``+x``). At every
    reversal the motor crosses the play before the tip moves: the *dead band*.

    Method (documented choice): variable-projection least squares of the backlash
    model. For candidate contact positions the play operator (:func:`backlash_play`)
    gives the effective angle ``psi_e``; the tip is modelled as a polynomial
    ``sum_{p=1..degree} c_p psi_e**p`` with no constant (the straight sheath
    ``psi_e = 0`` is at the image origin, which fixes the centre of the play, not only
    its width); the polynomial coefficients are solved in closed form and the residual
    is minimised over ``(centre, width)`` by a vectorised grid search with ``rounds``
    successive zooms (41 x 41, then 21 x 21, each 4x finer). The dead band at the
    reversals is exactly what discriminates the width.

    Parameters
    ----------
    psi : array_like, shape (n,) or (n, n_pulleys)
        Motor (pulley) angles of the sweep [rad].
    tip : array_like, same shape as ``psi``
        Measured tip coordinate per pulley [m] (x for ``psi_x``, y for ``psi_y``),
        relative to the straight-sheath position.
    degree : int, optional
        Degree of the tip polynomial (1..5).
    rounds : int, optional
        Grid zoom rounds.
    min_reversals : int, optional
        Fewest direction reversals required per pulley.

    Returns
    -------
    BacklashEstimate

    Raises
    ------
    BacklashIdentificationError
        Mismatched shapes, too few samples, NaN/inf, or a pulley whose sweep has fewer
        than ``min_reversals`` reversals (named in the message).
    """
    pa = np.asarray(psi, dtype=float)
    ta = np.asarray(tip, dtype=float)
    if pa.ndim == 1:
        pa = pa[:, None]
    if ta.ndim == 1:
        ta = ta[:, None]
    if pa.ndim != 2 or ta.shape != pa.shape:
        raise BacklashIdentificationError(
            f"psi and tip must have the same shape (n,) or (n, n_pulleys); got {np.shape(psi)} and {np.shape(tip)}"
        )
    if not 1 <= degree <= 5:
        raise BacklashIdentificationError(f"degree: expected 1..5, got {degree}")
    n = pa.shape[0]
    if n < 10 * degree:
        raise BacklashIdentificationError(f"too few samples: {n} (need at least {10 * degree})")
    for name, arr in (("psi", pa), ("tip", ta)):
        if not np.all(np.isfinite(arr)):
            raise BacklashIdentificationError(f"{name}: {int((~np.isfinite(arr)).sum())} NaN/inf value(s)")
    results = []
    reversals = []
    for j in range(pa.shape[1]):
        span = float(np.ptp(pa[:, j]))
        rev = _count_reversals(pa[:, j], 1e-3 * span) if span > 0 else 0
        if rev < min_reversals:
            raise BacklashIdentificationError(
                f"pulley {j}: the sweep has {rev} direction reversal(s), need at least {min_reversals}"
            )
        reversals.append(rev)
        results.append(_identify_one(pa[:, j], ta[:, j], degree, rounds))
    res = np.array(results)
    return BacklashEstimate(
        alpha_plus=res[:, 0],
        alpha_minus=res[:, 1],
        width=res[:, 0] - res[:, 1],
        rms_residual=res[:, 2],
        rms_residual_no_backlash=res[:, 3],
        reversals=np.array(reversals, dtype=int),
    )
