"""Full-state LQR from :class:`qcar_jax.baselines.LQRWeights`: u = -K [zs - zu, zs', zu - zr, zu'].

IDEALISED: reads every true state and the road height under the wheel (the
tyre deflection zu - zr); the road enters as a feed-through. The digital
version samples these true signals (no noise, bias or quantisation on them).
The variant from estimated states is :class:`~qcar_jax.controllers.lqg.LQG`.
"""

from __future__ import annotations

from typing import Any, ClassVar

import jax.numpy as jnp

from ..baselines import check_baseline, lqr_gain
from ..loop import ClosedLoop
from ..model import QuarterCar, pytree_dataclass
from ._baseline import baseline_loop
from .base import AbstractController, Realisation, zeros_realisation

__all__ = ["LQR"]


@pytree_dataclass
class LQR(AbstractController):
    """u = -K x with x = [zs - zu, zs', zu - zr, zu'] (K from the nominal car's Riccati equation)."""

    params: Any
    scheme: ClassVar[str] = "lqr"
    measures: ClassVar[tuple[str, ...]] = ("zs", "zs_dot", "zu", "zu_dot", "zr")

    def check(self, nominal: QuarterCar) -> None:
        check_baseline(self.scheme, self.params, nominal, name="params")

    def _law(self, nominal: QuarterCar):
        K = lqr_gain(nominal, self.params)
        # x = [zs - zu, zs', zu - zr, zu']: u = -K x
        return -jnp.stack([K[0], K[1], K[2] - K[0], K[3]]), K[2]

    def realisation(self, nominal: QuarterCar) -> Realisation:
        F, F_road = self._law(nominal)
        return zeros_realisation(5)._replace(D=jnp.concatenate([F, F_road[None]]))

    def loop(self, car: QuarterCar, nominal: QuarterCar) -> ClosedLoop:
        F, F_road = self._law(nominal)
        return baseline_loop(car, nominal, F, F_road, jnp.zeros(2))
