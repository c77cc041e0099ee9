"""``rads replay FILE``: re-run segmentation (default) or the whole loop on a recording.

``--segment`` runs B's ``segment_tip`` on every stored frame as the loop did and prints a
comparison with the recorded detections; ``--loop`` re-runs L's control loop offline on
the recorded frames (open loop, ideal drives; ``--out FILE`` records that run). The
recorded configuration is used unless ``--config`` gives another one (e.g. to try new
segmentation parameters on real data).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any

from ._common import CliError, guarded, load_config


def _bar(total: int, unit: str, disable: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, file=sys.stderr, unit=unit, leave=False,
                disable=True if disable else None)


@guarded
def _replay(args: argparse.Namespace) -> int:
    from server.recording import Recording, RecordingFormatError
    from server.recording.replay import compare_segmentation, run_offline_loop

    try:
        rec = Recording(args.file)
    except RecordingFormatError as exc:
        raise CliError(str(exc)) from exc
    with rec:
        cfg = load_config(args.config) if args.config is not None else rec.config
        info = rec.info()
        print(f"recording {info.id}: {info.cycles} cycles, {info.frames} frames, "
              f"{info.duration_s:.2f} s, started {info.start_time_utc}"
              f"{'' if info.complete else ' (not closed cleanly)'}")
        if args.limit is not None and args.limit < 1:
            raise CliError(f"--limit: must be >= 1, got {args.limit}")
        do_segment = args.segment or not args.loop
        if do_segment:
            if rec.n_frames == 0:
                raise CliError(f"{args.file}: the recording has no frames (recording.frame_every = 0?)")
            n = rec.n_frames if args.limit is None else min(args.limit, rec.n_frames)
            with _bar(n, "frame", args.no_progress) as bar:
                cmp = compare_segmentation(
                    rec, cfg, window=False if args.full_frame else None, limit=args.limit,
                    on_frame=lambda i, n: bar.update(1))
            print("segmentation replay (recorded detection vs re-run):")
            print(cmp.format())
            if args.csv is not None:
                with open(args.csv, "w", newline="", encoding="utf-8") as fh:
                    w = csv.writer(fh)
                    w.writerow(["frame", "row", "recorded_x_mm", "recorded_y_mm",
                                "replayed_x_mm", "replayed_y_mm", "difference_mm", "inliers",
                                "time_ms"])
                    for c in cmp.per_frame:
                        w.writerow([c.frame, c.row, *(v * 1e3 for v in c.recorded),
                                    *(v * 1e3 for v in c.replayed), c.difference_mm, c.inliers,
                                    f"{c.time_ms:.3f}"])
                print(f"per-frame comparison written to {args.csv}")
        if args.loop:
            if args.out is not None and Path(args.out).exists():
                raise CliError(f"--out {args.out} already exists")
            with _bar(rec.n_cycles, "cycle", args.no_progress) as bar:
                res = run_offline_loop(rec, cfg, controller=args.controller, output=args.out,
                                       on_cycle=lambda k, n: bar.update(1))
            print("offline loop replay (open loop on the recorded frames, ideal drives):")
            print(res.format())
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads replay``."""
    p = sub.add_parser("replay", help="re-run segmentation or the loop on a recording",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", type=Path, metavar="FILE", help="recording (.h5)")
    p.add_argument("--segment", action="store_true",
                   help="re-run segmentation on the stored frames and compare (default)")
    p.add_argument("--loop", action="store_true",
                   help="re-run the whole control loop offline on the recorded frames")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="TOML configuration to use instead of the recorded one")
    p.add_argument("--full-frame", action="store_true",
                   help="segment the whole frame (no search window around the estimate)")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="first N frames only")
    p.add_argument("--csv", type=Path, default=None, metavar="OUT",
                   help="write the per-frame comparison (mm) as CSV")
    p.add_argument("--controller", default="mpc", choices=("mpc", "mpc-no-preview", "pid"),
                   help="controller for --loop (default mpc)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE",
                   help="record the --loop run to FILE (.h5)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_replay)
