"""Configuration: frozen dataclasses, one per parameter group, loaded from TOML.

Every value is in SI units (m, rad, s, rad/s, m/s) unless the field name carries its
unit (``*_px``, ``*_bpm``, ``*_frames``). Defaults come from the paper (Vrooijink et al.,
IJRR 2017) and from ``DESIGN.md`` section 5. Each field declares its allowed range in its
metadata; ``__post_init__`` validates, so an out-of-range object cannot be constructed.

The module is pure: :func:`loads` parses text, :func:`dumps` writes text; reading a file
is the caller's job (``tomllib`` on bytes the caller read).

Examples
--------
>>> cfg = loads("[geometry]\\narc_length = 0.025\\n")
>>> cfg.geometry.arc_length
0.025
>>> loads(dumps(cfg)) == cfg
True
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from typing import Any, TypeVar

__all__ = [
    "ConfigError",
    "GeometryConfig",
    "UltrasoundConfig",
    "SegmentationConfig",
    "ValveConfig",
    "MpcConfig",
    "EkfConfig",
    "LimitsConfig",
    "HysteresisConfig",
    "PlantConfig",
    "HeartConfig",
    "LoopConfig",
    "SupervisorConfig",
    "HardwareConfig",
    "ServerConfig",
    "RecordingConfig",
    "IgtlConfig",
    "RadsConfig",
    "loads",
    "dumps",
    "replace",
]


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names the key."""


def param(
    default: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    choices: tuple[str, ...] | None = None,
    length: int | None = None,
    doc: str = "",
) -> Any:
    """Declare a validated configuration field.

    Parameters
    ----------
    default
        Default value (float, int, bool, str or tuple of floats).
    lo, hi
        Inclusive bounds for numbers (applied to each element of a tuple).
    choices
        Allowed strings for a ``str`` field.
    length
        Required length for a tuple field (``None``: any length >= 1).
    doc
        One-line description with the unit, shown by ``rads config show``.
    """
    meta = {"lo": lo, "hi": hi, "choices": choices, "length": length, "doc": doc}
    if isinstance(default, tuple):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)


def _kind(default: Any) -> type:
    if isinstance(default, bool):
        return bool
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    if isinstance(default, str):
        return str
    if isinstance(default, tuple):
        return tuple
    raise TypeError(f"unsupported config field type {type(default).__name__}")


def _range_text(lo: float | None, hi: float | None) -> str:
    if lo is None and hi is None:
        return "any finite value"
    if hi is None:
        return f">= {lo:g}"
    if lo is None:
        return f"<= {hi:g}"
    return f"{lo:g}..{hi:g}"


def _check_number(key: str, value: Any, kind: type, lo: float | None, hi: float | None) -> Any:
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {type(value).__name__} {value!r}")
    else:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key}: value {value!r} is not finite (allowed {_range_text(lo, hi)})")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{key}: value {value!r} is out of range (allowed {_range_text(lo, hi)})")
    return value


def _section_name(obj: Any) -> str:
    return getattr(type(obj), "SECTION", type(obj).__name__)


class _Section:
    """Mixin: validate every field against its declared metadata after construction."""

    SECTION = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            key = f"{_section_name(self)}.{f.name}"
            value = getattr(self, f.name)
            default: Any = f.default
            if default is dataclasses.MISSING:
                default = f.default_factory()  # type: ignore[operator]
            kind = _kind(default)
            meta = f.metadata
            if kind is bool:
                if not isinstance(value, bool):
                    raise ConfigError(f"{key}: expected true or false, got {value!r}")
            elif kind is str:
                if not isinstance(value, str):
                    raise ConfigError(f"{key}: expected a string, got {value!r}")
                choices = meta.get("choices")
                if choices and value not in choices:
                    raise ConfigError(f"{key}: {value!r} is not one of {', '.join(choices)}")
            elif kind is tuple:
                if not isinstance(value, (list, tuple)):
                    raise ConfigError(f"{key}: expected a list of numbers, got {value!r}")
                length = meta.get("length")
                if length is not None and len(value) != length:
                    raise ConfigError(f"{key}: expected {length} numbers, got {len(value)}")
                if len(value) == 0:
                    raise ConfigError(f"{key}: expected at least one number")
                elem_kind = _kind(default[0]) if default else float
                checked = tuple(
                    _check_number(f"{key}[{i}]", v, elem_kind, meta.get("lo"), meta.get("hi"))
                    for i, v in enumerate(value)
                )
                object.__setattr__(self, f.name, checked)
            else:
                checked = _check_number(key, value, kind, meta.get("lo"), meta.get("hi"))
                object.__setattr__(self, f.name, checked)
        self._check()

    def _check(self) -> None:
        """Cross-field checks of a section (override)."""


# --------------------------------------------------------------------------------------
# Parameter groups. Each group owns its section name in the TOML file.
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeometryConfig(_Section):
    """Sheath geometry (paper Fig. 2; defaults DESIGN.md section 5), metres."""

    SECTION = "geometry"
    arc_length: float = param(0.020, 1e-3, 0.2, doc="bending section arc length ell [m]")
    link_length: float = param(0.005, 0.0, 0.1, doc="rigid tip link l_t [m]")
    tendon_offset: float = param(0.002, 1e-4, 0.02, doc="tendon distance to backbone d_b [m]")
    pulley_radius: float = param(0.005, 1e-4, 0.1, doc="pulley radius r_p [m]")
    sheath_radius: float = param(0.0025, 1e-4, 0.01, doc="sheath outer radius [m]")


@dataclass(frozen=True)
class UltrasoundConfig(_Section):
    """2D ultrasound image geometry and timing (DESIGN.md section 5)."""

    SECTION = "ultrasound"
    pixel_spacing: float = param(0.12e-3, 1e-5, 1e-3, doc="image pixel size [m/px]")
    width_px: int = param(640, 32, 4096, doc="frame width [px]")
    height_px: int = param(480, 32, 4096, doc="frame height [px]")
    origin_x_px: float = param(320.0, -1e4, 1e4, doc="column of the straight-sheath position [px]")
    origin_y_px: float = param(240.0, -1e4, 1e4, doc="row of the straight-sheath position [px]")
    frame_rate: float = param(25.0, 1.0, 1000.0, doc="frames per second [1/s]")
    delay: float = param(0.2, 0.0, 2.0, doc="exposure-to-memory latency [s]")
    slice_thickness: float = param(0.001, 1e-4, 0.01, doc="elevational slice thickness [m]")
    depth: float = param(0.04, 0.005, 0.3, doc="imaging depth [m]; rows deeper than this are black")
    smear_time: float = param(0.04, 0.0, 0.5, doc="effective exposure time of motion smear [s] (synthetic frames)")
    fade_speed: float = param(0.02, 1e-4, 1.0, doc="tip speed at which the one-way contrast halves (echo: a quarter) [m/s] (synthetic)")
    clutter_blobs: float = param(6.0, 0.0, 100.0, doc="mean number of bright clutter blobs per synthetic frame")
    clutter_lines: float = param(3.0, 0.0, 100.0, doc="mean number of clutter line segments per synthetic frame")
    gain_variation: float = param(0.15, 0.0, 0.5, doc="relative frame-to-frame gain/contrast variation (synthetic)")


@dataclass(frozen=True)
class SegmentationConfig(_Section):
    """Tip segmentation: Gaussian blur, Canny, RANSAC circle (paper section 2.2, Alg. 2)."""

    SECTION = "segmentation"
    blur_sigma_px: float = param(2.0, 0.0, 20.0, doc="Gaussian blur sigma [px]")
    canny_low: float = param(40.0, 0.0, 1000.0, doc="Canny lower hysteresis threshold")
    canny_high: float = param(100.0, 0.0, 1000.0, doc="Canny upper hysteresis threshold")
    iterations: int = param(800, 1, 1_000_000, doc="RANSAC iterations n")
    radius_tolerance: float = param(0.3, 0.0, 1.0, doc="allowed radius band, fraction of sheath radius")
    inlier_tolerance_px: float = param(1.5, 0.1, 20.0, doc="inlier distance to the circle [px]")
    min_coverage: float = param(0.5, 0.0, 1.0, doc="fraction of each quarter of the transducer-facing half circle covered by inliers")
    window_radius: float = param(0.004, 0.0, 0.1, doc="search window half-size around the prediction [m] (0: full frame)")
    seed: int = param(0, 0, 2**31 - 1, doc="RANSAC random seed")
    max_edge_points: int = param(1500, 10, 1_000_000, doc="edge points kept for RANSAC (seeded subsample above)")
    sampling: str = param(
        "local", choices=("local", "uniform"),
        doc="triples: local (2nd/3rd point near the 1st) or uniform over all edges (paper)",
    )
    coverage_bins: int = param(12, 2, 360, doc="angular bins of the transducer-facing half circle")
    min_inliers: int = param(12, 3, 100_000, doc="fewest inliers for a detection")
    min_arc_fraction: float = param(
        0.8, 0.0, 4.0, doc="fewest inliers for a detection, as a fraction of the half circumference pi*r"
    )
    refine_iterations: int = param(3, 0, 50, doc="least-squares refit/re-collect rounds on the inliers")
    early_stop: float = param(
        0.999, 0.0, 0.999999,
        doc="stop RANSAC early once this confidence of having sampled an all-inlier triple is reached (0: always all n iterations, as in the paper)",
    )
    min_depth: float = param(
        0.005, 0.0, 0.3, doc="shallowest tip centre depth [m]: excludes the probe's near-field band"
    )
    max_normal_angle: float = param(
        0.5, 0.0, 1.5708, doc="inlier: largest angle between the edge gradient and the circle normal [rad]"
    )

    def _check(self) -> None:
        if self.canny_low > self.canny_high:
            raise ConfigError(
                f"segmentation.canny_low: {self.canny_low} must not exceed canny_high {self.canny_high}"
            )


@dataclass(frozen=True)
class ValveConfig(_Section):
    """Aortic valve motion model, eqs. (31)-(32), Table 1 (converted to metres).

    Coefficient order: ``(a0, a1, b1, a2, b2)``.
    """

    SECTION = "valve"
    x_coefficients: tuple[float, ...] = param(
        (0.0547e-3, -1.7850e-3, -2.4530e-3, -0.5737e-3, -0.7064e-3), -0.1, 0.1, length=5,
        doc="Fourier coefficients of f_x (a0, a1, b1, a2, b2) [m]",
    )
    y_coefficients: tuple[float, ...] = param(
        (0.3157e-3, -3.7290e-3, -2.7090e-3, -2.4190e-3, 0.4965e-3), -0.1, 0.1, length=5,
        doc="Fourier coefficients of f_y (a0, a1, b1, a2, b2) [m]",
    )
    omega_x: float = param(4.4050, 0.5, 30.0, doc="fitted frequency of x [rad/s]")
    omega_y: float = param(4.4240, 0.5, 30.0, doc="fitted frequency of y [rad/s]")


@dataclass(frozen=True)
class MpcConfig(_Section):
    """Model predictive control (paper eqs. 20-49; DESIGN.md section 2)."""

    SECTION = "mpc"
    horizon: int = param(15, 1, 100, doc="prediction horizon N [steps]")
    cost_start: int = param(1, 1, 100, doc="first step counted in the tracking cost N_m")
    control_horizon: int = param(10, 1, 100, doc="control horizon N_c (v = 0 after it)")
    input_weight: tuple[float, ...] = param(
        (1e-2, 1e-7), 0.0, 1e3, length=2,
        doc="lambda diagonal for the arc input [phi, kappa], eq. (27), paper values in SI (rad, 1/m)",
    )
    parametrisation: str = param(
        "curvature", choices=("curvature", "arc"),
        doc="input: curvature vector kappa*[cos phi, sin phi] or paper's [phi, kappa]",
    )
    preview: bool = param(True, doc="use the valve model over the horizon")
    slack_weight: float = param(
        1.0, 0.0, 1e12,
        doc="L1 weight of position/region slack [1/m] on the SI cost (1 mm costs like a 31 mm error; exact penalty)",
    )
    eps_abs: float = param(1e-4, 1e-12, 1e-2, doc="OSQP absolute tolerance (internal units: mm, mm^2 cost)")
    eps_rel: float = param(1e-4, 1e-12, 1e-2, doc="OSQP relative tolerance")
    max_iter: int = param(4000, 1, 1_000_000, doc="OSQP iteration limit")
    input_weight_curvature: tuple[float, ...] = param(
        (1e-7, 1e-7), 0.0, 1e3, length=2,
        doc="lambda diagonal for the curvature vector [c_x, c_y] (SI, 1/m): the paper's kappa weight on both axes",
    )
    speed_constraint: str = param(
        "exact", choices=("exact", "pseudo_inverse"),
        doc="tip speed box: exact on J_R a (DESIGN.md 2) or the paper's pseudo-inverse box on a (eq. 41)",
    )
    max_regions: int = param(8, 0, 64, doc="forbidden regions the QP has room for (one half-plane each)")
    region_margin: float = param(0.0, 0.0, 0.01, doc="extra clearance kept from forbidden regions [m]")
    slack_weight_l2: float = param(1e3, 0.0, 1e12, doc="quadratic weight of the slack [1/m^2] on the SI cost")
    polish: bool = param(True, doc="OSQP solution polishing (active constraints to machine precision)")
    time_limit: float = param(0.0, 0.0, 10.0, doc="OSQP wall-clock limit per solve [s] (0: none; non-zero makes simulations load-dependent)")

    def _check(self) -> None:
        if self.cost_start > self.horizon:
            raise ConfigError(f"mpc.cost_start: {self.cost_start} exceeds horizon {self.horizon}")
        if self.control_horizon > self.horizon:
            raise ConfigError(
                f"mpc.control_horizon: {self.control_horizon} exceeds horizon {self.horizon}"
            )


@dataclass(frozen=True)
class EkfConfig(_Section):
    """Extended Kalman filter with delayed, sometimes missing measurements."""

    SECTION = "ekf"
    measurement_std: float = param(0.15e-3, 1e-7, 0.01, doc="tip measurement noise std [m]")
    process_std: float = param(0.02, 0.0, 10.0, doc="input process noise std, fraction of the commanded increment")
    bias_std: float = param(5e-5, 0.0, 0.01, doc="random walk std of the position bias per step [m]")
    delay_frames: int = param(5, 0, 100, doc="measurement delay [frames]")
    gate_chi2: float = param(13.8, 0.1, 1e4, doc="Mahalanobis gate (chi-square, 2 dof)")
    history_frames: int = param(50, 1, 10000, doc="state history kept for delayed fusion [frames]")
    bias_time_constant: float = param(0.5, 0.01, 1e4, doc="correlation time of the Gauss-Markov position bias [s]")
    tip_process_std: float = param(2e-5, 0.0, 0.01, doc="tip random walk per step not explained by the increments [m]")
    initial_tip_std: float = param(1e-3, 1e-7, 0.05, doc="initial tip uncertainty, mapped into the input [m]")
    compensate_delay: bool = param(True, doc="fuse delayed measurements at their exposure step (false: treat as current)")
    estimate_gain: bool = param(True, doc="estimate the increment gain error G (u += (I + G) a): mismatch, crosstalk")
    gain_std: float = param(2e-3, 0.0, 1.0, doc="random walk std of each gain-error entry per step")
    initial_gain_std: float = param(0.05, 1e-6, 1.0, doc="initial std of each gain-error entry")


@dataclass(frozen=True)
class LimitsConfig(_Section):
    """Hardware/task limits: tip box, tip speed, linear stage (DESIGN.md sections 4, 5)."""

    SECTION = "limits"
    position_max: float = param(0.010, 1e-4, 0.05, doc="tip box half-width |p_x|, |p_y| <= [m]")
    speed_max: float = param(0.020, 1e-4, 1.0, doc="tip speed per axis [m/s]")
    stage_travel: float = param(0.05, 1e-3, 1.0, doc="linear stage travel, +- [m]")
    stage_speed_max: float = param(0.230, 1e-3, 10.0, doc="linear stage speed [m/s]")
    stage_accel_max: float = param(2.8, 1e-3, 100.0, doc="linear stage acceleration [m/s^2]")


@dataclass(frozen=True)
class HysteresisConfig(_Section):
    """Backlash compensation, eq. (50), per pulley (x, y)."""

    SECTION = "hysteresis"
    enabled: bool = param(True, doc="apply the compensation")
    alpha_plus: tuple[float, ...] = param((0.02, 0.02), -1.0, 1.0, length=2, doc="upper contact position per pulley [rad]")
    alpha_minus: tuple[float, ...] = param((-0.02, -0.02), -1.0, 1.0, length=2, doc="lower contact position per pulley [rad]")
    velocity_threshold: float = param(0.0, 0.0, 100.0, doc="optional extra gate: a direction switch also needs the commanded pulley speed of that step above this [rad/s]; 0 (default): off; > 0 lets slow reversals creep through the play and the late switch then jumps the tip (use reversal_deadband against chatter)")
    reversal_deadband: float = param(0.0005, 0.0, 1.0, doc="direction detector hysteresis in position [rad]: the direction switches once the command is more than this back from its last extreme, at any speed; dither of peak-to-peak span within it never toggles (no chatter); reversals lag by at most this (~1/80 of the 0.04 rad play, ~0.02 mm of tip)")


@dataclass(frozen=True)
class PlantConfig(_Section):
    """Simulated plant: motors, backlash, model mismatch, measurement."""

    SECTION = "plant"
    motor_speed_max: float = param(20.0, 0.01, 1000.0, doc="pulley speed limit [rad/s]")
    motor_accel_max: float = param(400.0, 0.1, 1e5, doc="pulley acceleration limit [rad/s^2]")
    motor_lag: float = param(0.01, 0.0, 1.0, doc="first-order motor lag time constant [s]")
    backlash: tuple[float, ...] = param((0.04, 0.04), 0.0, 1.0, length=2, doc="play width per pulley [rad]")
    mismatch_arc: float = param(0.03, -0.5, 0.5, doc="relative error of the true arc length")
    mismatch_link: float = param(0.03, -0.5, 0.5, doc="relative error of the true link length")
    mismatch_tendon: float = param(-0.03, -0.5, 0.5, doc="relative error of the true tendon offset")
    crosstalk: float = param(0.02, 0.0, 0.5, doc="coupling between the two tendon pairs")
    use_images: bool = param(True, doc="render frames and segment them (false: noisy positions)")
    position_noise: float = param(0.1e-3, 0.0, 0.01, doc="measurement noise without images [m]")
    dropout_rate: float = param(0.02, 0.0, 1.0, doc="probability a frame gives no measurement")
    seed: int = param(0, 0, 2**31 - 1, doc="plant random seed")
    substep: float = param(0.002, 1e-4, 0.02, doc="fixed physics integration step of the simulator [s]")
    z_plane_offset: float = param(0.0, -0.05, 0.05, doc="true image-plane z minus the true straight tip z (set-up calibration error) [m]")


@dataclass(frozen=True)
class HeartConfig(_Section):
    """True valve motion of the simulated patient (may differ from the a-priori model)."""

    SECTION = "heart"
    rate_scale: float = param(1.0, 0.2, 5.0, doc="true heart rate / model heart rate")
    amplitude_scale: float = param(1.0, 0.0, 5.0, doc="true amplitude / model amplitude")
    beat_variability: float = param(0.0, 0.0, 0.5, doc="beat-to-beat period std, fraction")
    noise: float = param(0.0, 0.0, 0.01, doc="additive motion noise std [m]")
    phase: float = param(0.0, -10.0, 10.0, doc="phase offset of the true motion [rad]")
    beat_trigger: bool = param(False, doc="re-phase/re-scale the model on each ECG beat")
    noise_time_constant: float = param(0.05, 1e-3, 10.0, doc="correlation time of the motion noise [s]")
    tracker_beats: int = param(3, 1, 50, doc="beats averaged by the controller's period estimate")


@dataclass(frozen=True)
class LoopConfig(_Section):
    """Control loop scheduling."""

    SECTION = "loop"
    period: float = param(0.04, 1e-3, 1.0, doc="control period T_s [s]")
    search_window: bool = param(True, doc="segment in a window around the predicted tip")
    pid_kp: float = param(4.0, 0.0, 100.0, doc="PID baseline proportional gain [1/s] (grid-tuned on the simulated circle)")
    pid_ki: float = param(5.0, 0.0, 1000.0, doc="PID baseline integral gain [1/s^2]")
    pid_kd: float = param(0.0, 0.0, 10.0, doc="PID baseline derivative gain [1]")
    region_margin: float = param(1.5e-4, 0.0, 0.005, doc="safety margin kept from forbidden regions: the loop inflates them by it for the MPC and the last-line clamp [m]")
    box_margin: float = param(1.5e-4, 0.0, 0.005, doc="safety margin kept inside the tip position box: the MPC and the last-line clamp use position_max minus it [m]")
    stats_window: int = param(1000, 10, 100000, doc="cycles kept for the loop timing statistics")


@dataclass(frozen=True)
class SupervisorConfig(_Section):
    """Safety supervisor thresholds (watchdogs)."""

    SECTION = "supervisor"
    lost_frames_hold: int = param(5, 1, 1000, doc="consecutive frames without the tip before hold")
    recover_frames: int = param(3, 1, 1000, doc="good frames to resume tracking after a lost-tip hold")
    stay_held: bool = param(False, doc="stay in hold after a lost tip until the operator resumes")
    frame_timeout: float = param(0.5, 0.01, 10.0, doc="no new frame for this long -> hold [s]")
    overruns_hold: int = param(4, 1, 1000, doc="hold on this many consecutive loop overruns (default: more than 3)")
    position_error_tolerance: float = param(0.05, 1e-4, 10.0, doc="pulley following error (measured vs last setpoint) -> fault [rad]")
    stage_error_tolerance: float = param(0.002, 1e-5, 0.1, doc="linear stage following error -> fault [m]")
    qp_failures_hold: int = param(3, 1, 1000, doc="consecutive QP failures before hold")
    divergence_frames: int = param(5, 1, 1000, doc="consecutive gated innovations before hold")
    clamp_speed_tolerance: float = param(0.05, 0.0, 1.0, doc="relative excess over the speed limit tolerated before the last-line clamp acts")
    clamp_position_tolerance: float = param(2e-5, 0.0, 0.001, doc="excess over the box / into a region tolerated before the clamp acts [m]")


@dataclass(frozen=True)
class HardwareConfig(_Section):
    """Real hardware: Elmo drives over RS-232 and the frame grabber."""

    SECTION = "hardware"
    port_pulley_x: str = param("/dev/ttyUSB0", doc="serial port of the x pulley drive")
    port_pulley_y: str = param("/dev/ttyUSB1", doc="serial port of the y pulley drive")
    port_stage: str = param("/dev/ttyUSB2", doc="serial port of the linear stage drive")
    baud: int = param(19200, 300, 1_000_000, doc="serial baud rate")
    timeout: float = param(0.05, 0.001, 5.0, doc="reply timeout [s]")
    pulley_counts_per_rev: int = param(2048, 1, 10_000_000, doc="encoder counts per motor revolution")
    pulley_gear_ratio: float = param(22.0, 0.01, 10000.0, doc="motor turns per pulley turn")
    stage_counts_per_m: float = param(1e6, 1.0, 1e12, doc="stage encoder counts per metre")
    echo: bool = param(True, doc="drives echo every character (RS-232, EO=1)")
    retries: int = param(2, 0, 10, doc="extra attempts for idempotent reads after a communication error")
    pulley_limit: float = param(1.0, 0.01, 20.0, doc="pulley software limit |psi| <= [rad] (checked before sending)")
    pulley_speed: float = param(20.0, 0.01, 1000.0, doc="pulley profile speed SP [rad/s]")
    pulley_accel: float = param(400.0, 0.1, 1e5, doc="pulley profile acceleration AC = DC [rad/s^2]")
    capture_device: str = param("0", doc="OpenCV capture device index, file or URL, or igtl://HOST:PORT for PLUS IMAGE messages")
    crop: tuple[int, ...] = param((0, 0, 0, 0), 0, 100000, length=4, doc="x, y, w, h of the sector in the grab (0,0,0,0: whole)")


@dataclass(frozen=True)
class ServerConfig(_Section):
    """Console service."""

    SECTION = "server"
    host: str = param("127.0.0.1", doc="bind address")
    api_port: int = param(8000, 1, 65535, doc="FastAPI port")
    console_port: int = param(8080, 1, 65535, doc="viser 3D console port")
    stream_rate: float = param(25.0, 0.1, 1000.0, doc="default WebSocket state rate [1/s]")


@dataclass(frozen=True)
class RecordingConfig(_Section):
    """Session recording."""

    SECTION = "recording"
    enabled: bool = param(False, doc="record sessions")
    directory: str = param("recordings", doc="where recordings are written")
    frame_every: int = param(1, 0, 10000, doc="store every k-th frame (0: none)")
    flush_interval: float = param(0.5, 0.01, 1.0, doc="writer flush period: a crash loses at most this [s]")
    queue_size: int = param(256, 1, 100000, doc="records buffered for the writer before drops are counted")
    compression_level: int = param(1, 0, 9, doc="deflate level of the frames (0: uncompressed)")


@dataclass(frozen=True)
class IgtlConfig(_Section):
    """OpenIGTLink bridge (3D Slicer, PLUS)."""

    SECTION = "igtl"
    enabled: bool = param(False, doc="publish on OpenIGTLink")
    port: int = param(18944, 1, 65535, doc="OpenIGTLink server port")
    host: str = param("127.0.0.1", doc="bind address of the OpenIGTLink server (0.0.0.0: all interfaces, for Slicer on another machine)")
    tip_device: str = param("SheathTipToProbe", doc="TRANSFORM device name")
    image_device: str = param("Image_Reference", doc="IMAGE device name")


_GROUPS: dict[str, type[_Section]] = {
    cls.SECTION: cls
    for cls in (
        GeometryConfig, UltrasoundConfig, SegmentationConfig, ValveConfig, MpcConfig,
        EkfConfig, LimitsConfig, HysteresisConfig, PlantConfig, HeartConfig, LoopConfig,
        SupervisorConfig, HardwareConfig, ServerConfig, RecordingConfig, IgtlConfig,
    )
}


@dataclass(frozen=True)
class RadsConfig:
    """The whole effective configuration: one frozen group per TOML section."""

    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    ultrasound: UltrasoundConfig = field(default_factory=UltrasoundConfig)
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    valve: ValveConfig = field(default_factory=ValveConfig)
    mpc: MpcConfig = field(default_factory=MpcConfig)
    ekf: EkfConfig = field(default_factory=EkfConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    hysteresis: HysteresisConfig = field(default_factory=HysteresisConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    heart: HeartConfig = field(default_factory=HeartConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    hardware: HardwareConfig = field(default_factory=HardwareConfig)
    server: ServerConfig = field(default_factory=ServerConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    igtl: IgtlConfig = field(default_factory=IgtlConfig)


T = TypeVar("T")


def from_dict(data: dict[str, Any]) -> RadsConfig:
    """Build a validated :class:`RadsConfig` from nested dicts (parsed TOML).

    Raises
    ------
    ConfigError
        Unknown section or key, wrong type, non-finite or out-of-range value; the message
        names ``section.key`` and the allowed range.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"configuration must be a table, got {type(data).__name__}")
    groups: dict[str, Any] = {}
    for section, values in data.items():
        cls = _GROUPS.get(section)
        if cls is None:
            raise ConfigError(
                f"unknown section [{section}] (known: {', '.join(sorted(_GROUPS))})"
            )
        if not isinstance(values, dict):
            raise ConfigError(f"[{section}] must be a table, got {values!r}")
        known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        for key in values:
            if key not in known:
                raise ConfigError(
                    f"unknown key {section}.{key} (known: {', '.join(sorted(known))})"
                )
        groups[section] = cls(**values)
    return RadsConfig(**groups)


def loads(text: str) -> RadsConfig:
    """Parse TOML text into a validated configuration (missing keys take defaults)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"invalid TOML: {exc}") from exc
    return from_dict(data)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        return f'"{escaped}"'
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def dumps(cfg: RadsConfig, *, comments: bool = True) -> str:
    """Write the full configuration as TOML that :func:`loads` reads back unchanged."""
    lines: list[str] = []
    for top in dataclasses.fields(cfg):
        group = getattr(cfg, top.name)
        lines.append(f"[{top.name}]")
        for f in dataclasses.fields(group):
            doc = f.metadata.get("doc", "")
            lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
            choices = f.metadata.get("choices")
            allowed = " | ".join(choices) if choices else _range_text(lo, hi)
            line = f"{f.name} = {_toml_value(getattr(group, f.name))}"
            if comments and (doc or allowed):
                line += f"  # {doc} ({allowed})" if doc else f"  # ({allowed})"
            lines.append(line)
        lines.append("")
    return "\n".join(lines)


def replace(cfg: RadsConfig, **sections: dict[str, Any]) -> RadsConfig:
    """Return a copy with some fields of some sections changed, validated.

    Examples
    --------
    >>> cfg = replace(RadsConfig(), mpc={"horizon": 20})
    >>> cfg.mpc.horizon
    20
    """
    groups = {}
    for name, changes in sections.items():
        if not hasattr(cfg, name):
            raise ConfigError(f"unknown section [{name}]")
        groups[name] = dataclasses.replace(getattr(cfg, name), **changes)
    return dataclasses.replace(cfg, **groups)
