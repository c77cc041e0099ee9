"""``rads report FILE [--out DIR]``: Table-2 metrics, plots and an HTML page for a recording."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import CliError, guarded


@guarded
def _report(args: argparse.Namespace) -> int:
    from server.recording import RecordingFormatError
    from server.recording.report import make_report

    if args.skip < 0:
        raise CliError(f"--skip: must be >= 0 s, got {args.skip}")
    out = args.out if args.out is not None else args.file.with_name(f"{args.file.stem}-report")
    modes = () if args.all_modes else ("tracking",)
    try:
        res = make_report(args.file, out, skip=args.skip, modes=modes)
    except RecordingFormatError as exc:
        raise CliError(str(exc)) from exc
    m = res.metrics
    print(f"recording {m.recording}: {m.cycles} cycles, {m.duration_s:.2f} s; evaluated "
          f"{m.evaluated_cycles} cycles after skipping {m.skipped_s:g} s; against {m.target}")
    if m.errors:
        print(f"{'tip':<10} {'n':>6} {'eps_x [mm]':>12} {'eps_y [mm]':>12} {'eps [mm]':>12}")
        for name, e in m.errors.items():
            print(f"{name:<10} {e.n:>6} {e.eps_x_mm:>12.3f} {e.eps_y_mm:>12.3f} {e.eps_mm:>12.3f}")
    for name, e in m.errors_projected.items():
        print(f"{name + '*':<10} {e.n:>6} {e.eps_x_mm:>12.3f} {e.eps_y_mm:>12.3f} {e.eps_mm:>12.3f}"
              "   (* against the reference projected onto the allowed region)")
    if m.max_intrusion_mm is not None:
        print(f"worst intrusion into a forbidden region: {m.max_intrusion_mm:.3f} mm")
    for note in m.notes:
        print(f"note: {note}")
    print(f"report: {res.html}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads report``."""
    p = sub.add_parser("report", help="metrics, plots and an HTML summary of a recording")
    p.add_argument("file", type=Path, metavar="FILE", help="recording (.h5)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output directory (default: FILE's name + '-report' next to it)")
    p.add_argument("--skip", type=float, default=2.0, metavar="S",
                   help="transient seconds after the first tracking cycle not counted (default 2)")
    p.add_argument("--all-modes", action="store_true",
                   help="evaluate every cycle, not only those in mode 'tracking'")
    p.set_defaults(func=_report)
