"""Gradient-based tuning of a controller's parameters with optax, over batches of scenarios.

The parameters are the chapter's five poles (``tuning.structure = "poles"``, the
default), the extended structure's roots, disturbance gain / low-pass and flat-output
reference (``structure = "extended"``, settings in an ``[extended]`` table, see
:mod:`qcar_jax.extended`), or a baseline's (``scheme = "lqr"``, ``"lqg"``,
``"skyhook"``, ``"skyhook_semi"``, from the ``[lqr]`` / ``[kalman]`` / ``[skyhook]``
tables): every scalar named by :mod:`qcar_jax.params`.

``qcar-jax tune --config configs/tune.toml --out DIR [--resume]``.

Each step draws a fresh mini-batch of scenarios (roads times plant
perturbations, :mod:`qcar_jax.scenarios`) from ``fold_in(seed, step)``,
computes the passive car's costs on it (the normaliser), the mean objective
(:mod:`qcar_jax.objective`) of the current poles and its gradient (reverse
mode through the checkpointed rollout), and proposes an optax update. The
update is then tried on the same batch: it is **rejected** (never applied,
reported in ``history.csv``) if the loss or the gradient is not finite, or if
the trial poles make more scenarios of the batch unstable (rollout diverged,
or linearised loop unstable: a slow instability can stay in bounds for the
whole horizon) than the current ones do; after a rejection the step is halved (and grows back by 2x per
accepted step, up to 1). A fixed validation set is evaluated every
``validate_every`` steps; the poles best on it are kept.

Parameters are optimised in log space: ``p = exp(theta)``, or with bounds
``[lo, hi]``, ``p = lo (hi / lo)^sigmoid(theta)``; the linear ones (kappa,
lam_s, lam_u) as ``p = lo + (hi - lo) sigmoid(theta)`` (bounds default to their
allowed range); frozen parameters keep their initial values. The run
directory holds the resolved config, ``history.csv``,
``best_poles.json``, ``checkpoint.npz`` (every ``checkpoint_every`` steps,
written atomically), ``summary.md`` / ``summary.json`` and plots; ``--resume``
continues from the checkpoint (from step 0 if the run was killed before its
first one) and ends exactly where an uninterrupted run with the same config
ends, bit for bit (tested with SIGKILLs at seeded random points).
"""

from __future__ import annotations

import csv
import dataclasses
import io as _io
import json
import math
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import schema
from .baselines import BASELINES
from .closed_loop import check_scheme
from .config import (
    _check_keys,
    _number,
    _parse_baselines,
    apply_overrides,
    parse_cars,
    parse_extended,
    parse_poles,
    read_toml,
)
from .costs import COST_NAMES, CostLimits
from .evaluate import batch_objective, limit_cycle_figures, passive_costs
from .gains import M_MAX
from .io import atomic_file, check_out, config_hash, open_run_dir, seal_run_dir, write_json, write_text
from .model import Poles, QuarterCar
from .objective import PENALTIES, WEIGHTABLE, Objective
from .params import default_bounds, design_to_json, flat_names, flat_values, from_flat, is_linear, value_ceiling
from .scenarios import Batch, ScenarioSpec, draw
from .simulate import MAX_STEPS

__all__ = ["TuneConfig", "parse_tune_config", "load_tune_config", "run_tune", "Params", "POLE_NAMES"]

POLE_NAMES = tuple(f.name for f in dataclasses.fields(Poles))
_CAR_FIELDS = tuple(f.name for f in dataclasses.fields(QuarterCar))
# Key sets, defaults and choices: the schema (qcar_jax/schema.py, docs/config_reference.md).
_OPTIMIZERS = schema.choices("optimizer", "name")
_SCHEDULES = schema.choices("optimizer", "schedule")
_SCHEMES = schema.choices("tuning", "scheme")

_OPT_KEYS = schema.table("optimizer").optional()
_OBJ_KEYS = set().union(*schema.keys("objective"))


# ---------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    name: str = "adam"
    learning_rate: float = 0.05
    schedule: str = "constant"
    decay_rate: float = 0.1  # exponential: lr * decay_rate^(step / steps)
    warmup_steps: int = 0
    clip_norm: float = 1.0  # global-norm clipping of the gradient (0: off)

    def build(self, steps: int) -> optax.GradientTransformation:
        lr: Any
        if self.schedule == "constant":
            lr = self.learning_rate
        elif self.schedule == "cosine":
            lr = optax.cosine_decay_schedule(self.learning_rate, max(steps, 1), alpha=0.05)
        else:
            lr = optax.exponential_decay(self.learning_rate, max(steps, 1), self.decay_rate)
        if self.warmup_steps > 0:
            lr = optax.join_schedules(
                [
                    optax.linear_schedule(0.0, self.learning_rate, self.warmup_steps),
                    lr if callable(lr) else (lambda s: lr),
                ],
                [self.warmup_steps],
            )
        opt = getattr(optax, self.name)(lr)
        return optax.chain(optax.clip_by_global_norm(self.clip_norm), opt) if self.clip_norm > 0 else opt


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A validated tuning configuration (see ``configs/tune.toml``)."""

    car: QuarterCar
    nominal: QuarterCar
    poles: Any  # the initial parameters: Poles, Extended or a baseline's pytree
    scheme: str
    free: tuple[str, ...]
    bounds: tuple[tuple[str, float, float], ...]
    steps: int
    batch_size: int
    seed: int
    T: float
    dt: float
    m: int
    validate_every: int
    checkpoint_every: int
    gradient: str
    optimizer: OptimizerConfig
    objective: Objective
    scenarios: ScenarioSpec
    validation: ScenarioSpec
    validation_size: int
    validation_seed: int
    raw: dict[str, Any]
    digital: Any = None  # a qcar_jax.digital.Digital: tune the sampled-data loop (the [digital] table)
    road_interp: str = "bspline"  # how road samples are joined ("linear": straight, biased; see roads.SampledRoad)

    def replace(self, **changes: Any) -> TuneConfig:
        return dataclasses.replace(self, **changes)


def _int(table: dict, key: str, where: str, low: int) -> int:
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ValueError(f"{where}.{key} = {v!r}: allowed: integer >= {low}")
    return v


def _num_or_default(table: dict, key: str, where: str) -> float:
    """``table[key]`` as a number, or the schema's default for ``where.key``."""
    return _number(table, key, where) if key in table else schema.default(where, key, "tune")


def _int_or_default(table: dict, key: str, where: str, low: int) -> int:
    """``table[key]`` as an integer >= ``low``, or the schema's default for ``where.key``."""
    return _int(table, key, where, low) if key in table else schema.default(where, key, "tune")


def parse_tune_config(data: dict[str, Any]) -> TuneConfig:
    """Validate a parsed TOML dictionary; errors name the key and the allowed values."""
    _check_keys(data, "config", *schema.keys("config", "tune"))
    car, nominal = parse_cars(data)
    tun = data["tuning"]
    _check_keys(tun, "tuning", *schema.keys("tuning"))
    scheme = tun["scheme"]
    if scheme not in _SCHEMES:
        raise ValueError(f"tuning.scheme = {scheme!r}: allowed one of {', '.join(_SCHEMES)}")
    check_scheme(scheme)
    steps = _int(tun, "steps", "tuning", 0)
    batch_size = _int(tun, "batch_size", "tuning", 1)
    seed = _int(tun, "seed", "tuning", 0)
    T = _num_or_default(tun, "T", "tuning")
    if T <= 0:
        raise ValueError(f"tuning.T = {T:g}: allowed range is (0, inf) s")
    dt = _num_or_default(tun, "dt", "tuning")
    if not 0 < dt <= T / 2 or not T / dt <= MAX_STEPS or abs(round(T / dt) * dt - T) > 1e-9 * T:
        raise ValueError(
            f"tuning.dt = {dt:g}: allowed: 0 < dt <= T / 2 with T a whole multiple of dt (at most 2**31 - 1 steps)"
        )
    m = _int_or_default(tun, "m", "tuning", 2)
    if m > M_MAX:
        raise ValueError(f"tuning.m = {m!r}: allowed: integer >= 2 (at most {M_MAX})")
    poles = _initial_params(data, scheme, m, nominal)
    names = flat_names(poles)
    free = tun.get("free", [n for n in names if not n.startswith("noise.")])
    if not isinstance(free, list) or not free:
        raise ValueError("tuning.free: must be a non-empty list of parameter names")
    init = flat_values(poles)
    for f in free:
        if f not in names:
            raise ValueError(f"tuning.free: unknown parameter {f!r} (allowed: {', '.join(names)})")
        if not is_linear(f) and not init[f] > 0:
            raise ValueError(
                f"tuning.free: {f} = {init[f]:g} is tuned in log space and must start > 0 "
                "(give it a positive initial value or leave it out of tuning.free)"
            )
    validate_every = _int_or_default(tun, "validate_every", "tuning", 1)
    checkpoint_every = _int_or_default(tun, "checkpoint_every", "tuning", 1)
    road_interp = tun.get("road_interp", schema.default("tuning", "road_interp"))
    if road_interp not in schema.choices("tuning", "road_interp"):
        raise ValueError(f"tuning.road_interp = {road_interp!r}: allowed one of linear, bspline")
    gradient = tun.get("gradient", schema.default("tuning", "gradient"))
    if gradient not in schema.choices("tuning", "gradient"):
        raise ValueError(f"tuning.gradient = {gradient!r}: allowed one of reverse, forward")
    bnd_t = tun.get("bounds", {})
    _check_keys(bnd_t, "tuning.bounds", set(), set(names))
    bounds = []
    for k, v in bnd_t.items():
        if not (
            isinstance(v, list)
            and len(v) == 2
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        ):
            raise ValueError(f"tuning.bounds.{k} = {v!r}: must be [low, high] numbers")
        lo, hi = float(v[0]), float(v[1])
        if is_linear(k):
            if not lo < hi:
                raise ValueError(f"tuning.bounds.{k} = {v!r}: need low < high")
        elif not 0 < lo < hi:
            raise ValueError(f"tuning.bounds.{k} = {v!r}: need 0 < low < high")
        p0 = init[k]
        if not lo < p0 < hi:
            raise ValueError(f"tuning.bounds.{k} = [{lo:g}, {hi:g}]: excludes the initial value {k} = {p0:g}")
        bounds.append((k, lo, hi))
    for k in free:  # linear parameters: bounded by their allowed range unless given
        if is_linear(k) and k not in bnd_t:
            lo, hi = default_bounds(k)
            if not lo < init[k] < hi:
                raise ValueError(
                    f"tuning.free: {k} = {init[k]:g} starts on the edge of its range [{lo:g}, {hi:g}]: "
                    f"give tuning.bounds.{k} or start inside"
                )
            bounds.append((k, lo, hi))

    opt_t = data.get("optimizer", {})
    _check_keys(opt_t, "optimizer", set(), _OPT_KEYS)
    name = opt_t.get("name", schema.default("optimizer", "name"))
    if name not in _OPTIMIZERS:
        raise ValueError(f"optimizer.name = {name!r}: allowed one of {', '.join(_OPTIMIZERS)}")
    schedule = opt_t.get("schedule", schema.default("optimizer", "schedule"))
    if schedule not in _SCHEDULES:
        raise ValueError(f"optimizer.schedule = {schedule!r}: allowed one of {', '.join(_SCHEDULES)}")
    lr = _num_or_default(opt_t, "learning_rate", "optimizer")
    if lr <= 0:
        raise ValueError(f"optimizer.learning_rate = {lr:g}: allowed range is (0, inf)")
    decay = _num_or_default(opt_t, "decay_rate", "optimizer")
    if not 0 < decay <= 1:
        raise ValueError(f"optimizer.decay_rate = {decay:g}: allowed range is (0, 1]")
    warm = _int_or_default(opt_t, "warmup_steps", "optimizer", 0)
    clip = _num_or_default(opt_t, "clip_norm", "optimizer")
    if clip < 0:
        raise ValueError(f"optimizer.clip_norm = {clip:g}: allowed range is [0, inf) (0: no clipping)")
    optimizer = OptimizerConfig(name, lr, schedule, decay, warm, clip)

    obj_t = data["objective"]
    _check_keys(obj_t, "objective", {"weights"}, _OBJ_KEYS - {"weights"})
    weights = obj_t["weights"]
    if not isinstance(weights, dict):
        raise ValueError("objective.weights: must be a table {cost = weight} of " + ", ".join(WEIGHTABLE))
    for k, v in weights.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"objective.weights.{k} = {v!r}: must be a number")
    lim_kw = {}
    for k in ("t_start", "rattle_space", "force_limit"):
        if k in obj_t:
            lim_kw[k] = _number(obj_t, k, "objective")
    try:
        limits = CostLimits(**lim_kw)
    except ValueError as e:
        raise ValueError(f"objective.{e}") from None
    if limits.t_start >= T:
        raise ValueError(f"objective.t_start = {limits.t_start:g}: must be below tuning.T = {T:g} s")
    obj_kw = {
        k: _number(obj_t, k, "objective")
        for k in _OBJ_KEYS - {"weights", "t_start", "rattle_space", "force_limit", "stability_measure"}
        if k in obj_t
    }
    if "stability_measure" in obj_t:
        if not isinstance(obj_t["stability_measure"], str):
            raise ValueError("objective.stability_measure: must be a string (smoothed or abscissa)")
        obj_kw["stability_measure"] = obj_t["stability_measure"]
    objective = Objective(weights=weights, limits=limits, **obj_kw)

    scenarios = ScenarioSpec.parse("scenarios", data["scenarios"], car)
    _check_keys(data.get("validation", {}), "validation", *schema.keys("validation"))
    val_t = dict(data.get("validation", {}))
    v_size = _int_or_default(val_t, "size", "validation", 1)
    v_seed = _int(val_t, "seed", "validation", 0) if "seed" in val_t else seed + 1_000_003
    v_spec = {k: val_t[k] for k in ("roads", "perturb") if k in val_t}
    validation = ScenarioSpec.parse("validation", {**_spec_table(data["scenarios"]), **v_spec}, car)
    return TuneConfig(
        car=car,
        nominal=nominal,
        poles=poles,
        scheme=scheme,
        free=tuple(free),
        bounds=tuple(bounds),
        steps=steps,
        batch_size=batch_size,
        seed=seed,
        T=T,
        dt=dt,
        m=m,
        validate_every=validate_every,
        checkpoint_every=checkpoint_every,
        gradient=gradient,
        optimizer=optimizer,
        objective=objective,
        scenarios=scenarios,
        validation=validation,
        validation_size=v_size,
        validation_seed=v_seed,
        raw=data,
        digital=parse_digital(data["digital"], dt) if "digital" in data else None,
        road_interp=road_interp,
    )


_FIXED_ORDER_KEYS = schema.table("fixed_order").optional()


def parse_fixed_order(table: dict[str, Any]) -> Any:
    """The ``[fixed_order]`` table: a :class:`~qcar_jax.controllers.FixedOrder` to start from.

    ``n_real`` / ``n_pair`` (default 1, 1): the order n = n_real + 2 n_pair; ``rate``, ``wn``
    [rad/s], ``zeta`` (0 < zeta < 1): the initial poles, one number for every mode or a list of one
    per mode (distinct poles: gradient steps cannot split a repeated one); ``measures`` (default ["zs", "zu"]):
    the p signals read; ``B`` (n x p list) and ``D`` (p numbers) the initial gains, in the
    controller's reference units (default zero: the passive car).
    """
    from .controllers import FixedOrder

    _check_keys(table, "fixed_order", set(), _FIXED_ORDER_KEYS)
    n_real = _int_or_default(table, "n_real", "fixed_order", 0)
    n_pair = _int_or_default(table, "n_pair", "fixed_order", 0)
    per_mode = {}  # rate, wn, zeta: one number for every mode, or a list of one per mode
    for k, count in (("rate", n_real), ("wn", n_pair), ("zeta", n_pair)):
        if k not in table:
            continue
        v = table[k]
        if isinstance(v, list):
            if len(v) != count:
                raise ValueError(f"fixed_order.{k} = {v!r}: a list needs {count} numbers (one per mode)")
            vals = [_number({k: x}, k, "fixed_order") for x in v]
        else:
            vals = [_number(table, k, "fixed_order")] * count
        for x in vals:
            if k in ("rate", "wn") and not x > 0:
                raise ValueError(f"fixed_order.{k} = {x:g}: allowed range is (0, inf) rad/s")
            if k == "zeta" and not 0 < x < 1:
                raise ValueError(f"fixed_order.zeta = {x:g}: allowed range is (0, 1)")
        per_mode[k] = vals
    kw = {}
    if "measures" in table:
        meas = table["measures"]
        if not isinstance(meas, list) or not meas or not all(isinstance(x, str) for x in meas):
            raise ValueError(f"fixed_order.measures = {meas!r}: allowed a non-empty list of signal names")
        kw["measures"] = tuple(meas)
    try:
        fo = FixedOrder.zeros(n_real, n_pair, **kw)
    except ValueError as e:
        raise ValueError(f"fixed_order: {e}") from None
    modes = {}
    if "rate" in per_mode:
        modes["log_rate"] = np.log(per_mode["rate"])
    if "wn" in per_mode:
        modes["log_wn"] = np.log(per_mode["wn"])
    if "zeta" in per_mode:
        z = np.asarray(per_mode["zeta"])
        modes["zeta_logit"] = np.log(z / (1 - z))
    if modes:
        fo = fo.replace(**modes)
    gains = {k: table[k] for k in ("B", "D") if k in table}
    return fo.replace(**gains) if gains else fo


def fixed_order_table(fo: Any) -> dict[str, Any]:
    """The ``[fixed_order]`` table of a :class:`~qcar_jax.controllers.FixedOrder` (the inverse of
    :func:`parse_fixed_order`: ``parse_fixed_order(fixed_order_table(fo))`` is ``fo`` to rounding)."""
    zeta = 1.0 / (1.0 + np.exp(-np.asarray(fo.zeta_logit, dtype=float)))
    return {
        "n_real": int(fo.n_real),
        "n_pair": int(fo.n_pair),
        "rate": np.exp(np.asarray(fo.log_rate, dtype=float)).tolist(),
        "wn": np.exp(np.asarray(fo.log_wn, dtype=float)).tolist(),
        "zeta": zeta.tolist(),
        "B": np.asarray(fo.B, dtype=float).tolist(),
        "D": np.asarray(fo.D, dtype=float).tolist(),
        "measures": list(fo.measures),
    }


def _initial_params(data: dict[str, Any], scheme: str, m: int, nominal: QuarterCar) -> Any:
    """The initial parameters: [poles] (+ [extended]) for the chapter's schemes, a baseline's tables else."""
    tun = data["tuning"]
    if scheme == "fixed_order":
        structure = tun.get("structure", "fixed_order")
        if structure != "fixed_order":
            raise ValueError(f"tuning.structure = {structure!r}: scheme fixed_order takes structure fixed_order")
        return parse_fixed_order(data.get("fixed_order", {}))
    if "fixed_order" in data:
        raise ValueError('fixed_order: only for tuning.scheme = "fixed_order"')
    structure = tun.get("structure", "baseline" if scheme in BASELINES else "poles")
    if scheme in BASELINES:
        if structure != "baseline":
            raise ValueError(f"tuning.structure = {structure!r}: a baseline scheme ({scheme!r}) takes no structure")
        if "extended" in data:
            raise ValueError('extended: only for tuning.structure = "extended" with scheme model or lumped')
        return _parse_baselines(data, [scheme], nominal, "tuning.scheme")[scheme]
    if structure not in ("poles", "extended"):
        raise ValueError(
            f"tuning.structure = {structure!r}: allowed one of poles, extended for scheme {scheme!r} "
            "(baseline: a baseline scheme's own; fixed_order: scheme fixed_order)"
        )
    if "poles" not in data:
        raise ValueError("poles: missing table (the initial poles of the chapter's design)")
    poles = parse_poles(data["poles"])
    if structure == "poles":
        if "extended" in data:
            raise ValueError('extended: given, but tuning.structure = "poles" (set structure = "extended")')
        return poles
    return parse_extended(data.get("extended", {}), poles, m)


_DIGITAL_KEYS = schema.table("digital").optional()


def parse_digital(t: dict[str, Any], dt: float, where: str = "digital", grid: str = "tuning.dt") -> Any:
    """A :class:`~qcar_jax.digital.Digital` from a ``[digital]`` table (``rate_hz`` or ``Ts``; the
    sample period must divide the tuning grid ``dt``; ``seed`` is required with noise)."""
    from .digital import Digital

    _check_keys(t, where, set(), _DIGITAL_KEYS)
    if ("rate_hz" in t) == ("Ts" in t):
        raise ValueError(f"{where}.rate_hz: give exactly one of rate_hz [Hz] or Ts [s]")
    kw: dict[str, Any] = {}
    for k in _DIGITAL_KEYS - {"rate_hz", "Ts", "method", "delay", "seed"}:
        if k in t:
            kw[k] = _number(t, k, where)
    if "method" in t:
        kw["method"] = t["method"]
    if "delay" in t:
        if not isinstance(t["delay"], bool):
            raise ValueError(f"{where}.delay = {t['delay']!r}: allowed true or false")
        kw["delay"] = t["delay"]
    if "seed" in t:
        kw["key"] = jax.random.PRNGKey(_int(t, "seed", where, 0))
    try:
        if "rate_hz" in t:
            rate = _number(t, "rate_hz", where)
            if rate <= 0:
                raise ValueError(f"{where}.rate_hz = {rate:g}: allowed range is (0, inf) Hz")
            dig = Digital(Ts=1.0 / rate, **kw)
        else:
            dig = Digital(Ts=_number(t, "Ts", where), **kw)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    k = round(dt / dig.Ts)
    if k < 1 or abs(k * dig.Ts - dt) > 1e-9 * dt:
        raise ValueError(f"{where}: Digital.Ts = {dig.Ts:g} s must divide {grid} = {dt:g} s")
    return dig


def _spec_table(t: dict[str, Any]) -> dict[str, Any]:
    return {k: t[k] for k in ("roads", "perturb") if k in t}


def load_tune_config(path: str | Path, overrides: dict[str, Any] | None = None) -> TuneConfig:
    """Read and validate a tuning TOML file; ``overrides`` = {"table.key": value} applied first."""
    return parse_tune_config(apply_overrides(read_toml(path), overrides))


# ---------------------------------------------------------------------------
# Parameterisation


@dataclasses.dataclass(frozen=True)
class Params:
    """Map between unconstrained ``theta`` and the parameters (see the module docstring)."""

    names: tuple[str, ...]
    lo: tuple[float, ...]  # lower bounds (log bounds for log-space names; -inf: unbounded)
    hi: tuple[float, ...]
    free: tuple[bool, ...]
    init: tuple[float, ...]  # initial values
    linear: tuple[bool, ...]  # tuned on a linear scale (else log)
    template: Any = dataclasses.field(compare=False)  # the initial parameter pytree
    ceiling: tuple[float, ...]  # largest value the structure accepts (inf: none; params.value_ceiling)

    @classmethod
    def from_config(cls, cfg: TuneConfig) -> Params:
        names = flat_names(cfg.poles)
        init = flat_values(cfg.poles)
        b = {k: (lo, hi) for k, lo, hi in cfg.bounds}
        linear = tuple(is_linear(k) for k in names)

        def tr(x: float, lin: bool) -> float:  # bounds live in theta's scale: linear or log
            return x if lin else math.log(x)

        lo = tuple(tr(b[k][0], lin) if k in b else -math.inf for k, lin in zip(names, linear, strict=True))
        hi = tuple(tr(b[k][1], lin) if k in b else math.inf for k, lin in zip(names, linear, strict=True))
        ceiling = tuple(value_ceiling(cfg.poles, k) for k in names)
        free = tuple(k in cfg.free for k in names)
        return cls(names, lo, hi, free, tuple(init[k] for k in names), linear, cfg.poles, ceiling)

    def theta0(self) -> np.ndarray:
        th = []
        for p, lo, hi, lin, free in zip(self.init, self.lo, self.hi, self.linear, self.free, strict=True):
            if not free:
                th.append(0.0)
                continue
            lp = p if lin else math.log(p)
            if math.isfinite(lo):
                s = (lp - lo) / (hi - lo)
                th.append(math.log(s / (1 - s)))
            else:
                th.append(lp)
        return np.array(th)

    def values(self, theta: jax.Array) -> jax.Array:
        """The parameter values (n,) of ``theta``."""
        lo, hi = jnp.asarray(self.lo), jnp.asarray(self.hi)
        bounded = jnp.isfinite(lo)
        lo_s, hi_s = jnp.where(bounded, lo, 0.0), jnp.where(bounded, hi, 1.0)
        x = jnp.where(bounded, lo_s + (hi_s - lo_s) * jax.nn.sigmoid(theta), theta)
        p = jnp.where(jnp.asarray(self.linear), x, jnp.exp(x))
        if any(math.isfinite(c) for c in self.ceiling):
            # e.g. Extended's zo <= 100: beyond it the tuned design would not load back
            p = jnp.minimum(p, jnp.asarray(self.ceiling))
        return jnp.where(jnp.asarray(self.free), p, jnp.asarray(self.init))

    def poles(self, theta: jax.Array) -> Any:
        """The parameter pytree (Poles, Extended or a baseline's) of ``theta``."""
        p = self.values(theta)
        return from_flat(self.template, {k: p[i] for i, k in enumerate(self.names)})

    def mask(self) -> np.ndarray:
        return np.asarray(self.free, dtype=float)


# ---------------------------------------------------------------------------
# The run


def resolved_config(cfg: TuneConfig) -> dict[str, Any]:
    """Every setting of ``cfg`` with the defaults filled in (JSON-able)."""

    def conv(x: Any) -> Any:
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, (tuple, list)):
            return [conv(v) for v in x]
        if hasattr(x, "shape"):
            a = np.asarray(x)
            return a.tolist() if a.ndim else float(a)  # (a PRNG key is an array)
        return x

    d = conv(cfg)
    d.pop("raw")
    return d


def _summaries(out: dict) -> dict[str, float]:
    """Batch means of the objective and its terms (host floats)."""
    row = {"loss": float(jnp.mean(out["total"]))}
    for k, v in out["ratios"].items():
        row[f"ratio_{k}"] = float(jnp.mean(v))
    for k in PENALTIES:
        row[f"pen_{k}"] = float(jnp.mean(out["penalties"][k]))
    stable = np.asarray(out["costs"]["stable"]) > 0.5
    row["diverged"] = int(np.sum(~stable))
    for k in COST_NAMES:  # means over the rollouts that did not diverge
        row[f"cost_{k}"] = float(np.mean(np.asarray(out["costs"][k])[stable])) if stable.any() else math.nan
    row["alpha_max"] = float(jnp.max(out["alpha"]))
    row.update(limit_cycle_figures(out))
    return row


def _n_unstable(out: dict) -> int:
    """Scenarios whose rollout diverged or whose linearised loop is unstable (a slow
    instability may stay inside the bounds for the whole horizon)."""
    bad = (np.asarray(out["costs"]["stable"]) < 0.5) | (np.asarray(out["alpha"]) >= 0)
    return int(np.sum(bad))


class Tuner:
    """The jitted pieces of a tuning run for one config (shapes fixed: no retracing).

    ``Tuner(cfg)`` builds (and so compiles, on first use) its own programs; :meth:`for_config`
    returns the one already built for an equal config, so a run repeated or resumed in the same
    process (a notebook; ``run_tune(..., resume=True)`` after an interrupt) compiles nothing again."""

    _built: OrderedDict[str, Tuner] = OrderedDict()  # the last few, by config (for_config)
    KEEP = 2

    @classmethod
    def for_config(cls, cfg: TuneConfig, checkpoint: bool = True) -> Tuner:
        """The Tuner of an equal config built earlier in this process (the last ``KEEP``), or a new one.

        Equal: every resolved setting (:func:`resolved_config`), the parameter structure's type
        and ``checkpoint``; anything else builds afresh."""
        types = type(cfg.poles).__qualname__, type(cfg.digital).__qualname__
        key = config_hash([resolved_config(cfg), *types, checkpoint])  # the hash --resume checks
        tuner = cls._built.pop(key, None) or cls(cfg, checkpoint)
        cls._built[key] = tuner
        while len(cls._built) > cls.KEEP:
            cls._built.popitem(last=False)
        return tuner

    def __init__(self, cfg: TuneConfig, checkpoint: bool = True):
        """``checkpoint``: the rollouts' chunked checkpointing for reverse mode (the benchmark turns it off)."""
        self.cfg = cfg
        self.params = Params.from_config(cfg)
        self.opt = cfg.optimizer.build(cfg.steps)
        self.mask = jnp.asarray(self.params.mask())
        kw = dict(scheme=cfg.scheme, objective=cfg.objective, m=cfg.m, digital=cfg.digital, checkpoint=checkpoint)

        # Only arrays cross the jit boundary (a Batch's labels are static and
        # differ from batch to batch: passing it would recompile every step).
        def loss_fn(theta, cars, zr, passive):
            batch = Batch(
                cars=cars,
                zr=zr,
                road_id=jnp.zeros(zr.shape[0], int),
                dt=cfg.dt,
                labels=(),
                road_interp=cfg.road_interp,
            )
            out = batch_objective(self.params.poles(theta), batch, cfg.nominal, passive, **kw)
            return jnp.mean(out["total"]), out

        if cfg.gradient == "reverse":  # through the checkpointed scan (the default: faster, see benchmarks)
            self._value_and_grad = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
        else:  # forward mode: five tangents carried through the scan

            def fwd(theta, cars, zr, passive):
                def f(th):
                    loss, out = loss_fn(th, cars, zr, passive)
                    return loss, (loss, out)

                g, (loss, out) = jax.jacfwd(f, has_aux=True)(theta)
                return (loss, out), g

            self._value_and_grad = jax.jit(fwd)
        self._value = jax.jit(loss_fn)

        def update(theta, grads, opt_state, scale):
            updates, new_state = self.opt.update(grads * self.mask, opt_state, theta)
            return theta + scale * updates * self.mask, new_state

        self._update = jax.jit(update)

    def batch(self, step: int) -> tuple[Batch, dict]:
        key = jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), step)
        b = draw(
            self.cfg.scenarios, self.cfg.car, key, self.cfg.batch_size, self.cfg.T, self.cfg.dt, self.cfg.road_interp
        )
        return b, passive_costs(b, self.cfg.nominal, self.cfg.objective.limits.t_start, self.cfg.m)

    def validation_batch(self) -> tuple[Batch, dict]:
        key = jax.random.PRNGKey(self.cfg.validation_seed)
        b = draw(
            self.cfg.validation,
            self.cfg.car,
            key,
            self.cfg.validation_size,
            self.cfg.T,
            self.cfg.dt,
            self.cfg.road_interp,
        )
        return b, passive_costs(b, self.cfg.nominal, self.cfg.objective.limits.t_start, self.cfg.m)

    def value_and_grad(self, theta, batch, passive):
        (loss, out), g = self._value_and_grad(theta, batch.cars, batch.zr, passive)
        return loss, out, g

    def value(self, theta, batch, passive):
        return self._value(theta, batch.cars, batch.zr, passive)

    def guarded_step(self, theta, opt_state, scale, loss, out, g, value):
        """One optimiser step, tried before it is taken.

        ``loss, out, g``: value, per-scenario output and gradient at ``theta`` on a batch;
        ``value(trial) -> (loss, out)`` scores a trial point on the same batch. The step
        (scaled by ``scale``) is rejected if the gradient or the trial is not finite or if
        the trial makes more scenarios unstable; a rejection halves the scale, an accepted
        step doubles it back towards 1. Returns ``(theta, opt_state, scale, reason,
        grad_norm)``, ``reason`` "" for an accepted step, else "non-finite" / "unstable".
        """
        gnorm = float(jnp.linalg.norm(g * self.mask))
        reason = ""
        if not (np.isfinite(float(loss)) and np.isfinite(gnorm)):
            reason = "non-finite"
        else:
            trial, new_state = self._update(theta, g, opt_state, scale)
            t_loss, t_out = value(trial)
            if not np.isfinite(float(t_loss)) or not np.all(np.isfinite(np.asarray(trial))):
                reason = "non-finite"
            elif _n_unstable(t_out) > _n_unstable(out):
                reason = "unstable"
        if reason:
            return theta, opt_state, 0.5 * scale, reason, gnorm
        return trial, new_state, min(1.0, 2 * scale), "", gnorm


def _save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """One file, written to a temporary name and renamed (atomic)."""
    leaves = jax.tree.leaves(state["opt_state"])
    meta = {k: v for k, v in state.items() if k not in ("opt_state", "theta", "best_theta")}
    buf = _io.BytesIO()
    np.savez(
        buf,
        theta=np.asarray(state["theta"]),
        best_theta=np.asarray(state["best_theta"]),
        meta=np.array(json.dumps(meta)),
        **{f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)},
    )
    with atomic_file(path, "wb") as f:
        f.write(buf.getvalue())


def _load_checkpoint(path: Path, opt_state_like: Any) -> dict[str, Any]:
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        leaves_like, tdef = jax.tree.flatten(opt_state_like)
        leaves = [jnp.asarray(z[f"opt_{i}"]).astype(jnp.asarray(x).dtype) for i, x in enumerate(leaves_like)]
        state = dict(meta)
        state["opt_state"] = jax.tree.unflatten(tdef, leaves)
        state["theta"] = jnp.asarray(z["theta"])
        state["best_theta"] = jnp.asarray(z["best_theta"])
    return state


def _history_columns(cfg: TuneConfig) -> list[str]:
    cols = [
        "step",
        "loss",
        "val_loss",
        "accepted",
        "reason",
        "step_scale",
        "grad_norm",
        "step_time_s",
        "diverged",
        "alpha_max",
        "limit_cycles",
        "saturated",
    ]
    cols += [f"ratio_{k}" for k, _ in cfg.objective.weights] + [f"pen_{k}" for k in PENALTIES]
    cols += [f"cost_{k}" for k in COST_NAMES] + list(flat_names(cfg.poles))
    return cols


def _write_history(path: Path, cfg: TuneConfig, rows: list[dict[str, Any]]) -> None:
    cols = _history_columns(cfg)
    s = _io.StringIO()
    w = csv.DictWriter(s, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.10g}" if isinstance(v, float) else v) for k, v in r.items()})
    write_text(path, s.getvalue())


class Interrupted(Exception):
    """Raised by ``run_tune(stop_after=...)`` to simulate a killed run (tests)."""


def run_tune(
    cfg: TuneConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    report: bool = True,
) -> dict[str, Any]:
    """Run (or resume) a tuning run into ``out_dir``; returns the summary dictionary.

    ``out_dir`` must be absent or empty, or an earlier tuning run: continued with
    ``resume``, replaced with ``overwrite`` (only if it holds nothing but its own
    files); see :func:`qcar_jax.io.open_run_dir`.
    """
    out = Path(out_dir)
    ckpt = out / "checkpoint.npz"
    if resume and (not out.exists() or (out.is_dir() and not any(out.iterdir()))):
        resume = False  # killed before it wrote anything: start afresh
    check_out(out, "tune", resume=resume, overwrite=overwrite)  # --out is refused before anything else
    open_run_dir(
        out, cfg.raw, cfg.seed, resume, extra={"resolved": resolved_config(cfg)}, verb="tune", overwrite=overwrite
    )
    for p in out.glob(".checkpoint.*"):  # a temporary file of a checkpoint write that was killed
        p.unlink(missing_ok=True)

    t_call = time.perf_counter()
    tuner = Tuner.for_config(cfg)
    theta0 = jnp.asarray(tuner.params.theta0())
    val_batch, val_passive = tuner.validation_batch()
    if resume and ckpt.is_file():
        st = _load_checkpoint(ckpt, tuner.opt.init(theta0))
    else:
        st = dict(
            step=0,
            theta=theta0,
            opt_state=tuner.opt.init(theta0),
            best_theta=theta0,
            best_val=math.inf,
            best_step=-1,
            step_scale=1.0,
            rejected={"non-finite": 0, "unstable": 0},
            history=[],
        )
    history = st["history"]
    theta, opt_state = st["theta"], st["opt_state"]

    def validate(th) -> float:
        v, _ = tuner.value(th, val_batch, val_passive)
        return float(v)

    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    bar = tqdm(total=cfg.steps, initial=st["step"], desc=f"tune {cfg.scheme}", disable=not progress) if tqdm else None
    last_val = math.nan
    step = st["step"]
    while step < cfg.steps:
        t0 = time.perf_counter()
        batch, passive = tuner.batch(step)
        loss, outb, g = tuner.value_and_grad(theta, batch, passive)
        row = {"step": step, **_summaries(outb), **flat_values(tuner.params.poles(theta))}
        row["step_scale"] = st["step_scale"]
        theta, opt_state, st["step_scale"], reason, row["grad_norm"] = tuner.guarded_step(
            theta, opt_state, st["step_scale"], loss, outb, g, lambda th, b=batch, p=passive: tuner.value(th, b, p)
        )
        if reason:
            st["rejected"][reason] += 1
        row["accepted"] = int(not reason)
        row["reason"] = reason
        step += 1
        if step % cfg.validate_every == 0 or step == cfg.steps:
            last_val = validate(theta)
            row["val_loss"] = last_val
            if last_val < st["best_val"]:
                st["best_val"], st["best_theta"], st["best_step"] = last_val, theta, step
        row["step_time_s"] = time.perf_counter() - t0
        history.append(row)
        if bar is not None:
            bar.set_postfix(
                loss=f"{row['loss']:.4g}",
                val=f"{last_val:.4g}",
                t=f"{row['step_time_s']:.2f}s",
                rej=sum(st["rejected"].values()),
            )
            bar.update(1)
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            st.update(step=step, theta=theta, opt_state=opt_state, history=history)
            _save_checkpoint(ckpt, st)
            _write_history(out / "history.csv", cfg, history)
        if stop_after is not None and step >= stop_after:
            if bar is not None:
                bar.close()
            raise Interrupted(f"stopped after step {step}")
    if bar is not None:
        bar.close()

    # The initial poles are a candidate too: tuning never returns worse poles than it started from.
    init_val = validate(theta0)
    if init_val <= st["best_val"]:
        st["best_val"], st["best_theta"], st["best_step"] = init_val, theta0, 0
    best = tuner.params.poles(st["best_theta"])
    result = {
        "scheme": cfg.scheme,
        "initial_poles": flat_values(cfg.poles),
        "best_poles": flat_values(best),
        "best_step": st["best_step"],
        "best_val_loss": st["best_val"],
        "initial_val_loss": init_val,
        "rejected": st["rejected"],
        "steps": cfg.steps,
        "wall_s": time.perf_counter() - t_call,  # this call (a resumed run: since the resume)
    }
    write_json(
        out / "best_poles.json",
        {
            "scheme": cfg.scheme,
            "poles": flat_values(best),
            "design": design_to_json(cfg.scheme, best),
            "val_loss": st["best_val"],
            "step": st["best_step"],
        },
    )
    _write_history(out / "history.csv", cfg, history)
    if report:
        from .tune_report import write_report

        result.update(write_report(cfg, tuner, out, history, cfg.poles, best, val_batch, val_passive))
    write_json(out / "summary.json", result)
    seal_run_dir(out, "tune")
    return result
