"""TOML run configurations, validated strictly.

A configuration (see ``configs/paper.toml``) has the tables

- ``[car]``: the plant, every field of :class:`~qcar_jax.QuarterCar`;
- ``[nominal]`` (optional): what the controller and observer assume; any
  subset of the car's fields, the rest copied from ``[car]``;
- ``[poles]``: every field of :class:`~qcar_jax.Poles`;
- ``[road]``: ``kind`` = "paper" | "sine" | "bump" | "iso8608" | "samples"
  and that kind's parameters;
- ``[simulation]``: ``schemes`` (list), ``T``, and optionally ``save_dt``,
  ``dt``, ``m``;
- the parameters of any baseline scheme listed (:mod:`qcar_jax.baselines`):
  ``[skyhook]`` (``c_sky``, optional ``c_ground``) for "skyhook" and
  "skyhook_semi", ``[lqr]`` (``q_acc``, ``q_tyre``, ``q_travel``,
  ``r_force``) for "lqr" and "lqg", ``[kalman]`` (``w_road``, ``v_zs``,
  ``v_zu``, optional ``w_force``) for "lqg";
- ``[extended]`` (optional): the extended structure (:mod:`qcar_jax.extended`)
  started from ``[poles]``: ``kappa``, ``lowpass``, ``w_xi``, ``reference``,
  ``lam_s``, ``w_lo``, ``lam_u``, ``w_hi``, root lists ``wc``, ``zc`` (2 each),
  ``wo``, ``zo`` (m each) and ``spread`` (relative spread of roots not given,
  default 0.1); with it, "model" and "lumped" run the extended controller.

Unknown, misspelt or missing keys raise ``ValueError`` naming the key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import jax
import numpy as np

from . import roads as roads_mod
from . import schema
from .baselines import BASELINES, LQG, KalmanNoise, LQRWeights, Skyhook
from .closed_loop import check_scheme
from .gains import M_MAX
from .model import Poles, QuarterCar

__all__ = ["RunConfig", "load_config", "parse_config", "build_road", "PAPER_CONFIG"]

_CAR_FIELDS = tuple(f.name for f in dataclasses.fields(QuarterCar))
_POLE_FIELDS = tuple(f.name for f in dataclasses.fields(Poles))
# The key sets, defaults and choices come from the schema (qcar_jax/schema.py, which also writes
# docs/config_reference.md); tests/test_schema.py holds the checks below to it.
_ROAD_KEYS = {  # kind -> (required, optional)
    t.tag[1]: schema.keys("road", "simulate", t.tag[1]) for t in schema.TABLES if t.path == "road"
}
_SIM_REQUIRED, _SIM_OPTIONAL = schema.keys("simulation")
_TOP, _TOP_OPTIONAL = schema.keys("config", "simulate")
# baseline parameter tables: (required keys, optional keys, class)
_BASELINE_TABLES = {
    "skyhook": (*schema.keys("skyhook"), Skyhook),
    "lqr": (*schema.keys("lqr"), LQRWeights),
    "kalman": (*schema.keys("kalman"), KalmanNoise),
}
_SCHEME_TABLES = {"skyhook": ("skyhook",), "skyhook_semi": ("skyhook",), "lqr": ("lqr",), "lqg": ("lqr", "kalman")}


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A validated configuration."""

    car: QuarterCar
    nominal: QuarterCar
    poles: Poles
    road_spec: dict[str, Any]
    schemes: tuple[str, ...]
    T: float
    save_dt: float
    dt: float | None
    m: int
    raw: dict[str, Any]  # the parsed TOML, for provenance
    base_dir: Path  # where relative paths (road files) are resolved
    baselines: dict[str, Any] = dataclasses.field(default_factory=dict)  # scheme -> its parameters
    extended: Any = None  # an Extended from an [extended] table: used by "model" / "lumped" instead of the poles

    def road(self) -> Any:
        return build_road(self.road_spec, self.T, self.base_dir)

    def params(self, scheme: str) -> Any:
        """What ``scheme`` takes in simulate's ``poles`` slot: the poles, or a baseline's parameters."""
        if scheme in BASELINES:
            return self.baselines[scheme]
        if self.extended is not None and scheme in ("model", "lumped"):
            return self.extended
        return self.poles


def _check_keys(table: dict[str, Any], where: str, required: set[str], optional: set[str]) -> None:
    if not isinstance(table, dict):
        raise ValueError(f"{where}: must be a table")
    unknown = sorted(set(table) - required - optional)
    if unknown:
        allowed = ", ".join(sorted(required | optional))
        raise ValueError(f"{where}.{unknown[0]}: unknown key (allowed: {allowed})")
    missing = sorted(required - set(table))
    if missing:
        raise ValueError(f"{where}.{missing[0]}: missing key")


def _number(table: dict[str, Any], key: str, where: str, allow_inf: bool = False) -> float:
    """``table[key]`` as a float: a number, finite (``inf`` too if ``allow_inf``), never NaN."""
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{where}.{key} = {v!r}: must be a number")
    try:
        x = float(v)
    except OverflowError:  # an integer beyond the float range
        x = math.inf if v > 0 else -math.inf
    if math.isnan(x) or (math.isinf(x) and not (allow_inf and x > 0)):
        raise ValueError(f"{where}.{key} = {v!r}: must be a finite number" + (" or inf" if allow_inf else ""))
    return x


def parse_cars(data: dict[str, Any]) -> tuple[QuarterCar, QuarterCar]:
    """``[car]`` (every field) and the optional ``[nominal]`` (any subset; the rest from ``[car]``)."""
    car_t = data["car"]
    _check_keys(car_t, "car", set(_CAR_FIELDS), set())
    car = QuarterCar(**{k: _number(car_t, k, "car") for k in _CAR_FIELDS})
    nom_t = data.get("nominal", {})
    _check_keys(nom_t, "nominal", set(), set(_CAR_FIELDS))
    nominal = car.replace(**{k: _number(nom_t, k, "nominal") for k in nom_t}) if nom_t else car
    return car, nominal


def parse_poles(pol_t: dict[str, Any], where: str = "poles") -> Poles:
    """A table of the five poles, every one required."""
    _check_keys(pol_t, where, set(_POLE_FIELDS), set())
    return Poles(**{k: _number(pol_t, k, where) for k in _POLE_FIELDS})


_EXTENDED_KEYS = schema.table("extended").optional()
# Repeated roots stay repeated under gradient descent (the gradient of a symmetric product is
# symmetric), so the extended structure starts from the chapter's roots spread by this
# relative amount unless its roots are given ([extended] spread = 0 keeps them repeated).
SPREAD = schema.default("extended", "spread")


def parse_extended(table: dict[str, Any], poles: Poles, m: int) -> Any:
    """The ``[extended]`` table: an :class:`~qcar_jax.extended.Extended` started from ``poles``.

    Roots not given are the chapter's, spread by ``spread`` (default 10 %) so
    that gradient descent can separate them; switches ``lowpass`` /
    ``reference`` and every other field of :class:`~qcar_jax.extended.Extended`.
    """
    _check_keys(table, "extended", set(), _EXTENDED_KEYS)
    ext = dict(table)
    spread = _number(ext, "spread", "extended") if "spread" in ext else SPREAD
    if not 0 <= spread < 0.5:
        raise ValueError(f"extended.spread = {spread:g}: allowed range is [0, 0.5)")
    ext.pop("spread", None)
    kw: dict[str, Any] = {}
    for name, n, p0 in (("wc", 2, poles.wc), ("wo", m, poles.wo)):
        f = np.linspace(1 - spread, 1 + spread, n) if n > 1 else np.ones(1)
        kw[name] = [float(p0) * float(x) for x in f]
    for k, v in ext.items():
        if k in ("lowpass", "reference"):
            if not isinstance(v, bool):
                raise ValueError(f"extended.{k} = {v!r}: allowed true or false")
            kw[k] = v
        elif k in ("wc", "zc", "wo", "zo"):
            n = 2 if k in ("wc", "zc") else m
            if not (isinstance(v, list) and len(v) == n and all(_is_num(x) for x in v)):
                raise ValueError(f"extended.{k} = {v!r}: must be a list of {n} numbers")
            kw[k] = [float(x) for x in v]
        else:
            kw[k] = _number(ext, k, "extended")
    from .extended import Extended

    try:
        return Extended.from_poles(poles, m, **kw)
    except ValueError as e:
        raise ValueError(f"extended: {e}") from None


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def parse_config(data: dict[str, Any], base_dir: Path | str = ".") -> RunConfig:
    """Validate a parsed TOML dictionary into a :class:`RunConfig`."""
    _check_keys(data, "config", _TOP, _TOP_OPTIONAL)
    car, nominal = parse_cars(data)
    poles = parse_poles(data["poles"])

    road_t = data["road"]
    if not isinstance(road_t, dict) or "kind" not in road_t:
        raise ValueError("road.kind: missing key (one of " + ", ".join(_ROAD_KEYS) + ")")
    kind = road_t["kind"]
    if not isinstance(kind, str) or kind not in _ROAD_KEYS:
        raise ValueError(f"road.kind = {kind!r}: allowed one of " + ", ".join(_ROAD_KEYS))
    _check_keys(road_t, "road", *_ROAD_KEYS[kind])

    sim = data["simulation"]
    _check_keys(sim, "simulation", _SIM_REQUIRED, _SIM_OPTIONAL)
    schemes = sim["schemes"]
    if isinstance(schemes, str):
        schemes = [schemes]
    if not isinstance(schemes, list) or not schemes:
        raise ValueError("simulation.schemes: must be a non-empty list of scheme names")
    for s in schemes:
        if s not in schema.SCHEMES:  # not every registered family is built from a config's tables
            try:
                check_scheme(s)
            except ValueError as e:
                raise ValueError(f"simulation.schemes: {e}") from None
            raise ValueError(
                f"simulation.schemes: {s!r} cannot be configured here (allowed: {', '.join(schema.SCHEMES)}; "
                "run other families from Python)"
            )
    baselines = _parse_baselines(data, schemes, nominal)
    T = _number(sim, "T", "simulation")
    if T <= 0:
        raise ValueError(f"simulation.T = {T:g}: allowed range is (0, inf) s")
    save_dt = _number(sim, "save_dt", "simulation") if "save_dt" in sim else schema.default("simulation", "save_dt")
    dt = _number(sim, "dt", "simulation") if "dt" in sim else None
    m = sim.get("m", schema.default("simulation", "m"))
    if isinstance(m, bool) or not isinstance(m, int) or not 2 <= m <= M_MAX:
        raise ValueError(f"simulation.m = {m!r}: allowed: integer >= 2 (at most {M_MAX})")
    from .simulate import _steps

    try:  # the rollout's grid, checked here so that errors name the config's keys
        _steps(T, save_dt, dt)
    except ValueError as e:
        raise ValueError(f"simulation.{e}") from None
    cfg = RunConfig(
        car=car,
        nominal=nominal,
        poles=poles,
        road_spec=dict(road_t),
        schemes=tuple(schemes),
        T=T,
        save_dt=save_dt,
        dt=dt,
        m=m,
        raw=data,
        base_dir=Path(base_dir),
        baselines=baselines,
        extended=parse_extended(data["extended"], poles, m) if "extended" in data else None,
    )
    road = cfg.road()  # validates the road parameters
    if road.duration < T:
        raise ValueError(f"road: defined up to t = {road.duration:g} s, shorter than simulation.T = {T:g} s")
    return cfg


def _parse_baselines(
    data: dict[str, Any], schemes: list[str], nominal: QuarterCar, where: str = "simulation.schemes"
) -> dict[str, Any]:
    """The parameters of every baseline scheme listed, from its tables (validated, solvability included)."""
    from .simulate import check_params

    tables = {}
    for name, (required, optional, cls) in _BASELINE_TABLES.items():
        if name in data:
            t = data[name]
            _check_keys(t, name, required, optional)
            tables[name] = cls(**{k: _number(t, k, name) for k in t})
    out = {}
    for s in schemes:
        if s not in BASELINES:
            continue
        for name in _SCHEME_TABLES[s]:
            if name not in tables:
                keys = ", ".join(sorted(_BASELINE_TABLES[name][0]))
                raise ValueError(f"{where}: {s!r} needs a [{name}] table ({keys})")
        out[s] = LQG(tables["lqr"], tables["kalman"]) if s == "lqg" else tables[_SCHEME_TABLES[s][0]]
        check_params(s, out[s], nominal)
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file or bad TOML is a ``ValueError`` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"config: no such file {str(path)!r}")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"config: {path}: not valid TOML ({e})") from None


def apply_overrides(data: dict[str, Any], overrides: dict[str, Any] | None) -> dict[str, Any]:
    """Set ``{"table.key": value}`` overrides (``--set``) in a parsed TOML dictionary, in place."""
    for dotted, value in (overrides or {}).items():
        *heads, last = dotted.split(".")
        t = data
        for i, h in enumerate(heads):
            t = t.setdefault(h, {})
            if not isinstance(t, dict):
                raise ValueError(f"--set {dotted}: {'.'.join(heads[: i + 1])} is a value, not a table")
        t[last] = value
    return data


def load_config(path: str | Path) -> RunConfig:
    """Read and validate a TOML configuration file."""
    return parse_config(read_toml(path), base_dir=Path(path).parent)


def build_road(spec: dict[str, Any], T: float, base_dir: Path | str = ".") -> Any:
    """Construct the road of a ``[road]`` table (validated by the road itself)."""
    kind = spec["kind"]
    params = {k: v for k, v in spec.items() if k != "kind"}
    if kind == "paper":
        return roads_mod.paper(**params)
    if kind == "sine":
        return roads_mod.sine(**params)
    if kind == "bump":
        return roads_mod.bump(**params)
    if kind == "iso8608":
        seed = params.pop("seed")
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            raise ValueError(f"road.seed = {seed!r}: must be an integer in [0, 2**63)")
        road_class = params.pop("road_class")
        speed = params.pop("speed")
        return roads_mod.iso8608(jax.random.PRNGKey(seed), road_class, speed, T, **params)
    if kind == "samples":
        file = Path(base_dir) / params["file"]
        if not file.is_file():
            raise ValueError(f"road.file: no such file {str(file)!r}")
        arr = np.loadtxt(file, delimiter=",", comments="#", ndmin=2)
        if arr.shape[1] != 2:
            raise ValueError(f"road.file: {file} must have two columns t [s], zr [m]")
        return roads_mod.from_samples(arr[:, 0], arr[:, 1], interp=params.get("interp"))
    raise ValueError(f"road.kind = {kind!r}: allowed one of " + ", ".join(_ROAD_KEYS))


PAPER_CONFIG: dict[str, Any] = {
    "car": {"ms": 216.75, "mu": 28.85, "ks": 21700.0, "cs": 1200.0, "kt": 184000.0, "kns": 2170.0, "cns": 120.0},
    "poles": {"wc": 10.0, "zc": 0.7071, "wo": 300.0, "zo": 20.0, "po": 300.0},
    "road": {"kind": "paper"},
    "simulation": {"schemes": ["model", "lumped", "passive"], "T": 15.0, "save_dt": 1e-3},
}
