"""Comparing designs of every family on common road sets (experiments/compare_controllers.py).

A *design* is ``(label, family, scheme, params)``; :func:`evaluate` rolls it out
on each road set (a :class:`~qcar_jax.scenarios.Batch`) next to the passive car
on the same roads and reports, per set, the means of every cost, the mean
per-road ratio to the passive car, the worst peak force and travel and the
fraction of rollouts that stayed bounded. :func:`pareto` picks the
non-dominated designs of a family; :func:`road_sets` draws the held-out sets.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np

from .costs import COST_NAMES, CostLimits
from .evaluate import batch_objective, limit_cycle_figures, passive_costs
from .model import QuarterCar
from .objective import Objective
from .scenarios import Batch, ScenarioSpec, draw
from .stability import closed_loop_eigenvalues, stable_mass_range

__all__ = ["road_sets", "evaluate", "pareto", "mass_range", "fastest_mode", "RATIO_COSTS"]

RATIO_COSTS = ("wk_rms_acc", "rms_acc", "rms_tyre", "rms_travel", "peak_travel")


def road_sets(
    car: QuarterCar,
    classes: tuple[str, ...],
    speeds: tuple[float, ...],
    n: int,
    T: float,
    seed: int,
    dt: float = 1e-3,
    paper_T: float = 15.0,
    road_interp: str = "bspline",
) -> dict[str, Batch]:
    """``{"C@20": Batch, ..., "paper": Batch}``: ``n`` ISO 8608 roads per class and speed, and the chapter's road.

    Each set draws from its own ``fold_in(PRNGKey(seed), index)``; the plant is ``car``; roads are joined
    as ``road_interp`` (default "bspline": smooth, costs on the 1-ms grid resolved, see
    :class:`~qcar_jax.roads.SampledRoad`).
    """
    out: dict[str, Batch] = {}
    i = 0
    for c in classes:
        for v in speeds:
            spec = ScenarioSpec.parse("road_sets", {"roads": [{"kind": "iso8608", "classes": [c], "speeds": [v]}]}, car)
            key = jax.random.fold_in(jax.random.PRNGKey(seed), i)
            out[f"{c}@{v:g}"] = draw(spec, car, key, n, T, dt, road_interp)
            i += 1
    spec = ScenarioSpec.parse("road_sets", {"roads": [{"kind": "paper"}]}, car)
    out["paper"] = draw(spec, car, jax.random.PRNGKey(seed), 1, paper_T, dt, road_interp)
    return out


def evaluate(
    scheme: str,
    params: Any,
    sets: dict[str, Batch],
    nominal: QuarterCar,
    *,
    t_start: float,
    force_limit: float = 3000.0,
    rattle_space: float = 0.12,
    m: int = 4,
    passive: dict[str, dict] | None = None,
) -> dict[str, dict[str, float]]:
    """Per road set: ``mean_<cost>`` (over bounded rollouts), ``ratio_<cost>`` (mean per-road ratio to
    passive), ``max_peak_force``, ``max_peak_travel``, ``stable`` (fraction bounded), ``n``."""
    lim = CostLimits(t_start=t_start, rattle_space=rattle_space, force_limit=force_limit)
    obj = Objective(weights=(("wk_rms_acc", 1.0),), limits=lim)
    res = {}
    for name, b in sets.items():
        pas = passive[name] if passive is not None else passive_costs(b, nominal, t_start, m)
        out = batch_objective(params, b, nominal, pas, scheme=scheme, objective=obj, m=m)
        c = {k: np.asarray(v) for k, v in out["costs"].items()}
        ok = c["stable"] > 0.5
        row: dict[str, float] = {"n": int(ok.size), "stable": float(np.mean(ok))}
        for k in COST_NAMES:
            row[f"mean_{k}"] = float(np.mean(c[k][ok])) if ok.any() else math.nan
        for k in RATIO_COSTS:
            p = np.asarray(pas[k])
            r = c[k] / np.where(p > 0, p, np.nan)
            row[f"ratio_{k}"] = float(np.mean(r[ok])) if ok.any() else math.nan
        row["max_peak_force"] = float(np.max(c["peak_force"][ok])) if ok.any() else math.nan
        row["max_peak_travel"] = float(np.max(c["peak_travel"][ok])) if ok.any() else math.nan
        row["alpha"] = float(np.max(np.asarray(out["alpha"])))
        row.update(limit_cycle_figures(out))
        res[name] = row
    return res


def passive_of(sets: dict[str, Batch], nominal: QuarterCar, t_start: float, m: int = 4) -> dict[str, dict]:
    """The passive car's per-scenario costs on every set (the normaliser of :func:`evaluate`)."""
    return {k: passive_costs(b, nominal, t_start, m) for k, b in sets.items()}


def pareto(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the non-dominated points (both coordinates minimised; NaN points never qualify), sorted by x."""
    idx = [i for i, (x, y) in enumerate(points) if np.isfinite(x) and np.isfinite(y)]
    keep = []
    for i in idx:
        xi, yi = points[i]
        dominated = any(
            (points[j][0] <= xi and points[j][1] <= yi) and (points[j][0] < xi or points[j][1] < yi) for j in idx
        )
        if not dominated:
            keep.append(i)
    return sorted(keep, key=lambda i: points[i][0])


def mass_range(nominal: QuarterCar, params: Any, scheme: str, lo: float, hi: float, m: int = 4) -> tuple[float, float]:
    """Contiguous sprung-mass interval [kg] (within [lo, hi]) around nominal over which the linearised loop is
    stable with the controller assuming ``nominal`` (``(nan, nan)``: unstable at the nominal mass)."""
    ms0 = float(nominal.ms)
    if scheme == "passive":
        return lo, hi
    a, b = stable_mass_range(nominal, nominal, params, scheme, m, factors=(lo / ms0, hi / ms0), n=801)
    return float(a), float(b)


def fastest_mode(nominal: QuarterCar, params: Any, scheme: str, m: int = 4) -> float:
    """Largest |eigenvalue| [rad/s] of the loop linearised at rest (plant = nominal): the
    bandwidth a digital implementation would have to resolve (0 for the passive car)."""
    if scheme == "passive":
        return 0.0
    ev = np.asarray(closed_loop_eigenvalues(nominal, nominal, params, scheme, m))
    return float(np.max(np.abs(ev)))
