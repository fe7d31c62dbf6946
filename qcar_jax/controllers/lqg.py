"""LQG from :class:`qcar_jax.baselines.LQG`: u = -K x_hat, x_hat from a Kalman filter on the measured zs, zu.

Controller state: the filter's estimate x_hat = [zs, zs', zu, zu', zr]; it is fed
the applied force (its model input). Measures zs and zu.
"""

from __future__ import annotations

from typing import Any, ClassVar

import jax.numpy as jnp

from ..baselines import check_baseline, kalman_gain, kalman_problem, lqr_gain
from ..loop import N_PLANT, ClosedLoop
from ..model import QuarterCar, pytree_dataclass
from ._baseline import baseline_loop
from .base import AbstractController, Realisation

__all__ = ["LQG"]


@pytree_dataclass
class LQG(AbstractController):
    """LQR weights and Kalman noise (:class:`qcar_jax.baselines.LQG`): u = -K x_hat."""

    params: Any
    scheme: ClassVar[str] = "lqg"
    measures: ClassVar[tuple[str, ...]] = ("zs", "zu")
    estimates: ClassVar[str | None] = "kalman"

    def check(self, nominal: QuarterCar) -> None:
        check_baseline(self.scheme, self.params, nominal, name="params")

    def _gain(self, nominal: QuarterCar):
        K = lqr_gain(nominal, self.params.weights)
        return -jnp.stack([K[0], K[1], K[2] - K[0], K[3], -K[2]])

    def realisation(self, nominal: QuarterCar) -> Realisation:
        A_f, B_f, C_f, _, _ = kalman_problem(nominal, self.params.noise)
        L = kalman_gain(nominal, self.params.noise)
        return Realisation(
            A=A_f - L @ C_f, Bu=B_f, By=L, C=self._gain(nominal), D=jnp.zeros(2), Cy=jnp.eye(2), S=jnp.eye(5, N_PLANT)
        )

    def loop(self, car: QuarterCar, nominal: QuarterCar) -> ClosedLoop:
        F = jnp.zeros(N_PLANT + 5).at[N_PLANT:].set(self._gain(nominal))

        def kalman():
            A_f, B_f, C_f, _, _ = kalman_problem(nominal, self.params.noise)
            return A_f, B_f, C_f, kalman_gain(nominal, self.params.noise)

        return baseline_loop(car, nominal, F, jnp.zeros(()), jnp.zeros(2), kalman)
