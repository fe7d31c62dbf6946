"""The closed loop as a linear system plus one scalar nonlinearity (old import path).

The plant and the loop assembly live in :mod:`qcar_jax.loop`, each controller
family's loop in :mod:`qcar_jax.controllers`; :func:`closed_loop` maps today's
``(params, scheme)`` pair to a family (:func:`qcar_jax.controllers.from_scheme`)
and returns its :class:`~qcar_jax.loop.ClosedLoop`.

The plant uses ``car``; the controller and observer use ``nominal``,
including the measured flat output y = ms_nom zs + mu_nom zu.
"""

from __future__ import annotations

from typing import Any

from .controllers import CHAPTER_SCHEMES, SCHEMES, AbstractController, from_scheme
from .controllers.chapter import add_observer, true_observer_state
from .inputs import check_scheme
from .loop import N_PLANT, ClosedLoop, assemble_loop, plant_block
from .model import QuarterCar

__all__ = ["SCHEMES", "CHAPTER_SCHEMES", "ClosedLoop", "closed_loop", "check_scheme"]
_REEXPORTS = (check_scheme, N_PLANT, add_observer, assemble_loop, plant_block, true_observer_state)


def closed_loop(car: QuarterCar, nominal: QuarterCar, poles: Any, scheme: str, m: int = 4) -> ClosedLoop:
    """Assemble the closed loop of ``scheme`` for plant ``car`` and model ``nominal``.

    ``poles`` is a :class:`~qcar_jax.Poles` (or an
    :class:`~qcar_jax.extended.Extended`) for the chapter's schemes and the
    baseline's parameters (:data:`qcar_jax.baselines.PARAMS`) otherwise, or a
    controller object (:mod:`qcar_jax.controllers`; ``scheme`` then unused).
    """
    if isinstance(poles, AbstractController):
        return poles.loop(car, nominal)
    check_scheme(scheme)
    return from_scheme(scheme, poles, m).loop(car, nominal)
