"""``rads faults run``: a randomised fault-injection campaign on the simulator (issue 7).

Many seeded runs, each mixing random faults from :data:`server.faults.KINDS` through the
real control loop (:class:`server.faults.FaultHarness`); prints a table of runs, faults
injected by kind, correct reactions, worst intrusion, unhandled exceptions and lost cycles.
Exit code 0 when every reaction was correct and nothing was unsafe, lost or unhandled;
1 otherwise (the failing runs are listed).

``rads faults kinds`` lists the fault kinds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from ._common import CliError, add_config_argument, guarded, load_config


def register(subparsers: Any) -> None:
    """Add ``rads faults {run,kinds}``."""
    p = subparsers.add_parser("faults", help="fault-injection campaign on the simulator (issue 7)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="faults_command", metavar="ACTION")
    run = sub.add_parser("run", help="randomised campaign of seeded runs mixing faults")
    add_config_argument(run)
    run.add_argument("--seed", type=int, default=0, metavar="S", help="first seed (default 0)")
    run.add_argument("--count", type=int, default=24, metavar="N", help="runs (default 24)")
    run.add_argument("--faults-per-run", type=int, default=3, metavar="K",
                     help="random faults per run (default 3; plus one invalid-config check)")
    run.add_argument("--kinds", default=None, metavar="K1,K2",
                     help="only these fault kinds (default: all; see `rads faults kinds`)")
    run.add_argument("--serial-every", type=int, default=4, metavar="M",
                     help="every M-th run on the fake-serial rig (default 4; 0: never)")
    run.add_argument("--realtime-every", type=int, default=8, metavar="M",
                     help="every M-th run on the real clock with a loop stall (default 8; 0: never)")
    img = run.add_mutually_exclusive_group()
    img.add_argument("--images", dest="images", action="store_true", default=True,
                     help="render ultrasound frames and segment them (default)")
    img.add_argument("--no-images", dest="images", action="store_false",
                     help="noisy positions instead of images (fast)")
    run.add_argument("--no-record", dest="record", action="store_false", default=True,
                     help="count recorded cycles in memory instead of an HDF5 recording")
    run.add_argument("--json", metavar="OUT", default=None, help="write every run's result as JSON")
    run.add_argument("--verbose", "-v", action="store_true", help="print every run's summary")
    run.set_defaults(func=_run)
    kinds = sub.add_parser("kinds", help="list the fault kinds")
    kinds.set_defaults(func=_kinds)
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])


@guarded
def _kinds(args: argparse.Namespace) -> int:
    from server.faults import KINDS

    width = max(len(k) for k in KINDS)
    for k in KINDS.values():
        print(f"{k.name:<{width}}  {k.layer:<8}  {k.needs:<11}  {k.description}")
    return 0


def _mm(x: float) -> str:
    return f"{x * 1e3:.3f} mm"


def campaign_table(results: list[Any], elapsed: float) -> tuple[str, bool]:
    """The campaign table and whether everything passed."""
    from server.faults import SAFETY_TOLERANCE

    by_kind: dict[str, list[int]] = {}
    for r in results:
        for o in r.outcomes:
            c = by_kind.setdefault(o.fault.kind, [0, 0])
            c[0] += 1
            c[1] += int(o.correct)
    n_faults = sum(c[0] for c in by_kind.values())
    n_ok = sum(c[1] for c in by_kind.values())
    worst_intr = max((r.worst_intrusion for r in results), default=0.0)
    worst_box = max((r.worst_box_excess for r in results), default=float("-inf"))
    unhandled = sum(len(r.unhandled) for r in results)
    cyc_exc = sum(len(r.cycle_exceptions) for r in results)
    lost = sum(r.lost_cycles for r in results)
    cycles = sum(r.cycles for r in results)
    backends: dict[str, int] = {}
    for r in results:
        key = r.backend + (" (real time)" if r.realtime else "")
        backends[key] = backends.get(key, 0) + 1
    lines = [
        f"runs                  {len(results)}  ({', '.join(f'{v} {k}' for k, v in sorted(backends.items()))})",
        f"cycles                {cycles}  ({cycles * 0.04:.0f} s of loop time, {elapsed:.0f} s wall)",
        f"faults injected       {n_faults}",
    ]
    width = max((len(k) for k in by_kind), default=4)
    for k in sorted(by_kind):
        tot, ok = by_kind[k]
        lines.append(f"  {k:<{width}}  {tot:4d}  correct {ok:4d}" + ("" if ok == tot else "  <-- WRONG"))
    lines += [
        f"correct reactions     {n_ok}/{n_faults}",
        f"worst intrusion       {_mm(worst_intr)}  (limit {_mm(SAFETY_TOLERANCE)})",
        f"worst box excess      {_mm(max(worst_box, 0.0))}  (largest |x|,|y| beyond the box)",
        f"unhandled exceptions  {unhandled}",
        f"cycle exceptions      {cyc_exc}  (cycles ending in the catch-all exception fault)",
        f"lost cycles           {lost}",
    ]
    ok = (n_ok == n_faults and worst_intr <= SAFETY_TOLERANCE and worst_box <= SAFETY_TOLERANCE
          and unhandled == 0 and cyc_exc == 0 and lost == 0)
    lines.append("result                " + ("PASS" if ok else "FAIL"))
    return "\n".join(lines), ok


@guarded
def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from server.faults import KINDS, harness_config, run_campaign

    if args.count < 1:
        raise CliError(f"--count: must be >= 1, got {args.count}")
    if args.faults_per_run < 1:
        raise CliError(f"--faults-per-run: must be >= 1, got {args.faults_per_run}")
    for name in ("serial_every", "realtime_every"):
        if getattr(args, name) < 0:
            raise CliError(f"--{name.replace('_', '-')}: must be >= 0")
    kinds = None
    if args.kinds:
        kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
        unknown = [k for k in kinds if k not in KINDS]
        if unknown:
            raise CliError(f"--kinds: unknown {', '.join(unknown)} (known: {', '.join(KINDS)})")
    cfg = harness_config(load_config(args.config), images=args.images)
    bar = tqdm(total=args.count, desc="fault runs", unit="run", file=sys.stderr, leave=False,
               disable=None)
    failed: list[Any] = []

    def progress(r: Any) -> None:
        bar.update(1)
        if not r.ok:
            failed.append(r)
        if args.verbose:
            tqdm.write(r.summary(), file=sys.stderr)

    t0 = time.perf_counter()
    try:
        results = run_campaign(cfg, seed=args.seed, count=args.count,
                               faults_per_run=args.faults_per_run, kinds=kinds,
                               serial_every=args.serial_every, realtime_every=args.realtime_every,
                               record=args.record, progress=progress)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    finally:
        bar.close()
    table, ok = campaign_table(results, time.perf_counter() - t0)
    print(table)
    if failed:
        print("\nfailing runs:")
        for r in failed:
            print(r.summary())
    if args.json:
        doc = [_result_doc(r) for r in results]
        try:
            Path(args.json).write_text(json.dumps(doc, indent=2, default=str) + "\n", encoding="utf-8")
        except OSError as exc:
            raise CliError(f"cannot write {args.json}: {exc.strerror}") from exc
    return 0 if ok else 1


def _result_doc(r: Any) -> dict[str, Any]:
    import math

    def num(x: float) -> float | None:
        return x if math.isfinite(x) else None

    return {
        "seed": r.seed, "backend": r.backend, "images": r.images, "realtime": r.realtime,
        "cycles": r.cycles, "ok": r.ok, "worst_box_excess_m": num(r.worst_box_excess),
        "worst_intrusion_m": num(r.worst_intrusion), "unhandled": r.unhandled,
        "cycle_exceptions": r.cycle_exceptions, "lost_cycles": r.lost_cycles,
        "recorded_rows": r.recorded_rows, "clamp_counts": r.clamp_counts, "modes": r.modes,
        "faults": [{"kind": o.fault.kind, "at_s": o.fault.at, "duration_s": o.fault.duration,
                    "params": dict(o.fault.params), "expected": o.expected.text,
                    "observed": o.observed, "correct": o.correct, "detail": o.detail}
                   for o in r.outcomes],
        "transitions": r.transitions,
    }
