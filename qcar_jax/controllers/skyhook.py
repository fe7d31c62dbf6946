"""Skyhook damping: ideal (active) and semi-active (clipped), from :class:`qcar_jax.baselines.Skyhook`.

IDEALISED: both read the true body and wheel velocities zs', zu' (a built one
integrates accelerometers or differentiates positions); the digital version
samples those true velocities (no noise, bias or quantisation on them).
:class:`EstimatedSkyhook` is the variant from estimated states: it reads zs, zu
and applies the skyhook law to a Kalman filter's velocity estimates.
"""

from __future__ import annotations

from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from ..baselines import KalmanNoise, Skyhook, check_baseline, kalman_gain, kalman_problem
from ..loop import N_PLANT, ClosedLoop
from ..model import QuarterCar, pytree_dataclass
from ._baseline import baseline_loop
from .base import AbstractController, Realisation, zeros_realisation

__all__ = ["IdealSkyhook", "SemiActiveSkyhook", "EstimatedSkyhook", "semi_active_force"]


def semi_active_force(c: jax.Array, vs: jax.Array, vu: jax.Array) -> jax.Array:
    """The clipped skyhook force [N]: u_d = -c_sky zs' + c_ground zu' where a damper can give
    it (u_d (zs' - zu') < 0: the force opposes the suspension's motion), else exactly 0.

    ``c`` = [c_sky, c_ground] [N s/m]; ``vs``, ``vu`` = zs', zu' [m/s]. With
    c_ground = 0 the force is -c_sky zs' where zs' (zs' - zu') > 0, else 0.
    """
    ud = -c[0] * vs + c[1] * vu
    return jnp.where(ud * (vs - vu) < 0, ud, 0.0)


@pytree_dataclass
class IdealSkyhook(AbstractController):
    """u = -c_sky zs' + c_ground zu' (ideal, active). IDEALISED: reads the true zs', zu'."""

    params: Any
    scheme: ClassVar[str] = "skyhook"
    measures: ClassVar[tuple[str, ...]] = ("zs_dot", "zu_dot")

    def check(self, nominal: QuarterCar) -> None:
        check_baseline(self.scheme, self.params, nominal, name="params")

    def realisation(self, nominal: QuarterCar) -> Realisation:
        r = zeros_realisation(2)
        return r._replace(D=jnp.stack([-jnp.asarray(self.params.c_sky), jnp.asarray(self.params.c_ground)]))

    def loop(self, car: QuarterCar, nominal: QuarterCar) -> ClosedLoop:
        F = jnp.zeros(N_PLANT).at[1].set(-self.params.c_sky).at[3].set(self.params.c_ground)
        return baseline_loop(car, nominal, F, jnp.zeros(()), jnp.zeros(2))


@pytree_dataclass
class SemiActiveSkyhook(AbstractController):
    """The skyhook force where a damper can give it (u (zs' - zu') < 0), else 0.

    IDEALISED: reads the true zs', zu'. Linear part zero; the clip is the static
    force nonlinearity :meth:`force` (left out of every linearisation).
    """

    params: Any
    scheme: ClassVar[str] = "skyhook_semi"
    measures: ClassVar[tuple[str, ...]] = ("zs_dot", "zu_dot")

    def check(self, nominal: QuarterCar) -> None:
        check_baseline(self.scheme, self.params, nominal, name="params")

    def semi_gains(self) -> jax.Array:
        return jnp.stack([jnp.asarray(self.params.c_sky), jnp.asarray(self.params.c_ground)])

    def force(self, u: jax.Array, v: jax.Array) -> jax.Array:
        return u + semi_active_force(self.semi_gains(), v[0], v[1])

    def realisation(self, nominal: QuarterCar) -> Realisation:
        return zeros_realisation(2)

    def loop(self, car: QuarterCar, nominal: QuarterCar) -> ClosedLoop:
        return baseline_loop(car, nominal, jnp.zeros(N_PLANT), jnp.zeros(()), self.semi_gains())


@pytree_dataclass
class EstimatedSkyhook(AbstractController):
    """Skyhook from estimated states: u = -c_sky zs'_hat + c_ground zu'_hat, the velocities from a
    steady-state Kalman filter (:class:`~qcar_jax.baselines.KalmanNoise`) on the measured zs, zu.

    What a built skyhook without velocity sensors would do. (No scheme name: use the object form.)
    """

    params: Any  # Skyhook
    noise: Any  # KalmanNoise
    scheme: ClassVar[str] = "skyhook_estimated"
    measures: ClassVar[tuple[str, ...]] = ("zs", "zu")
    estimates: ClassVar[str | None] = "kalman"

    def check(self, nominal: QuarterCar) -> None:
        if not isinstance(self.params, Skyhook):
            raise ValueError(f"EstimatedSkyhook.params must be a qcar_jax.Skyhook, got {type(self.params).__name__}")
        if not isinstance(self.noise, KalmanNoise):
            raise ValueError(f"EstimatedSkyhook.noise must be a qcar_jax.KalmanNoise, got {type(self.noise).__name__}")

    def realisation(self, nominal: QuarterCar) -> Realisation:
        A_f, B_f, C_f, _, _ = kalman_problem(nominal, self.noise)
        L = kalman_gain(nominal, self.noise)
        C = jnp.zeros(5).at[1].set(-self.params.c_sky).at[3].set(self.params.c_ground)
        return Realisation(A=A_f - L @ C_f, Bu=B_f, By=L, C=C, D=jnp.zeros(2), Cy=jnp.eye(2), S=jnp.eye(5, N_PLANT))
