"""The extended chapter controller (:class:`qcar_jax.extended.Extended`) as a controller family.

Measures zs and zu (the observer's y = ms_nom zs + mu_nom zu, and zu itself for
the flat-output reference filters), like the chapter's schemes. Controller
state: ``[observer (2 m + 1), xf (lowpass), p_lo (4), p_hi (4) (reference)]``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax.numpy as jnp

from ..extended import N_REF, Extended, controller_alpha_factors, design_coefficients_factors, filter_block
from ..gains import n_disturbance_states, observer_gains
from ..loop import N_PLANT, ClosedLoop, assemble_loop, plant_block
from ..model import QuarterCar, pytree_dataclass
from .base import AbstractController, Realisation
from .chapter import add_observer, observer_realisation, true_observer_state

__all__ = ["ChapterExtended", "extended_loop", "extended_law"]


def extended_law(nominal: QuarterCar, ex: Extended, scheme: str, m: int):
    """``(F, K, model_based, sizes, (a_nom, b_nom))``: the control law u = F @ X over the loop state
    (plant first) and the observer gains."""
    r = n_disturbance_states(m)
    n_obs = 4 + r
    o = N_PLANT
    i_xf = o + n_obs  # index of xf (if lowpass)
    i_ref = i_xf + int(ex.lowpass)  # first reference filter state (if reference)
    N = i_ref + 2 * N_REF * int(ex.reference)

    a_nom, b_nom = nominal.flat_coefficients()
    alpha = controller_alpha_factors(ex.wc, ex.zc)
    c = design_coefficients_factors(ex.wo, ex.zo, ex.po)
    model_based = scheme == "model"
    K = observer_gains(c, a_nom if model_based else None)

    eta_part = (a_nom - alpha) if model_based else -alpha
    F = jnp.zeros(N).at[o : o + 4].set(eta_part)
    if ex.lowpass:
        F = F.at[i_xf].set(-ex.kappa)
    else:
        F = F.at[o + 4].set(-ex.kappa)
    if ex.reference:
        # R_k = lam_s ms_nom p_lo_k + lam_u mu_nom p_hi_k, k = 0..4 (R_4 from the filter equation)
        for j, (lam, mass, w) in enumerate(((ex.lam_s, nominal.ms, ex.w_lo), (ex.lam_u, nominal.mu, ex.w_hi))):
            s = i_ref + j * N_REF
            A_f, b_f = filter_block(w)
            g = lam * mass
            # + alpha . R_{0..3} + R_4, with R_4 = A_f[3] @ p + b_f[3] zu
            F = F.at[s : s + N_REF].add(g * (alpha + A_f[N_REF - 1]))
            F = F.at[2].add(g * b_f[N_REF - 1])
    F = F / b_nom
    return F, K, model_based, (n_obs, i_xf, i_ref, N), (a_nom, b_nom)


def extended_loop(car: QuarterCar, nominal: QuarterCar, ex: Extended, scheme: str, m: int) -> ClosedLoop:
    """The :class:`~qcar_jax.loop.ClosedLoop` of the extended controller."""
    F, K, model_based, (n_obs, i_xf, i_ref, N), (a_nom, b_nom) = extended_law(nominal, ex, scheme, m)
    o = N_PLANT
    ms, mu = car.ms, car.mu

    A, b_nl, b_road = plant_block(car, N)
    A = A.at[1, :].add(F / ms)
    A = A.at[3, :].add(-F / mu)

    # Observer: z' = A_o z + b_nom u e_eta4 + K (y - eta1) (as the chapter's).
    A, c_y = add_observer(A, F, K, a_nom, b_nom, nominal, n_obs, model_based)

    if ex.lowpass:
        A = A.at[i_xf, o + 4].add(ex.w_xi).at[i_xf, i_xf].add(-ex.w_xi)
    if ex.reference:
        for j, w in enumerate((ex.w_lo, ex.w_hi)):
            s = i_ref + j * N_REF
            A_f, b_f = filter_block(w)
            A = A.at[s : s + N_REF, s : s + N_REF].add(A_f)
            A = A.at[s : s + N_REF, 2].add(b_f)  # driven by the measured zu

    S_obs = true_observer_state(nominal, scheme, m)
    S = jnp.concatenate([S_obs, jnp.zeros((N - N_PLANT - n_obs, N_PLANT))])
    return assemble_loop(car, A, b_nl, b_road, F, a_nom, b_nom, c_y, S)


@pytree_dataclass
class ChapterExtended(AbstractController):
    """:class:`~qcar_jax.extended.Extended` parameters with the "model" or "lumped" structure.

    Measures zs and zu (no noise, no lag); with ``reference`` the measured zu also
    drives the reference filters and enters u directly (D != 0).
    """

    params: Any
    scheme: str = dataclasses.field(default="model", metadata=dict(static=True))
    measures: ClassVar[tuple[str, ...]] = ("zs", "zu")
    estimates: ClassVar[str | None] = "observer"

    @property
    def m(self) -> int:
        return self.params.m

    @property
    def lumped(self) -> bool:  # type: ignore[override]
        return self.scheme == "lumped"

    def check(self, nominal: QuarterCar) -> None:
        from ..extended import check_extended

        if not isinstance(self.params, Extended):
            raise ValueError(f"params must be a qcar_jax.extended.Extended, got {type(self.params).__name__}")
        check_extended(self.params, self.scheme, self.params.m)

    def loop(self, car: QuarterCar, nominal: QuarterCar) -> ClosedLoop:
        return extended_loop(car, nominal, self.params, self.scheme, self.m)

    def realisation(self, nominal: QuarterCar) -> Realisation:
        ex, m = self.params, self.m
        F, K, model_based, (n_obs, i_xf, i_ref, N), _ = extended_law(nominal, ex, self.scheme, m)
        n = N - N_PLANT
        Acl, bu_obs = observer_realisation(nominal, K, F[N_PLANT : N_PLANT + n_obs], model_based)
        A = jnp.zeros((n, n)).at[:n_obs, :n_obs].set(Acl)
        By = jnp.zeros((n, 2)).at[:n_obs, 0].set(K)  # inputs v = [y, zu]
        if ex.lowpass:
            j = i_xf - N_PLANT
            A = A.at[j, 4].add(ex.w_xi).at[j, j].add(-ex.w_xi)
        if ex.reference:
            for k, w in enumerate((ex.w_lo, ex.w_hi)):
                s = i_ref - N_PLANT + k * N_REF
                A_f, b_f = filter_block(w)
                A = A.at[s : s + N_REF, s : s + N_REF].add(A_f)
                By = By.at[s : s + N_REF, 1].add(b_f)
        S_obs = true_observer_state(nominal, self.scheme, m)
        return Realisation(
            A=A,
            Bu=jnp.zeros(n).at[:n_obs].set(bu_obs),
            By=By,
            C=F[N_PLANT:],
            D=jnp.stack([jnp.zeros(()), F[2]]),
            Cy=jnp.stack([jnp.stack([nominal.ms, nominal.mu]), jnp.array([0.0, 1.0])]),  # v = [y, zu]
            S=jnp.concatenate([S_obs, jnp.zeros((n - n_obs, N_PLANT))]),
        )
