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

import jax
import jax.numpy as jnp

from .costs import all_costs
from .model import Poles, QuarterCar
from .objective import Objective, scenario_objective
from .roads import SampledRoad
from .scenarios import Batch
from .simulate import _simulate, check_params
from .stability import closed_loop_abscissa

__all__ = ["passive_costs", "batch_objective", "batch_rollouts"]


def _road(zr: jax.Array, dt: float) -> SampledRoad:
    return SampledRoad(t=jnp.arange(zr.shape[-1]) * dt, zr=zr, spacing=dt, start=0.0)


def _rollout(car, nominal, poles, zr, *, scheme, dt, m):
    return _simulate(car, nominal, poles, _road(zr, dt), scheme=scheme, n_save=zr.shape[-1] - 1, n_sub=1, h=dt, m=m)


@partial(jax.jit, static_argnames=("dt", "t_start", "m"))
def _passive(cars, nominal, zr, *, dt, t_start, m):
    poles = Poles.paper()  # the observer runs open loop; the plant outputs do not depend on it

    def one(car, z):
        return all_costs(_rollout(car, nominal, poles, z, scheme="passive", dt=dt, m=m), car, t_start)

    return jax.vmap(one)(cars, zr)


def passive_costs(batch: Batch, nominal: QuarterCar, t_start: float = 0.0, m: int = 4) -> dict[str, jax.Array]:
    """:func:`~qcar_jax.costs.all_costs` of the passive car on every scenario (arrays (n,))."""
    return _passive(batch.cars, nominal, batch.zr, dt=batch.dt, t_start=float(t_start), m=m)


@partial(jax.jit, static_argnames=("scheme", "objective", "dt", "m"))
def _objective(poles, nominal, cars, zr, passive, *, scheme, objective, dt, m):
    def one(car, z, pas):
        tr = _rollout(car, nominal, poles, z, scheme=scheme, dt=dt, m=m)
        alpha = closed_loop_abscissa(car, nominal, poles, scheme, m)
        out = scenario_objective(tr, car, pas, alpha, objective)
        out["alpha"] = alpha
        return out

    return jax.vmap(one)(cars, zr, passive)


def batch_objective(
    poles: Poles,
    batch: Batch,
    nominal: QuarterCar,
    passive: dict[str, jax.Array],
    *,
    scheme: str,
    objective: Objective,
    m: int = 4,
) -> dict:
    """Per-scenario objective of ``poles`` (``total``, ``costs``, ``ratios``, ``penalties``, ``alpha``).

    ``poles``: the scheme's parameters (a baseline's pytree for a baseline scheme).
    """
    check_params(scheme, poles, nominal)
    return _objective(
        poles, nominal, batch.cars, batch.zr, passive, scheme=scheme, objective=objective, dt=batch.dt, m=m
    )


@partial(jax.jit, static_argnames=("scheme", "dt", "m"))
def _rollouts(poles, nominal, cars, zr, *, scheme, dt, m):
    return jax.vmap(lambda car, z: _rollout(car, nominal, poles, z, scheme=scheme, dt=dt, m=m))(cars, zr)


def batch_rollouts(poles: Poles, batch: Batch, nominal: QuarterCar, *, scheme: str, m: int = 4):
    """Full trajectories of every scenario (a batched :class:`~qcar_jax.Trajectory`)."""
    check_params(scheme, poles, nominal)
    return _rollouts(poles, nominal, batch.cars, batch.zr, scheme=scheme, dt=batch.dt, m=m)
