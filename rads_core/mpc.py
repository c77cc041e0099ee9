"""Tip model predictive control on OSQP (paper section 2.3, eqs. 20-49; DESIGN.md section 2).

The paper's constrained standard predictive control problem (CSPCP) is written as one sparse
quadratic programme whose **sparsity never changes**: it is set up once with OSQP, and each
control cycle only the values that depend on the current estimate are written into it
(``J_R`` and the forbidden-region half-planes into ``A``'s values, the measured tip, the
previous increment, the reference and the limits into ``q``, ``l`` and ``u``). The solver is
warm-started from the previous primal-dual solution (after a failure: from zero).
Internally positions and slacks are in millimetres and the cost in mm^2 (the SI cost times
1e6) so that the QP data are O(1); inputs, outputs and configuration stay SI.

Model (eqs. 20-21), tip position ``p`` in the image plane (rows x, y of ``J_R``, eq. 38)::

    p_{j+1} = p_j + J_R(u) a_j,        a_j = a_{j-1} + Ts**2 v_j,       j = 0 .. N-1

with ``p_0`` the estimated tip and ``a_{-1}`` the increment applied in the previous cycle,
i.e. the state of eq. (33) is ``x(k) = [p(k), a(k-1)]`` and the increment applied *now* is
``a_0 = u(k+1) - u(k)``. ``J_R`` is the input Jacobian at the current input, held over the
horizon as in the paper.

Cost (eq. 26 / 43), ``N`` = horizon, ``N_m`` = cost_start, ``N_c`` = control_horizon::

    J = sum_{j=N_m}^{N} |p_j - r_j|^2 + sum_{j=0}^{N_c-1} |lambda v_j|^2
        + sum_j (w1 s_j + w2 s_j^2)          (slack, L1 + small L2)

with ``v_j = 0`` for ``j >= N_c`` (eq. 45, control horizon: ``a_j = a_{N_c-1}`` after it), so
only ``a_0 .. a_{N_c-1}`` and their changes ``d_j = a_j - a_{j-1} = Ts**2 v_j`` are decision
variables; the Hessian is constant and diagonal in ``d``, and ``a_{-1}`` enters only a
constraint bound (not ``q``, where the paper's phi weight would put 1e6-sized entries that
make OSQP's relative tolerances accept millimetre errors).

Input weighting ``lambda``: in the paper's parametrisation ``u = [phi, kappa]`` the paper's
values (eq. 27) ``diag(1e-2, 1e-7)`` in SI (rad, 1/m) are used (``mpc.input_weight``). For
the default curvature vector ``c = kappa [cos phi, sin phi]`` (1/m) the radial component of
``c`` *is* ``kappa``, so the paper's kappa weight carries over unchanged; the same weight is
used on the tangential component (``mpc.input_weight_curvature = (1e-7, 1e-7)``) so that a
tip-space acceleration costs the same in every direction (near the straight pose
``p ~= g(0) c`` with ``g(0) = ell^2/2 + l_t ell``). The paper's much larger phi weight exists
to stop phi whirling near ``kappa = 0`` where phi is undefined, a problem the curvature
vector does not have.

Constraints (eqs. 23-24, 40-41, 45-48):

- tip box ``|p_{j,x}|, |p_{j,y}| <= position_max`` for ``j = 1..N``, softened by a
  non-negative slack per step;
- tip speed per axis, **exactly**: ``|p_{j+1} - p_j| = |J_R a_j| <= speed_max Ts``
  (``mpc.speed_constraint = "exact"``; the rows are on the predicted positions, which the
  model equalities tie to ``J_R a_j`` exactly). Hard: ``a = 0`` always satisfies it. The
  paper's approximation ``|a_j| <= |Ts J_R^+ pdot_max|`` (eq. 41) is selectable with
  ``"pseudo_inverse"``;
- forbidden regions: each convex polygon is kept out by **one half-plane per region per
  cycle**, ``n . p_j <= b - margin`` for every predicted ``j = 1..N``, chosen by
  :meth:`rads_core.regions.ConvexRegion.separating_halfplane` from the previous plan (the
  candidate edge / supporting line that best separates the predicted path from the
  polygon). Each candidate half-plane contains no interior point of the polygon, so every
  predicted position - and every straight segment between two of them - that satisfies it
  is outside the region; the (non-convex) "stay outside" set is replaced by a convex subset
  of it, which can only be more restrictive. Softened by a slack per step so the QP is
  feasible even when the tip or the reference starts inside a region.

The slack weights (``mpc.slack_weight`` L1 [1/m], ``mpc.slack_weight_l2`` [1/m^2], on the SI
cost) make the penalty exact whenever the L1 weight exceeds the constraint multipliers: for
tracking these are about ``2 |p_j - r_j|`` per step (0.04 /m at a 20 mm error) and the
default 1 /m (a 1 mm violation costs as much as a 31 mm tracking error for one step) keeps
the slack at zero whenever the constraints can be met. Exception: with the paper's heavy
phi weight (``parametrisation = "arc"``), braking a phi rotation can be worth more, and the
box may then give by up to ~0.1 mm (seen from a state rotating at the speed limit in a
corner of the box). Much larger weights slow ADMM down (the relative
tolerances scale with ``|q|``; an active slack's dual equals the weight).

Examples
--------
>>> import numpy as np
>>> from rads_core.config import RadsConfig
>>> from rads_core.kinematics import SheathGeometry
>>> cfg = RadsConfig()
>>> mpc = TipMpc(cfg.mpc, cfg.limits, SheathGeometry.from_config(cfg.geometry), 0.04)
>>> res = mpc.solve(MpcState(p=[0.0, 0.0, 0.025], u=[0.0, 0.0], a_prev=[0.0, 0.0]),
...                 np.tile([0.002, 0.0], (15, 1)))
>>> res.ok, res.status.value
(True, 'solved')
>>> bool(np.all(np.abs(np.diff(res.predicted, axis=0, prepend=[[0, 0]])) <= 0.02 * 0.04 + 1e-12))
True
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import osqp
from numpy.typing import ArrayLike, NDArray
from scipy import sparse

from rads_core.config import LimitsConfig, MpcConfig
from rads_core.kinematics import SheathGeometry, input_jacobian
from rads_core.regions import ConvexRegion

__all__ = [
    "MpcResult",
    "MpcState",
    "MpcStatus",
    "QpData",
    "TipMpc",
]

FloatArray = NDArray[np.float64]
_INF = 1e30  # OSQP_INFTY
_MM = 1e3  # internal length unit: millimetres


class MpcStatus(enum.Enum):
    """Outcome of one MPC solve (OSQP status mapped to a project type)."""

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    MAX_ITER = "max_iter"
    TIME_LIMIT = "time_limit"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    NON_CONVEX = "non_convex"
    INVALID_INPUT = "invalid_input"
    SOLVER_ERROR = "solver_error"


_S = osqp.SolverStatus
_STATUS_MAP: dict[int, MpcStatus] = {
    int(_S.OSQP_SOLVED): MpcStatus.SOLVED,
    int(_S.OSQP_SOLVED_INACCURATE): MpcStatus.SOLVED_INACCURATE,
    int(_S.OSQP_PRIMAL_INFEASIBLE): MpcStatus.PRIMAL_INFEASIBLE,
    int(_S.OSQP_PRIMAL_INFEASIBLE_INACCURATE): MpcStatus.PRIMAL_INFEASIBLE,
    int(_S.OSQP_DUAL_INFEASIBLE): MpcStatus.DUAL_INFEASIBLE,
    int(_S.OSQP_DUAL_INFEASIBLE_INACCURATE): MpcStatus.DUAL_INFEASIBLE,
    int(_S.OSQP_MAX_ITER_REACHED): MpcStatus.MAX_ITER,
    int(_S.OSQP_TIME_LIMIT_REACHED): MpcStatus.TIME_LIMIT,
    int(_S.OSQP_NON_CVX): MpcStatus.NON_CONVEX,
}


def map_osqp_status(status_val: int) -> MpcStatus:
    """Map an OSQP ``info.status_val`` to :class:`MpcStatus` (unknown: SOLVER_ERROR)."""
    return _STATUS_MAP.get(int(status_val), MpcStatus.SOLVER_ERROR)


def _vec(name: str, value: ArrayLike, sizes: tuple[int, ...]) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or arr.shape[0] not in sizes:
        want = " or ".join(f"({s},)" for s in sizes)
        raise ValueError(f"{name} must have shape {want}, got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class MpcState:
    """What the MPC needs to know about the present (from the EKF).

    Parameters
    ----------
    p : array_like, shape (3,) or (2,)
        Estimated tip position in the base frame [m]; only x, y are used (eq. 38).
    u : array_like, shape (2,)
        Current input in the configured parametrisation: ``[c_x, c_y]`` [1/m] or
        ``[phi, kappa]`` [rad, 1/m]; ``J_R`` is evaluated here.
    a_prev : array_like, shape (2,)
        Increment applied in the previous cycle ``u(k) - u(k-1)`` (state ``a`` of eq. 21).
    """

    p: FloatArray
    u: FloatArray
    a_prev: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "p", _vec("MpcState.p", self.p, (3, 2)))
        object.__setattr__(self, "u", _vec("MpcState.u", self.u, (2,)))
        object.__setattr__(self, "a_prev", _vec("MpcState.a_prev", self.a_prev, (2,)))


@dataclass(frozen=True)
class MpcResult:
    """One MPC solve.

    Attributes
    ----------
    status : MpcStatus
    ok : bool
        True only for :attr:`MpcStatus.SOLVED`.
    a : numpy.ndarray, shape (2,)
        Increment to apply now (``u_next - u``); zeros when not ok (hold).
    u_next : numpy.ndarray, shape (2,)
        ``u + a``, the input to command now; the current (last safe) input when not ok.
    predicted : numpy.ndarray, shape (N, 2)
        Predicted tip positions ``p_1 .. p_N`` [m] (the hold position when not ok).
    slack_max : float
        Largest slack used [m] (position box or region); 0 when the constraints are met.
    solve_time : float
        Wall time of :meth:`TipMpc.solve` [s].
    iterations : int
        OSQP ADMM iterations.
    held : bool
        True when the command is the hold (``a = 0``) because the solve failed.
    slack_box, slack_region : float
        Largest slack of the tip box / of the region half-planes [m].
    halfplanes : numpy.ndarray, shape (R, 3)
        ``[n_x, n_y, b]`` of the half-plane used for each region kept (``n . p <= b``).
    regions_dropped : int
        Regions beyond ``mpc.max_regions`` left out (the farthest from the predicted path).
    speed_scaled : bool
        True when ``a`` was scaled down (by at most the solver tolerance) so that
        ``|J_R a| <= speed_max Ts`` holds exactly per axis.
    solver_time : float
        OSQP's own setup-free run time [s].
    objective : float
        Optimal QP objective (without the constant term), NaN when not solved.
    polished : bool
        OSQP's polishing succeeded (active constraints hold to machine precision).
    """

    status: MpcStatus
    ok: bool
    a: FloatArray
    u_next: FloatArray
    predicted: FloatArray
    slack_max: float
    solve_time: float
    iterations: int
    held: bool = False
    slack_box: float = 0.0
    slack_region: float = 0.0
    halfplanes: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    regions_dropped: int = 0
    speed_scaled: bool = False
    solver_time: float = 0.0
    objective: float = float("nan")
    polished: bool = False


@dataclass(frozen=True)
class QpData:
    """The QP of the last :meth:`TipMpc.solve` in OSQP form, for comparisons and tests.

    ``minimise 1/2 x' P x + q' x  subject to  lower <= A x <= upper``; ``P`` is upper triangular
    CSC as OSQP takes it (use ``P + P.T - diag(P)`` for the full matrix).
    """

    P: sparse.csc_matrix
    q: FloatArray
    A: sparse.csc_matrix
    lower: FloatArray
    upper: FloatArray
    n_p: int
    a_offset: int
    n_a: int


class _Triplets:
    """Sparse matrix assembly that remembers where each entry lands in the CSC data."""

    def __init__(self) -> None:
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []

    def add(self, r: int, c: int, v: float) -> int:
        self.rows.append(r)
        self.cols.append(c)
        self.vals.append(v)
        return len(self.vals) - 1

    def build(self, shape: tuple[int, int]) -> tuple[sparse.csc_matrix, NDArray[np.intp]]:
        """CSC matrix and ``pos[t]`` = index in ``data`` of triplet ``t``."""
        n = len(self.vals)
        ids = np.arange(1, n + 1, dtype=np.float64)
        m = sparse.csc_matrix((ids, (self.rows, self.cols)), shape=shape)
        m.sort_indices()
        if m.nnz != n or not np.array_equal(np.sort(m.data), ids):
            raise RuntimeError("internal: duplicate entries in the MPC constraint matrix")
        pos = np.empty(n, dtype=np.intp)
        pos[m.data.astype(np.intp) - 1] = np.arange(n)
        m.data = np.asarray(self.vals, dtype=np.float64)[m.data.astype(np.intp) - 1]
        return m, pos


class TipMpc:
    """Constrained predictive tip controller, one sparse OSQP problem reused every cycle.

    Parameters
    ----------
    mpc_cfg : MpcConfig
        Horizon ``N``, ``N_m``, ``N_c``, weights, parametrisation, solver settings.
    limits_cfg : LimitsConfig
        Configured tip box ``position_max`` [m] and speed ``speed_max`` [m/s] per axis; the
        run-time limits (:meth:`set_limits`) may only be tighter.
    geom : SheathGeometry
        Kinematic model used for ``J_R`` (eq. 14 or its curvature analogue).
    period : float
        Control period ``Ts`` [s].

    Notes
    -----
    Decision vector ``x = [p_1..p_N (2N), a_0..a_{Nc-1} (2Nc), d_0..d_{Nc-1} (2Nc),
    s_box (N), s_reg (N)]`` with ``d_i = a_i - a_{i-1} = Ts^2 v_i`` (``s_reg`` only when
    ``max_regions > 0``); positions and slacks in mm. Constraint blocks, in row order:
    increments (2Nc, ``a_{-1}`` in the bounds), model equalities (2N), speed (2Nc), tip box
    (4N), region half-planes (R N), slack >= 0.
    The Hessian is constant; ``J_R`` enters 4N values of ``A`` and the region normals 2RN
    values; everything else changes only through ``q``, ``l``, ``u``.
    """

    def __init__(
        self, mpc_cfg: MpcConfig, limits_cfg: LimitsConfig, geom: SheathGeometry, period: float
    ) -> None:
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0.0):
            raise ValueError(f"period must be a positive number of seconds, got {period!r}")
        self.cfg = mpc_cfg
        self.limits_cfg = limits_cfg
        self.geom = geom
        self.period = float(period)
        self.parametrisation = mpc_cfg.parametrisation
        self._position_max = float(limits_cfg.position_max)
        self._speed_max = float(limits_cfg.speed_max)

        N = self.N = mpc_cfg.horizon
        Nc = self.Nc = mpc_cfg.control_horizon
        Nm = mpc_cfg.cost_start
        R = self.R = mpc_cfg.max_regions
        ts = self.period
        lam = np.asarray(
            mpc_cfg.input_weight if self.parametrisation == "arc" else mpc_cfg.input_weight_curvature
        )
        # Internal units: positions and slacks in millimetres, cost in mm^2 (SI cost x 1e6),
        # so that the QP data are O(1) and OSQP's tolerances mean something.
        j0 = self._placeholder_jacobian()
        # |lambda v|^2 with v = (a_j - a_{j-1}) / Ts^2 on the mm^2 cost
        w_si = lam**2 / ts**4 * _MM**2
        # Hook for a variable scaling a_int = S a; S = 1 because OSQP's Ruiz equilibration
        # already does it (S = |J_R| columns or sqrt(w) changed no iteration count).
        scale = np.ones(2)
        self._a_scale = scale
        w_eff = w_si / scale**2
        self._w_eff = w_eff
        self._exact_speed = mpc_cfg.speed_constraint == "exact"

        # ---- variable layout
        self._ip = 0
        self._ia = 2 * N
        self._iv = self._ia + 2 * Nc  # increments of a: d_i = a_i - a_{i-1} = Ts^2 v_i
        self._isb = self._iv + 2 * Nc
        self._isr = self._isb + N
        n = self._isr + (N if R > 0 else 0)
        self.n = n

        # ---- Hessian (constant) and constant part of q
        Pd = np.zeros((n, n))
        for j in range(Nm, N + 1):
            k = self._ip + 2 * (j - 1)
            Pd[k, k] = Pd[k + 1, k + 1] = 2.0
        # sum_i d_i' W d_i on explicit variables d_i = a_i - a_{i-1} (a_{-1} = a_prev enters
        # a constraint bound, not q): with the paper's phi weight the expanded form puts
        # ~1e6 entries into q and OSQP's relative tolerances then accept millimetre errors.
        for i in range(Nc):
            for c in range(2):
                k = self._iv + 2 * i + c
                Pd[k, k] = 2.0 * w_eff[c]
        # Slack stays unscaled (mm): scaling it by the L1 weight keeps |q| small but makes
        # the dual of an active slack huge, and OSQP then stalls or reports a false
        # infeasibility when the tip starts inside a region.
        w1 = mpc_cfg.slack_weight * _MM  # SI 1/m on a m^2 cost -> per mm on the mm^2 cost
        w2 = 2.0 * mpc_cfg.slack_weight_l2  # SI 1/m^2 on m^2 -> same number on mm^2 cost
        for k in range(self._isb, n):
            Pd[k, k] = max(w2, 1e-12)
        self._P = sparse.triu(sparse.csc_matrix(Pd), format="csc")
        self._q = np.zeros(n)
        self._q[self._isb:] = w1
        self._track_factor = np.zeros(2 * N)  # q_p = -2 r (mm) on the tracked steps N_m..N
        self._track_factor[2 * (Nm - 1):] = -2.0 * _MM

        # ---- constraints
        t = _Triplets()
        row = 0
        jac_triplets: list[int] = []
        # increments: a_i - a_{i-1} - d_i = 0 (a_{-1} = a_prev: bounds of the first rows)
        self._r_inc = row
        for i in range(Nc):
            for c in range(2):
                t.add(row, self._ia + 2 * i + c, 1.0)
                if i >= 1:
                    t.add(row, self._ia + 2 * (i - 1) + c, -1.0)
                t.add(row, self._iv + 2 * i + c, -1.0)
                row += 1
        # model equalities: p_{j+1} - p_j - J a_{min(j, Nc-1)} = 0 (p_0 given)
        self._r_dyn = row
        for j in range(N):
            ia = self._ia + 2 * min(j, Nc - 1)
            for ax in range(2):
                t.add(row, self._ip + 2 * j + ax, 1.0)
                if j >= 1:
                    t.add(row, self._ip + 2 * (j - 1) + ax, -1.0)
                for c in range(2):
                    jac_triplets.append(t.add(row, ia + c, -_MM * j0[ax, c] / scale[c]))
                row += 1
        # speed: exact on p_{j+1} - p_j = J a_j (j < Nc; after Nc it repeats j = Nc-1),
        # or the paper's box on a_j (eq. 41).
        self._r_spd = row
        for j in range(Nc):
            for ax in range(2):
                if self._exact_speed:
                    t.add(row, self._ip + 2 * j + ax, 1.0)
                    if j >= 1:
                        t.add(row, self._ip + 2 * (j - 1) + ax, -1.0)
                else:
                    t.add(row, self._ia + 2 * j + ax, 1.0)
                row += 1
        # tip box, softened: p - s <= pmax and p + s >= -pmax
        self._r_box = row
        for j in range(N):
            for ax in range(2):
                for sign in (-1.0, 1.0):
                    t.add(row, self._ip + 2 * j + ax, 1.0)
                    t.add(row, self._isb + j, sign)
                    row += 1
        # regions: n_r . p_j - s_reg_j <= b_r
        self._r_reg = row
        reg_triplets: list[int] = []
        for _r in range(R):
            for j in range(N):
                for ax in range(2):
                    reg_triplets.append(t.add(row, self._ip + 2 * j + ax, 0.6 if ax == 0 else 0.8))
                t.add(row, self._isr + j, -1.0)
                row += 1
        # slack >= 0
        self._r_slk = row
        for k in range(self._isb, n):
            t.add(row, k, 1.0)
            row += 1
        self.m = row
        self._A, pos = t.build((self.m, n))
        self._A_data = self._A.data.copy()
        self._pos_jac = pos[np.asarray(jac_triplets, dtype=np.intp)]
        self._jac_pattern = np.tile(np.arange(4), N)  # triplet order: j, axis, component
        self._jac_factor = -_MM / self._a_scale[None, :]
        self._pos_reg = pos[np.asarray(reg_triplets, dtype=np.intp)]
        self._l = np.zeros(self.m)
        self._u = np.zeros(self.m)
        self._l[self._r_box:self._r_reg:2] = -_INF  # p - s <= pmax rows
        self._u[self._r_box + 1:self._r_reg:2] = _INF  # p + s >= -pmax rows
        self._l[self._r_reg:self._r_slk] = -_INF
        self._u[self._r_reg:self._r_slk] = _INF
        self._u[self._r_slk:] = _INF
        self._set_bounds(np.zeros(2), j0)

        self._solver = osqp.OSQP()
        settings = {
            "eps_abs": mpc_cfg.eps_abs,
            "eps_rel": mpc_cfg.eps_rel,
            "max_iter": mpc_cfg.max_iter,
            "polishing": mpc_cfg.polish,
            "warm_starting": True,
            "verbose": False,
        }
        if mpc_cfg.time_limit > 0.0:
            settings["time_limit"] = mpc_cfg.time_limit
        self._solver.setup(self._P, self._q, self._A, self._l, self._u, **settings)
        ext = getattr(self._solver, "_solver", None)
        self._ext = ext if all(
            hasattr(ext, name) for name in ("update_data_vec", "update_data_mat", "solve", "info")
        ) else None
        self._x_prev: FloatArray | None = None

    # ------------------------------------------------------------------ helpers

    def _placeholder_jacobian(self) -> FloatArray:
        """A generic (all entries non-zero) J for the structure at setup time."""
        u0 = np.array([0.3, 20.0]) if self.parametrisation == "arc" else np.array([12.0, 7.0])
        return np.asarray(input_jacobian(self.geom, u0, self.parametrisation))[:2, :]

    def _set_bounds(self, p0: FloatArray, jac: FloatArray) -> None:
        """Write the limit- and state-dependent parts of l, u."""
        Nc = self.Nc
        ts = self.period
        vmax = self._speed_max * ts * _MM
        pmax = self._position_max * _MM
        p0 = p0 * _MM
        lo, up = self._l, self._u
        # dynamics: first rows = p0, others 0
        lo[self._r_dyn:self._r_dyn + 2] = p0
        up[self._r_dyn:self._r_dyn + 2] = p0
        s = self._r_spd
        if self._exact_speed:
            lo[s:s + 2 * Nc] = -vmax
            up[s:s + 2 * Nc] = vmax
            lo[s:s + 2] += p0
            up[s:s + 2] += p0
        else:
            # eq. (41): |a| <= |Ts J^+ pdot_max| component-wise (paper's approximation)
            bound = np.abs(np.linalg.pinv(jac) @ np.array([vmax, vmax])) / _MM * self._a_scale
            lo[s:s + 2 * Nc] = np.tile(-bound, Nc)
            up[s:s + 2 * Nc] = np.tile(bound, Nc)
        up[self._r_box:self._r_reg:2] = pmax
        lo[self._r_box + 1:self._r_reg:2] = -pmax

    # ------------------------------------------------------------------ public API

    @property
    def limits(self) -> tuple[float, float]:
        """Run-time ``(position_max [m], speed_max [m/s])``."""
        return self._position_max, self._speed_max

    def set_limits(self, position_max: float, speed_max: float) -> None:
        """Change the tip box and speed limit for the next solves.

        Parameters
        ----------
        position_max : float
            Tip box half-width [m], ``0 < position_max <= limits.position_max`` (config).
        speed_max : float
            Tip speed per axis [m/s], ``0 < speed_max <= limits.speed_max`` (config).

        Raises
        ------
        ValueError
            Naming the value that is not finite, not positive, or beyond the configured limit.
        """
        for name, value, cap in (
            ("position_max", position_max, self.limits_cfg.position_max),
            ("speed_max", speed_max, self.limits_cfg.speed_max),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
            if value > cap * (1.0 + 1e-12):
                raise ValueError(
                    f"{name} = {value:g} exceeds the configured limit {cap:g} (limits.{name})"
                )
        self._position_max = float(position_max)
        self._speed_max = float(speed_max)

    def reset(self) -> None:
        """Forget the previous plan (next solve starts from a cold guess)."""
        self._x_prev = None

    @property
    def sparsity(self) -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...], tuple[int, ...]]:
        """``(A.indptr, A.indices, P.indptr, P.indices)`` of the QP (constant by design)."""
        return (
            tuple(self._A.indptr.tolist()), tuple(self._A.indices.tolist()),
            tuple(self._P.indptr.tolist()), tuple(self._P.indices.tolist()),
        )

    def qp_data(self) -> QpData:
        """The QP as last written (values of the last :meth:`solve`)."""
        A = self._A.copy()
        A.data = self._A_data.copy()
        return QpData(
            P=self._P.copy(), q=self._q.copy(), A=A, lower=self._l.copy(), upper=self._u.copy(),
            n_p=2 * self.N, a_offset=self._ia, n_a=2 * self.Nc,
        )

    def _previous_path(self, p0: FloatArray) -> FloatArray:
        """``[p_0, p_2 .. p_N, p_N]`` of the previous plan (shifted), or p0 repeated."""
        if self._x_prev is None:
            return np.broadcast_to(p0, (2, 2))
        prev = self._x_prev[self._ip:self._ia].reshape(self.N, 2) / _MM
        return np.vstack([p0[None, :], prev[1:], prev[-1:]])

    def _halfplanes(
        self, regions: Sequence[ConvexRegion], p0: FloatArray
    ) -> tuple[FloatArray, int]:
        """One ``[n_x, n_y, b]`` per kept region (the closest ``max_regions`` to the path)."""
        if not regions:
            return np.zeros((0, 3)), 0
        path = self._previous_path(p0)
        hp = []
        for region in regions:
            n, b, margin = region._halfplane(path)
            hp.append((margin, n[0], n[1], b))
        arr = np.asarray(hp, dtype=np.float64)
        dropped = 0
        if len(arr) > self.R:
            order = np.argsort(arr[:, 0], kind="stable")
            dropped = len(arr) - self.R
            arr = arr[order[: self.R]]
        return arr[:, 1:], dropped

    def _fail(
        self, status: MpcStatus, state_u: FloatArray, p0: FloatArray, t0: float, iters: int = 0
    ) -> MpcResult:
        return MpcResult(
            status=status, ok=False, a=np.zeros(2), u_next=state_u.copy(),
            predicted=np.tile(p0, (self.N, 1)), slack_max=0.0,
            solve_time=time.perf_counter() - t0, iterations=iters, held=True,
        )

    def solve(
        self,
        state: MpcState,
        reference: ArrayLike,
        regions: Sequence[ConvexRegion] = (),
    ) -> MpcResult:
        """Solve the CSPCP (eq. 49) for the present state and return the increment to apply.

        Parameters
        ----------
        state : MpcState
            Estimated tip ``p`` [m], current input ``u``, previous increment ``a_prev``.
        reference : array_like, shape (N, 2)
            Reference preview ``r = r_AHV + r_d`` (eq. 25) for steps ``k+1 .. k+N`` [m].
        regions : sequence of ConvexRegion
            Forbidden regions (any number; the ``mpc.max_regions`` closest to the predicted
            path are constrained, the rest are counted in ``regions_dropped``).

        Returns
        -------
        MpcResult
            ``ok`` only for a solved QP. Any numeric failure (non-finite input, solver
            status other than solved) gives ``ok=False``, ``a = 0``, ``u_next = u``,
            ``held=True``; this method does not raise for numeric problems.

        Raises
        ------
        ValueError
            ``reference`` of the wrong shape (a programming error).
        """
        t0 = time.perf_counter()
        ref = np.asarray(reference, dtype=np.float64)
        if ref.shape != (self.N, 2):
            raise ValueError(f"reference must have shape ({self.N}, 2) in metres, got {ref.shape}")
        p0 = state.p[:2]
        # one sum is non-finite iff some entry is (values are metres/radians, no overflow)
        total = float(ref.sum()) + float(state.p.sum()) + float(state.u.sum())
        if not math.isfinite(total + float(state.a_prev.sum())):
            return self._fail(MpcStatus.INVALID_INPUT, state.u, np.nan_to_num(p0), t0)
        try:
            jac = np.asarray(input_jacobian(self.geom, state.u, self.parametrisation))[:2, :]
        except ValueError:
            return self._fail(MpcStatus.INVALID_INPUT, state.u, p0, t0)
        if not math.isfinite(float(jac.sum())):
            return self._fail(MpcStatus.INVALID_INPUT, state.u, p0, t0)

        # ---- values of A
        data = self._A_data
        data[self._pos_jac] = (jac * self._jac_factor).reshape(-1)[self._jac_pattern]
        hp, dropped = self._halfplanes(regions, p0)
        k = len(hp)
        if k:
            data[self._pos_reg[: 2 * self.N * k]] = np.repeat(hp[:, :2], self.N, axis=0).reshape(-1)
        # ---- q: tracking and previous increment
        q = self._q
        np.multiply(ref.reshape(-1), self._track_factor, out=q[self._ip:self._ia])
        a0 = self._a_scale * state.a_prev
        self._l[self._r_inc:self._r_inc + 2] = a0
        self._u[self._r_inc:self._r_inc + 2] = a0
        # ---- l, u
        self._set_bounds(p0, jac)
        r0 = self._r_reg
        if self.R:
            u = self._u
            u[r0:self._r_slk] = _INF
            if k:
                u[r0:r0 + self.N * k] = np.repeat(
                    (hp[:, 2] - self.cfg.region_margin) * _MM, self.N
                )

        solver = self._solver
        try:
            if self._x_prev is None:
                solver.update(q=q, l=self._l, u=self._u, Ax=data)
                # cold: start from "hold still" (feasible for the model and speed rows)
                x0 = np.zeros(self.n)
                x0[self._ip:self._ia] = np.tile(p0 * _MM, self.N)
                solver.warm_start(x=x0, y=np.zeros(self.m))
                res = solver.solve(raise_error=False)
                info, x = res.info, res.x
            elif self._ext is not None:
                # osqp 1.x extension object: same calls as OSQP.update/solve without the
                # wrapper's per-call copies and namespace building (bounds are already
                # clipped to OSQP_INFTY)
                self._ext.update_data_vec(q=q, l=self._l, u=self._u)
                self._ext.update_data_mat(P_x=None, P_i=None, A_x=data, A_i=None)
                self._ext.solve()
                info, x = self._ext.info, self._ext.solution.x
            else:  # pragma: no cover - other osqp builds
                solver.update(q=q, l=self._l, u=self._u, Ax=data)
                res = solver.solve(raise_error=False)
                info, x = res.info, res.x
        except Exception:  # noqa: BLE001 - the solver must never take the loop down
            self.reset()
            return self._fail(MpcStatus.SOLVER_ERROR, state.u, p0, t0)
        status = map_osqp_status(info.status_val)
        iters = int(info.iter)
        if status is not MpcStatus.SOLVED or x is None or not np.all(np.isfinite(x)):
            self.reset()
            if status is MpcStatus.SOLVED:
                status = MpcStatus.SOLVER_ERROR
            return self._fail(status, state.u, p0, t0, iters)
        self._x_prev = np.array(x)

        a = x[self._ia:self._ia + 2] / self._a_scale
        # exact per-axis speed on the command actually applied (removes solver tolerance)
        speed_scaled = False
        if self._exact_speed:
            step = np.max(np.abs(jac @ a))
            vmax = self._speed_max * self.period
            if step > vmax:
                a *= vmax / step
                speed_scaled = True
        pred = x[self._ip:self._ia].reshape(self.N, 2) / _MM
        s_div = _MM
        s_box = float(max(0.0, np.max(x[self._isb:self._isb + self.N]))) / s_div
        s_reg = (
            float(max(0.0, np.max(x[self._isr:self._isr + self.N]))) / s_div if (self.R and k) else 0.0
        )
        return MpcResult(
            status=status,
            ok=True,
            a=a,
            u_next=state.u + a,
            predicted=pred,
            slack_max=max(s_box, s_reg),
            solve_time=time.perf_counter() - t0,
            iterations=iters,
            held=False,
            slack_box=s_box,
            slack_region=s_reg,
            halfplanes=hp,
            regions_dropped=dropped,
            speed_scaled=speed_scaled,
            solver_time=float(info.run_time),
            objective=float(info.obj_val) / _MM**2,
            polished=int(info.status_polish) == 1,
        )
