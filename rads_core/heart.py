"""True aortic-valve motion of the simulated patient, ECG beat times, and the controller's
beat-phase tracker.

The a-priori valve model of the paper is the two-term Fourier series of eqs. (31)-(32) with
the Table-1 coefficients (:class:`rads_core.valve.ValveModel`). A patient does not follow it
exactly: the heart rate differs, varies from beat to beat, the amplitude differs and the
motion is noisy. :class:`TrueValveMotion` produces such a *true* motion: it moves the
*reference* the tip should follow (the valve), it never moves the sheath.

Time warping. Beat ``i`` starts at the R-wave time ``t_i`` and lasts ``T_i``; inside it the
model phase runs linearly,

.. math:: \\theta(t) = 2\\pi\\,(i + (t - t_i) / T_i),

and the true position is

.. math:: p(t) = a_0 + s_A\\,(f(\\theta/\\omega) - a_0) + n(t),

with ``f`` the model of eqs. (31)-(32), ``a_0`` its constant term, ``s_A`` the amplitude
scale and ``n`` a Gauss-Markov (first-order low-pass) noise. With ``T_i = T_model /
rate_scale`` for every beat, no noise and no phase offset, ``p(t) = f(t)`` exactly. The
R-wave is at model phase 0 of each true cycle, so a phase offset (``heart.phase``) makes the
a-priori model ``f(t)`` wrong while the ECG trigger still tells the true phase.

:class:`BeatPhaseTracker` is the controller side: from the R-wave times it estimates the
period and maps loop time to model time, ``t_model = (t - t_last) * T_model / T_est``, so the
valve preview is re-phased on every beat and re-scaled in time to the measured heart rate.

Everything is deterministic for a seed; beats and noise are generated lazily in time order
from their own random streams, so the result does not depend on how the signal is queried.
"""

from __future__ import annotations

import bisect
import math
from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rads_core.config import HeartConfig
from rads_core.valve import ValveModel

__all__ = ["TrueValveMotion", "BeatPhaseTracker", "MIN_PERIOD", "MAX_PERIOD"]

#: Plausible beat intervals [s] (240 and 20 BPM); other intervals are treated as missed or
#: double triggers by :class:`BeatPhaseTracker`.
MIN_PERIOD = 0.25
MAX_PERIOD = 3.0

_NOISE_DT = 0.005  # grid of the motion noise [s]


class TrueValveMotion:
    """The simulated patient's valve motion with ECG-like beat (R-wave) times.

    Parameters
    ----------
    model : ValveModel
        The a-priori valve model (eqs. 31-32, Table 1), metres.
    heart : HeartConfig
        ``rate_scale`` (true rate / model rate), ``amplitude_scale``, ``beat_variability``
        (std of the beat period as a fraction of the mean), ``noise`` (std [m]),
        ``noise_time_constant`` [s], ``phase`` [rad] (phase of the true motion at t = 0).
    seed : int
        Seed of the beat-period and noise streams.

    Notes
    -----
    Beat periods are drawn as ``T_mean * (1 + beat_variability * N(0, 1))`` clipped to
    ``[0.5, 1.5] * T_mean``. Beat 0 starts at ``t_0 = -(phase mod 2 pi) / (2 pi) * T_0 <= 0``
    so that the true phase at ``t = 0`` is ``phase``.
    """

    def __init__(self, model: ValveModel, heart: HeartConfig, seed: int = 0) -> None:
        if not isinstance(heart, HeartConfig):
            raise TypeError(f"heart: expected HeartConfig, got {type(heart).__name__}")
        self.model = model
        self.cfg = heart
        self.mean_period = float(model.period) / heart.rate_scale
        self._a0 = np.array([model.x_coefficients[0], model.y_coefficients[0]], dtype=float)
        self._beat_rng = np.random.default_rng([seed, 0x48])
        self._noise_rng = np.random.default_rng([seed, 0x4E])
        t0_period = self._draw_period()
        frac = (heart.phase % (2.0 * math.pi)) / (2.0 * math.pi)
        self._starts: list[float] = [-frac * t0_period]
        self._periods: list[float] = [t0_period]
        self._arrays: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        # Gauss-Markov noise on a fixed grid, extended lazily.
        self._noise = np.zeros((1, 2)) if heart.noise == 0.0 else self._noise_rng.normal(
            0.0, heart.noise, size=(1, 2)
        )

    # ---------------------------------------------------------------- beats
    def _draw_period(self) -> float:
        var = self.cfg.beat_variability
        if var == 0.0:
            return self.mean_period
        factor = float(np.clip(1.0 + var * self._beat_rng.standard_normal(), 0.5, 1.5))
        return self.mean_period * factor

    def _extend_beats(self, t: float) -> None:
        grown = False
        while self._starts[-1] + self._periods[-1] <= t:
            self._starts.append(self._starts[-1] + self._periods[-1])
            self._periods.append(self._draw_period())
            grown = True
        if grown or self._arrays is None:
            self._arrays = (np.asarray(self._starts), np.asarray(self._periods))

    def beat_times(self, t_end: float, t_start: float = 0.0) -> NDArray[np.float64]:
        """R-wave times in ``[t_start, t_end]`` [s], ascending, shape (M,)."""
        self._extend_beats(t_end)
        starts = np.asarray(self._starts)
        return starts[(starts >= t_start) & (starts <= t_end)].copy()

    def last_beat(self, t: float) -> float | None:
        """Most recent R-wave at or before ``t`` and at or after 0 [s]; None before the first."""
        self._extend_beats(t)
        idx = bisect.bisect_right(self._starts, t) - 1
        if idx < 0 or self._starts[idx] < 0.0:
            return None
        return self._starts[idx]

    def phase(self, t: ArrayLike) -> NDArray[np.float64]:
        """Unwrapped true phase ``theta(t)`` [rad], same shape as ``t``."""
        tt = np.asarray(t, dtype=float)
        if tt.size and not np.all(np.isfinite(tt)):
            raise ValueError("t: times must be finite")
        self._extend_beats(float(tt.max()) if tt.size else 0.0)
        assert self._arrays is not None
        starts, periods = self._arrays
        idx = np.clip(np.searchsorted(starts, tt, side="right") - 1, 0, None)
        # Before beat 0 (t < t_0) extrapolate with the first period.
        return 2.0 * math.pi * (idx + (tt - starts[idx]) / periods[idx])

    # ---------------------------------------------------------------- motion
    def _extend_noise(self, t: float) -> None:
        n_needed = int(math.ceil(t / _NOISE_DT)) + 2
        have = self._noise.shape[0]
        if n_needed <= have:
            return
        # grow geometrically (amortised O(1) per sample over a long run); the samples are
        # drawn in order from their own stream, so the result does not depend on the growth
        n_needed = max(n_needed, 2 * have, 1024)
        rho = math.exp(-_NOISE_DT / self.cfg.noise_time_constant)
        q = self.cfg.noise * math.sqrt(1.0 - rho * rho)
        w = self._noise_rng.normal(0.0, q, size=(n_needed - have, 2))
        out = np.empty((n_needed - have, 2))
        prev = self._noise[-1]
        for i in range(n_needed - have):  # short: only the newly needed samples
            prev = rho * prev + w[i]
            out[i] = prev
        self._noise = np.vstack([self._noise, out])

    def noise_at(self, t: ArrayLike) -> NDArray[np.float64]:
        """Motion noise ``n(t)`` [m], shape ``t.shape + (2,)`` (zero for ``t < 0``)."""
        tt = np.asarray(t, dtype=float)
        if self.cfg.noise == 0.0:
            return np.zeros(tt.shape + (2,))
        if tt.size:
            self._extend_noise(float(tt.max()))
        s = np.clip(tt / _NOISE_DT, 0.0, None)
        i0 = np.floor(s).astype(int)
        w = (s - i0)[..., None]
        return (1.0 - w) * self._noise[i0] + w * self._noise[i0 + 1]

    def position(self, t: ArrayLike) -> NDArray[np.float64]:
        """True valve position ``p(t)`` [m] in the image plane, shape ``t.shape + (2,)``.

        Equals ``model.position(t)`` for the default heart configuration.
        """
        tt = np.asarray(t, dtype=float)
        theta = self.phase(tt)
        f = np.asarray(self.model.position(theta / self.model.omega), dtype=float)
        p = self._a0 + self.cfg.amplitude_scale * (f - self._a0)
        if self.cfg.noise > 0.0:
            p = p + self.noise_at(tt)
        return p


class BeatPhaseTracker:
    """Controller-side re-phasing and time re-scaling of the valve model from R-wave times.

    Parameters
    ----------
    model : ValveModel
        The a-priori model (its period ``T_model`` and phase-0 at each R-wave are assumed).
    n_beats : int
        Number of recent beat intervals averaged for the period estimate ``T_est``.

    Notes
    -----
    Without a beat yet, ``model_time(t) = t`` (the plain a-priori model). After a beat at
    ``t_last``, ``model_time(t) = (t - t_last) * T_model / T_est`` — the model restarts at
    phase 0 at each R-wave and runs at the measured rate. Intervals outside
    ``[MIN_PERIOD, MAX_PERIOD]`` or far from the running estimate (< 0.6 or > 1.6 times it,
    a missed or a double trigger) do not enter the estimate (the beat still re-phases).

    Examples
    --------
    >>> tracker = BeatPhaseTracker(model)                     # doctest: +SKIP
    >>> tracker.observe(beats.last_beat())                    # once per cycle  # doctest: +SKIP
    >>> ref = tracker.position(t + period * np.arange(1, 16)) # preview (15, 2) # doctest: +SKIP
    """

    def __init__(self, model: ValveModel, n_beats: int = 3) -> None:
        if n_beats < 1:
            raise ValueError(f"n_beats: must be >= 1, got {n_beats}")
        self.model = model
        self.model_period = float(model.period)
        self._intervals: deque[float] = deque(maxlen=n_beats)
        self._last: float | None = None
        self.beats_seen = 0
        self.rejected_intervals = 0

    def reset(self) -> None:
        """Forget all beats (back to the plain a-priori model)."""
        self._intervals.clear()
        self._last = None
        self.beats_seen = 0
        self.rejected_intervals = 0

    @property
    def last_beat(self) -> float | None:
        """Time of the last registered beat [s]."""
        return self._last

    @property
    def period_estimate(self) -> float:
        """Estimated beat period ``T_est`` [s] (the model period before two beats)."""
        if not self._intervals:
            return self.model_period
        return float(sum(self._intervals) / len(self._intervals))

    @property
    def rate_scale_estimate(self) -> float:
        """Estimated true rate / model rate."""
        return self.model_period / self.period_estimate

    def observe(self, last_beat: float | None) -> bool:
        """Register the beat source's latest R-wave time (idempotent); True if it was new."""
        if last_beat is None or (self._last is not None and last_beat <= self._last):
            return False
        if not math.isfinite(last_beat):
            raise ValueError(f"last_beat: must be finite, got {last_beat!r}")
        if self._last is not None:
            interval = last_beat - self._last
            est = self.period_estimate
            plausible = MIN_PERIOD <= interval <= MAX_PERIOD
            consistent = not self._intervals or 0.6 * est <= interval <= 1.6 * est
            if plausible and consistent:
                self._intervals.append(interval)
            else:
                self.rejected_intervals += 1
                if plausible and len(self._intervals) < 2:
                    # Early on the estimate itself may be wrong: restart from this interval.
                    self._intervals.clear()
                    self._intervals.append(interval)
        self._last = float(last_beat)
        self.beats_seen += 1
        return True

    def model_time(self, t: ArrayLike) -> NDArray[np.float64]:
        """Model time [s] at which to evaluate the valve model for loop times ``t``."""
        tt = np.asarray(t, dtype=float)
        if self._last is None:
            return tt
        return (tt - self._last) * (self.model_period / self.period_estimate)

    def position(self, t: ArrayLike) -> NDArray[np.float64]:
        """Re-phased, re-scaled valve model position at loop times ``t`` [m], ``(..., 2)``."""
        return np.asarray(self.model.position(self.model_time(t)), dtype=float)
