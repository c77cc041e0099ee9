"""Figures and output shared by the ``rads bench`` modules (not a command: the leading
underscore keeps it out of the ``rads bench`` discovery).

* :func:`percentile` — one percentile of a sample, ``nan`` for an empty sample.
* :func:`summary` — the ``p50``/``p99`` (and ``max``) dictionary every benchmark reports,
  scaled to the unit of its keys (``scale=1e3, suffix="_ms"`` for seconds -> ms).
* :func:`write_json` — the ``--json OUT`` convention: ``"-"`` is stdout, anything else a file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike


def percentile(values: ArrayLike, q: float, *, finite_only: bool = False) -> float:
    """The ``q``-th percentile (0..100) of ``values``; ``nan`` when there are none.

    Parameters
    ----------
    values : array_like, shape (n,)
        The sample (any unit; the result is in the same unit).
    q : float
        Percentile in [0, 100] (100 is the maximum).
    finite_only : bool
        Drop non-finite values first (otherwise a ``nan`` in the sample gives ``nan``).
    """
    arr = np.asarray(values, dtype=float)
    if finite_only:
        arr = arr[np.isfinite(arr)]
    return float(np.percentile(arr, q)) if arr.size else math.nan


def summary(
    values: ArrayLike,
    *,
    scale: float = 1.0,
    suffix: str = "",
    with_max: bool = False,
    finite_only: bool = False,
    quantiles: Sequence[int] = (50, 99),
) -> dict[str, float]:
    """``{"p50<suffix>": ..., "p99<suffix>": ...[, "max<suffix>": ...]}`` of ``values * scale``.

    Parameters
    ----------
    values : array_like, shape (n,)
        The sample, e.g. times [s].
    scale : float
        Unit factor applied first (``1e3``: s -> ms, ``1e6``: s -> us).
    suffix : str
        Appended to every key (the unit, e.g. ``"_ms"``).
    with_max : bool
        Also report the maximum.
    finite_only, quantiles
        As in :func:`percentile`; which percentiles to report (default p50, p99).
    """
    arr = np.asarray(values, dtype=float) * scale
    out = {f"p{q}{suffix}": percentile(arr, q, finite_only=finite_only) for q in quantiles}
    if with_max:
        out[f"max{suffix}"] = percentile(arr, 100, finite_only=finite_only)
    return out


def write_json(figures: Any, dest: str | Path) -> None:
    """Write ``figures`` as indented JSON to ``dest`` (``"-"``: print it to stdout)."""
    text = json.dumps(figures, indent=2)
    if str(dest) == "-":
        print(text)
    else:
        Path(dest).write_text(text, encoding="utf-8")
