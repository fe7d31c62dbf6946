"""Property-based fuzzing of the input surface (hypothesis).

Every input either works or raises ``ValueError`` whose message names the field
it is about; never another exception type, never a NaN in what was accepted.

- configs: valid simulate, tune and sweep configs mutated (keys dropped, unknown
  keys added, numbers replaced by strings, booleans, lists, tables, dates, NaN,
  inf, negative, zero, huge and tiny values, empty lists, whole tables replaced);
- the Python constructors: QuarterCar, Poles, Extended, the baselines' parameter
  classes, Digital, roads (from_samples, iso8608, sine, bump, paper) with random
  values; accepted cars and poles are simulated briefly (outputs must be finite);
- the CLI: a config that the parser rejects gives exit status 2, one line on
  stderr starting ``qcar-jax: error:``, and no output directory (or the one
  already there untouched).

Sizes: the ``ci`` profile (default; derandomized, so CI runs the same examples
every time) takes well under a minute for the file on 2 cores. The ``long``
profile runs thousands of examples per property: ``pytest -m slow
tests/test_fuzz.py`` (the ``*_long`` tests), or ``QCAR_JAX_FUZZ=long`` to run the
default tests with it too (``QCAR_JAX_FUZZ_EXAMPLES=N`` sets its size).
"""

from __future__ import annotations

import copy
import datetime
import json
import math
import os
import tomllib
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import qcar_jax as q
from qcar_jax import config as config_mod
from qcar_jax import roads, scenarios, sweep, tune
from qcar_jax.baselines import LQG, KalmanNoise, LQRWeights, Skyhook
from qcar_jax.cli import main
from qcar_jax.digital import Digital
from qcar_jax.extended import Extended
from qcar_jax.simulate import _steps

REPO = Path(__file__).resolve().parents[1]
NAN, INF = float("nan"), float("inf")

_COMMON = dict(deadline=None, database=None, suppress_health_check=list(HealthCheck), print_blob=True)
settings.register_profile("ci", max_examples=10, derandomize=True, **_COMMON)
LONG_EXAMPLES = int(os.environ.get("QCAR_JAX_FUZZ_EXAMPLES", "2000"))
settings.register_profile("long", max_examples=LONG_EXAMPLES, derandomize=False, **_COMMON)
PROFILE = os.environ.get("QCAR_JAX_FUZZ", "ci")
CI = settings.get_profile(PROFILE)
LONG = settings.get_profile("long")


def both(strategy: Any, ci_scale: float = 1.0):
    """``(test, test_long)``: the property under the CI profile, and marked slow under the long one."""

    def deco(prop):
        ci = settings(CI, max_examples=max(1, int(CI.max_examples * ci_scale)))(given(strategy)(prop))
        long = pytest.mark.slow(settings(LONG)(given(strategy)(prop)))
        return ci, long

    return deco


# ---------------------------------------------------------------------------
# Values


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


SPECIAL = [NAN, INF, -INF, -1.0, 0.0, 0, -1, 1, 1e300, -1e300, 1e-300, 5e-324, 2**63, -(2**63), 10**30]
WORDS = ["", "x", "model", "lumped", "passive", "skyhook", "lqg", "paper", "iso8608", "C", "c", "Z", "zoh", "true"]
WRONG_TYPES = st.one_of(
    st.sampled_from(WORDS),
    st.text(alphabet="abcXYZ019._ ", max_size=5),
    st.booleans(),
    st.builds(list),
    st.builds(dict),
    st.lists(st.sampled_from([1.0, -1.0, NAN, "a", 0]), min_size=1, max_size=3),
    st.dictionaries(st.sampled_from(["a", "kind", "value", "dist"]), st.sampled_from([1, "x", 2.5]), max_size=2),
    st.just(datetime.date(2020, 1, 1)),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**70), max_value=2**70),
)


def bad_value(orig: Any) -> st.SearchStrategy:
    """A replacement for ``orig``: special numbers, scaled copies, wrong types, edits of lists / tables."""
    opts = [st.sampled_from(SPECIAL), WRONG_TYPES]
    if _is_num(orig):
        f = st.sampled_from([-1.0, 0.0, 1e-12, 1e-3, 0.5, 0.999, 1.001, 2.0, 1e3, 1e12])
        opts.append(f.map(lambda k: orig * k))
        if isinstance(orig, int):
            opts.append(st.integers(-3, 3).map(lambda d: orig + d))
            opts.append(st.just(float(orig)))
    if isinstance(orig, list):
        opts.append(st.just(orig[:-1]))
        opts.append(st.just(orig + orig[-1:]) if orig else st.just([1.0]))
        opts.append(st.just(list(reversed(orig))))
    if isinstance(orig, str):
        opts.append(st.sampled_from([orig.upper(), orig.lower(), orig + "x", " " + orig]))
    return st.one_of(*opts)


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path (tuple of keys / indices) into nested dicts and lists, the root excluded."""
    out = []
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(_paths(v, prefix + (k,)))
    return out


def _get(obj: Any, path: tuple) -> Any:
    for k in path:
        obj = obj[k]
    return obj


def _name(path: tuple) -> str:
    """The key a path ends in (the nearest string key)."""
    for k in reversed(path):
        if isinstance(k, str):
            return k
    return ""


UNKNOWN_KEYS = ["foo", "Ms", "t", "T0", "kind_", "scheme", "seed", "m", "dt"]


@st.composite
def mutated(draw, base: dict[str, Any], max_mutations: int = 3):
    """``(config, names)``: ``base`` with 1..max_mutations random edits and the keys they touched."""
    cfg = copy.deepcopy(base)
    names: set[str] = set()
    for _ in range(draw(st.integers(1, max_mutations))):
        paths = _paths(cfg)
        tables = [()] + [p for p in paths if isinstance(_get(cfg, p), dict)]
        op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add"]))
        if op == "add":
            where = draw(st.sampled_from(tables))
            key = draw(st.sampled_from(UNKNOWN_KEYS + list(_get(cfg, where)) or ["foo"]))
            key = key if key not in _get(cfg, where) else key + "_x"
            _get(cfg, where)[key] = draw(st.one_of(st.sampled_from([1.0, 0, "x", True]), WRONG_TYPES))
            names.add(key)
            continue
        if not paths:
            continue
        path = draw(st.sampled_from(paths))
        parent, last = _get(cfg, path[:-1]), path[-1]
        names.add(_name(path))
        if op == "delete":
            del parent[last]
        else:
            parent[last] = draw(bad_value(parent[last]))
    return cfg, names


def expect_value_error_naming(fn, names: set[str], related: dict[str, set[str]] | None = None):
    """Call ``fn``: its result, or ``None`` after a ValueError whose message names one of ``names``.

    Any other exception propagates (and fails the property).
    """
    try:
        return fn()
    except ValueError as e:
        msg = str(e)
        allowed = set(names)
        for n in names:
            allowed |= (related or {}).get(n, set())
        assert any(n and n in msg for n in allowed), f"message names none of {sorted(allowed)}: {msg}"
        assert "\n" not in msg.strip(), f"multi-line message: {msg!r}"
        return None


def _finite_tree(tree: Any, what: str) -> None:
    for leaf in jax.tree.leaves(tree):
        a = np.asarray(leaf)
        if a.dtype.kind in "fc":
            assert np.all(np.isfinite(a)), f"{what}: non-finite value accepted: {tree}"


# ---------------------------------------------------------------------------
# Simulate configs

_CAR = {"ms": 216.75, "mu": 28.85, "ks": 21700.0, "cs": 1200.0, "kt": 184000.0, "kns": 2170.0, "cns": 120.0}
_POLES = {"wc": 10.0, "zc": 0.7071, "wo": 300.0, "zo": 20.0, "po": 300.0}
SIM_BASES = [
    {
        "car": dict(_CAR),
        "poles": dict(_POLES),
        "road": {"kind": "paper", "scale": 1.0},
        "simulation": {"schemes": ["model", "lumped", "passive"], "T": 1.0, "save_dt": 1e-3, "dt": 5e-4, "m": 4},
        "meta": {"description": "fuzz"},
    },
    {
        "car": dict(_CAR),
        "nominal": {"ms": 200.0, "kt": 190000.0},
        "poles": dict(_POLES),
        "road": {
            "kind": "iso8608",
            "road_class": "C",
            "speed": 20.0,
            "seed": 0,
            "dt": 1e-3,
            "waviness": 2.0,
            "n_min": 0.011,
            "n_max": 2.83,
            "fade_in": 0.5,
        },
        "simulation": {"schemes": ["skyhook", "skyhook_semi", "lqr", "lqg", "model"], "T": 0.5},
        "skyhook": {"c_sky": 3000.0, "c_ground": 0.0},
        "lqr": {"q_acc": 1.0, "q_tyre": 0.3, "q_travel": 0.3, "r_force": 0.01},
        "kalman": {"w_road": 1.0106e-3, "v_zs": 1e-11, "v_zu": 1e-11, "w_force": 0.0},
    },
    {
        "car": dict(_CAR),
        "poles": dict(_POLES),
        "road": {"kind": "sine", "amplitude": 0.01, "frequency": 1.5, "phase": 0.3},
        "simulation": {"schemes": "model", "T": 0.2, "save_dt": 1e-3, "m": 3},
        "extended": {
            "kappa": 0.8,
            "lowpass": True,
            "w_xi": 50.0,
            "reference": True,
            "lam_s": 1.0,
            "w_lo": 6.0,
            "lam_u": 0.5,
            "w_hi": 300.0,
            "wc": [9.0, 11.0],
            "zc": [0.7, 0.8],
            "wo": [200.0, 300.0, 400.0],
            "zo": [1.0, 2.0, 3.0],
            "po": 300.0,
            "spread": 0.1,
        },
    },
    {
        "car": dict(_CAR),
        "poles": dict(_POLES),
        "road": {"kind": "bump", "height": 0.05, "start": 0.1, "length": 0.2},
        "simulation": {"schemes": ["lumped"], "T": 0.4, "save_dt": 2e-3},
        "extended": {"spread": 0.0},
    },
]
# An error about one key may be reported through a key it constrains (and that one names it).
SIM_RELATED = {
    "T": {"save_dt", "dt", "road"},
    "save_dt": {"dt", "T"},
    "dt": {"save_dt"},
    "m": {"wo", "zo"},
    "spread": {"extended"},
    **{k: {"LQRWeights", "KalmanNoise"} for k in _CAR},
    "schemes": {"skyhook", "lqr", "kalman"},
    "duration": {"T"},
}


def check_sim_config(data: dict[str, Any], names: set[str]) -> None:
    cfg = expect_value_error_naming(lambda: config_mod.parse_config(data), names, SIM_RELATED)
    if cfg is None:
        return
    _finite_tree((cfg.car, cfg.nominal, cfg.poles), "car / nominal / poles")
    _finite_tree(cfg.baselines, "baselines")
    _finite_tree(cfg.extended, "extended")
    assert math.isfinite(cfg.T) and cfg.T > 0
    # the rollout's grid is validated with the config (its errors name simulation.*), not later
    _steps(cfg.T, cfg.save_dt, cfg.dt)
    road = cfg.road()
    _finite_tree(road.evaluate(np.linspace(0.0, min(cfg.T, 1.0), 7)), "road")


@st.composite
def sim_configs(draw):
    return draw(mutated(draw(st.sampled_from(SIM_BASES))))


@both(sim_configs(), ci_scale=3)
def _sim_config(case):
    check_sim_config(*case)


test_simulate_config, test_simulate_config_long = _sim_config


def test_simulate_bases_are_valid():
    for base in SIM_BASES:
        check_sim_config(copy.deepcopy(base), set())
        assert config_mod.parse_config(copy.deepcopy(base)).T == base["simulation"]["T"]


# ---------------------------------------------------------------------------
# Tune configs

_TUNE_BASE = {
    "meta": {"description": "fuzz"},
    "car": dict(_CAR),
    "poles": dict(_POLES),
    "tuning": {
        "scheme": "model",
        "steps": 3,
        "batch_size": 2,
        "seed": 0,
        "T": 1.0,
        "dt": 1e-3,
        "m": 4,
        "validate_every": 1,
        "checkpoint_every": 1,
        "free": ["wc", "zc", "wo", "zo", "po"],
        "gradient": "reverse",
        "road_interp": "linear",
        "bounds": {"wc": [2.0, 40.0], "zc": [0.3, 2.0], "wo": [30.0, 1000.0], "zo": [0.7, 30.0], "po": [30.0, 1000.0]},
    },
    "optimizer": {
        "name": "adam",
        "learning_rate": 0.1,
        "schedule": "cosine",
        "decay_rate": 0.5,
        "warmup_steps": 1,
        "clip_norm": 1.0,
    },
    "objective": {
        "weights": {"wk_rms_acc": 1.0, "rms_tyre": 1.0},
        "t_start": 0.5,
        "rattle_space": 0.12,
        "force_limit": 3000.0,
        "penalty_force": 1000.0,
        "penalty_rattle": 1000.0,
        "penalty_lift_off": 100.0,
        "stability_margin": 1.0,
        "stability_weight": 1000.0,
        "divergence_penalty": 100.0,
        "power_scale": 1000.0,
    },
    "scenarios": {
        "roads": [
            {"kind": "paper"},
            {"kind": "iso8608", "classes": ["B", "C"], "speeds": [10.0, 20.0]},
            {"kind": "bump", "heights": [0.05, -0.05], "lengths": [0.2], "start": 0.2},
        ],
        "perturb": {
            "ms": {"dist": "uniform", "low": 180.0, "high": 260.0},
            "kt": {"dist": "lognormal", "median": 184000.0, "sigma": 0.1},
            "cs": {"dist": "truncnormal", "mean": 1200.0, "std": 100.0, "low": 900.0, "high": 1500.0},
            "kns": {"dist": "fixed", "value": 2000.0},
        },
    },
    "validation": {"size": 2, "seed": 1, "roads": [{"kind": "paper"}]},
}
_TUNE_DIGITAL = copy.deepcopy(_TUNE_BASE) | {
    "digital": {
        "Ts": 1e-3,
        "method": "zoh",
        "delay": False,
        "noise_rms_zs": 1e-4,
        "noise_rms_zu": 1e-4,
        "quant_step": 1e-5,
        "umax": 3000.0,
        "actuator_hz": 20.0,
        "bias_zs": 0.0,
        "bias_zu": 0.0,
        "seed": 7,
    },
}
_TUNE_DIGITAL["poles"] = {"wc": 11.0, "zc": 1.2, "wo": 33.0, "zo": 1.9, "po": 160.0}
_TUNE_EXT = copy.deepcopy(_TUNE_BASE)
_TUNE_EXT["tuning"] |= {"structure": "extended", "free": ["wc1", "kappa", "w_xi"], "bounds": {"kappa": [0.1, 1.5]}}
_TUNE_EXT["extended"] = {"kappa": 0.8, "lowpass": True, "w_xi": 50.0}
_TUNE_LQG = copy.deepcopy(_TUNE_BASE)
del _TUNE_LQG["poles"]
_TUNE_LQG["tuning"] |= {"scheme": "lqg", "free": ["weights.q_tyre", "weights.r_force"], "bounds": {}}
_TUNE_LQG["lqr"] = {"q_acc": 1.0, "q_tyre": 0.3, "q_travel": 0.3, "r_force": 0.01}
_TUNE_LQG["kalman"] = {"w_road": 1.0106e-3, "v_zs": 1e-11, "v_zu": 1e-11}
_TUNE_SKY = copy.deepcopy(_TUNE_BASE)
del _TUNE_SKY["poles"]
_TUNE_SKY["tuning"] |= {"scheme": "skyhook_semi", "free": ["c_sky"], "bounds": {"c_sky": [100.0, 10000.0]}}
_TUNE_SKY["skyhook"] = {"c_sky": 3000.0}
TUNE_BASES = [_TUNE_BASE, _TUNE_DIGITAL, _TUNE_EXT, _TUNE_LQG, _TUNE_SKY]
TUNE_RELATED = {
    "T": {"dt", "t_start"},
    "dt": {"Ts", "rate_hz"},
    "t_start": {"T"},
    "m": {"wo", "zo"},
    "structure": {"extended", "poles", "digital", "free", "bounds"},
    "scheme": {"structure", "extended", "poles", "digital", "skyhook", "lqr", "kalman", "free", "bounds"},
    "free": {"bounds"},
    **{k: {"LQRWeights", "KalmanNoise", "bounds"} for k in _CAR},
    **{k: {"bounds", "free"} for k in (*_POLES, "kappa", "w_xi", "c_sky", "q_tyre", "r_force", "extended")},
    "lowpass": {"free", "bounds"},
    "seed": {"key"},
    "noise_rms_zs": {"key", "seed"},
    "noise_rms_zu": {"key", "seed"},
    "poles": {"extended"},
    "rate_hz": {"Ts"},
    "Ts": {"rate_hz"},
    **{k: {"perturb"} for k in ("low", "high", "mean", "std", "median", "sigma", "value")},
}


def check_tune_config(data: dict[str, Any], names: set[str]) -> None:
    cfg = expect_value_error_naming(lambda: tune.parse_tune_config(data), names, TUNE_RELATED)
    if cfg is None:
        return
    _finite_tree((cfg.car, cfg.nominal, cfg.poles), "car / nominal / params")
    if cfg.digital is not None:  # (umax = inf is allowed: no saturation)
        d = cfg.digital
        _finite_tree([d.Ts, d.noise_rms_zs, d.noise_rms_zu, d.quant_step, d.bias_zs, d.bias_zu], "digital")
    assert math.isfinite(cfg.T) and math.isfinite(cfg.dt) and 0 < cfg.dt <= cfg.T
    for _, lo, hi in cfg.bounds:
        assert math.isfinite(lo) and math.isfinite(hi) and lo < hi
    assert math.isfinite(cfg.optimizer.learning_rate) and math.isfinite(cfg.optimizer.clip_norm)
    _finite_tree(cfg.objective.weights, "objective.weights")
    for f in ("penalty_force", "stability_margin", "stability_weight", "divergence_penalty"):
        assert math.isfinite(float(getattr(cfg.objective, f))), f
    # a short draw of both scenario sets: finite plants and roads
    for spec in (cfg.scenarios, cfg.validation):
        b = scenarios.draw(spec, cfg.car, jax.random.PRNGKey(0), 2, 0.05, cfg.dt)
        _finite_tree((b.cars, b.zr), "scenarios")


@st.composite
def tune_configs(draw):
    return draw(mutated(draw(st.sampled_from(TUNE_BASES))))


@both(tune_configs(), ci_scale=3)
def _tune_config(case):
    check_tune_config(*case)


test_tune_config, test_tune_config_long = _tune_config


def test_tune_bases_are_valid():
    for base in TUNE_BASES:
        check_tune_config(copy.deepcopy(base), set())


# ---------------------------------------------------------------------------
# Sweep configs

_SWEEP_MC = {
    "meta": {"description": "fuzz"},
    "car": dict(_CAR),
    "nominal": {"ms": 216.75},
    "sweep": {
        "kind": "montecarlo",
        "n": 8,
        "seed": 0,
        "chunk_size": 4,
        "T": 1.0,
        "dt": 1e-3,
        "m": 4,
        "t_start": 0.5,
        "flat_mass": "nominal",
        "rattle_space": 0.12,
        "force_limit": 3000.0,
        "perturb": {
            "ms": {"dist": "uniform", "low": 150.0, "high": 400.0},
            "nominal.kt": {"dist": "truncnormal", "mean": 184000.0, "std": 1e4, "low": 1e5, "high": 3e5},
            "nominal.cns": {"dist": "fixed", "value": 100.0},
            "poles.wo": {"dist": "lognormal", "median": 300.0, "sigma": 0.1},
        },
    },
    "roads": [{"kind": "iso8608", "road_class": "C", "speed": 20.0, "seed": 1, "name": "C20"}, {"kind": "paper"}],
    "designs": {"schemes": ["model", "lumped"], "passive": True, "poles": {"paper": "paper", "mine": dict(_POLES)}},
}
_SWEEP_GRID = copy.deepcopy(_SWEEP_MC)
del _SWEEP_GRID["sweep"]["perturb"], _SWEEP_GRID["sweep"]["n"]
_SWEEP_GRID["sweep"] |= {
    "kind": "grid",
    "grid": {"car.ms": {"low": 200.0, "high": 240.0, "num": 3, "log": True}, "poles.wo": {"values": [80.0, 120.0]}},
}
_SWEEP_GRID["designs"] |= {"tuned_file": "tuned_poles.json", "poles": {"t": "tuned", "r": "tuned:robust"}}
SWEEP_BASES = [_SWEEP_MC, _SWEEP_GRID]
SWEEP_RELATED = {
    "T": {"dt", "t_start"},
    "dt": {"T"},
    "kind": {"grid", "perturb", "n"},
    "name": {"roads"},
    "tuned_file": {"tuned"},
    "low": {"high", "perturb"},
    "high": {"low", "perturb"},
    "mean": {"perturb"},
    "std": {"perturb"},
    "median": {"perturb"},
    "sigma": {"perturb"},
    "value": {"perturb"},
    "values": {"grid"},
    "num": {"grid"},
    "log": {"grid"},
}


def check_sweep_config(data: dict[str, Any], names: set[str]) -> None:
    cfg = expect_value_error_naming(lambda: sweep.parse_sweep_config(data, REPO / "configs"), names, SWEEP_RELATED)
    if cfg is None:
        return
    _finite_tree((cfg.car, cfg.nominal), "car / nominal")
    assert math.isfinite(cfg.T) and 0 < cfg.dt <= cfg.T and 0 <= cfg.t_start < cfg.T
    for d in cfg.designs:
        assert all(math.isfinite(v) for _, v in d.poles), d
    if cfg.n <= 10_000:
        table = sweep.scenario_table(cfg)
        _finite_tree(table, "scenario table")


@st.composite
def sweep_configs(draw):
    return draw(mutated(draw(st.sampled_from(SWEEP_BASES))))


@both(sweep_configs(), ci_scale=2)
def _sweep_config(case):
    check_sweep_config(*case)


test_sweep_config, test_sweep_config_long = _sweep_config


def test_sweep_bases_are_valid():
    for base in SWEEP_BASES:
        check_sweep_config(copy.deepcopy(base), set())


# ---------------------------------------------------------------------------
# Python constructors

NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=1e-6, max_value=1e6),
    st.sampled_from(SPECIAL),
)
VALUES = st.one_of(
    NUMBERS,
    NUMBERS,
    NUMBERS,
    WRONG_TYPES,
    st.just(None),
    st.just(1 + 1j),
    st.just(np.array([])),
    st.lists(st.floats(min_value=0.1, max_value=10.0), min_size=2, max_size=3).map(np.array),
    st.just(np.float32(2.0)),
    st.just(np.array(3.0)),
    st.just(np.array(["a"])),
)


def _cons_case(cls, fields: dict[str, Any], keep: st.SearchStrategy | None = None):
    """Keyword arguments for ``cls``: valid values with one to all of them replaced by random ones."""

    @st.composite
    def case(draw):
        kw = dict(fields)
        chosen = draw(st.lists(st.sampled_from(sorted(kw)), min_size=1, max_size=len(kw), unique=True))
        for k in chosen:
            kw[k] = draw(VALUES)
        return kw, set(chosen)

    return case()


def check_constructor(make, kw: dict[str, Any], names: set[str]) -> Any:
    obj = expect_value_error_naming(lambda: make(**kw), names)
    if obj is not None:
        _finite_tree(obj, type(obj).__name__)
    return obj


_SIM_ROAD = roads.paper()


@both(st.tuples(_cons_case(q.QuarterCar, _CAR), _cons_case(q.Poles, _POLES)), ci_scale=2)
def _car_and_poles(case):
    (ckw, cnames), (pkw, pnames) = case
    car = check_constructor(q.QuarterCar, ckw, cnames)
    poles = check_constructor(q.Poles, pkw, pnames)
    if car is None or poles is None or np.ndim(car.ms) or any(np.ndim(x) for x in jax.tree.leaves((car, poles))):
        return
    # an accepted scalar car and poles: a short rollout stays finite (a diverging one is frozen, ok = False)
    tr = q.simulate(car, poles, _SIM_ROAD, scheme="model", T=0.01, save_dt=1e-3)
    _finite_tree(tr, "trajectory")


test_car_and_poles, test_car_and_poles_long = _car_and_poles

_EXT = dict(
    wc=[10.0, 12.0],
    zc=[0.7, 0.8],
    wo=[300.0] * 4,
    zo=[20.0] * 4,
    po=300.0,
    kappa=1.0,
    w_xi=100.0,
    lam_s=0.0,
    w_lo=6.0,
    lam_u=0.0,
    w_hi=300.0,
    lowpass=False,
    reference=False,
)


@both(_cons_case(Extended, _EXT))
def _extended(case):
    check_constructor(Extended, *case)


test_extended, test_extended_long = _extended


@both(st.tuples(st.sampled_from([0, 1, 2, 4, -1, 1.5, "4", None, True, 10**6]), st.booleans()))
def _extended_from_poles(case):
    m, lowpass = case
    check_constructor(lambda **kw: Extended.from_poles(q.Poles.paper(), m, **kw), {"lowpass": lowpass}, {"m"})


test_extended_from_poles, test_extended_from_poles_long = _extended_from_poles


@both(
    st.one_of(
        st.tuples(st.just(Skyhook), _cons_case(Skyhook, dict(c_sky=3000.0, c_ground=0.0))),
        st.tuples(st.just(LQRWeights), _cons_case(LQRWeights, dict(q_acc=1.0, q_tyre=0.3, q_travel=0.3, r_force=0.01))),
        st.tuples(
            st.just(KalmanNoise), _cons_case(KalmanNoise, dict(w_road=1e-3, v_zs=1e-11, v_zu=1e-11, w_force=0.0))
        ),
        st.tuples(st.just(LQG), _cons_case(LQG, dict(weights=LQRWeights.default(), noise=KalmanNoise.iso8608()))),
        st.tuples(
            st.just(KalmanNoise.iso8608),
            _cons_case(KalmanNoise.iso8608, dict(road_class="C", speed=20.0, position_rms=1e-4, sample_dt=1e-3)),
        ),
    ),
    ci_scale=2,
)
def _baselines(case):
    cls, (kw, names) = case
    names = names | ({"KalmanNoise"} if cls is KalmanNoise.iso8608 else set())
    obj = check_constructor(cls, kw, names | {"LQRWeights"} if cls is LQRWeights else names)
    if obj is not None and cls in (LQRWeights, KalmanNoise, KalmanNoise.iso8608, LQG):
        # the solvability check (what simulate and the configs run) raises ValueError or passes
        scheme = "lqr" if isinstance(obj, LQRWeights) else "lqg"
        params = obj if scheme == "lqr" else obj if isinstance(obj, LQG) else LQG(LQRWeights.default(), obj)
        expect_value_error_naming(
            lambda: q.baselines.check_baseline(scheme, params, q.QuarterCar.paper()), {"LQRWeights", "KalmanNoise"}
        )


test_baselines, test_baselines_long = _baselines

_DIG = dict(
    Ts=1e-3,
    method="zoh",
    delay=False,
    noise_rms_zs=1e-4,
    noise_rms_zu=0.0,
    quant_step=1e-5,
    umax=3000.0,
    actuator_hz=20.0,
    bias_zs=0.0,
    bias_zu=0.0,
    key=jax.random.PRNGKey(0),
)


@both(_cons_case(Digital, _DIG), ci_scale=2)
def _digital(case):
    kw, names = case
    names = names | ({"key"} if names & {"noise_rms_zs", "noise_rms_zu", "key"} else set())
    dig = expect_value_error_naming(lambda: Digital(**kw), names)
    if dig is not None:
        _finite_tree([dig.Ts, dig.noise_rms_zs, dig.noise_rms_zu, dig.quant_step, dig.bias_zs, dig.bias_zu], "Digital")


test_digital, test_digital_long = _digital


@both(st.sampled_from([1e3, 0.0, -1.0, NAN, INF, "1000", None, [1e3], 5e-324, 1e300]))
def _digital_at_rate(rate):
    dig = expect_value_error_naming(lambda: Digital.at_rate(rate), {"rate"})
    if dig is not None:
        assert math.isfinite(dig.Ts) and dig.Ts > 0


test_digital_at_rate, test_digital_at_rate_long = _digital_at_rate

# Roads: sampled roads with NaN / inf, unsorted or repeated times, mismatched shapes, 0-d, empty.
_TIMES = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=6).map(np.array),
    st.lists(st.floats(min_value=0.0, max_value=100.0), min_size=2, max_size=6).map(np.array),
    st.lists(st.floats(min_value=0.0, max_value=100.0), min_size=2, max_size=6).map(lambda x: np.array(sorted(x))),
    st.integers(2, 6).map(lambda n: np.arange(n) * 0.1),
    st.integers(2, 6).map(lambda n: np.arange(n, dtype=float) * 5e-324),
    st.just(np.array(1.0)),
    st.just(np.array([])),
    st.just(np.zeros((2, 3))),
    st.just(np.array([0.0, 0.5, 0.5, 1.0])),
    st.just(np.array([0.0, 1.0, 1e308])),
    st.just([0.0, 0.5, 1.0]),
    WRONG_TYPES,
    st.just(None),
)
_HEIGHTS = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=6).map(np.array),
    st.lists(st.floats(min_value=-1.0, max_value=1.0), min_size=2, max_size=6).map(np.array),
    st.just(np.array(0.0)),
    st.just(np.array([0.0, 1e308, -1e308])),
    st.just([0.0, 0.1, 0.0]),
    WRONG_TYPES,
    st.just(None),
)


@both(st.tuples(_TIMES, _HEIGHTS), ci_scale=3)
def _from_samples(case):
    t, z = case
    road = expect_value_error_naming(lambda: roads.from_samples(t, z), {"road t", "road zr"})
    if road is not None:
        tt = np.asarray(road.t)
        if tt.ndim == 1:
            _finite_tree(road.evaluate(np.linspace(tt[0], tt[-1], 9)), "sampled road")


test_from_samples, test_from_samples_long = _from_samples

_ISO = dict(road_class="C", speed=20.0, duration=1.0, dt=1e-3, waviness=2.0, n_min=0.011, n_max=2.83, fade_in=0.5)


@both(_cons_case(roads.iso8608, _ISO), ci_scale=2)
def _iso8608(case):
    kw, names = case
    names = {"iso8608 " + n if n != "road_class" else n for n in names}
    road = expect_value_error_naming(lambda: roads.iso8608(jax.random.PRNGKey(0), **kw), names)
    if road is not None:
        _finite_tree(road, "iso8608 road")


test_iso8608, test_iso8608_long = _iso8608


@both(
    st.one_of(
        st.tuples(st.just(roads.sine), _cons_case(roads.sine, dict(amplitude=0.01, frequency=1.0, phase=0.0))),
        st.tuples(st.just(roads.bump), _cons_case(roads.bump, dict(height=0.05, start=1.0, length=0.2))),
        st.tuples(st.just(roads.paper), _cons_case(roads.paper, dict(scale=1.0))),
    ),
)
def _analytic_roads(case):
    make, (kw, names) = case
    prefix = {roads.sine: "sine ", roads.bump: "bump ", roads.paper: "paper "}[make]
    road = expect_value_error_naming(lambda: make(**kw), {prefix + n for n in names})
    if road is not None and all(np.ndim(x) == 0 for x in jax.tree.leaves(road)):  # (array fields: a batch)
        _finite_tree(road.evaluate(np.linspace(0.0, 2.0, 11)), "road")


test_analytic_roads, test_analytic_roads_long = _analytic_roads

# Scenario specs (the [scenarios] table of tune configs, parsed on its own)
_SPEC = _TUNE_BASE["scenarios"]


@both(mutated(_SPEC))
def _scenario_spec(case):
    table, names = case
    spec = expect_value_error_naming(
        lambda: scenarios.ScenarioSpec.parse("scenarios", table, q.QuarterCar.paper()),
        names,
        {"value": {"perturb"}, "low": {"high"}, "high": {"low"}},
    )
    if spec is not None:
        b = scenarios.draw(spec, q.QuarterCar.paper(), jax.random.PRNGKey(1), 3, 0.05)
        _finite_tree((b.cars, b.zr), "scenarios")


test_scenario_spec, test_scenario_spec_long = _scenario_spec


# ---------------------------------------------------------------------------
# The command line


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, datetime.date):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(data: dict[str, Any]) -> str | None:
    """A TOML text of ``data`` (every table inline), or None if it does not read back as ``data``."""
    text = "\n".join(f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in data.items()) + "\n"
    try:
        back = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return None
    ok = json.dumps(back, default=str, sort_keys=True) == json.dumps(data, default=str, sort_keys=True)
    return text if ok else None


_CLI_PARSERS = {
    "simulate": lambda d: config_mod.parse_config(d),
    "tune": lambda d: tune.parse_tune_config(d),
    "sweep": lambda d: sweep.parse_sweep_config(d, REPO / "configs"),
}


@st.composite
def cli_cases(draw):
    verb = draw(st.sampled_from(sorted(_CLI_PARSERS)))
    bases = {"simulate": SIM_BASES, "tune": TUNE_BASES, "sweep": SWEEP_BASES}[verb]
    data, _ = draw(mutated(draw(st.sampled_from(bases))))
    return verb, data, draw(st.booleans())


def check_cli(verb: str, data: dict[str, Any], existing_out: bool, tmp: Path, capsys) -> None:
    text = to_toml(data)
    if text is None:
        return
    try:
        _CLI_PARSERS[verb](tomllib.loads(text))
    except ValueError as e:
        expected = str(e)
    else:
        return  # accepted: the CLI would run the study (the parse itself is fuzzed above)
    cfg = tmp / "cfg.toml"
    cfg.write_text(text)
    if verb == "sweep":  # designs.tuned_file is found next to the config
        (tmp / "tuned_poles.json").write_text((REPO / "configs" / "tuned_poles.json").read_text())
    out = tmp / "out"
    if existing_out:
        out.mkdir()
        (out / "notes.txt").write_text("mine\n")
    before = sorted(p.name for p in tmp.iterdir())
    capsys.readouterr()
    code = main([verb, "--config", str(cfg), "--out", str(out)])
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert code == 2, (code, err)
    assert err.startswith("qcar-jax: error: ") and "\n" not in err, err
    assert err == f"qcar-jax: error: {expected}"
    assert sorted(p.name for p in tmp.iterdir()) == before  # nothing created beside the config
    if existing_out:
        assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
        assert (out / "notes.txt").read_text() == "mine\n"


def _cli_prop(case, tmp_path_factory, capsys):
    verb, data, existing = case
    check_cli(verb, data, existing, tmp_path_factory.mktemp("cli"), capsys)


@settings(CI, max_examples=CI.max_examples * 2)
@given(cli_cases())
def test_cli(tmp_path_factory, capsys, case):
    _cli_prop(case, tmp_path_factory, capsys)


@pytest.mark.slow
@settings(LONG)
@given(cli_cases())
def test_cli_long(tmp_path_factory, capsys, case):
    _cli_prop(case, tmp_path_factory, capsys)


def test_toml_writer_round_trips():
    for base in SIM_BASES + TUNE_BASES + SWEEP_BASES:
        text = to_toml(base)
        assert text is not None and tomllib.loads(text) == base


# ---------------------------------------------------------------------------
# What the fuzzer found, kept as fixed regression cases (each used to pass unchecked or raise
# another exception type: TypeError, OverflowError, a hang, numpy's or JAX's own message).


def _sim_with(table: str, **changes: Any) -> dict[str, Any]:
    d = copy.deepcopy(SIM_BASES[0])
    d[table] |= changes
    return d


def _tune_with(table: str, **changes: Any) -> dict[str, Any]:
    d = copy.deepcopy(TUNE_BASES[0])
    d[table] = changes if not isinstance(d.get(table), dict) else d[table] | changes
    return d


_KEY = jax.random.PRNGKey(0)
FOUND = [
    (lambda: q.QuarterCar.paper().replace(ms="1"), r"QuarterCar\.ms = '1': must be a real number"),
    (lambda: q.QuarterCar.paper().replace(ks=None), r"QuarterCar\.ks = None: must be a real number"),
    (lambda: q.QuarterCar.paper().replace(kt=[1.0, 2.0]), r"QuarterCar\.kt = \[1\.0, 2\.0\]: must be a real number"),
    (lambda: q.QuarterCar.paper().replace(cs=True), r"QuarterCar\.cs = True: must be a real number"),
    (lambda: q.Poles.paper().replace(wo=1 + 1j), r"Poles\.wo = \(1\+1j\): must be a real number"),
    (lambda: Skyhook(np.array(["a"])), r"Skyhook\.c_sky = .*must be a real number"),
    (lambda: Digital(Ts=None), r"Digital\.Ts = None: must be a real number"),
    (lambda: Digital(Ts=1e-3, umax="x"), r"Digital\.umax = 'x'"),
    (lambda: Digital(Ts=1e-3, method=np.array([])), r"Digital\.method"),
    (lambda: Digital(Ts=1e-3, noise_rms_zs=1e-3, key=5), r"Digital\.key = 5"),
    (lambda: Digital.at_rate(5e-324), r"controller_rate = 4\.94066e-324 Hz: its period"),
    (lambda: roads.sine(0.01, 1.0, NAN), r"sine phase = nan"),
    (lambda: roads.paper("x"), r"paper scale = 'x'"),
    (lambda: roads.bump(None), r"bump height = None"),
    (lambda: roads.from_samples(None, None), r"road t = None"),
    (lambda: roads.from_samples([0.0, 1e-300], [0.0, 1e10]), r"road zr: the slope between two samples overflows"),
    (lambda: roads.iso8608(_KEY, "C", 20.0, 1e300), r"iso8608 dt = 0\.001 s: duration / dt = 1e\+303 samples"),
    (lambda: roads.iso8608(_KEY, "C", "20", 1.0), r"iso8608 speed = '20'"),
    (lambda: roads.iso8608(0, "C", 20.0, 1.0), r"iso8608 key = 0"),
    (lambda: roads.iso8608(_KEY, "C", 20.0, 1.0, waviness=1e300), r"iso8608 waviness = 1e\+300: the PSD"),
    (lambda: Extended.from_poles(q.Poles.paper(), 4, wc="ab"), r"Extended\.wc = ab: must be a vector"),
    (lambda: Extended.from_poles(q.Poles.paper(), 0), r"Extended\.from_poles: m = 0"),
    (lambda: Extended.from_poles(q.Poles.paper(), 10**6), r"Extended\.from_poles: m = 1000000"),  # took minutes
    (lambda: roads.from_samples([0.0, 5e-324], [0.0, 0.0]), r"road t: samples 4\.94066e-324 s apart"),  # NaN road
    (
        lambda: q.simulate(q.QuarterCar.paper(), q.Poles.paper(), roads.paper(), scheme="model", T=1e300),
        r"save_dt = 0\.001 s: T / save_dt = 1e\+303 points",
    ),
    (
        lambda: q.baselines.check_baseline(
            "lqg", LQG(LQRWeights.default(), KalmanNoise(1e300, 1e-11, 1e-11)), q.QuarterCar.paper()
        ),
        r"KalmanNoise: .*overflow",
    ),
    (  # a sensor noise 1e89 times below the other's: the filter's Riccati equation has no solution
        lambda: q.baselines.check_baseline(
            "lqg", LQG(LQRWeights.default(), KalmanNoise(1.0, 1e-100, 1e-11)), q.QuarterCar.paper()
        ),
        r"KalmanNoise: .*no stabilising solution.*KalmanNoise\.v_zs = 1e-100",
    ),
    (  # every weight deleted: the message named neither of them
        lambda: q.objective.Objective(weights={}),
        r"objective\.weights = \{\}: at least one weight must be positive \(weightable costs: .*wk_rms_acc",
    ),
    (  # a huge integer n_min: the message named only n_max
        lambda: roads.iso8608(jax.random.PRNGKey(0), "C", 20.0, 0.5, n_min=2**63),
        r"iso8608 n_min = 9\.22337e\+18, n_max = 2\.83 cycles/m: allowed only n_min < n_max",
    ),
    (  # a huge integer dt: OverflowError inside jax
        lambda: roads.iso8608(jax.random.PRNGKey(0), "C", 20.0, 0.5, dt=2**63),
        r"iso8608 dt = 9\.22337e\+18 s: allowed range is \(0, duration = 0\.5\] s",
    ),
    (  # speed * dt underflows: ZeroDivisionError
        lambda: roads.iso8608(jax.random.PRNGKey(0), "C", 5e-324, 0.5),
        r"iso8608 speed = 4\.94066e-324 m/s, dt = 0\.001 s: the spatial sample spacing",
    ),
    (  # a seed beyond uint64 / int64: OverflowError in PRNGKey
        lambda: config_mod.build_road({"kind": "iso8608", "seed": 2**63, "road_class": "C", "speed": 20.0}, 1.0),
        r"road\.seed = 9223372036854775808: must be an integer in \[0, 2\*\*63\)",
    ),
    (  # weights 6e14 apart: the message named no field
        lambda: q.baselines.check_baseline(
            "lqr", LQRWeights(q_acc=1.0, q_tyre=0.3, q_travel=5815626907524.0, r_force=0.01), q.QuarterCar.paper()
        ),
        r"LQRWeights: the LQR problem has no stabilising solution.*LQRWeights\.q_travel = 5\.81563e\+12",
    ),
    (  # position_rms^2 underflows to 0: the message named KalmanNoise.v_zs, not what was given
        lambda: KalmanNoise.iso8608("C", 20.0, position_rms=1e-170),
        r"KalmanNoise\.iso8608 position_rms = 1e-170.*must be positive and finite",
    ),
    (lambda: config_mod.parse_config(_sim_with("simulation", T=NAN)), r"simulation\.T = nan: must be a finite"),
    (lambda: config_mod.parse_config(_sim_with("simulation", save_dt=2)), r"simulation\.save_dt = 2 is out of range"),
    (lambda: config_mod.parse_config(_sim_with("simulation", dt=5e-324)), r"simulation\.dt = 4\.94066e-324 s"),
    (lambda: config_mod.parse_config(_sim_with("simulation", m=10**6)), r"simulation\.m = 1000000: allowed"),
    (lambda: config_mod.parse_config(_sim_with("road", kind=[])), r"road\.kind = \[\]"),
    (lambda: config_mod.parse_config(_sim_with("simulation") | {"extended": 1.0}), r"extended: must be a table"),
    (lambda: tune.parse_tune_config(_tune_with("tuning", dt=1e-312)), r"tuning\.dt = 1e-312"),
    (lambda: tune.parse_tune_config(_tune_with("validation") | {"validation": "x"}), r"validation: must be a table"),
    (lambda: scenarios.RoadOption.parse("r", {"kind": ["paper"]}), r"r\.kind = \['paper'\]"),
    (lambda: scenarios.Distribution.parse("p", {"dist": {}}), r"p\.dist = \{\}"),
    (
        lambda: scenarios.Distribution.parse("p", {"dist": "lognormal", "median": 300.0, "sigma": 100.0}),
        r"p\.sigma = 100",
    ),
    (lambda: scenarios.Distribution.parse("p", {"dist": "normal", "mean": 0.0, "std": 1e308}), r"p\.std = 1e\+308"),
    (
        lambda: scenarios.Distribution.parse("p", {"dist": "uniform", "low": -1e308, "high": 1e308}),
        r"p\.high = 1e\+308",
    ),
]


@pytest.mark.parametrize("make,match", FOUND, ids=[f"found{i}" for i in range(len(FOUND))])
def test_found_by_fuzzing(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_lognormal_perturbation_of_a_positive_field_is_accepted():
    # the messages recommend lognormal for positive fields, but its support was reported as [0, inf)
    spec = scenarios.ScenarioSpec.parse(
        "scenarios",
        {"roads": [{"kind": "paper"}], "perturb": {"kt": {"dist": "lognormal", "median": 1.8e5, "sigma": 0.1}}},
        q.QuarterCar.paper(),
    )
    assert spec.perturb[0][0] == "kt"
    d = copy.deepcopy(SWEEP_BASES[0])
    cfg = sweep.parse_sweep_config(d, REPO / "configs")
    assert ("poles.wo", "lognormal") in [(n, dist.kind) for n, dist in cfg.perturb]


def test_sweep_road_names_and_tuned_file():
    d = copy.deepcopy(SWEEP_BASES[0])
    d["roads"][0]["name"] = {}
    with pytest.raises(ValueError, match=r"roads\[0\]\.name = \{\}: must be a non-empty string"):
        sweep.parse_sweep_config(d, REPO / "configs")
    d = copy.deepcopy(SWEEP_BASES[1])
    with pytest.raises(ValueError, match=r"designs\.tuned_file = 'tuned_poles\.json': no such file"):
        sweep.parse_sweep_config(d, REPO)  # the config's folder holds no tuned_poles.json
    d["designs"]["tuned_file"] = 5
    with pytest.raises(ValueError, match=r"designs\.tuned_file = 5: must be a path"):
        sweep.parse_sweep_config(d, REPO / "configs")
