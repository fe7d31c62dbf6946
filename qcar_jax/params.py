"""Every controller's parameters as named scalars: for tuning, sweeps, files.

A *design* is a scheme plus its parameter pytree: :class:`~qcar_jax.Poles` or
:class:`~qcar_jax.extended.Extended` for the chapter's schemes, a baseline's
pytree (:mod:`qcar_jax.baselines`) otherwise. This module names its scalars
(``wc``; ``wc1``, ``wo3``, ``kappa``; ``q_tyre``; ``weights.q_acc`` for LQG),
rebuilds the pytree from (possibly traced) values, says which scalars are
tuned in log space (positive rates, damping ratios, weights) and which
linearly (kappa, lam_s, lam_u: zero and negative values are meaningful), and
writes / reads a design as JSON.
"""

from __future__ import annotations

import math
import re
from typing import Any

import jax
import jax.numpy as jnp

from .baselines import BASELINES, LQG, KalmanNoise, LQRWeights, Skyhook
from .controllers.fixed_order import FixedOrder
from .controllers.state_space import DiscreteStateSpace, StateSpace
from .extended import RANGES, Extended
from .model import Poles

__all__ = [
    "STRUCTURES",
    "structure_of",
    "flat_names",
    "flat_values",
    "from_flat",
    "linear_names",
    "is_linear",
    "default_bounds",
    "value_ceiling",
    "design_to_json",
    "design_from_json",
    "digital_from_json",
    "load_design_file",
]

STRUCTURES = ("poles", "extended", "baseline", "fixed_order")
_LINEAR = {k: (RANGES[k].low, RANGES[k].high) for k in ("kappa", "lam_s", "lam_u")}
# FixedOrder's scalars: log-rates, damping logits and gains, all unbounded and linear
_FIXED_ORDER = re.compile(r"^(log_rate\d+|log_wn\d+|zeta_logit\d+|B\d+_\d+|D\d+)$")


def structure_of(params: Any) -> str:
    """``"poles"``, ``"extended"``, ``"baseline"`` or ``"fixed_order"``."""
    if isinstance(params, Poles):
        return "poles"
    if isinstance(params, Extended):
        return "extended"
    if isinstance(params, FixedOrder):
        return "fixed_order"
    if isinstance(params, StateSpace):
        return "state_space"
    if isinstance(params, DiscreteStateSpace):
        return "discrete_state_space"
    if isinstance(params, (Skyhook, LQRWeights, LQG)):
        return "baseline"
    raise ValueError(f"controller parameters: unknown type {type(params).__name__}")


def _leaf_names(params: Any) -> list[str]:
    paths = jax.tree_util.tree_flatten_with_path(params)[0]
    return [".".join(str(getattr(k, "name", k)) for k in path) for path, _ in paths]


def flat_names(params: Any) -> tuple[str, ...]:
    """The scalars' names, in a fixed order."""
    if isinstance(params, (Extended, FixedOrder)):
        return params.flat_names()
    return tuple(_leaf_names(params))


def flat_values(params: Any) -> dict[str, float]:
    """``{name: value}`` (concrete parameters)."""
    if isinstance(params, (Extended, FixedOrder)):
        return params.flat_values()
    return {n: float(v) for n, v in zip(_leaf_names(params), jax.tree.leaves(params), strict=True)}


def from_flat(template: Any, values: dict[str, Any]) -> Any:
    """``template`` with the named scalars replaced (values may be traced; not validated)."""
    if isinstance(template, (Extended, FixedOrder)):
        return template.with_flat(values)
    names = _leaf_names(template)
    unknown = set(values) - set(names)
    if unknown:
        raise ValueError(f"parameter {sorted(unknown)[0]!r}: unknown (allowed: {', '.join(names)})")
    leaves = [values.get(n, v) for n, v in zip(names, jax.tree.leaves(template), strict=True)]
    return jax.tree.unflatten(jax.tree.structure(template), [jnp.asarray(x) for x in leaves])


def linear_names() -> tuple[str, ...]:
    """Scalars tuned on a linear scale (the rest are positive and tuned in log space)."""
    return tuple(_LINEAR)


def is_linear(name: str) -> bool:
    """Whether the scalar ``name`` is tuned on a linear scale (else it is positive, tuned in log space)."""
    return name in _LINEAR or bool(_FIXED_ORDER.match(name))


def value_ceiling(params: Any, name: str) -> float:
    """The largest value ``params``' constructor accepts for its scalar ``name`` (inf: no upper
    end): for the extended structure's log-space scalars, the top of their range in
    ``extended.RANGES`` (damping ratios <= 100, frequencies <= W_MAX). The tuner keeps log-space
    scalars at or below it, so a tuned design always loads back."""
    if isinstance(params, Extended):
        base = name.rstrip("0123456789")
        if base in RANGES and base not in _LINEAR:  # the linear ones are bounded by default_bounds
            return RANGES[base].high
    return math.inf


def default_bounds(name: str) -> tuple[float, float] | None:
    """Bounds applied when a linear scalar is tuned without explicit ones (its allowed range;
    FixedOrder's scalars are unbounded)."""
    if _FIXED_ORDER.match(name):
        return (-math.inf, math.inf)
    return _LINEAR.get(name)


def design_to_json(scheme: str, params: Any) -> dict[str, Any]:
    """A JSON-able description: scheme, structure, switches, values."""
    if isinstance(params, StateSpace | DiscreteStateSpace):  # matrices, not a flat list of tunable scalars
        return {"scheme": scheme, "structure": structure_of(params), "values": {}, "matrices": params.to_json()}
    d: dict[str, Any] = {"scheme": scheme, "structure": structure_of(params), "values": flat_values(params)}
    if isinstance(params, Extended):
        d.update(m=params.m, lowpass=params.lowpass, reference=params.reference)
    if isinstance(params, FixedOrder):
        d.update(n_real=params.n_real, n_pair=params.n_pair, measures=list(params.measures))
    return d


def design_from_json(d: dict[str, Any], where: str = "design") -> tuple[str, Any]:
    """``(scheme, params)`` from :func:`design_to_json`'s output (validated)."""
    from .closed_loop import check_scheme

    if not isinstance(d, dict) or "scheme" not in d or "values" not in d:
        raise ValueError(f"{where}: must be a table with scheme, structure and values")
    scheme = d["scheme"]
    try:
        check_scheme(scheme)
    except ValueError as e:
        raise ValueError(f"{where}.{e}") from None
    v = {k: float(x) for k, x in d["values"].items()}
    structure = d.get("structure", "baseline" if scheme in BASELINES else "poles")
    try:
        if structure == "poles":
            return scheme, Poles(**v)
        if structure == "extended":
            m = int(d.get("m", 4))
            vec = {
                name: [v.pop(f"{name}{i + 1}") for i in range(2 if name in ("wc", "zc") else m)]
                for name in ("wc", "zc", "wo", "zo")
            }
            return scheme, Extended(**vec, **v, lowpass=bool(d.get("lowpass")), reference=bool(d.get("reference")))
        if structure == "state_space":
            return scheme, StateSpace.from_json(d.get("matrices", {}), f"{where}.matrices")
        if structure == "discrete_state_space":
            return scheme, DiscreteStateSpace.from_json(d.get("matrices", {}), f"{where}.matrices")
        if structure == "fixed_order":
            meas = d.get("measures", ["zs", "zu"])
            if not isinstance(meas, list | tuple) or not all(isinstance(x, str) for x in meas):
                raise ValueError(f"{where}.measures = {meas!r}: allowed a list of signal names")
            fo = FixedOrder.zeros(int(d.get("n_real", 0)), int(d.get("n_pair", 0)), measures=tuple(meas))
            return scheme, fo.with_flat(v).replace()
        if structure == "baseline":
            if scheme == "lqg":
                w = {k.split(".", 1)[1]: x for k, x in v.items() if k.startswith("weights.")}
                n = {k.split(".", 1)[1]: x for k, x in v.items() if k.startswith("noise.")}
                return scheme, LQG(LQRWeights(**w), KalmanNoise(**n))
            if scheme == "lqr":
                return scheme, LQRWeights(**v)
            return scheme, Skyhook(**v)
    except (TypeError, KeyError) as e:
        raise ValueError(f"{where}.values: {e} (structure {structure!r}, scheme {scheme!r})") from None
    raise ValueError(f"{where}.structure = {structure!r}: allowed one of {', '.join(STRUCTURES)}")


def digital_from_json(d: dict[str, Any], where: str = "digital") -> Any:
    """A :class:`~qcar_jax.digital.Digital` from its keyword arguments, with ``"seed"`` for the
    noise key (the form of ``configs/buildable_design.json``)."""
    import jax as _jax

    from .sampling import Digital

    if not isinstance(d, dict):
        raise ValueError(f"{where}: must be a table of Digital's keyword arguments")
    kw = dict(d)
    seed = kw.pop("seed", None)
    if seed is not None:
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ValueError(f"{where}.seed = {seed!r}: allowed an integer")
        kw["key"] = _jax.random.PRNGKey(seed)
    try:
        return Digital(**kw)
    except TypeError as e:
        raise ValueError(f"{where}: {e}") from None
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def load_design_file(path: Any, name: str) -> tuple[Any, Any]:
    """``(controller, Digital)`` of entry ``name`` of a design file such as
    ``configs/buildable_design.json`` (``{name: {"design": ..., "digital": ...}}``):
    ``simulate(car, controller, road, T=..., digital=digital)`` runs it as built."""
    import json
    from pathlib import Path

    data = json.loads(Path(path).read_text())
    if name not in data:
        raise ValueError(f"{path}: no design {name!r}; allowed: {', '.join(data)}")
    entry = data[name]
    _, ctrl = design_from_json(entry.get("design"), f"{name}.design")
    return ctrl, digital_from_json(entry.get("digital"), f"{name}.digital")
