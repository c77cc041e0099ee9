"""``rads bench ekf`` and ``rads bench sim``: per-call time of engineer D's estimator and
simulator.

``rads bench ekf`` replays one seeded open-loop run of the simulated plant (positions, 200 ms
delay) through :class:`rads_core.ekf.DelayedEkf` and times, per control cycle,
``update`` (a measurement ``delay_frames`` old: fuse at the exposure step and re-propagate
to now), ``estimate`` and ``predict`` — for both input parametrisations, with and without
delay compensation — and prints the estimate error against the true tip. The commands go
through A's backlash compensator (eq. 50) as in the loop.

``rads bench sim`` times :class:`rads_core.sim.SimWorld` per control cycle: integrating the
physics up to ``now`` (``plant.substep`` substeps, one frame capture), and ``latest()`` with
positions and with rendered images (B's renderer).

Times are p50/p99 over the cycles of one run; on a shared machine they vary with load (the
load average is printed). Nothing here is asserted in tests.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import numpy as np

from rads_core.config import RadsConfig, replace
from rads_core.ekf import DelayedEkf
from rads_core.hysteresis import BacklashCompensator
from rads_core.kinematics import SheathGeometry, input_from_tip, input_to_pulleys
from rads_core.plant import stage_setpoint
from rads_core.sim import SimWorld
from server.bench._report import summary, write_json
from server.cli._common import CliError, add_config_argument, guarded, load_config


class _Clock:
    """A settable simulated clock."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _pct(xs: list[float]) -> dict[str, float]:
    return summary(xs, scale=1e3, suffix="_ms")


def _target(t: float) -> np.ndarray:
    return np.array([6e-3 * np.cos(2 * np.pi * t / 1.4), 8e-3 * np.sin(2 * np.pi * t / 1.4)])


def bench_ekf(cfg: RadsConfig, cycles: int, seed: int) -> list[dict[str, Any]]:
    """Time the EKF on a seeded open-loop ellipse (~35 mm/s) of the simulated plant."""
    cfg = replace(cfg, plant={"use_images": False})
    geom = SheathGeometry.from_config(cfg.geometry)
    period = cfg.loop.period
    rows = []
    for param in ("curvature", "arc"):
        for comp in (True, False):
            clock = _Clock()
            world = SimWorld(cfg, clock, seed=seed)
            world.enable()
            u = input_from_tip(geom, _target(0.0), param)
            world.plant.reset(np.r_[input_to_pulleys(geom, u, param), 0.0])
            ekf = DelayedEkf(cfg.ekf, geom, period, param, compensate_delay=comp, u0=u)
            hyst = BacklashCompensator.from_config(cfg.hysteresis)
            t_upd: list[float] = []
            t_est: list[float] = []
            t_pred: list[float] = []
            errs = []
            gated = 0
            last = -1
            for k in range(cycles):
                clock.t = k * period
                f = world.latest()
                if f is not None and f.index != last and f.position_m is not None:
                    last = f.index
                    t0 = time.perf_counter()
                    est = ekf.update(f.position_m, int(round(f.t_exposure / period)))
                    t_upd.append(time.perf_counter() - t0)
                    gated += est.gated
                t0 = time.perf_counter()
                est = ekf.estimate()
                t_est.append(time.perf_counter() - t0)
                if k >= 50:
                    errs.append(float(np.linalg.norm(est.p[:2] - world.truth()["tip"][:2])))
                u_next = input_from_tip(geom, _target((k + 1) * period), param)
                psi = input_to_pulleys(geom, u_next, param)
                if cfg.hysteresis.enabled:
                    psi = hyst.apply(psi, period)
                world.servo_jp(np.array([psi[0], psi[1], stage_setpoint(geom, est.p[2])]))
                t0 = time.perf_counter()
                ekf.predict(u_next - u)
                t_pred.append(time.perf_counter() - t0)
                u = u_next
            rows.append({
                "parametrisation": param, "compensate_delay": comp, "states": ekf.n,
                "update": _pct(t_upd), "estimate": _pct(t_est), "predict": _pct(t_pred),
                "error_mm": float(np.mean(errs) * 1e3) if errs else float("nan"),
                "gated": int(gated),
            })
    return rows


def bench_sim(cfg: RadsConfig, cycles: int, seed: int) -> list[dict[str, Any]]:
    """Time SimWorld per control cycle with positions and with images."""
    geom = SheathGeometry.from_config(cfg.geometry)
    period = cfg.loop.period
    rows = []
    for images in (False, True):
        c = replace(cfg, plant={"use_images": images})
        clock = _Clock()
        world = SimWorld(c, clock, seed=seed)
        world.enable()
        t_adv: list[float] = []
        t_lat: list[float] = []
        for k in range(1, cycles + 1):
            clock.t = k * period
            t0 = time.perf_counter()
            world.measured_jp()  # integrates the physics up to now
            t1 = time.perf_counter()
            world.latest()
            t2 = time.perf_counter()
            t_adv.append(t1 - t0)
            t_lat.append(t2 - t1)
            psi = input_to_pulleys(geom, input_from_tip(geom, _target(k * period), "curvature"), "curvature")
            world.servo_jp(np.r_[psi, 0.0])
        rows.append({
            "images": images, "substeps_per_cycle": int(round(period / c.plant.substep)),
            "advance": _pct(t_adv), "latest": _pct(t_lat),
        })
    return rows


def _load() -> str:
    try:
        return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    except OSError:
        return "load average n/a"


@guarded
def _main_ekf(args: argparse.Namespace) -> int:
    if args.cycles < 60:
        raise CliError(f"--cycles must be >= 60, got {args.cycles}")
    rows = bench_ekf(load_config(args.config), args.cycles, args.seed)
    if args.json:
        write_json({"ekf": rows, "load": _load()}, "-")
        return 0
    print(f"{'param':<10} {'delay comp':<10} {'n':>2}  {'update p50/p99 [ms]':>20}  "
          f"{'estimate':>13}  {'predict':>13}  {'err [mm]':>8}  gated")
    for r in rows:
        print(f"{r['parametrisation']:<10} {str(r['compensate_delay']):<10} {r['states']:>2}  "
              f"{r['update']['p50_ms']:>9.3f}/{r['update']['p99_ms']:<10.3f}  "
              f"{r['estimate']['p50_ms']:>6.3f}/{r['estimate']['p99_ms']:<6.3f}  "
              f"{r['predict']['p50_ms']:>6.3f}/{r['predict']['p99_ms']:<6.3f}  "
              f"{r['error_mm']:>8.3f}  {r['gated']}")
    print(f"{args.cycles} cycles, open-loop ellipse (~35 mm/s) on the default plant, positions, "
          f"backlash compensation {'on' if load_config(args.config).hysteresis.enabled else 'off'}, "
          f"seed {args.seed}; {_load()}")
    return 0


@guarded
def _main_sim(args: argparse.Namespace) -> int:
    if args.cycles < 10:
        raise CliError(f"--cycles must be >= 10, got {args.cycles}")
    rows = bench_sim(load_config(args.config), args.cycles, args.seed)
    if args.json:
        write_json({"sim": rows, "load": _load()}, "-")
        return 0
    print(f"{'frames':<10} {'substeps':>8}  {'advance p50/p99 [ms]':>21}  {'latest p50/p99 [ms]':>20}")
    for r in rows:
        print(f"{'images' if r['images'] else 'positions':<10} {r['substeps_per_cycle']:>8}  "
              f"{r['advance']['p50_ms']:>10.3f}/{r['advance']['p99_ms']:<10.3f}  "
              f"{r['latest']['p50_ms']:>9.3f}/{r['latest']['p99_ms']:<10.3f}")
    print(f"{args.cycles} cycles per row, seed {args.seed}; {_load()}")
    return 0


def register(bench_sub: argparse._SubParsersAction) -> None:
    """Add ``rads bench ekf`` and ``rads bench sim``."""
    for name, func, default, help_text in (
        ("ekf", _main_ekf, 500, "EKF update/estimate/predict time and error, both parametrisations"),
        ("sim", _main_sim, 300, "SimWorld physics and frame time per control cycle"),
    ):
        p = bench_sub.add_parser(name, help=help_text, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--cycles", type=int, default=default, help=f"control cycles (default {default})")
        p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
        p.add_argument("--json", action="store_true", help="print JSON instead of the table")
        add_config_argument(p)
        p.set_defaults(func=func)
