"""A sweep's results as one tidy table: one row per rollout (scenario x road x design).

:func:`sweep_table` reads a run directory of ``qcar-jax sweep`` (its chunks and its
``config.json``) into columns of equal length: ``scenario`` (the index), ``road``,
``design`` (the design key, e.g. ``paper/model`` or ``passive``), ``scheme``, every
perturbed field of the run's :func:`~qcar_jax.sweep.scenario_table` (``car.ms``,
``nominal.kt``, ``poles.wo``, ...), and every quantity a sweep records per rollout
(:data:`~qcar_jax.sweep.RECORDED`), ``stable`` as a bool. The costs of a rollout that
did not stay bounded are NaN (its frozen rollout left 0 or a partial value there), so a
plain mean of a cost column is its mean over the bounded rollouts; ``stable``, ``alpha``
and the flags ``over_force``, ``over_rattle``, ``lifts_off`` are kept as recorded. Rows
are ordered by road, then design (both in the config's order), then scenario.

:func:`to_pandas` makes a ``pandas.DataFrame`` of it, and :func:`write_table` writes
``DIR/results.csv`` (and ``DIR/results.parquet`` where pyarrow is installed); a complete
``run_sweep`` calls it. pandas and pyarrow are optional: ``pip install "qcar_jax[tables]"``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .costs import COST_NAMES
from .io import atomic_file, write_text

__all__ = ["sweep_table", "to_pandas", "write_table", "NAN_IF_DIVERGED"]

# The quantities set to NaN for a rollout that did not stay bounded: every cost of
# qcar_jax.costs and the fraction of time at the force limit.
NAN_IF_DIVERGED = (*COST_NAMES, "saturated")


def _run_inputs(out: Path) -> tuple[list[str], dict[str, np.ndarray]]:
    """The run's road names (its ``config.json``, in the config's order) and its scenario table.

    The table is ``scenarios.npz``, the :func:`~qcar_jax.sweep.scenario_table` the run drew: not
    one re-drawn from ``config.json``, whose keys are saved sorted (the draws of a Monte Carlo
    follow the order of ``sweep.perturb``, the points of a grid the order of its axes).
    """
    from .sweep import _road_spec

    try:
        raw = json.loads((out / "config.json").read_text())["config"]
        roads = [_road_spec(f"roads[{i}]", r).name for i, r in enumerate(raw["roads"])]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"out_dir {str(out)!r}: no readable config.json of a sweep run ({e})") from None
    try:
        with np.load(out / "scenarios.npz") as z:
            fields = {k.replace("__", "."): np.asarray(z[k], dtype=np.float64) for k in z.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"out_dir {str(out)!r}: no readable scenarios.npz of a sweep run ({e})") from None
    return roads, fields


def _design_keys(res: dict[str, np.ndarray], roads: list[str]) -> list[str]:
    """The design keys recorded for every road, in the order the run wrote them (the config's)."""
    per_road = []
    for r in roads:
        pre, post = f"{r}|", "|stable"
        per_road.append([k[len(pre) : -len(post)] for k in res if k.startswith(pre) and k.endswith(post)])
    common = set.intersection(*(set(p) for p in per_road)) if per_road else set()
    return [d for d in per_road[0] if d in common] if per_road else []


def sweep_table(out_dir: str | Path) -> dict[str, np.ndarray]:
    """One row per rollout of the sweep in ``out_dir`` (see the module's docstring for the columns).

    Only the scenarios of the chunks written so far are there (all of them once the run is complete).
    """
    from .sweep import RECORDED, load_results

    out = Path(out_dir)
    roads, fields = _run_inputs(out)
    res = load_results(out)
    if "index" not in res:
        raise ValueError(f"out_dir {str(out)!r}: no finished chunks in chunks/ (not a sweep run, or none ran yet)")
    idx = res["index"].astype(np.int64)
    designs = _design_keys(res, roads)
    n = idx.size
    cols: dict[str, list[np.ndarray]] = {"scenario": [], "road": [], "design": [], "scheme": []}
    cols.update({f: [] for f in fields})
    cols.update({k: [] for k in RECORDED})
    for road in roads:
        for des in designs:
            pre = f"{road}|{des}|"
            cols["scenario"].append(idx)
            cols["road"].append(np.full(n, road, dtype=object))
            cols["design"].append(np.full(n, des, dtype=object))
            cols["scheme"].append(np.full(n, des.rpartition("/")[2] if "/" in des else "passive", dtype=object))
            for f, v in fields.items():
                cols[f].append(v[idx])
            stable = res[pre + "stable"] > 0.5
            for k in RECORDED:
                if k == "stable":
                    cols[k].append(stable)
                    continue
                v = np.asarray(res.get(pre + k, np.full(n, math.nan)), dtype=np.float64)  # older runs lack some
                cols[k].append(np.where(stable, v, math.nan) if k in NAN_IF_DIVERGED else v)
    table = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    for k in ("road", "design", "scheme"):
        table[k] = table[k].astype(str)
    table["scenario"] = table["scenario"].astype(np.int64)
    table["stable"] = table["stable"].astype(bool)
    return table


def to_pandas(table: dict[str, np.ndarray]) -> Any:
    """The table as a ``pandas.DataFrame`` (columns in the table's order); pandas is optional."""
    try:
        import pandas as pd
    except ImportError:
        raise ImportError(
            'to_pandas needs pandas, which is not installed: pip install "qcar_jax[tables]" (or pip install pandas)'
        ) from None
    return pd.DataFrame({k: np.asarray(v) for k, v in table.items()})


def _cell(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "True" if v else "False"
    if isinstance(v, (float, np.floating)):
        return repr(float(v))  # shortest repr that reads back to the same double; nan as "nan"
    return str(v)


def write_table(out_dir: str | Path) -> dict[str, np.ndarray]:
    """Write :func:`sweep_table` of ``out_dir`` as ``results.csv`` and, with pyarrow, ``results.parquet``.

    Both are written atomically (a temporary file renamed into place). Returns the table.
    """
    out = Path(out_dir)
    table = sweep_table(out)
    s = io.StringIO()
    w = csv.writer(s, lineterminator="\n")
    w.writerow(list(table))
    for row in zip(*(v.tolist() for v in table.values()), strict=True):
        w.writerow([_cell(v) for v in row])
    write_text(out / "results.csv", s.getvalue())
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return table
    with atomic_file(out / "results.parquet", "wb") as f:
        pq.write_table(pa.table({k: np.asarray(v) for k, v in table.items()}), f)
    return table
