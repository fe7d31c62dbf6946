"""Controller families: one class per family, one interface (:mod:`.base`).

=================== ======================== ==========================================
scheme              class                    parameters
=================== ======================== ==========================================
"model"             :class:`ModelBased`      :class:`~qcar_jax.Poles`
"lumped"            :class:`Lumped`          :class:`~qcar_jax.Poles`
"passive"           :class:`Passive`         :class:`~qcar_jax.Poles` (observer only)
"model" / "lumped"  :class:`ChapterExtended` :class:`~qcar_jax.extended.Extended`
"skyhook"           :class:`IdealSkyhook`    :class:`~qcar_jax.Skyhook`
"skyhook_semi"      :class:`SemiActiveSkyhook` :class:`~qcar_jax.Skyhook`
"lqr"               :class:`LQR`             :class:`~qcar_jax.LQRWeights`
"lqg"               :class:`LQG`             :class:`~qcar_jax.LQG`
(object form only)  :class:`EstimatedSkyhook` Skyhook + KalmanNoise
"fixed_order"       :class:`FixedOrder`      its own fields (modal form)
"state_space"       :class:`StateSpace`      its own matrices (any LTI controller)
"discrete_state_space" :class:`DiscreteStateSpace` its own matrices at a fixed Ts (digital only)
=================== ======================== ==========================================

:func:`from_scheme` maps today's ``(scheme, params)`` pairs to a controller object;
``simulate(car, controller, road, T=...)`` takes the object directly.
"""

from __future__ import annotations

from typing import Any

from ..baselines import PARAMS
from ..model import Poles
from .base import AbstractController, Realisation
from .chapter import Lumped, ModelBased
from .extended import ChapterExtended
from .fixed_order import FixedOrder
from .lqg import LQG
from .lqr import LQR
from .passive import Passive
from .skyhook import EstimatedSkyhook, IdealSkyhook, SemiActiveSkyhook
from .state_space import DiscreteStateSpace, StateSpace

__all__ = [
    "AbstractController",
    "Realisation",
    "ModelBased",
    "Lumped",
    "Passive",
    "ChapterExtended",
    "IdealSkyhook",
    "SemiActiveSkyhook",
    "EstimatedSkyhook",
    "LQR",
    "LQG",
    "FixedOrder",
    "StateSpace",
    "DiscreteStateSpace",
    "FAMILIES",
    "from_scheme",
]

# scheme -> family taking that scheme's parameter pytree
FAMILIES = {
    "model": ModelBased,
    "lumped": Lumped,
    "passive": Passive,
    "skyhook": IdealSkyhook,
    "skyhook_semi": SemiActiveSkyhook,
    "lqr": LQR,
    "lqg": LQG,
    "fixed_order": FixedOrder,  # its own object is the parameter pytree
    "state_space": StateSpace,  # likewise
    "discrete_state_space": DiscreteStateSpace,  # likewise
}
OWN_PARAMS = ("fixed_order", "state_space", "discrete_state_space")  # families whose object is their parameter pytree
CHAPTER_SCHEMES = ("model", "lumped", "passive")
SCHEMES = tuple(FAMILIES)


def from_scheme(scheme: str, params: Any, m: int = 4) -> AbstractController:
    """The controller object of today's ``(scheme, params)`` pair (``params`` unchecked beyond its type)."""
    from ..extended import Extended

    if scheme not in FAMILIES:
        raise ValueError(f"scheme = {scheme!r}; allowed: one of {', '.join(SCHEMES)}")
    if isinstance(params, AbstractController):
        return params
    if isinstance(params, Extended):
        if scheme not in ("model", "lumped"):
            raise ValueError(f"scheme = {scheme!r} with qcar_jax.extended.Extended; allowed: model, lumped")
        return ChapterExtended(params, scheme)
    if scheme in OWN_PARAMS:
        raise ValueError(
            f"scheme {scheme!r} takes a qcar_jax.controllers.{FAMILIES[scheme].__name__}, got {type(params).__name__}"
        )
    if scheme in CHAPTER_SCHEMES:
        return FAMILIES[scheme](params, m)
    return FAMILIES[scheme](params)


def check_controller(ctrl: Any, nominal: Any, m: int | None = None) -> AbstractController:
    """``ValueError`` unless ``ctrl`` is a controller usable with ``nominal`` (and ``m``, if given)."""
    if not isinstance(ctrl, AbstractController):
        raise ValueError(f"controller must be a qcar_jax.controllers family, got {type(ctrl).__name__}")
    ctrl.check(nominal)
    return ctrl


def check_params(scheme: str, params: Any, nominal: Any, m: int = 4) -> None:
    """``ValueError`` unless ``params`` is what ``scheme`` takes (and, for LQR / LQG, solvable)."""
    from ..baselines import check_baseline
    from ..extended import Extended, check_extended

    baselines = tuple(PARAMS)
    if isinstance(params, AbstractController):
        if params.scheme != scheme:
            raise ValueError(f"scheme = {scheme!r}, but the controller {type(params).__name__} is {params.scheme!r}")
        params.check(nominal)
        return
    if scheme in OWN_PARAMS:
        raise ValueError(
            f"scheme {scheme!r} takes a qcar_jax.controllers.{FAMILIES[scheme].__name__}, got {type(params).__name__}"
        )
    if scheme in baselines:
        if isinstance(params, Poles):
            raise ValueError(
                f"scheme = {scheme!r}; allowed: one of model, lumped, passive with qcar_jax.Poles "
                f"(the baseline {scheme!r} takes its own parameters, see qcar_jax.baselines.PARAMS)"
            )
        check_baseline(scheme, params, nominal)
    elif isinstance(params, Extended):
        check_extended(params, scheme, m)
    elif not isinstance(params, Poles):
        raise ValueError(
            f"poles must be a qcar_jax.Poles or qcar_jax.extended.Extended for scheme {scheme!r}, "
            f"got {type(params).__name__} (baseline schemes: {', '.join(baselines)})"
        )
