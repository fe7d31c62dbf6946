"""Batched, jitted evaluation of poles on a :class:`~qcar_jax.scenarios.Batch`.

These are the building blocks of tuning and sweeps: the passive car's costs
of a batch (the normaliser), and the objective of given poles on it, one
``jax.vmap`` over the scenarios around the jitted rollout.

``poles`` may be any scheme's parameters: :class:`~qcar_jax.Poles` for the
chapter's schemes, a baseline's pytree (:mod:`qcar_jax.baselines`) for the
others, so ``jax.grad`` of the objective with respect to c_sky or the LQR
weights works the same way.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .costs import CostReducer
from .model import Poles, QuarterCar
from .objective import Objective, costs_objective
from .roads import SampledRoad
from .scenarios import Batch
from .simulate import _simulate, check_checkpoint, check_params
from .stability import closed_loop_abscissa, closed_loop_smoothed_abscissa

__all__ = ["passive_costs", "batch_objective", "batch_rollouts", "limit_cycle_figures"]


def _road(zr: jax.Array, dt: float, interp: str = "bspline") -> SampledRoad:
    return SampledRoad(t=jnp.arange(zr.shape[-1]) * dt, zr=zr, spacing=dt, start=0.0, interp=interp)


def _rollout(
    car, nominal, poles, zr, *, scheme, dt, m, digital=None, index=None, interp="bspline", costs=None, checkpoint=True
):
    """One scenario's rollout on the batch grid: a Trajectory, or with ``costs`` (a (t_start, CostLimits
    or None) pair) only its costs, reduced in the scan (:func:`qcar_jax.costs.rollout_costs`)."""
    road = _road(zr, dt, interp)

    def reducer(save_dt):
        return None if costs is None else CostReducer(save_dt=save_dt, t_start=costs[0], limits=costs[1])

    if digital is None:
        kw = dict(reducer=reducer(1 * dt), checkpoint=checkpoint)
        return _simulate(car, nominal, poles, road, scheme=scheme, n_save=zr.shape[-1] - 1, n_sub=1, h=dt, m=m, **kw)
    from .digital import _simulate_digital, grid, replace_unchecked

    n_save, k, n_sub, h = grid((zr.shape[-1] - 1) * dt, dt, float(digital.Ts), None)
    kw = dict(reducer=reducer(k * (n_sub * h)), checkpoint=checkpoint)
    if digital.key is not None and index is not None:  # each scenario its own noise
        digital = replace_unchecked(digital, key=jax.random.fold_in(digital.key, index))
    return _simulate_digital(
        car, nominal, poles, road, digital, scheme=scheme, n_save=n_save, k=k, n_sub=n_sub, h=h, m=m, **kw
    )


def _abscissa(car, nominal, poles, scheme, m, digital):
    """The linearised loop's decay rate: continuous spectral abscissa, or log(rho) / Ts of the sampled loop."""
    if digital is None:
        return closed_loop_abscissa(car, nominal, poles, scheme, m)
    from .digital import sampled_abscissa

    return sampled_abscissa(car, nominal, poles, scheme, digital, m)


@partial(jax.jit, static_argnames=("dt", "t_start", "m", "interp"))
def _passive(cars, nominal, zr, *, dt, t_start, m, interp):
    poles = Poles.paper()  # the observer runs open loop; the plant outputs do not depend on it

    def one(car, z):  # all_costs, reduced inside the scan
        return _rollout(car, nominal, poles, z, scheme="passive", dt=dt, m=m, interp=interp, costs=(t_start, None))

    return jax.vmap(one)(cars, zr)


def passive_costs(batch: Batch, nominal: QuarterCar, t_start: float = 0.0, m: int = 4) -> dict[str, jax.Array]:
    """:func:`~qcar_jax.costs.all_costs` of the passive car on every scenario (arrays (n,))."""
    return _passive(batch.cars, nominal, batch.zr, dt=batch.dt, t_start=float(t_start), m=m, interp=batch.road_interp)


@partial(jax.jit, static_argnames=("scheme", "objective", "dt", "m", "Ts", "interp", "checkpoint"))
def _objective(poles, nominal, cars, zr, passive, digital, *, scheme, objective, dt, m, Ts, interp, checkpoint=True):
    from .digital import replace_unchecked

    if digital is not None:
        digital = replace_unchecked(digital, Ts=Ts)  # the grid needs it concrete

    def one(car, z, pas, i):
        lim = objective.limits
        kw = dict(digital=digital, index=i, interp=interp, costs=(lim.t_start, lim), checkpoint=checkpoint)
        costs = _rollout(car, nominal, poles, z, scheme=scheme, dt=dt, m=m, **kw)  # reduced inside the scan
        alpha = _abscissa(car, nominal, poles, scheme, m, digital)
        sigma = None
        if objective.stability_measure == "smoothed" and digital is None:
            sigma = closed_loop_smoothed_abscissa(car, nominal, poles, scheme, m, eps=objective.stability_eps)
        out = costs_objective(costs, pas, alpha, objective, sigma)
        out["alpha"] = alpha
        out["sigma"] = alpha if sigma is None else sigma
        return out

    return jax.vmap(one)(cars, zr, passive, jnp.arange(zr.shape[0]))


def batch_objective(
    poles: Poles,
    batch: Batch,
    nominal: QuarterCar,
    passive: dict[str, jax.Array],
    *,
    scheme: str,
    objective: Objective,
    m: int = 4,
    digital: Any = None,
    checkpoint: bool = True,
) -> dict:
    """Per-scenario objective of ``poles`` (``total``, ``costs``, ``ratios``, ``penalties``, ``alpha``).

    ``poles``: the scheme's parameters (a baseline's pytree for a baseline scheme).
    With ``digital`` (a :class:`~qcar_jax.digital.Digital` whose Ts divides the
    batch's grid) the rollouts are the sampled-data loop's and ``alpha`` is its
    log(spectral radius) / Ts; scenario i draws its noise from fold_in(key, i).
    ``checkpoint`` (static): chunked checkpointing of the rollout's scan for reverse mode.
    """
    check_params(scheme, poles, nominal, m)
    check_checkpoint(checkpoint)
    Ts = _static_Ts(digital)
    return _objective(
        poles,
        nominal,
        batch.cars,
        batch.zr,
        passive,
        digital,
        scheme=scheme,
        objective=objective,
        dt=batch.dt,
        m=m,
        Ts=Ts,
        interp=batch.road_interp,
        checkpoint=bool(checkpoint),
    )


def _static_Ts(digital: Any) -> float | None:
    if digital is None:
        return None
    from .digital import Digital

    if not isinstance(digital, Digital):
        raise ValueError(f"digital must be a qcar_jax.digital.Digital or None, got {type(digital).__name__}")
    return float(digital.Ts)


@partial(jax.jit, static_argnames=("scheme", "dt", "m", "Ts", "interp"))
def _rollouts(poles, nominal, cars, zr, digital, *, scheme, dt, m, Ts, interp):
    from .digital import replace_unchecked

    if digital is not None:
        digital = replace_unchecked(digital, Ts=Ts)

    def one(car, z, i):
        return _rollout(car, nominal, poles, z, scheme=scheme, dt=dt, m=m, digital=digital, index=i, interp=interp)

    return jax.vmap(one)(cars, zr, jnp.arange(zr.shape[0]))


def batch_rollouts(poles: Poles, batch: Batch, nominal: QuarterCar, *, scheme: str, m: int = 4, digital: Any = None):
    """Full trajectories of every scenario (a batched :class:`~qcar_jax.Trajectory`)."""
    check_params(scheme, poles, nominal, m)
    return _rollouts(
        poles,
        nominal,
        batch.cars,
        batch.zr,
        digital,
        scheme=scheme,
        dt=batch.dt,
        m=m,
        Ts=_static_Ts(digital),
        interp=batch.road_interp,
    )


def limit_cycle_figures(out: dict) -> dict[str, Any]:
    """``saturated``: the mean fraction of the time the command was at the force limit (digital
    loop; 0 in continuous time); ``limit_cycles``: rollouts that stayed bounded although their
    linearised loop is unstable (alpha >= 0: held by the saturation, not a working design)."""
    stable = np.asarray(out["costs"]["stable"]) > 0.5
    sat = np.asarray(out["costs"]["saturated"])
    return {"saturated": float(np.mean(sat)), "limit_cycles": int(np.sum(stable & (np.asarray(out["alpha"]) >= 0)))}
