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
    "play_operator",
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


def play_operator(
    tendon: NDArray[np.float64], motor: NDArray[np.float64], width: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Backlash (play) operator: the tendon follows the motor only beyond ``+-width/2``.

    Parameters
    ----------
    tendon, motor, width : ndarray, same shape
        Previous tendon angle, current motor angle, play width [rad].

    Returns
    -------
    ndarray
        New tendon angle, ``clip(tendon, motor - width/2, motor + width/2)``.
    """
    half = 0.5 * width
    return np.clip(tendon, motor - half, motor + half)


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
        Simulated time [s] (advanced by :meth:`step`).
    setpoint : ndarray (3,)
        Commanded ``[psi_x rad, psi_y rad, z_stage m]``.
    motor : ndarray (3,)
        Motor-side positions (what the encoders measure) ``[psi_x, psi_y, z_stage]``.
    velocity : ndarray (3,)
        Motor-side velocities.
    tendon : ndarray (2,)
        Pulley angles after the backlash [rad].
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
        self.setpoint = np.zeros(3)
        self.motor = np.zeros(3)
        self.velocity = np.zeros(3)
        self.tendon = np.zeros(2)

    def reset(self, q: ArrayLike | None = None) -> None:
        """Put motors (and tendons, centred in the play) at ``q`` at rest."""
        q_arr = np.zeros(3) if q is None else _check_q(q)
        q_arr[2] = float(np.clip(q_arr[2], -self.limits.stage_travel, self.limits.stage_travel))
        self.setpoint = q_arr.copy()
        self.motor = q_arr.copy()
        self.velocity = np.zeros(3)
        self.tendon = q_arr[:2].copy()

    def command(self, q: ArrayLike) -> None:
        """Set the joint setpoint ``[psi_x, psi_y, z_stage]``; the stage is clipped to travel."""
        q_arr = _check_q(q)
        travel = self.limits.stage_travel
        q_arr[2] = min(max(q_arr[2], -travel), travel)
        self.setpoint = q_arr

    def step(self, dt: float) -> None:
        """Advance the physics by ``dt`` [s] (one substep; call with a fixed small ``dt``)."""
        if not dt > 0.0:
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        err = self.setpoint - self.motor
        abs_err = np.abs(err)
        tau = max(self.cfg.motor_lag, dt)
        # discrete braking speed: stopping from it with decelerations of a_max dt per
        # substep covers exactly |e| (v^2 / (2 a) + v dt / 2 = |e|)
        adt = self._amax * dt
        brake = adt * (np.sqrt(0.25 + 2.0 * abs_err / (adt * dt)) - 0.5)
        v_des = np.sign(err) * np.minimum(np.minimum(abs_err / tau, brake), self._vmax)
        dv = np.clip(v_des - self.velocity, -self._amax * dt, self._amax * dt)
        self.velocity = np.clip(self.velocity + dv, -self._vmax, self._vmax)
        self.motor = self.motor + self.velocity * dt
        travel = self.limits.stage_travel
        if abs(self.motor[2]) > travel:  # end stop (setpoints are clipped: round-off only)
            self.motor[2] = math.copysign(travel, self.motor[2])
        self.tendon = play_operator(self.tendon, self.motor[:2], self._width)
        self.t += dt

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
        p[2] += self.motor[2]
        return p

    def out_of_plane(self) -> float:
        """Signed distance of the true tip from the image plane, ``p_z + z_s - z_plane`` [m]."""
        return float(self.tip_sheath()[2] + self.motor[2] - self.z_plane)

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
