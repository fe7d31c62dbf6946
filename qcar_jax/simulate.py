"""The closed-loop rollout, the public entry point: ``simulate``.

``simulate`` validates its (concrete) arguments eagerly, then calls one
jitted function: the continuous rollout (:func:`qcar_jax.rollout.rollout`) or
the digital one (:func:`qcar_jax.digital.rollout_digital`), for any controller
family (:mod:`qcar_jax.controllers`). Batching is the caller's ``jax.vmap``;
gradients are the caller's ``jax.grad``; a diverging rollout is frozen at its
last good state and flagged (``Trajectory.ok``), so it stays cheap and finite
in a batch.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import numpy as np

from .controllers import check_params as _check_params
from .controllers import from_scheme
from .controllers.skyhook import semi_active_force
from .digital import rollout_digital
from .inputs import MAX_STEPS, _steps, check_inputs
from .model import QuarterCar
from .rollout import BOUNDS, Trajectory, _checkpointed_scan, _output_fn, rollout

__all__ = ["Trajectory", "simulate", "BOUNDS"]
_REEXPORTS = (semi_active_force, _checkpointed_scan, _output_fn, _steps, MAX_STEPS)
_check_inputs = check_inputs  # the old private name


def simulate(
    car: QuarterCar,
    poles: Any,
    road: Any,
    T: float | None = None,
    *,
    scheme: str | None = None,
    nominal: QuarterCar | None = None,
    save_dt: float = 1e-3,
    dt: float | None = None,
    m: int = 4,
    digital: Any = None,
    checkpoint: bool = True,
    unroll: int = 1,
) -> Trajectory:
    """Roll out the closed loop from rest.

    Args:
      car: the plant.
      poles: a controller object (any family of :mod:`qcar_jax.controllers`, e.g.
        ``simulate(car, controllers.FixedOrder(...), road, T=2.0)``; it carries its
        scheme, ``scheme`` and ``m`` are then unused), or the controller and observer
        poles (:class:`~qcar_jax.Poles`) for the chapter's schemes; for a baseline
        scheme its parameters instead:
        :class:`~qcar_jax.baselines.Skyhook` ("skyhook", "skyhook_semi"),
        :class:`~qcar_jax.baselines.LQRWeights` ("lqr"),
        :class:`~qcar_jax.baselines.LQG` ("lqg").
      road: any road of :mod:`qcar_jax.roads` (``evaluate``, ``duration``).
      scheme: ``"model"`` (controller (7), observer (14)), ``"lumped"``
        (controller (20), observer (23)), ``"passive"`` (u = 0; the
        model-based observer still runs, open loop, for its estimates), or a
        baseline: ``"skyhook"``, ``"skyhook_semi"``, ``"lqr"``, ``"lqg"``
        (see :mod:`qcar_jax.baselines`).
      T: horizon [s], a whole multiple of ``save_dt``.
      nominal: the car the controller and observer assume (default ``car``),
        including the ms and mu that form y = ms zs + mu zu.
      save_dt: output spacing [s].
      dt: integration step [s], dividing ``save_dt`` (default ``save_dt``).
      m: design polynomial (s + po)(s^2 + 2 zo wo s + wo^2)^m; m = 4 gives the
        chapter's 9-state observer (Taylor degree 2 m - 4).
      digital: ``None`` (the continuous controller) or a
        :class:`~qcar_jax.digital.Digital`: the observer and control law run at
        sample period ``digital.Ts`` (which must divide ``save_dt``), with its
        sensors and actuator, for every family (its realisation discretised; the
        idealised families, skyhook and LQR, sample the true velocities / road they
        read); ``dt`` is then the plant's substep (dividing Ts;
        default: Ts split into steps of at most 1 ms). Signals at a saved time
        are right limits (after that sample's command), ``u`` the force applied.
      checkpoint: reverse-mode memory control (static): the scan runs in chunks of
        ~sqrt(n) steps, each ``jax.checkpoint``-ed (memory ~ sqrt(n), one extra forward
        pass in the backward one); False: a plain scan (reverse mode stores every step).
      unroll: ``lax.scan`` unrolling of the loop over save intervals (static, an int >= 1;
        the same values). Unrolling lowers the per-step loop overhead that dominates an
        unbatched rollout (one 15-s cost-only rollout: ~2x faster at 8 on a 2-core CPU,
        see docs/benchmarks.md), at a longer compile; batched rollouts gain little.

    Returns:
      :class:`Trajectory` on t = 0, save_dt, ..., T.
    """
    ctrl, nominal, steps = check_inputs(car, poles, road, scheme, T, nominal, save_dt, dt, m, digital)
    check_checkpoint(checkpoint)
    unroll = check_unroll(unroll)
    kw = dict(checkpoint=bool(checkpoint), unroll=unroll)
    if digital is not None:
        n_save, k, n_sub, h = steps
        return rollout_digital(car, nominal, ctrl, road, digital, n_save=n_save, k=k, n_sub=n_sub, h=h, **kw)
    n_save, n_sub, h = steps
    return _simulate_controller(car, nominal, ctrl, road, n_save=n_save, n_sub=n_sub, h=h, **kw)


def check_checkpoint(checkpoint: Any) -> None:
    """``ValueError`` unless ``checkpoint`` is a Python bool (it is static: it changes the program)."""
    if not isinstance(checkpoint, (bool, np.bool_)):
        raise ValueError(f"checkpoint must be True or False, got {checkpoint!r}")


def check_unroll(unroll: Any) -> int:
    """``unroll`` as an int, or ``ValueError`` unless it is a whole number >= 1 (static: it changes the program)."""
    if isinstance(unroll, (bool, np.bool_)) or not isinstance(unroll, (int, np.integer)) or unroll < 1:
        raise ValueError(f"unroll must be a whole number >= 1 (lax.scan unrolling), got {unroll!r}")
    return int(unroll)


def check_params(scheme: str, poles: Any, nominal: QuarterCar, m: int = 4) -> None:
    """``ValueError`` unless ``poles`` is what ``scheme`` takes (and, for LQR / LQG, solvable)."""
    _check_params(scheme, poles, nominal, m)


@partial(jax.jit, static_argnames=("n_save", "n_sub", "h", "checkpoint", "unroll"))
def _simulate_controller(car, nominal, ctrl, road, *, n_save, n_sub, h, checkpoint=True, unroll=1) -> Trajectory:
    return rollout(car, nominal, ctrl, road, n_save=n_save, n_sub=n_sub, h=h, checkpoint=checkpoint, unroll=unroll)


@partial(jax.jit, static_argnames=("scheme", "n_save", "n_sub", "h", "m", "checkpoint", "reducer"))
def _simulate(car, nominal, poles, road, *, scheme, n_save, n_sub, h, m, checkpoint=True, reducer=None):
    """The continuous rollout of ``(scheme, poles)`` (unchecked; old entry point of the batch code).

    A :class:`Trajectory`, or with ``reducer`` (e.g. :class:`qcar_jax.costs.CostReducer`) its result."""
    ctrl = from_scheme(scheme, poles, m)
    return rollout(car, nominal, ctrl, road, n_save=n_save, n_sub=n_sub, h=h, reducer=reducer, checkpoint=checkpoint)
