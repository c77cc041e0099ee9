"""TipMpc: bounds on random problems, forbidden regions, parametrisations, status mapping."""

from __future__ import annotations

import numpy as np
import osqp
import pytest
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from rads_core.config import RadsConfig, replace
from rads_core.kinematics import SheathGeometry, input_from_tip, input_jacobian, input_to_tip
from rads_core.mpc import MpcState, MpcStatus, TipMpc, map_osqp_status
from rads_core.regions import ConvexRegion

TS = 0.04
N = 15
NC = 10
GEOM = SheathGeometry.from_config(RadsConfig().geometry)
TOL = 1e-6  # m: OSQP tolerance (eps 1e-4 mm, usually polished to ~1e-12) with headroom


def make(par: str = "curvature", **mpc: object) -> tuple[TipMpc, RadsConfig]:
    cfg = replace(RadsConfig(), mpc={"parametrisation": par, **mpc})
    return TipMpc(cfg.mpc, cfg.limits, GEOM, TS), cfg


def jac(u: np.ndarray, par: str) -> np.ndarray:
    return np.asarray(input_jacobian(GEOM, u, par))[:2]


@st.composite
def problems(draw: st.DrawFn) -> dict:
    par = draw(st.sampled_from(["curvature", "arc"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    if par == "curvature":
        u = rng.uniform(-1, 1, 2) * rng.uniform(0, 40)
        a_prev = rng.normal(0, 1.0, 2)
    else:
        kappa = draw(st.sampled_from([0.0, 1e-3, float(rng.uniform(0, 40))]))
        u = np.array([rng.uniform(-np.pi, np.pi), kappa])
        a_prev = np.array([rng.normal(0, 0.02), rng.normal(0, 1.0)])
    pmax = draw(st.floats(3e-3, 10e-3))
    vmax = draw(st.floats(5e-3, 20e-3))
    # the previous increment came from the MPC, so it respected the speed box (realistic
    # states; a previous phi rate far beyond it makes the paper's phi weight ill-conditioned)
    step = np.max(np.abs(jac(u, par) @ a_prev))
    if step > 0.9 * vmax * TS:
        a_prev = a_prev * (0.9 * vmax * TS / step)
    p = np.asarray(input_to_tip(GEOM, u, par)).copy()
    p[:2] = np.clip(p[:2] + rng.normal(0, 2e-4, 2), -pmax, pmax)  # feasible start
    ref = rng.uniform(-12e-3, 12e-3, (N, 2))  # partly outside the box
    return {"par": par, "u": u, "a_prev": a_prev, "p": p, "ref": ref, "limits": (pmax, vmax)}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems())
def test_random_problems_respect_every_bound(pb: dict) -> None:
    note(repr(pb))
    mpc, _ = make(pb["par"])
    pmax, vmax = pb["limits"]
    mpc.set_limits(pmax, vmax)
    state = MpcState(p=pb["p"], u=pb["u"], a_prev=pb["a_prev"])
    res = mpc.solve(state, pb["ref"])
    assert res.ok and res.status is MpcStatus.SOLVED and not res.held
    j = jac(pb["u"], pb["par"])
    step = vmax * TS
    # speed exactly on J_R a for the command applied now (eq. 24, DESIGN.md 2)
    assert np.all(np.abs(j @ res.a) <= step * (1 + 1e-12))
    np.testing.assert_allclose(res.u_next, pb["u"] + res.a, rtol=0, atol=1e-15)
    # the predicted path is the model (eq. 20) driven by the plan
    np.testing.assert_allclose(res.predicted[0], pb["p"][:2] + j @ res.a, atol=TOL)
    d = np.diff(res.predicted, axis=0, prepend=pb["p"][None, :2])
    assert np.all(np.abs(d) <= step + TOL)
    # control horizon (eq. 45): no change of increment after N_c
    np.testing.assert_allclose(d[NC:], np.tile(d[NC - 1], (N - NC, 1)), atol=TOL)
    # box (eq. 23) within the slack, and no slack needed from a feasible start
    assert np.all(np.abs(res.predicted) <= pmax + res.slack_box + TOL)
    # exact penalty: no slack needed from a feasible start. With the paper's heavy phi weight
    # braking a phi rotation can be worth more than the L1 weight, and the box gives by up
    # to ~0.1 mm (documented in rads_core.mpc); the curvature vector has no such term.
    assert res.slack_max <= (TOL if pb["par"] == "curvature" else 2e-4)


@st.composite
def polygon_and_tip(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    m = draw(st.integers(3, 8))
    ang = np.linspace(0, 2 * np.pi, m, endpoint=False) + rng.uniform(-0.2, 0.2, m)
    radii = rng.uniform(1.5e-3, 4e-3, 2)
    center = rng.uniform(-3e-3, 3e-3, 2)
    poly = center + np.stack([radii[0] * np.cos(ang), radii[1] * np.sin(ang)], axis=1)
    direction = rng.normal(size=2)
    direction /= np.linalg.norm(direction)
    region = ConvexRegion(poly)
    # start outside: walk from the centre along `direction` until 0.3..2 mm past the boundary
    gap = rng.uniform(0.3e-3, 2e-3)
    t = np.linspace(0, 0.02, 4001)
    pts = center + t[:, None] * direction
    sd = np.asarray(region.signed_distance(pts))
    tip = pts[int(np.argmax(sd >= gap))]
    return poly, tip


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(polygon_and_tip(), st.sampled_from(["curvature", "arc"]))
def test_reference_inside_region_stays_feasible_and_out(case: tuple, par: str) -> None:
    poly, tip = case
    region = ConvexRegion(poly)
    kw = {"input_weight": (1e-5, 1e-7)} if par == "arc" else {}
    mpc, _ = make(par, **kw)
    u = np.asarray(input_from_tip(GEOM, tip, par))
    ref = np.tile(np.mean(poly, axis=0), (N, 1))  # the reference is inside the region
    a_prev = np.zeros(2)
    for _ in range(25):
        p = np.asarray(input_to_tip(GEOM, u, par))
        res = mpc.solve(MpcState(p=p, u=u, a_prev=a_prev), ref, [region])
        assert res.ok, res.status
        assert res.slack_region <= TOL
        assert np.max(region.intrusion_depth(res.predicted)) <= TOL
        u, a_prev = res.u_next, res.a
        # The real (nonlinear) tip: for the curvature vector the map is nearly linear, so the
        # one-step linearisation error is tiny. (For [phi, kappa] near the straight pose a
        # phi step moves the tip along a small circle, not the tangent J_R predicts: the real
        # tip can cut into the region by ~rho*dphi^2/2, up to tenths of a millimetre.)
        if par == "curvature":
            assert region.intrusion_depth(np.asarray(input_to_tip(GEOM, u, par))[:2]) <= 2e-5


def test_tip_starting_inside_a_region_leaves_it() -> None:
    region = ConvexRegion([(-0.002, -0.002), (0.004, -0.002), (0.004, 0.004), (-0.002, 0.004)])
    mpc, _ = make()
    u = np.zeros(2)  # tip at the origin: 2 mm deep
    a_prev = np.zeros(2)
    depth = []
    for _ in range(10):
        p = np.asarray(input_to_tip(GEOM, u, "curvature"))
        res = mpc.solve(MpcState(p=p, u=u, a_prev=a_prev), np.zeros((N, 2)), [region])
        assert res.ok
        depth.append(float(region.intrusion_depth(p[:2])))
        u, a_prev = res.u_next, res.a
    assert res.slack_region <= TOL or depth[-1] == 0.0
    assert depth[0] == pytest.approx(0.002)
    assert depth[-1] == 0.0  # out in 3 steps at 20 mm/s (0.8 mm per step)


def test_curvature_goes_through_the_straight_pose() -> None:
    mpc, _ = make("curvature")
    k = np.arange(120)
    line = np.stack([np.linspace(-4e-3, 4e-3, 120), np.linspace(-3e-3, 3e-3, 120)], axis=1)
    u = np.asarray(input_from_tip(GEOM, line[0], "curvature"))
    a_prev = np.zeros(2)
    errors, norms = [], []
    for i in k:
        ref = line[np.minimum(i + 1 + np.arange(N), 119)]
        p = np.asarray(input_to_tip(GEOM, u, "curvature"))
        res = mpc.solve(MpcState(p=p, u=u, a_prev=a_prev), ref)
        assert res.ok, res.status
        u, a_prev = res.u_next, res.a
        norms.append(float(np.linalg.norm(u)))
        errors.append(float(np.linalg.norm(np.asarray(input_to_tip(GEOM, u, "curvature"))[:2] - line[min(i + 1, 119)])))
    assert min(norms) < 0.5  # passed within 0.5 /m of kappa = 0
    assert max(errors[5:]) < 2e-5  # follows the 2.8 mm/s line through it
    # exactly straight
    res = mpc.solve(MpcState(p=[0, 0, 0.025], u=[0.0, 0.0], a_prev=[0.0, 0.0]), np.tile([1e-3, -1e-3], (N, 1)))
    assert res.ok and np.linalg.norm(res.a) > 0


@pytest.mark.parametrize("weights", [None, (1e-5, 1e-7)])
def test_arc_parametrisation_solves_including_kappa_zero(weights: tuple | None) -> None:
    kw = {} if weights is None else {"input_weight": weights}
    mpc, _ = make("arc", **kw)
    target = np.array([1e-3, 2e-3])
    res = mpc.solve(MpcState(p=[0, 0, 0.025], u=[0.0, 0.0], a_prev=[0.0, 0.0]), np.tile(target, (N, 1)))
    assert res.ok  # singular J_R (phi column zero) is not a failure
    u = np.array([0.5, 5.0])
    a_prev = np.zeros(2)
    e0 = np.linalg.norm(np.asarray(input_to_tip(GEOM, u, "arc"))[:2] - target)
    for _ in range(100):
        p = np.asarray(input_to_tip(GEOM, u, "arc"))
        res = mpc.solve(MpcState(p=p, u=u, a_prev=a_prev), np.tile(target, (N, 1)))
        assert res.ok
        u, a_prev = res.u_next, res.a
    e1 = np.linalg.norm(np.asarray(input_to_tip(GEOM, u, "arc"))[:2] - target)
    assert e1 < e0
    if weights is not None:
        assert e1 < 1e-5


def test_sparsity_never_changes() -> None:
    mpc, _ = make(max_regions=3)
    before = mpc.sparsity
    solver = mpc._solver
    nnz = mpc.qp_data().A.nnz
    rng = np.random.default_rng(1)
    regions = [
        ConvexRegion(np.array([(0, 0), (3e-3, 0), (0, 3e-3)]) + rng.uniform(-5e-3, 5e-3, 2))
        for _ in range(4)
    ]
    for k in range(30):
        u = rng.uniform(-30, 30, 2)
        p = np.asarray(input_to_tip(GEOM, u, "curvature"))
        mpc.set_limits(rng.uniform(5e-3, 10e-3), rng.uniform(5e-3, 20e-3))
        res = mpc.solve(MpcState(p=p, u=u, a_prev=rng.normal(0, 1, 2)),
                        rng.uniform(-8e-3, 8e-3, (N, 2)), regions[: k % 5])
        assert res.ok
    assert mpc.sparsity == before
    assert mpc._solver is solver
    qp = mpc.qp_data()
    assert qp.A.nnz == nnz and qp.P.nnz == len(before[3])


def test_more_regions_than_room_are_counted() -> None:
    mpc, _ = make(max_regions=2)
    square = np.array([(0, 0), (1e-3, 0), (1e-3, 1e-3), (0, 1e-3)])
    regions = [ConvexRegion(square + [d, 0]) for d in (2e-3, 4e-3, 6e-3, 8e-3)]
    res = mpc.solve(MpcState(p=[0, 0, 0.025], u=[0, 0], a_prev=[0, 0]), np.zeros((N, 2)), regions)
    assert res.ok and res.regions_dropped == 2 and res.halfplanes.shape == (2, 3)
    # the two nearest are kept: both half-planes are the x <= 2 / x <= 4 mm edges
    assert sorted(np.round(res.halfplanes[:, 2] * 1e3, 6).tolist()) == [2.0, 4.0]


def test_max_iter_failure_holds() -> None:
    mpc, _ = make(max_iter=1)
    u = np.array([5.0, -3.0])
    p = np.asarray(input_to_tip(GEOM, u, "curvature"))
    res = mpc.solve(MpcState(p=p, u=u, a_prev=[0.5, 0.5]), np.tile([5e-3, 5e-3], (N, 1)))
    assert res.status is MpcStatus.MAX_ITER
    assert not res.ok and res.held
    assert np.array_equal(res.a, np.zeros(2)) and np.array_equal(res.u_next, u)
    assert res.iterations == 1
    np.testing.assert_allclose(res.predicted, np.tile(p[:2], (N, 1)))


def test_non_finite_input_is_a_result_not_an_exception() -> None:
    mpc, _ = make()
    bad = mpc.solve(MpcState(p=[np.nan, 0, 0], u=[0, 0], a_prev=[0, 0]), np.zeros((N, 2)))
    assert bad.status is MpcStatus.INVALID_INPUT and not bad.ok and np.all(bad.a == 0)
    ref = np.zeros((N, 2))
    ref[3, 1] = np.inf
    assert mpc.solve(MpcState(p=[0, 0, 0], u=[0, 0], a_prev=[0, 0]), ref).status is MpcStatus.INVALID_INPUT
    good = mpc.solve(MpcState(p=[0, 0, 0], u=[0, 0], a_prev=[0, 0]), np.full((N, 2), 1e-3))
    assert good.ok


def test_status_mapping_covers_osqp() -> None:
    assert map_osqp_status(int(osqp.SolverStatus.OSQP_SOLVED)) is MpcStatus.SOLVED
    assert map_osqp_status(int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED)) is MpcStatus.MAX_ITER
    assert map_osqp_status(int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE)) is MpcStatus.PRIMAL_INFEASIBLE
    assert map_osqp_status(int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)) is MpcStatus.TIME_LIMIT
    assert map_osqp_status(-12345) is MpcStatus.SOLVER_ERROR
    mapped = {map_osqp_status(int(s)) for s in osqp.SolverStatus}
    assert MpcStatus.SOLVED in mapped and len(mapped) >= 7


def test_set_limits_never_beyond_config() -> None:
    mpc, cfg = make()
    with pytest.raises(ValueError, match=r"position_max = 0.02 exceeds .*limits.position_max"):
        mpc.set_limits(0.02, 0.01)
    with pytest.raises(ValueError, match="speed_max"):
        mpc.set_limits(0.005, 0.03)
    with pytest.raises(ValueError, match="positive finite"):
        mpc.set_limits(float("nan"), 0.01)
    with pytest.raises(ValueError, match="positive finite"):
        mpc.set_limits(0.005, 0.0)
    assert mpc.limits == (cfg.limits.position_max, cfg.limits.speed_max)
    mpc.set_limits(0.004, 0.005)
    res = mpc.solve(MpcState(p=[0, 0, 0.025], u=[0, 0], a_prev=[0, 0]), np.tile([8e-3, 0], (N, 1)))
    assert res.ok and mpc.limits == (0.004, 0.005)
    assert np.max(np.abs(jac(np.zeros(2), "curvature") @ res.a)) <= 0.005 * TS * (1 + 1e-12)
    assert np.max(np.abs(res.predicted)) <= 0.004 + TOL


def test_pseudo_inverse_speed_box() -> None:
    mpc, cfg = make("curvature", speed_constraint="pseudo_inverse")
    u = np.array([20.0, -10.0])
    p = np.asarray(input_to_tip(GEOM, u, "curvature"))
    res = mpc.solve(MpcState(p=p, u=u, a_prev=[0, 0]), np.tile([-8e-3, 8e-3], (N, 1)))
    assert res.ok
    bound = np.abs(np.linalg.pinv(jac(u, "curvature")) @ np.full(2, cfg.limits.speed_max * TS))
    assert np.all(np.abs(res.a) <= bound + 1e-9)


def test_bad_shapes_raise_with_the_shape() -> None:
    mpc, _ = make()
    with pytest.raises(ValueError, match=r"reference must have shape \(15, 2\).*\(14, 2\)"):
        mpc.solve(MpcState(p=[0, 0, 0], u=[0, 0], a_prev=[0, 0]), np.zeros((14, 2)))
    with pytest.raises(ValueError, match=r"MpcState.p must have shape \(3,\) or \(2,\), got shape \(4,\)"):
        MpcState(p=[0, 0, 0, 0], u=[0, 0], a_prev=[0, 0])
    with pytest.raises(ValueError, match="period"):
        TipMpc(RadsConfig().mpc, RadsConfig().limits, GEOM, 0.0)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems(), st.booleans())
def test_matches_independent_cvxpy_formulation(pb: dict, with_region: bool) -> None:
    """The hand-assembled sparse QP equals the paper's equations written in cvxpy."""
    from server.bench.mpc import cvxpy_solve

    mpc, cfg = make(pb["par"])
    pmax, vmax = pb["limits"]
    mpc.set_limits(pmax, vmax)
    regions = [ConvexRegion([(1e-3, -9e-3), (9e-3, -9e-3), (9e-3, 9e-3), (1e-3, 9e-3)])] if with_region else []
    state = MpcState(p=pb["p"], u=pb["u"], a_prev=pb["a_prev"])
    res = mpc.solve(state, pb["ref"], regions)
    assert res.ok
    a_c, p_c, _ = cvxpy_solve(cfg, GEOM, TS, state, pb["ref"], res.halfplanes,
                              limits=mpc.limits, solver="CLARABEL")
    j = jac(pb["u"], pb["par"])
    assert np.max(np.abs(j @ (a_c - res.a))) < 5e-6
    assert np.max(np.abs(p_c - res.predicted)) < 2e-5


def test_bench_cli_runs(capsys: pytest.CaptureFixture[str]) -> None:
    from server.cli import main

    assert main(["bench", "mpc", "--problems", "3", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "rads TipMpc" in out and "cvxpy" in out and "clarabel" in out


def test_start_outside_the_box_reports_slack_and_returns() -> None:
    mpc, _ = make()
    mpc.set_limits(0.004, 0.02)
    u = np.asarray(input_from_tip(GEOM, [0.006, 0.0], "curvature"))  # 2 mm outside the box
    a_prev = np.zeros(2)
    slack = []
    for _ in range(6):
        p = np.asarray(input_to_tip(GEOM, u, "curvature"))
        res = mpc.solve(MpcState(p=p, u=u, a_prev=a_prev), np.tile([0.006, 0.0], (N, 1)))
        assert res.ok
        slack.append(res.slack_box)
        u, a_prev = res.u_next, res.a
    assert slack[0] == pytest.approx(0.002 - 0.0008, abs=1e-6)  # one 0.8 mm step back
    assert slack[-1] <= TOL
    assert np.asarray(input_to_tip(GEOM, u, "curvature"))[0] <= 0.004 + 1e-5
