"""The loop assembly shared by the baselines (moved from closed_loop._baseline_loop)."""

from __future__ import annotations

import jax.numpy as jnp

from ..loop import N_PLANT, ClosedLoop, assemble_loop, plant_block
from ..model import QuarterCar

__all__ = ["baseline_loop"]


def baseline_loop(car: QuarterCar, nominal: QuarterCar, F, F_road, semi, kalman=None) -> ClosedLoop:
    """The loop of a baseline law u = F @ X + F_road zr (+ the clipped force of ``semi``).

    ``kalman`` (a function returning (A_f, B_f, C_f, L); called after the plant block, in the
    order the outputs were recorded with) adds the LQG's filter state [zs, zs', zu, zu', zr]:
    x_hat' = A_f x_hat + B_f u + L (C x - C_f x_hat), measured (zs, zu) of the plant.
    """
    N = F.shape[0]
    ms, mu, kt = car.ms, car.mu, car.kt
    n_est = N - N_PLANT
    A, b_nl, b_road = plant_block(car, N)
    A = A.at[1, :].add(F / ms)
    A = A.at[3, :].add(-F / mu)
    if kalman is not None:
        A_f, B_f, C_f, L = kalman()
        o = N_PLANT
        A = A.at[o:, o:].add(A_f - L @ C_f)
        A = A.at[o:, :].add(jnp.outer(B_f, F))
        A = A.at[o:, 0].add(L[:, 0]).at[o:, 2].add(L[:, 1])
    S = jnp.eye(n_est, N_PLANT)  # x_hat - [x; 0] is the estimation error

    b_road = jnp.zeros(N).at[1].set(F_road / ms).at[3].set((kt - F_road) / mu)  # u feeds zr forward
    a_nom, b_nom = nominal.flat_coefficients()
    c_y = jnp.zeros(N).at[0].set(nominal.ms).at[2].set(nominal.mu)
    return assemble_loop(car, A, b_nl, b_road, F, a_nom, b_nom, c_y, S, F_road, semi)
