"""``rads ahv show`` / ``rads ahv fit``: the aortic valve motion model (eqs. 31-32, Table 1).

``show`` prints the configured model (coefficients in mm), heart rate, ranges, peak speed
and acceleration over one cycle. ``fit FILE.csv`` fits the model to annotated samples
(CSV header ``t_s,x_mm,y_mm``), prints the fitted table and R^2 per axis, and optionally
writes a ``[valve]`` TOML snippet (SI units) that ``--config`` files accept.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

from rads_core.config import ValveConfig, loads
from rads_core.valve import ValveFit, ValveFitError, ValveModel, fit_valve_model

from ._common import CliError, add_config_argument, guarded, load_config

CSV_COLUMNS = ("t_s", "x_mm", "y_mm")


def _table(model: ValveModel, omega_axes: tuple[float, float]) -> list[str]:
    head = f"{'axis':<5}" + "".join(f"{n:>10}" for n in ("a0", "a1", "b1", "a2", "b2")) + f"{'omega':>10}"
    lines = ["Fourier coefficients [mm], omega [rad/s] (eqs. 31-32, Table 1 layout)", head]
    for name, coefs, w in (("x", model.x_coefficients, omega_axes[0]), ("y", model.y_coefficients, omega_axes[1])):
        lines.append(f"{name:<5}" + "".join(f"{c * 1e3:>10.4f}" for c in coefs) + f"{w:>10.4f}")
    return lines


def describe(
    model: ValveModel, omega_axes: tuple[float, float], omega_note: str = "mean of omega_x, omega_y"
) -> str:
    """Human-readable description of a valve model (mm, mm/s, mm/s^2, BPM)."""
    s = model.summary()
    lines = _table(model, omega_axes)
    lines += [
        f"omega = {model.omega:.4f} rad/s ({omega_note}), period {model.period:.4f} s",
        f"heart rate: {model.heart_rate_bpm:.1f} BPM",
        f"x range: {s.x_range[0] * 1e3:.2f} .. {s.x_range[1] * 1e3:.2f} mm "
        f"(span {(s.x_range[1] - s.x_range[0]) * 1e3:.2f} mm)",
        f"y range: {s.y_range[0] * 1e3:.2f} .. {s.y_range[1] * 1e3:.2f} mm "
        f"(span {(s.y_range[1] - s.y_range[0]) * 1e3:.2f} mm)",
        f"peak speed: x {s.peak_speed[0] * 1e3:.1f} mm/s, y {s.peak_speed[1] * 1e3:.1f} mm/s",
        f"peak acceleration: x {s.peak_acceleration[0] * 1e3:.0f} mm/s^2, "
        f"y {s.peak_acceleration[1] * 1e3:.0f} mm/s^2",
    ]
    return "\n".join(lines) + "\n"


def read_samples_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``t_s,x_mm,y_mm`` samples; returns ``t`` [s] (n,) and ``xy`` [m] (n, 2).

    Raises
    ------
    CliError
        Unreadable file, missing columns or a non-numeric cell (names the line).
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CliError(f"cannot read {path}: {exc.strerror}") from exc
    reader = csv.reader(line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#"))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise CliError(f"{path}: empty file (expected header {','.join(CSV_COLUMNS)})") from None
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise CliError(f"{path}: missing column(s) {', '.join(missing)}; header is {','.join(header)} "
                       f"(expected {','.join(CSV_COLUMNS)})")
    idx = [header.index(c) for c in CSV_COLUMNS]
    rows: list[list[float]] = []
    for lineno, row in enumerate(reader, start=2):
        try:
            rows.append([float(row[i]) for i in idx])
        except (ValueError, IndexError):
            raise CliError(f"{path}: data row {lineno}: cannot read {CSV_COLUMNS} from {row!r}") from None
    data = np.array(rows, dtype=float).reshape(-1, 3)
    return data[:, 0], data[:, 1:] * 1e-3


def valve_snippet(cfg: ValveConfig, *, source: str = "") -> str:
    """A ``[valve]`` TOML section (SI units) for ``cfg``; checked to load back unchanged."""
    def arr(v: tuple[float, ...]) -> str:
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"

    lines = [f"# valve motion model fitted by `rads ahv fit {source}`".rstrip(), "[valve]",
             f"x_coefficients = {arr(cfg.x_coefficients)}  # a0, a1, b1, a2, b2 [m]",
             f"y_coefficients = {arr(cfg.y_coefficients)}  # a0, a1, b1, a2, b2 [m]",
             f"omega_x = {cfg.omega_x!r}  # [rad/s]", f"omega_y = {cfg.omega_y!r}  # [rad/s]", ""]
    text = "\n".join(lines)
    if loads(text).valve != cfg:  # pragma: no cover - guards the writer itself
        raise CliError("internal error: the [valve] snippet does not load back unchanged")
    return text


def describe_fit(fit: ValveFit) -> str:
    """The fitted table, R^2 per axis, heart rate and residuals."""
    head = describe(fit.model, (fit.model.omega, fit.model.omega), "joint fit of both axes")
    return head + "\n".join([
        f"per-axis frequencies: omega_x {fit.omega_axes[0]:.4f} rad/s, omega_y {fit.omega_axes[1]:.4f} rad/s",
        f"R^2: x {fit.r2[0]:.3f}, y {fit.r2[1]:.3f}",
        f"rms residual: x {fit.rmse[0] * 1e3:.3f} mm, y {fit.rmse[1] * 1e3:.3f} mm",
        f"samples: {fit.n_samples} over {fit.time_span:.2f} s",
    ]) + "\n"


@guarded
def _show(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    model = ValveModel.from_config(cfg.valve)
    print(describe(model, (cfg.valve.omega_x, cfg.valve.omega_y)), end="")
    return 0


@guarded
def _fit(args: argparse.Namespace) -> int:
    t, xy = read_samples_csv(args.file)
    try:
        fit = fit_valve_model(t, xy, rate_bounds_bpm=(args.min_bpm, args.max_bpm))
    except ValveFitError as exc:
        raise CliError(f"{args.file}: {exc}") from exc
    print(describe_fit(fit), end="")
    omega_ok = ValveConfig.__dataclass_fields__["omega_x"].metadata
    if not (omega_ok["lo"] <= fit.model.omega <= omega_ok["hi"]) or np.any(
        np.abs(fit.model.coefficients) > 0.1
    ):
        raise CliError("fitted model is outside the [valve] config ranges; no snippet written")
    snippet = valve_snippet(fit.to_config(), source=str(args.file))
    if args.out is not None:
        try:
            args.out.write_text(snippet, encoding="utf-8")
        except OSError as exc:
            raise CliError(f"cannot write {args.out}: {exc.strerror}") from exc
        print(f"wrote [valve] snippet to {args.out}")
    else:
        print()
        print(snippet, end="")
    return 0


def _positive(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads ahv``."""
    p = sub.add_parser("ahv", help="aortic valve motion model (show, fit)")
    asub = p.add_subparsers(dest="ahv_command", metavar="ACTION")
    show = asub.add_parser("show", help="print the configured valve model, heart rate, ranges, peaks")
    add_config_argument(show)
    show.set_defaults(func=_show)
    fit = asub.add_parser("fit", help="fit the model to annotated samples (CSV t_s,x_mm,y_mm)")
    fit.add_argument("file", type=Path, metavar="FILE.csv", help="samples with header t_s,x_mm,y_mm")
    fit.add_argument("--out", type=Path, metavar="SNIPPET.toml", default=None,
                     help="write the [valve] config snippet here (default: print it)")
    fit.add_argument("--min-bpm", type=_positive, default=20.0, help="lowest heart rate searched [BPM]")
    fit.add_argument("--max-bpm", type=_positive, default=300.0, help="highest heart rate searched [BPM]")
    fit.set_defaults(func=_fit)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1])
