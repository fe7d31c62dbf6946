"""The tuning objective: weighted costs normalised by the passive car, plus penalties.

For one scenario (a plant and a road), with passive costs ``c_p`` of the
same plant on the same road::

    J = sum_k w_k c_k / n_k                       (n_k = c_p,k for comfort, road
                                                   holding and travel; the force
                                                   limit for force costs;
                                                   power_scale for power)
      + p_force    h(softpeak(|u|) / force_limit - 1)
      + p_rattle   h(softpeak(|zs - zu|) / rattle_space - 1)
      + p_lift_off h(softpeak(-ratio) - 1)

(costs.soft_peak: a smooth max; h(e) = x^2 / (1 + x), x = max(0, e))
      + p_stab     s(sigma)                        (sigma: stability measure of the
                                                   loop linearised at rest)
      + divergence_penalty  if the rollout diverged

with s(sigma) = x^2 / (1 + x), x = max(0, sigma / margin + 1): zero when
sigma <= -``margin`` [1/s], quadratic just past it and linear far past it
(unstable designs reach sigma ~ 1e3-1e4, where a square would swamp every
other term). A diverged rollout contributes only the constant divergence
penalty (choose it above the worst objective of a stable design) and the
stability term, whose gradient leads back to the stable region: never NaN.

The measure sigma (``Objective.stability_measure``):

- ``"smoothed"`` (opt-in for now: with it, the shrunk robust-tuning test of tests/test_tune.py,
  50 steps from the paper's poles, ended at poles still unstable at some masses, max alpha +1.1):
  the smoothed spectral abscissa
  :func:`qcar_jax.stability.smoothed_abscissa` of the loop in Frobenius-balanced
  observer-error coordinates, with ``stability_eps`` (default 1e-6 1/s): the s at
  which integral ||exp((A - s I) t)||_F^2 dt = 1/eps. It is an upper bound of the
  spectral abscissa alpha (alpha + eps/2 <= sigma), so sigma <= -margin implies
  alpha <= -margin - eps/2: the penalty's margin means at least what it meant for
  alpha. It is larger than alpha where the loop is far from normal: at the chapter's
  design (fourfold roots, alpha = -7.07) sigma = -6.17; at the tuned designs of
  ``configs/tuned_poles.json`` (simple slowest roots) within about 0.02 of alpha.
  Unlike alpha it is smooth in the poles and well conditioned at repeated roots (a
  1e-12 change of the poles changes it by ~1e-11, alpha by up to 0.5 through the
  numerically split fourfold roots): derivative-free tuners cannot exploit it.
- ``"abscissa"`` (default): the spectral abscissa alpha itself (the behaviour before; its
  computed value at repeated roots carries rounding noise that derivative-free methods exploit).

The digital (sampled-data) loop has no smoothed measure: its penalty uses
log(rho) / Ts (``qcar_jax.digital.sampled_abscissa``) whatever the setting.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from .costs import COST_NAMES, CostLimits, all_costs, limit_penalties
from .model import QuarterCar, check_range
from .simulate import Trajectory

__all__ = [
    "Objective",
    "WEIGHTABLE",
    "STABILITY_MEASURES",
    "scenario_objective",
    "costs_objective",
    "stability_penalty",
]

# Costs that may carry a weight, and what each is normalised by.
WEIGHTABLE = {
    "rms_acc": "passive",
    "wk_rms_acc": "passive",
    "vdv": "passive",
    "rms_tyre": "passive",
    "peak_tyre": "passive",
    "rms_travel": "passive",
    "peak_travel": "passive",
    "rms_force": "force_limit",
    "peak_force": "force_limit",
    "rms_power": "power_scale",
}
PENALTIES = ("force", "rattle", "lift_off", "stability", "divergence")
STABILITY_MEASURES = ("smoothed", "abscissa")


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights, limits and penalty settings (hashable: a static argument of jitted code).

    Attributes:
      weights: ``{cost name: weight >= 0}`` over :data:`WEIGHTABLE`, not all zero.
      limits: start-up window, rattle space and force limit.
      penalty_force, penalty_rattle, penalty_lift_off: weights of the limit penalties.
      stability_margin: the penalty is zero when the stability measure is <= -margin [1/s].
      stability_weight: weight of the stability penalty.
      stability_measure: ``"smoothed"`` (the smoothed spectral abscissa) or ``"abscissa"``.
      stability_eps: eps of the smoothed spectral abscissa [1/s] (> 0; smaller: closer to alpha).
      divergence_penalty: added for a rollout that diverged.
      power_scale: normaliser of ``rms_power`` [W].
    """

    weights: tuple[tuple[str, float], ...] = (("wk_rms_acc", 1.0), ("rms_tyre", 1.0))
    limits: CostLimits = CostLimits()
    penalty_force: float = 100.0
    penalty_rattle: float = 100.0
    penalty_lift_off: float = 100.0
    stability_margin: float = 1.0
    stability_weight: float = 1.0
    divergence_penalty: float = 100.0
    power_scale: float = 1000.0
    stability_measure: str = "abscissa"  # "smoothed": opt-in until the robust-tuning test passes with it
    stability_eps: float = 1e-6

    def __post_init__(self) -> None:
        w = self.weights
        if isinstance(w, Mapping):
            w = tuple(sorted(w.items()))
        w = tuple((str(k), float(v)) for k, v in w)
        object.__setattr__(self, "weights", w)
        for k, v in w:
            if k not in WEIGHTABLE:
                raise ValueError(f"objective.weights.{k}: unknown cost (allowed: {', '.join(WEIGHTABLE)})")
            check_range(f"objective.weights.{k}", v, low=0.0, low_inclusive=True)
        if not w or all(v == 0 for _, v in w):
            raise ValueError(
                f"objective.weights = {dict(w)}: at least one weight must be positive "
                f"(weightable costs: {', '.join(WEIGHTABLE)})"
            )
        for name in ("penalty_force", "penalty_rattle", "penalty_lift_off", "stability_weight", "divergence_penalty"):
            check_range(f"objective.{name}", getattr(self, name), low=0.0, low_inclusive=True)
        check_range("objective.stability_margin", self.stability_margin, low=0.0)
        check_range("objective.power_scale", self.power_scale, low=0.0, unit="W")
        if self.stability_measure not in STABILITY_MEASURES:
            raise ValueError(
                f"objective.stability_measure: {self.stability_measure!r} (allowed: {', '.join(STABILITY_MEASURES)})"
            )
        check_range("objective.stability_eps", self.stability_eps, low=0.0, unit="1/s")

    @property
    def weight_dict(self) -> dict[str, float]:
        return dict(self.weights)


def stability_penalty(alpha: jax.Array, margin: float) -> jax.Array:
    """x^2 / (1 + x), x = max(0, alpha / margin + 1): C^1, zero for alpha <= -margin.

    ``alpha``: the stability measure, the smoothed or the plain spectral abscissa [1/s]."""
    x = jnp.maximum(alpha / margin + 1.0, 0.0)
    return x**2 / (1.0 + x)


def scenario_objective(
    traj: Trajectory,
    car: QuarterCar,
    passive: Mapping[str, jax.Array],
    alpha: jax.Array,
    objective: Objective,
    sigma: jax.Array | None = None,
) -> dict[str, Any]:
    """Objective of one rollout (or a batch: arrays broadcast over leading axes).

    Args:
      traj: the rollout of the controlled car.
      car: the plant of that rollout.
      passive: :func:`~qcar_jax.costs.all_costs` of the passive car on the same road.
      alpha: spectral abscissa of the linearised loop (reported; the penalty's measure if
        ``sigma`` is None).
      objective: weights and penalties.
      sigma: the stability measure the penalty uses (:func:`qcar_jax.stability.smoothed_abscissa`
        of the loop when ``objective.stability_measure == "smoothed"``).

    Returns:
      ``{"total": J, "costs": {...}, "ratios": {...}, "penalties": {...}}``.
    """
    lim = objective.limits
    costs = all_costs(traj, car, lim.t_start) | {"penalties": limit_penalties(traj, car, lim)}
    return costs_objective(costs, passive, alpha, objective, sigma)


def costs_objective(
    costs: Mapping[str, Any],
    passive: Mapping[str, jax.Array],
    alpha: jax.Array,
    objective: Objective,
    sigma: jax.Array | None = None,
) -> dict[str, Any]:
    """:func:`scenario_objective` from the rollout's costs instead of its Trajectory.

    ``costs``: :func:`~qcar_jax.costs.all_costs` at ``objective.limits.t_start`` plus
    ``"penalties"``, :func:`~qcar_jax.costs.limit_penalties` at ``objective.limits`` (what
    :func:`~qcar_jax.costs.rollout_costs` returns with ``limits=objective.limits``).
    """
    lim = objective.limits
    costs = dict(costs)
    limit_pens = costs.pop("penalties")
    # A diverged rollout's cost and limit terms are replaced by 0 (its costs,
    # from the samples before the failure, are reported but meaningless) and
    # carry no gradient: near the failure the trajectory depends exponentially
    # on the parameters, and reverse mode's adjoint grows backwards by
    # e^(alpha h) per step (1e26 per step for the paper's poles on a heavier
    # car), overflowing to inf * 0 = NaN. Such a scenario contributes the
    # divergence penalty plus the stability term, whose gradient is what leads
    # back to the stable region.
    stable = costs["stable"] > 0.5

    def guard(x):
        return jnp.where(stable, x, 0.0)

    reported = costs
    costs = {k: guard(v) for k, v in costs.items()}
    ratios = {}
    total = 0.0
    for k, w in objective.weights:
        kind = WEIGHTABLE[k]
        if kind == "passive":
            ref = jax.lax.stop_gradient(passive[k])
            r = costs[k] / jnp.where(ref > 0, ref, 1.0)
        elif kind == "force_limit":
            r = costs[k] / lim.force_limit
        else:
            r = costs[k] / objective.power_scale
        ratios[k] = r
        total = total + w * r
    lp = {k: guard(v) for k, v in limit_pens.items()}
    diverged = 1.0 - costs["stable"]
    pens = {
        "force": objective.penalty_force * lp["force"],
        "rattle": objective.penalty_rattle * lp["rattle"],
        "lift_off": objective.penalty_lift_off * lp["lift_off"],
        "stability": objective.stability_weight
        * stability_penalty(alpha if sigma is None else sigma, objective.stability_margin),
        "divergence": objective.divergence_penalty * diverged,
    }
    for v in pens.values():
        total = total + v
    return {"total": total, "costs": reported, "ratios": ratios, "penalties": pens}


assert set(WEIGHTABLE) <= set(COST_NAMES)
