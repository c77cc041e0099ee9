"""``rads experiment {circle,constrained-circle,ahv,compare}``: Table-2 experiments on the simulator."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ._common import CliError, add_config_argument, guarded, load_config

CASE_NAMES = ("circle", "constrained-circle", "ahv")
CONTROLLER_NAMES = ("mpc", "mpc-no-preview", "pid")


def _add_common(p: argparse.ArgumentParser, *, compare: bool = False) -> None:
    add_config_argument(p)
    p.add_argument("--repetitions", "-n", type=int, default=None, metavar="N",
                   help="repetitions with seeds S..S+N-1 (default: 12 circle, 12 constrained, "
                   "30 ahv" + ("; compare: 3 each" if compare else "") + ")")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="first seed (default 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds per repetition, transient included "
                   "(default: one circle revolution + 2 s; ahv 12 s)")
    p.add_argument("--skip", type=float, default=None, metavar="S",
                   help="transient seconds not counted (default 2 s)")
    img = p.add_mutually_exclusive_group()
    img.add_argument("--images", dest="images", action="store_true", default=True,
                     help="render ultrasound frames and segment them (default)")
    img.add_argument("--no-images", dest="images", action="store_false",
                     help="noisy positions instead of images (fast)")
    p.add_argument("--json", metavar="OUT", default=None,
                   help="write the results as JSON to OUT ('-': stdout, the table goes to stderr)")


def _progress(total: int, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, unit="rep", leave=False)


def _check(args: argparse.Namespace) -> None:
    if args.repetitions is not None and args.repetitions < 1:
        raise CliError(f"--repetitions: must be >= 1, got {args.repetitions}")
    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration: must be > 0 s, got {args.duration}")
    if args.skip is not None and args.skip < 0:
        raise CliError(f"--skip: must be >= 0 s, got {args.skip}")
    if args.duration is not None and args.skip is not None and args.skip >= args.duration:
        raise CliError(f"--skip {args.skip} must be shorter than --duration {args.duration}")


def _emit(args: argparse.Namespace, table: str, doc: Any) -> None:
    if args.json == "-":
        print(table, file=sys.stderr)
        json.dump(doc, sys.stdout, indent=2, allow_nan=False, default=_json_default)
        print()
        return
    print(table)
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(doc, indent=2, default=_json_default) + "\n",
                                       encoding="utf-8")
        except OSError as exc:
            raise CliError(f"cannot write {args.json}: {exc.strerror}") from exc


def _json_default(o: Any) -> Any:
    import math

    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(doc: Any) -> Any:
    """NaN -> None recursively (JSON has no NaN)."""
    import math

    if isinstance(doc, dict):
        return {k: _clean(v) for k, v in doc.items()}
    if isinstance(doc, list):
        return [_clean(v) for v in doc]
    if isinstance(doc, float) and not math.isfinite(doc):
        return None
    return doc


@guarded
def _run_case(args: argparse.Namespace) -> int:
    from server.experiments import CASES, format_table, plot_run, run_experiment

    _check(args)
    cfg = load_config(args.config)
    case = args.case
    reps = args.repetitions or CASES[case].repetitions
    bar = _progress(reps, f"{case} ({args.controller})")

    def progress(i: int, m: Any) -> None:
        bar.update(1)
        bar.set_postfix(eps_mm=f"{m.eps * 1e3:.3f}")

    try:
        res = run_experiment(case, cfg, repetitions=reps, seed=args.seed,
                             controller=args.controller, duration=args.duration, skip=args.skip,
                             images=args.images, keep_runs=1 if args.plot else 0,
                             progress=progress)
    finally:
        bar.close()
    if args.plot:
        try:
            plot_run(res, args.plot)
        except OSError as exc:
            raise CliError(f"cannot write {args.plot}: {exc.strerror}") from exc
    _emit(args, format_table([res]), _clean(res.to_json()))
    return 0


@guarded
def _run_compare(args: argparse.Namespace) -> int:
    from server.experiments import format_table, run_experiment

    _check(args)
    cfg = load_config(args.config)
    reps = args.repetitions or 3
    cases = args.cases or list(CASE_NAMES)
    controllers = args.controllers or list(CONTROLLER_NAMES)
    bar = _progress(reps * len(cases) * len(controllers), "compare")
    results = []
    try:
        for case in cases:
            for ctl in controllers:
                bar.set_description(f"{case} ({ctl})")

                def progress(i: int, m: Any) -> None:
                    bar.update(1)

                results.append(run_experiment(
                    case, cfg, repetitions=reps, seed=args.seed, controller=ctl,
                    duration=args.duration, skip=args.skip, images=args.images,
                    keep_runs=0, progress=progress))
    finally:
        bar.close()
    doc = {"compare": [_clean(r.to_json()) for r in results]}
    _emit(args, format_table(results), doc)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads experiment``."""
    p = sub.add_parser("experiment", help="run the Table-2 experiments on the simulator",
                       description="Closed-loop experiments of the paper (Table 2, Fig. 9) on "
                       "the simulated plant: errors against the true and the measured tip.")
    esub = p.add_subparsers(dest="experiment_case", metavar="CASE")
    for case in CASE_NAMES:
        c = esub.add_parser(case, help={
            "circle": "circle r = 6 mm at 2 mm/s",
            "constrained-circle": "the circle with a forbidden region x > 4 mm",
            "ahv": "aortic valve motion tracking (Table 1 model, r_d = 0)"}[case])
        _add_common(c)
        c.add_argument("--controller", choices=CONTROLLER_NAMES, default="mpc",
                       help="mpc (with valve preview), mpc-no-preview, or pid (default mpc)")
        c.add_argument("--plot", metavar="OUT.png", default=None,
                       help="draw Fig. 9 for the first repetition (reference red, tip blue)")
        c.set_defaults(func=_run_case, case=case)
    cmp_ = esub.add_parser("compare", help="all cases x all controllers in one table")
    _add_common(cmp_, compare=True)
    cmp_.add_argument("--cases", nargs="+", choices=CASE_NAMES, default=None,
                      help="subset of cases (default all three)")
    cmp_.add_argument("--controllers", nargs="+", choices=CONTROLLER_NAMES, default=None,
                      help="subset of controllers (default all three)")
    cmp_.set_defaults(func=_run_compare)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1])
