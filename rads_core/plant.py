"""Simulated plant ("mocked hardware" physics): pulley motors, backlash, model mismatch,
tendon crosstalk and the axial linear stage.

Signal chain per pulley ``i in {x, y}``::

    setpoint q_i --[first-order lag + speed/accel limits]--> motor angle m_i
        --[play operator, width w_i (backlash)]--> tendon angle t_i
        --[crosstalk M = [[1, c], [c, 1]]]--> effective angle psi_eff
        --[true kinematics, eqs. (5)-(6), (12), true geometry]--> tip in the sheath frame

and the stage ``z_s`` (lag + the paper's 230 mm/s, 2800 mm/s^2 and +-travel limits) moves
the whole sheath along z, so the tip in the base frame is ``p_tip + [0, 0, z_s]``.

The true geometry differs from the model: ``ell (1 + mismatch_arc)``, ``l_t (1 +
mismatch_link)``, ``d_b (1 + mismatch_tendon)`` (pulley radius as modelled). The image plane
is at ``z_plane = ell_true + l_t_true + z_plane_offset``: at set-up the probe is placed so the
straight sheath (stage at 0) is in the plane, up to ``z_plane_offset``. The tip's
out-of-plane distance is ``p_z + z_s - z_plane``.

Motor profile (per joint, each substep ``dt``)::

    v_des = sign(e) * min(|e| / max(tau, dt), v_brake(|e|), v_max),  e = q - m
    v    <- v + clip(v_des - v, -a_max dt, a_max dt)
    m    <- m + v dt

i.e. a first-order lag of time constant ``tau`` whose speed and acceleration are limited,
with the discrete braking speed ``v_brake`` (``v^2/(2 a) + v dt/2 = |e|``) as a cap so it
stops without overshooting.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rads_core.config import LimitsConfig, PlantConfig
from rads_core.kinematics import SheathGeometry, input_from_pulleys, input_to_tip

__all__ = [
    "SimulatedPlant",
    "true_geometry",
    "z_plane",
    "stage_setpoint",
]


def true_geometry(model: SheathGeometry, plant: PlantConfig) -> SheathGeometry:
    """The plant's true geometry: the model's with the configured relative mismatches."""
    return dataclasses.replace(
        model,
        arc_length=model.arc_length * (1.0 + plant.mismatch_arc),
        link_length=model.link_length * (1.0 + plant.mismatch_link),
        tendon_offset=model.tendon_offset * (1.0 + plant.mismatch_tendon),
    )


def z_plane(model: SheathGeometry, plant: PlantConfig) -> float:
    """Image-plane z [m] in the base frame: true straight tip height + ``z_plane_offset``."""
    true = true_geometry(model, plant)
    return true.arc_length + true.link_length + plant.z_plane_offset


def stage_setpoint(model: SheathGeometry, p_z: float) -> float:
    """Stage position [m] that brings a tip at sheath-frame height ``p_z`` to the image plane.

    This is the axial positioning of the paper (section 2.3.4): the estimated ``p_z`` of the
    EKF drives the stage, ``z_s = (ell + l_t) - p_z`` (0 for the straight sheath). The
    controller knows only the model geometry; a nonzero ``plant.z_plane_offset`` or the
    bend-dependent part of a geometry mismatch leaves the true tip out of the plane by the
    difference.
    """
    return model.arc_length + model.link_length - float(p_z)


class SimulatedPlant:
    """Physics of the sheath: motors, backlash, crosstalk, mismatch, stage.

    Parameters
    ----------
    model : SheathGeometry
        The controller's (nominal) geometry; the true one follows from ``plant``.
    plant : PlantConfig
        Motor limits and lag, backlash widths, mismatches, crosstalk, image-plane offset.
    limits : LimitsConfig
        Stage speed/acceleration/travel (paper: 230 mm/s, 2800 mm/s^2).

    Attributes
    ----------
    t : float
        Simulated time [s] (advanced by :meth:`step` / :meth:`run`).
    setpoint, motor, velocity : ndarray (3,)
        Commanded, motor-side (encoder) positions and velocities ``[psi_x, psi_y, z_stage]``
        (read-only copies; set through :meth:`command`, :meth:`reset`, :meth:`hold`).
    tendon : ndarray (2,)
        Pulley angles after the backlash [rad] (a copy).
    """

    def __init__(self, model: SheathGeometry, plant: PlantConfig, limits: LimitsConfig) -> None:
        self.model = model
        self.cfg = plant
        self.limits = limits
        self.geometry = true_geometry(model, plant)
        self.z_plane = z_plane(model, plant)
        self._vmax = np.array([plant.motor_speed_max, plant.motor_speed_max, limits.stage_speed_max])
        self._amax = np.array([plant.motor_accel_max, plant.motor_accel_max, limits.stage_accel_max])
        self._width = np.asarray(plant.backlash, dtype=float)
        c = plant.crosstalk
        self._crosstalk = np.array([[1.0, c], [c, 1.0]])
        self.t = 0.0
        # State as Python floats: the substep runs ~20 times per control period, and
        # scalar arithmetic on 3 joints is several times faster than numpy on 3-vectors.
        self._vmax_l = [float(v) for v in self._vmax]
        self._amax_l = [float(v) for v in self._amax]
        self._half_w = [0.5 * float(w) for w in self._width]
        self._sp = [0.0, 0.0, 0.0]
        self._m = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._t = [0.0, 0.0]

    @property
    def setpoint(self) -> NDArray[np.float64]:
        """Commanded ``[psi_x, psi_y, z_stage]`` (a copy)."""
        return np.array(self._sp)

    @property
    def motor(self) -> NDArray[np.float64]:
        """Motor-side positions ``[psi_x, psi_y, z_stage]`` (a copy)."""
        return np.array(self._m)

    @property
    def velocity(self) -> NDArray[np.float64]:
        """Motor-side velocities (a copy)."""
        return np.array(self._v)

    @property
    def tendon(self) -> NDArray[np.float64]:
        """Pulley angles after the backlash [rad] (a copy)."""
        return np.array(self._t)

    @property
    def stage_z(self) -> float:
        """Linear stage position [m]."""
        return self._m[2]

    def reset(self, q: ArrayLike | None = None) -> None:
        """Put motors (and tendons, centred in the play) at ``q`` at rest."""
        q_arr = np.zeros(3) if q is None else _check_q(q)
        travel = self.limits.stage_travel
        q_arr[2] = min(max(float(q_arr[2]), -travel), travel)
        self._sp = [float(v) for v in q_arr]
        self._m = list(self._sp)
        self._v = [0.0, 0.0, 0.0]
        self._t = self._sp[:2]

    def command(self, q: ArrayLike) -> None:
        """Set the joint setpoint ``[psi_x, psi_y, z_stage]``; the stage is clipped to travel."""
        q_arr = _check_q(q)
        travel = self.limits.stage_travel
        self._sp = [float(q_arr[0]), float(q_arr[1]), min(max(float(q_arr[2]), -travel), travel)]

    def hold(self) -> None:
        """Stop at once where the motors are (drives powered off: gearhead friction)."""
        self._v = [0.0, 0.0, 0.0]
        self._sp = list(self._m)

    def step(self, dt: float) -> None:
        """Advance the physics by one substep ``dt`` [s] (see the module docstring)."""
        self.run(1, dt)

    def run(self, n: int, dt: float) -> None:
        """Advance ``n`` substeps of ``dt`` [s] (motor profile, stage end stops, backlash)."""
        if not dt > 0.0:
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        tau = max(self.cfg.motor_lag, dt)
        sp, m, v, tnd = self._sp, self._m, self._v, self._t
        vmax, amax, half = self._vmax_l, self._amax_l, self._half_w
        travel = self.limits.stage_travel
        sqrt = math.sqrt
        for _ in range(n):
            for i in range(3):
                e = sp[i] - m[i]
                ae = abs(e)
                adt = amax[i] * dt
                # discrete braking speed: stopping from it with decelerations of a_max dt
                # per substep covers exactly |e| (v^2 / (2 a) + v dt / 2 = |e|)
                brake = adt * (sqrt(0.25 + 2.0 * ae / (adt * dt)) - 0.5)
                vd = min(ae / tau, brake, vmax[i])
                if e < 0.0:
                    vd = -vd
                vi = v[i] + min(max(vd - v[i], -adt), adt)
                vi = min(max(vi, -vmax[i]), vmax[i])
                v[i] = vi
                m[i] += vi * dt
            if abs(m[2]) > travel:  # end stop (setpoints are clipped: round-off only)
                m[2] = math.copysign(travel, m[2])
            for i in range(2):  # play operator (backlash)
                lo, hi = m[i] - half[i], m[i] + half[i]
                if tnd[i] < lo:
                    tnd[i] = lo
                elif tnd[i] > hi:
                    tnd[i] = hi
        self.t += n * dt

    @property
    def effective_angles(self) -> NDArray[np.float64]:
        """Pulley angles the bending section sees: crosstalk applied to the tendons [rad]."""
        return self._crosstalk @ self.tendon

    def true_input(self) -> NDArray[np.float64]:
        """True curvature vector ``[c_x, c_y]`` [1/m] of the bending section (true geometry)."""
        return np.asarray(input_from_pulleys(self.geometry, self.effective_angles, "curvature"), dtype=float)

    def tip_sheath(self) -> NDArray[np.float64]:
        """True tip position in the sheath frame (stage at 0) [m], shape (3,) (eq. 12)."""
        return np.asarray(input_to_tip(self.geometry, self.true_input(), "curvature"), dtype=float)

    def tip_world(self) -> NDArray[np.float64]:
        """True tip position in the base (probe) frame, stage included [m], shape (3,)."""
        p = self.tip_sheath().copy()
        p[2] += self._m[2]
        return p

    def out_of_plane(self) -> float:
        """Signed distance of the true tip from the image plane, ``p_z + z_s - z_plane`` [m]."""
        return float(self.tip_sheath()[2] + self._m[2] - self.z_plane)

    def model_tip_of_motor(self) -> NDArray[np.float64]:
        """Tip the *model* predicts from the motor encoders (no backlash/crosstalk/mismatch)."""
        u = input_from_pulleys(self.model, self.motor[:2], "curvature")
        return np.asarray(input_to_tip(self.model, u, "curvature"), dtype=float)


def _check_q(q: ArrayLike) -> NDArray[np.float64]:
    arr = np.array(q, dtype=float).reshape(-1) if np.ndim(q) <= 1 else None
    if arr is None or arr.shape != (3,):
        raise ValueError(
            f"q: expected [psi_x rad, psi_y rad, z_stage m] of shape (3,), got shape {np.shape(q)}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"q: joint setpoint must be finite, got {arr.tolist()}")
    return arr
