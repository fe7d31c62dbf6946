"""Scenario sets: roads times plant perturbations, drawn from a seed, as vmappable batches.

A scenario is a plant (the car with some fields perturbed; the controller
keeps the nominal values) and a road sampled on the simulator's step grid.
A :class:`ScenarioSpec` says which roads and which perturbations; :func:`draw`
turns it and a PRNG key into a :class:`Batch` of ``n`` scenarios whose arrays
have a leading batch axis (every road is a :class:`~qcar_jax.roads.SampledRoad`
on the same grid, so different kinds of road share one ``jax.vmap``).

Road options (each gets an equal share of a batch, in random order; then its own
choices are drawn uniformly):

- ``{"kind": "paper"}``: the chapter's profile (sampled every ``dt``; the
  piecewise-linear interpolation is within 1e-7 m of it);
- ``{"kind": "iso8608", "classes": [...], "speeds": [...]}``: class and speed
  picked uniformly, phases from the key;
- ``{"kind": "bump", "heights": [...], "lengths": [...], "start": 1.0}``: a
  half-cosine bump; a negative height is a pothole.

Distributions (``{"dist": ...}``): ``fixed`` (value), ``uniform`` (low, high),
``normal`` (mean, std), ``lognormal`` (median, sigma of the log),
``truncnormal`` (mean, std, low, high).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import roads as roads_mod
from . import schema
from .model import QuarterCar

__all__ = ["Distribution", "RoadOption", "ScenarioSpec", "Batch", "draw", "CAR_FIELDS"]

CAR_FIELDS = tuple(f.name for f in dataclasses.fields(QuarterCar))
# each distribution's parameters, in order (the schema's perturb.<field> tables)
_DIST_PARAMS = {
    t.tag[1]: tuple(k.name for k in t.keys if k.name != "dist")
    for t in schema.TABLES
    if t.path == "scenarios.perturb.<field>"
}


def _num(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ValueError(f"{where} = {v!r}: must be a finite number")
    return float(v)


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A 1-D distribution: ``kind`` of :data:`_DIST_PARAMS` and its parameters."""

    kind: str
    params: tuple[tuple[str, float], ...]

    @classmethod
    def parse(cls, where: str, table: Mapping[str, Any]) -> Distribution:
        """From ``{"dist": kind, <params>}``; errors name ``where`` and the key."""
        if not isinstance(table, Mapping) or "dist" not in table:
            raise ValueError(f"{where}.dist: missing key (one of {', '.join(_DIST_PARAMS)})")
        kind = table["dist"]
        if not isinstance(kind, str) or kind not in _DIST_PARAMS:
            raise ValueError(f"{where}.dist = {kind!r}: allowed one of {', '.join(_DIST_PARAMS)}")
        names = _DIST_PARAMS[kind]
        for k in table:
            if k != "dist" and k not in names:
                raise ValueError(f"{where}.{k}: unknown key for dist = {kind!r} (allowed: {', '.join(names)})")
        for k in names:
            if k not in table:
                raise ValueError(f"{where}.{k}: missing key for dist = {kind!r}")
        p = {k: _num(f"{where}.{k}", table[k]) for k in names}
        if kind in ("normal", "truncnormal") and p["std"] <= 0:
            raise ValueError(f"{where}.std = {p['std']:g}: allowed range is (0, inf)")
        if kind == "lognormal":
            if p["median"] <= 0:
                raise ValueError(f"{where}.median = {p['median']:g}: allowed range is (0, inf)")
            if p["sigma"] <= 0:
                raise ValueError(f"{where}.sigma = {p['sigma']:g}: allowed range is (0, inf)")
        if kind in ("uniform", "truncnormal") and not p["low"] < p["high"]:
            raise ValueError(f"{where}.high = {p['high']:g}: must exceed low = {p['low']:g}")
        # Draws must stay finite (a normal draw is within 12 standard deviations in float64).
        if kind == "uniform" and not math.isfinite(p["high"] - p["low"]):
            raise ValueError(f"{where}.high = {p['high']:g}: high - low overflows")
        if kind == "normal" and not (
            math.isfinite(p["mean"] + 12 * p["std"]) and math.isfinite(p["mean"] - 12 * p["std"])
        ):
            raise ValueError(f"{where}.std = {p['std']:g}: the draws overflow (mean +- 12 std must be finite)")
        if kind == "lognormal":
            e = 12 * p["sigma"]
            if e > 700 or not (math.isfinite(p["median"] * math.exp(e)) and p["median"] * math.exp(-e) > 0):
                raise ValueError(
                    f"{where}.sigma = {p['sigma']:g}: the draws overflow (median exp(+-12 sigma) must be finite, > 0)"
                )
        return cls(kind, tuple(p.items()))

    def sample(self, key: jax.Array, n: int) -> np.ndarray:
        p = dict(self.params)
        if self.kind == "fixed":
            x = jnp.full((n,), p["value"])
        elif self.kind == "uniform":
            x = jax.random.uniform(key, (n,), minval=p["low"], maxval=p["high"], dtype=jnp.float64)
        elif self.kind == "normal":
            x = p["mean"] + p["std"] * jax.random.normal(key, (n,), dtype=jnp.float64)
        elif self.kind == "lognormal":
            x = p["median"] * jnp.exp(p["sigma"] * jax.random.normal(key, (n,), dtype=jnp.float64))
        else:
            lo, hi = (p["low"] - p["mean"]) / p["std"], (p["high"] - p["mean"]) / p["std"]
            x = p["mean"] + p["std"] * jax.random.truncated_normal(key, lo, hi, (n,), dtype=jnp.float64)
        return np.asarray(x)

    def support(self) -> tuple[float, float]:
        p = dict(self.params)
        if self.kind == "fixed":
            return p["value"], p["value"]
        if self.kind in ("uniform", "truncnormal"):
            return p["low"], p["high"]
        if self.kind == "lognormal":
            return 0.0, math.inf
        return -math.inf, math.inf


@dataclasses.dataclass(frozen=True)
class RoadOption:
    """One kind of road in a scenario set (see the module docstring)."""

    kind: str
    classes: tuple[str, ...] = ()
    speeds: tuple[float, ...] = ()
    heights: tuple[float, ...] = ()
    lengths: tuple[float, ...] = ()
    start: float = 1.0

    _KEYS = {  # each kind's keys but kind (the schema's scenarios.roads[] tables)
        t.tag[1]: {k.name for k in t.keys if k.name != "kind"} for t in schema.TABLES if t.path == "scenarios.roads[]"
    }

    @classmethod
    def parse(cls, where: str, table: Mapping[str, Any]) -> RoadOption:
        if not isinstance(table, Mapping) or "kind" not in table:
            raise ValueError(f"{where}.kind: missing key (one of {', '.join(cls._KEYS)})")
        kind = table["kind"]
        if not isinstance(kind, str) or kind not in cls._KEYS:
            raise ValueError(f"{where}.kind = {kind!r}: allowed one of {', '.join(cls._KEYS)}")
        allowed = cls._KEYS[kind]
        for k in table:
            if k != "kind" and k not in allowed:
                raise ValueError(
                    f"{where}.{k}: unknown key for kind = {kind!r} (allowed: {', '.join(sorted(allowed))})"
                )

        def lst(k: str, check) -> tuple:
            if k not in table:
                raise ValueError(f"{where}.{k}: missing key for kind = {kind!r}")
            v = table[k]
            if not isinstance(v, list) or not v:
                raise ValueError(f"{where}.{k}: must be a non-empty list")
            return tuple(check(f"{where}.{k}[{i}]", x) for i, x in enumerate(v))

        def road_class(w: str, c: Any) -> str:
            if not isinstance(c, str) or c.upper() not in roads_mod.ISO8608_CLASSES:
                raise ValueError(f"{w} = {c!r}: allowed one of A, B, C, D, E, F, G, H")
            return c.upper()

        def positive(w: str, x: Any) -> float:
            x = _num(w, x)
            if x <= 0:
                raise ValueError(f"{w} = {x:g}: allowed range is (0, inf)")
            return x

        def nonzero(w: str, x: Any) -> float:
            x = _num(w, x)
            if x == 0 or abs(x) > 0.5:
                raise ValueError(f"{w} = {x:g}: allowed range is 0 < |height| <= 0.5 m")
            return x

        if kind == "paper":
            return cls(kind)
        if kind == "iso8608":
            return cls(kind, classes=lst("classes", road_class), speeds=lst("speeds", positive))
        start = _num(f"{where}.start", table.get("start", schema.default("scenarios.roads[]", "start", tag="bump")))
        if start < 0:
            raise ValueError(f"{where}.start = {start:g}: allowed range is [0, inf) s")
        return cls(kind, heights=lst("heights", nonzero), lengths=lst("lengths", positive), start=start)


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    """Roads and plant perturbations of a scenario set."""

    roads: tuple[RoadOption, ...]
    perturb: tuple[tuple[str, Distribution], ...] = ()

    def __post_init__(self) -> None:
        if not self.roads:
            raise ValueError("scenarios.roads: must list at least one road")
        for name, _ in self.perturb:
            if name not in CAR_FIELDS:
                raise ValueError(f"scenarios.perturb.{name}: unknown car field (allowed: {', '.join(CAR_FIELDS)})")

    @classmethod
    def parse(cls, where: str, table: Mapping[str, Any], car: QuarterCar) -> ScenarioSpec:
        if not isinstance(table, Mapping):
            raise ValueError(f"{where}: must be a table")
        for k in table:
            if k not in ("roads", "perturb"):
                raise ValueError(f"{where}.{k}: unknown key (allowed: perturb, roads)")
        if "roads" not in table:
            raise ValueError(f"{where}.roads: missing key (a non-empty list of road tables)")
        roads = table.get("roads")
        if not isinstance(roads, list) or not roads:
            raise ValueError(f"{where}.roads: must be a non-empty list of road tables")
        opts = tuple(RoadOption.parse(f"{where}.roads[{i}]", r) for i, r in enumerate(roads))
        pert = table.get("perturb", {})
        if not isinstance(pert, Mapping):
            raise ValueError(f"{where}.perturb: must be a table of field = {{dist = ...}}")
        items = []
        for name, t in pert.items():
            if name not in CAR_FIELDS:
                raise ValueError(f"{where}.perturb.{name}: unknown car field (allowed: {', '.join(CAR_FIELDS)})")
            d = Distribution.parse(f"{where}.perturb.{name}", t)
            lo, _ = d.support()
            positive_only = name in ("ms", "mu", "ks", "kt")
            if (positive_only and lo <= 0 and d.kind != "lognormal") or lo < 0:  # a lognormal's support is (0, inf)
                raise ValueError(
                    f"{where}.perturb.{name}: the distribution reaches {lo:g}; a {name} must stay "
                    + ("positive" if positive_only else "non-negative")
                    + " (use uniform, truncnormal or lognormal)"
                )
            items.append((name, d))
        return cls(opts, tuple(items))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Batch:
    """``n`` scenarios: ``cars`` (fields of shape (n,)), road samples ``zr`` (n, n_t) every ``dt``."""

    cars: QuarterCar
    zr: jax.Array
    road_id: jax.Array  # (n,) int: index of the road option drawn
    dt: float = dataclasses.field(metadata=dict(static=True))
    labels: tuple[str, ...] = dataclasses.field(metadata=dict(static=True))
    # how the road samples are joined (qcar_jax.roads.SampledRoad.interp)
    road_interp: str = dataclasses.field(default="bspline", metadata=dict(static=True))

    def __len__(self) -> int:
        return int(self.zr.shape[0])

    def road(self, i: int) -> roads_mod.SampledRoad:
        n_t = self.zr.shape[-1]
        return roads_mod.SampledRoad(
            t=np.arange(n_t) * self.dt, zr=self.zr[i], spacing=self.dt, start=0.0, interp=self.road_interp
        )

    def car(self, i: int) -> QuarterCar:
        return QuarterCar(**{k: float(np.asarray(getattr(self.cars, k))[i]) for k in CAR_FIELDS})


def _road_samples(opt: RoadOption, key: jax.Array, T: float, dt: float, n_t: int) -> tuple[np.ndarray, str]:
    t = np.arange(n_t) * dt
    k1, k2, k3 = jax.random.split(key, 3)
    if opt.kind == "paper":
        return np.asarray(roads_mod.paper().evaluate(t)[0]), "paper road"
    if opt.kind == "iso8608":
        c = opt.classes[int(jax.random.randint(k1, (), 0, len(opt.classes)))]
        v = opt.speeds[int(jax.random.randint(k2, (), 0, len(opt.speeds)))]
        road = roads_mod.iso8608(k3, c, v, T, dt=dt)
        return np.asarray(road.zr)[:n_t], f"ISO {c} {v:g} m/s"
    h = opt.heights[int(jax.random.randint(k1, (), 0, len(opt.heights)))]
    L = opt.lengths[int(jax.random.randint(k2, (), 0, len(opt.lengths)))]
    z = np.asarray(roads_mod.bump(h, opt.start, L).evaluate(t)[0])
    return z, f"{'bump' if h > 0 else 'pothole'} {abs(h) * 100:g} cm / {L:g} s"


def draw(
    spec: ScenarioSpec,
    car: QuarterCar,
    key: jax.Array,
    n: int,
    T: float,
    dt: float = 1e-3,
    road_interp: str = "bspline",
) -> Batch:
    """``n`` scenarios of ``spec`` around the plant ``car``, horizon ``T``, road samples every ``dt``
    (joined as ``road_interp``: "linear" or "bspline", see :class:`~qcar_jax.roads.SampledRoad`)."""
    if n < 1:
        raise ValueError(f"scenario count n = {n}: allowed: integer >= 1")
    if road_interp not in roads_mod.INTERPOLATIONS:
        raise ValueError(f"road_interp = {road_interp!r}; allowed: one of {', '.join(roads_mod.INTERPOLATIONS)}")
    n_t = int(round(T / dt)) + 1
    k_road, k_pick, k_pert = jax.random.split(key, 3)
    # Stratified: every road option appears n / len(roads) times (+-1), in random order.
    pick = np.asarray(jax.random.permutation(k_pick, np.arange(n) % len(spec.roads)))
    road_keys = jax.random.split(k_road, n)
    zr, labels = [], []
    for i in range(n):
        z, lab = _road_samples(spec.roads[pick[i]], road_keys[i], T, dt, n_t)
        zr.append(z)
        labels.append(lab)
    fields = {k: np.full(n, float(getattr(car, k))) for k in CAR_FIELDS}
    pkeys = jax.random.split(k_pert, max(len(spec.perturb), 1))
    for (name, dist), k in zip(spec.perturb, pkeys, strict=False):
        fields[name] = dist.sample(k, n)
    cars = jax.tree.unflatten(jax.tree.structure(car), [jnp.asarray(fields[k]) for k in CAR_FIELDS])
    return Batch(
        cars=cars,
        zr=jnp.asarray(np.stack(zr)),
        road_id=jnp.asarray(pick),
        dt=dt,
        labels=tuple(labels),
        road_interp=road_interp,
    )


def describe(spec: ScenarioSpec) -> list[str]:
    """One line per road option and perturbation (for reports)."""
    out = []
    for r in spec.roads:
        if r.kind == "paper":
            out.append("paper road")
        elif r.kind == "iso8608":
            out.append(f"ISO 8608 classes {'/'.join(r.classes)} at {'/'.join(f'{v:g}' for v in r.speeds)} m/s")
        else:
            out.append(f"bumps/potholes heights {list(r.heights)} m, lengths {list(r.lengths)} s")
    for name, d in spec.perturb:
        out.append(f"{name} ~ {d.kind}({', '.join(f'{k}={v:g}' for k, v in d.params)})")
    return out
