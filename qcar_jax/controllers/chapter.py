"""The chapter's controllers from :class:`~qcar_jax.Poles`: model-based (7)+(14), lumped (20)+(23), passive.

All three measure zs and zu and form the flat output y = ms_nom zs + mu_nom zu.
The controller state is the GPI observer's ``[eta1..eta4, xi1..xi_r]``
(r = 2 m - 3); the observer is fed the applied force (its model input b_nom u).
"passive" runs the model-based observer open loop (u = 0) for its estimates.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from ..gains import controller_alpha, design_coefficients, n_disturbance_states, observer_gains
from ..loop import N_PLANT, ClosedLoop, assemble_loop, plant_block
from ..model import Poles, QuarterCar, pytree_dataclass
from .base import AbstractController, Realisation

__all__ = ["ModelBased", "Lumped", "true_observer_state", "add_observer", "observer_realisation"]


def true_observer_state(nominal: QuarterCar, scheme: str, m: int = 4) -> jax.Array:
    """S (n_obs, 4): the linear part of the true observer state, z_true ~ S @ x_plant.

    eta = (y, y', -kt zu, -kt zu') with the nominal model (road left out); xi has no
    part linear in x, except the lumped term eps1 = -a . eta of the "lumped" scheme.
    """
    r = n_disturbance_states(m)
    kt_n = nominal.kt
    S_eta = jnp.zeros((4, N_PLANT))
    S_eta = S_eta.at[0, 0].set(nominal.ms).at[0, 2].set(nominal.mu)
    S_eta = S_eta.at[1, 1].set(nominal.ms).at[1, 3].set(nominal.mu)
    S_eta = S_eta.at[2, 2].set(-kt_n).at[3, 3].set(-kt_n)
    S_xi = jnp.zeros((r, N_PLANT))
    if scheme == "lumped":
        a_nom, _ = nominal.flat_coefficients()
        S_xi = S_xi.at[0].set(-a_nom @ S_eta)
    return jnp.concatenate([S_eta, S_xi])


def add_observer(A, F, K, a_nom, b_nom, nominal: QuarterCar, n_obs: int, model_based: bool):
    """Add the GPI observer z' = A_o z + b_nom u e_eta4 + K (y - eta1) (rows N_PLANT..N_PLANT + n_obs)
    to the loop matrix ``A`` under the control law u = F @ X; returns ``(A, c_y)``, y = c_y @ X."""
    N = A.shape[0]
    o = N_PLANT
    idx = jnp.arange(n_obs - 1)
    A = A.at[o + idx, o + idx + 1].add(1.0)  # chain eta1 -> ... -> eta4 -> xi1 -> ... -> xi_r
    if model_based:
        A = A.at[o + 3, o : o + 4].add(-a_nom)
    A = A.at[o + 3, :].add(b_nom * F)
    c_y = jnp.zeros(N).at[0].set(nominal.ms).at[2].set(nominal.mu)
    A = A + jnp.outer(jnp.zeros(N).at[o : o + n_obs].set(K), c_y)
    A = A.at[o : o + n_obs, o].add(-K)
    return A, c_y


def observer_realisation(nominal: QuarterCar, K, F_obs, model_based: bool) -> tuple[jax.Array, jax.Array]:
    """``(Acl, bu)`` of the observer z' = Acl z + bu u + K y, Acl = A_o - K e1^T."""
    n = K.shape[0]
    a_nom, b_nom = nominal.flat_coefficients()
    A_o = jnp.zeros((n, n)).at[jnp.arange(n - 1), jnp.arange(1, n)].set(1.0)
    if model_based:
        A_o = A_o.at[3, :4].add(-a_nom)
    Acl = A_o.at[:, 0].add(-K)
    bu = jnp.zeros(n).at[3].set(b_nom)
    return Acl, bu


class _Chapter(AbstractController):
    """The chapter's pole-placement design (shared by the three schemes)."""

    measures: ClassVar[tuple[str, ...]] = ("zs", "zu")
    estimates: ClassVar[str | None] = "observer"

    @property
    def params(self) -> Poles:
        return self.poles

    # (The order of operations below is the one the outputs were recorded with: XLA's
    # fusion, and so the last bits of the 2e22-sized gains, follow the traced order.)
    def _gains(self, nominal: QuarterCar):
        m = self.m
        r = n_disturbance_states(m)
        a_nom, b_nom = nominal.flat_coefficients()
        alpha = controller_alpha(self.poles.wc, self.poles.zc)
        c = design_coefficients(self.poles.wo, self.poles.zo, self.poles.po, m)
        model_based = self.scheme in ("model", "passive")
        K = observer_gains(c, a_nom if model_based else None)
        return r, a_nom, b_nom, alpha, K, model_based

    def _law(self, r, a_nom, b_nom, alpha):
        """Control law on the observer state: u = F_obs @ z."""
        if self.scheme == "passive":
            return jnp.zeros(4 + r)
        eta_part = (a_nom - alpha) if self.scheme == "model" else -alpha
        return jnp.concatenate([eta_part, jnp.array([-1.0]), jnp.zeros(r - 1)]) / b_nom

    def realisation(self, nominal: QuarterCar) -> Realisation:
        r, a_nom, b_nom, alpha, K, model_based = self._gains(nominal)
        n = 4 + r
        A_o = jnp.zeros((n, n)).at[jnp.arange(n - 1), jnp.arange(1, n)].set(1.0)
        if model_based:
            A_o = A_o.at[3, :4].add(-a_nom)
        Acl = A_o.at[:, 0].add(-K)
        F_obs = self._law(r, a_nom, b_nom, alpha)
        bu = jnp.zeros(n).at[3].set(b_nom)
        return Realisation(
            A=Acl,
            Bu=bu,
            By=K[:, None],
            C=F_obs,
            D=jnp.zeros(1),
            Cy=jnp.stack([nominal.ms, nominal.mu])[None, :],
            S=true_observer_state(nominal, self.scheme, self.m),
        )

    def loop(self, car: QuarterCar, nominal: QuarterCar) -> ClosedLoop:
        r, a_nom, b_nom, alpha, K, model_based = self._gains(nominal)
        n_obs = 4 + r
        N = N_PLANT + n_obs
        ms, mu = car.ms, car.mu
        F_obs = self._law(r, a_nom, b_nom, alpha)
        F = jnp.concatenate([jnp.zeros(N_PLANT), F_obs])

        A, b_nl, b_road = plant_block(car, N)
        A = A.at[1, :].add(F / ms)
        A = A.at[3, :].add(-F / mu)
        A, c_y = add_observer(A, F, K, a_nom, b_nom, nominal, n_obs, model_based)
        S = true_observer_state(nominal, self.scheme, self.m)
        return assemble_loop(car, A, b_nl, b_road, F, a_nom, b_nom, c_y, S)

    def check(self, nominal: QuarterCar) -> None:
        if not isinstance(self.poles, Poles):
            raise ValueError(
                f"poles must be a qcar_jax.Poles for scheme {self.scheme!r}, got {type(self.poles).__name__}"
            )
        n_disturbance_states(self.m)


@pytree_dataclass
class ModelBased(_Chapter):
    """Controller (7) with the model-based GPI observer (14). Measures zs, zu (no noise, no lag)."""

    poles: Any
    m: int = dataclasses.field(default=4, metadata=dict(static=True))
    scheme: ClassVar[str] = "model"


@pytree_dataclass
class Lumped(_Chapter):
    """Controller (20) with the lumped GPI observer (23). Measures zs, zu (no noise, no lag)."""

    poles: Any
    m: int = dataclasses.field(default=4, metadata=dict(static=True))
    scheme: ClassVar[str] = "lumped"
    lumped: ClassVar[bool] = True
