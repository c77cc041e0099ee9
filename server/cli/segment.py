"""``rads segment PATH...``: find the sheath tip in image files, directories or videos.

With ``--json`` one JSON object per frame on stdout, keys in this order::

    {"file", "frame", "found", "x_px", "y_px", "radius_px", "x_mm", "y_mm",
     "inliers", "confidence", "ms", "reason"}

``file`` is the file the frame came from, ``frame`` its 0-based index within the PATH given
(video: frame number; directory: position in natural order; image file: 0). ``x_px``,
``y_px``, ``radius_px``, ``x_mm``, ``y_mm``, ``inliers`` and ``confidence`` are null when the
tip was not found; ``reason`` is null when it was found, else the reason (one of
:data:`rads_core.segmentation.REASONS`, or ``"unreadable image"``). ``ms`` is the
segmentation time. Millimetres are in the sheath base frame (x right, y toward the
transducer, origin at the straight-sheath pixel). Without ``--json``: a table and a summary.
A progress bar goes to stderr (when it is a terminal).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from rads_core.config import ConfigError, RadsConfig, replace
from rads_core.segmentation import Detection, segment_tip
from rads_core.ultrasound import px_from_m
from server.frames import IMAGE_SUFFIXES, FrameSourceError, VideoFileSource, list_images, read_gray

from ._common import CliError, add_config_argument, guarded, load_config

KEYS = (
    "file", "frame", "found", "x_px", "y_px", "radius_px", "x_mm", "y_mm",
    "inliers", "confidence", "ms", "reason",
)


def _expand(paths: list[Path]) -> list[tuple[str, Path]]:
    """Validate the inputs and classify each as ("images", dir/file) or ("video", file)."""
    items: list[tuple[str, Path]] = []
    for p in paths:
        if p.is_dir():
            items.append(("dir", p))
        elif not p.exists():
            raise CliError(f"no such file or directory: {p}")
        elif p.suffix.lower() in IMAGE_SUFFIXES:
            items.append(("image", p))
        else:
            cap = cv2.VideoCapture(str(p))
            ok = cap.isOpened()
            cap.release()
            if ok:
                items.append(("video", p))
            elif read_gray(p) is not None:
                items.append(("image", p))
            else:
                raise CliError(f"not an image, video or directory: {p}")
    return items


def _count(items: list[tuple[str, Path]]) -> int | None:
    total = 0
    for kind, p in items:
        if kind == "dir":
            total += len(list_images(p))
        elif kind == "image":
            total += 1
        else:
            cap = cv2.VideoCapture(str(p))
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            cap.release()
            if n <= 0:
                return None
            total += n
    return total


def _frames(items: list[tuple[str, Path]]) -> Iterator[tuple[str, int, np.ndarray | None]]:
    """Yield (file, frame index within its PATH, gray image or None if unreadable)."""
    for kind, p in items:
        if kind == "image":
            yield str(p), 0, read_gray(p)
        elif kind == "dir":
            for i, f in enumerate(list_images(p)):
                yield str(f), i, read_gray(f)
        else:
            try:
                src = VideoFileSource(p, paced=False)
            except FrameSourceError as exc:
                raise CliError(str(exc)) from exc
            with src:
                for fr in src:
                    yield str(p), fr.index, fr.image


def _record(file: str, frame: int, det: Detection | None, reason: str | None = None) -> dict[str, Any]:
    rec: dict[str, Any] = dict.fromkeys(KEYS)
    rec.update(file=file, frame=frame, found=False)
    if det is None:
        rec.update(ms=0.0, reason=reason)
        return rec
    rec["ms"] = round(det.timings.get("total", 0.0) * 1e3, 3)
    if det.found:
        assert det.x_px is not None and det.y_px is not None and det.radius_px is not None
        assert det.x_m is not None and det.y_m is not None
        rec.update(
            found=True, x_px=round(det.x_px, 3), y_px=round(det.y_px, 3),
            radius_px=round(det.radius_px, 3), x_mm=round(det.x_m * 1e3, 4),
            y_mm=round(det.y_m * 1e3, 4), inliers=det.inliers,
            confidence=round(det.confidence, 3), reason=None,
        )
    else:
        rec["reason"] = det.reason
    return rec


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


@guarded
def _segment(args: argparse.Namespace) -> int:
    cfg: RadsConfig = load_config(args.config)
    try:
        if args.iterations is not None:
            cfg = replace(cfg, segmentation={"iterations": args.iterations})
        if args.seed is not None:
            cfg = replace(cfg, segmentation={"seed": args.seed})
        if args.mm_per_px is not None:
            cfg = replace(cfg, ultrasound={"pixel_spacing": args.mm_per_px * 1e-3})
    except ConfigError as exc:
        raise CliError(
            str(exc).replace("segmentation.iterations", "--iterations")
            .replace("ultrasound.pixel_spacing", "--mm-per-px (in m)")
        ) from exc
    items = _expand(list(args.paths))
    total = _count(items)
    seg, us, radius = cfg.segmentation, cfg.ultrasound, cfg.geometry.sheath_radius
    records: list[dict[str, Any]] = []
    prev: Detection | None = None
    bar = tqdm(total=total, file=sys.stderr, unit="frame", disable=True if args.no_progress else None)
    if not args.json:
        print(f"{'file':<32} {'frame':>5} {'found':>5} {'x_mm':>8} {'y_mm':>8} {'r_px':>6} "
              f"{'inl':>4} {'conf':>5} {'ms':>6}  reason")
    try:
        for file, idx, img in _frames(items):
            if img is None:
                rec = _record(file, idx, None, "unreadable image")
            else:
                window = None
                if args.track and prev is not None and prev.found:
                    window = px_from_m(us, np.array([prev.x_m, prev.y_m]))
                det = segment_tip(img, seg, us, radius, window_center_px=window)
                prev = det
                rec = _record(file, idx, det)
            records.append(rec)
            if args.json:
                print(json.dumps(rec), flush=False)
            else:
                name = file if len(file) <= 32 else "..." + file[-29:]
                print(
                    f"{name:<32} {idx:>5} {('yes' if rec['found'] else 'no'):>5} "
                    f"{_fmt(rec['x_mm'], '8.3f')} {_fmt(rec['y_mm'], '8.3f')} "
                    f"{_fmt(rec['radius_px'], '6.1f')} {_fmt(rec['inliers'], '4d')} "
                    f"{_fmt(rec['confidence'], '5.2f')} {rec['ms']:6.2f}  {rec['reason'] or ''}"
                )
            bar.update(1)
    finally:
        bar.close()
    if not args.json:
        n = len(records)
        found = sum(1 for r in records if r["found"])
        ms = np.array([r["ms"] for r in records if r["reason"] != "unreadable image"], float)
        print()
        print(f"frames: {n}   found: {found} ({100.0 * found / max(n, 1):.1f}%)", end="")
        if ms.size:
            print(f"   time: mean {ms.mean():.2f} ms, p50 {np.percentile(ms, 50):.2f} ms, "
                  f"p99 {np.percentile(ms, 99):.2f} ms")
        else:
            print()
        reasons = Counter(r["reason"] for r in records if not r["found"])
        if reasons:
            print("not found: " + ", ".join(f"{k} x{v}" for k, v in reasons.most_common()))
        print(f"settings: iterations {seg.iterations}, {us.pixel_spacing * 1e3:g} mm/px, "
              f"sheath radius {radius / us.pixel_spacing:.1f} px, seed {seg.seed}")
    sys.stdout.flush()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads segment``."""
    p = sub.add_parser(
        "segment", help="find the sheath tip in image files, directories or videos",
        description="Segment the sheath tip (Gaussian blur, Canny, RANSAC circle) in each frame.",
    )
    p.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                   help="image file, directory of images, or video file")
    p.add_argument("--iterations", type=int, default=None, metavar="N",
                   help="RANSAC iterations (default: segmentation.iterations)")
    p.add_argument("--mm-per-px", type=float, default=None, metavar="F",
                   help="pixel spacing in mm/px (default: ultrasound.pixel_spacing)")
    p.add_argument("--seed", type=int, default=None, help="RANSAC seed (default: segmentation.seed)")
    p.add_argument("--json", action="store_true", help="one JSON object per frame on stdout")
    p.add_argument("--track", action="store_true",
                   help="search around the previous detection first (as the control loop does)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_config_argument(p)
    p.set_defaults(func=_segment)
