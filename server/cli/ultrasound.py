"""``rads ultrasound render``: write a seeded synthetic B-mode dataset (PNGs + truth.csv).

Each frame shows the sheath tip at a random position in the tip box (``limits.position_max``)
with a random in-plane speed up to ``--max-speed-mm-s`` and an out-of-plane offset up to
``--max-out-of-plane-mm``; ``--empty-fraction`` of the frames have no sheath (for false
detection tests). ``truth.csv`` has one row per frame::

    file,index,sheath_visible,x_mm,y_mm,x_px,y_px,radius_px,visibility,
    out_of_plane_mm,speed_mm_s,gain,n_clutter

(positions in the sheath base frame: x right, y toward the transducer, origin at the
straight-sheath pixel; pixels: x = column, y = row). The same ``--seed`` and configuration
give byte-identical files.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from rads_core.ultrasound import UltrasoundRenderer

from ._common import CliError, add_config_argument, guarded, load_config

TRUTH_COLUMNS = (
    "file", "index", "sheath_visible", "x_mm", "y_mm", "x_px", "y_px", "radius_px",
    "visibility", "out_of_plane_mm", "speed_mm_s", "gain", "n_clutter",
)


@guarded
def _render(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.count < 1:
        raise CliError(f"--count: expected >= 1, got {args.count}")
    if not 0.0 <= args.empty_fraction <= 1.0:
        raise CliError(f"--empty-fraction: expected 0..1, got {args.empty_fraction}")
    if args.max_speed_mm_s < 0 or args.max_out_of_plane_mm < 0:
        raise CliError("--max-speed-mm-s and --max-out-of-plane-mm must be >= 0")
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot create output directory {out}: {exc.strerror}") from exc
    renderer = UltrasoundRenderer(cfg.ultrasound, cfg.geometry.sheath_radius, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    box = cfg.limits.position_max
    width = max(4, len(str(args.count - 1)))
    rows = []
    for i in tqdm(range(args.count), file=sys.stderr, unit="frame", disable=True if args.no_progress else None):
        tip = rng.uniform(-box, box, size=2)
        ang = rng.uniform(0.0, 2 * np.pi)
        speed = rng.uniform(0.0, args.max_speed_mm_s * 1e-3)
        vel = speed * np.array([np.cos(ang), np.sin(ang)])
        oop = rng.uniform(-1.0, 1.0) * args.max_out_of_plane_mm * 1e-3
        visible = bool(rng.random() >= args.empty_fraction)
        img, truth = renderer.render(
            tip, rng=rng, out_of_plane_m=oop, speed_m_s=vel, clutter=not args.no_clutter,
            sheath_visible=visible,
        )
        name = f"frame_{i:0{width}d}.png"
        if not cv2.imwrite(str(out / name), img):
            raise CliError(f"cannot write {out / name}")
        rows.append([
            name, i, int(truth.sheath_visible), f"{truth.tip_xy_m[0] * 1e3:.4f}",
            f"{truth.tip_xy_m[1] * 1e3:.4f}", f"{truth.tip_px[0]:.3f}", f"{truth.tip_px[1]:.3f}",
            f"{truth.radius_px:.3f}", f"{truth.visibility:.4f}", f"{truth.out_of_plane_m * 1e3:.4f}",
            f"{truth.speed_m_s * 1e3:.3f}", f"{truth.gain:.4f}", truth.n_clutter,
        ])
    with open(out / "truth.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(TRUTH_COLUMNS)
        w.writerows(rows)
    print(f"wrote {args.count} frames and truth.csv to {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads ultrasound``."""
    p = sub.add_parser("ultrasound", help="synthetic ultrasound frames")
    usub = p.add_subparsers(dest="ultrasound_command", metavar="ACTION")
    r = usub.add_parser("render", help="write seeded synthetic B-mode PNGs and truth.csv")
    r.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    r.add_argument("--count", type=int, required=True, metavar="N", help="number of frames")
    r.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    r.add_argument("--max-speed-mm-s", type=float, default=15.0,
                   help="largest in-plane tip speed [mm/s] (default 15)")
    r.add_argument("--max-out-of-plane-mm", type=float, default=0.0,
                   help="largest out-of-plane offset [mm] (default 0: in plane)")
    r.add_argument("--empty-fraction", type=float, default=0.0,
                   help="fraction of frames without the sheath (default 0)")
    r.add_argument("--no-clutter", action="store_true", help="no clutter blobs/lines")
    r.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_config_argument(r)
    r.set_defaults(func=_render)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1])
