"""Exponential Adams integrator for X' = A X + b_nl nl(X) + b_road zr(t).

Why this method (see ``../shared/design/numerics.md`` for the measurements):
the observer makes the loop stiff (poles near -12 000 rad/s) and badly scaled
(gains up to 2e22); RK4 needs dt ~ 1e-4 and an exponential RK2 of the whole
loop stalled at an error floor. Here the stiffness is all in the constant
matrix A, while the only things that are not linear are one scalar
nonlinearity (small, non-stiff) and the road (known). So:

1. Balance A by a diagonal similarity with exact powers of two (Osborne's
   algorithm, :func:`balance`): the loop is integrated in coordinates where
   every state is O(1), and mapped back exactly.
2. Variation of constants over a step h is exact for the linear part:
   X(t+h) = e^{hA} X(t) + h sum_k phi_{k+1}(hA) b g_k, where the forcing
   along b is the polynomial sum_k g_k s^k / k! (s = (tau - t) / h).
   e^{hA} and phi_k(hA) b come once per rollout from one matrix exponential
   of an augmented matrix (:func:`phi_weights`), not per step.
3. The road forcing is the cubic through zr at s = 0, 1/3, 2/3, 1 (exact for
   piecewise-linear roads sampled on the step grid); the nonlinearity is a
   cubic through past values (Adams-Bashforth, s = -3..0) for a predictor,
   then through s = -2..1 for a corrector (Adams-Moulton), PECE.

Per step this costs one N x N matrix-vector product plus a few N x 4 ones:
fourth order, A-stable in the linear part whatever h is.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "balance",
    "expm",
    "phi_weights",
    "EtdWeights",
    "etd_weights",
    "ROAD_NODES",
    "PREDICTOR_NODES",
    "CORRECTOR_NODES",
    "StepMatrix",
    "step_matrix",
]

ROAD_NODES = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
PREDICTOR_NODES = (-3.0, -2.0, -1.0, 0.0)
CORRECTOR_NODES = (-2.0, -1.0, 0.0, 1.0)
_ORDER = 4  # cubic forcing polynomials -> phi_1..phi_4


def balance(A: jax.Array, sweeps: int = 12) -> jax.Array:
    """log2 of a diagonal scaling D that balances ``D^-1 A D`` (Osborne, 1-norms).

    Scalings are integers (powers of two), so the change of coordinates is
    exact in floating point. The result carries no gradient: the solution of
    the ODE does not depend on the coordinates, only its rounding does.
    """
    A = jax.lax.stop_gradient(jnp.abs(A))
    n = A.shape[0]
    offdiag = 1.0 - jnp.eye(n)

    def body(i, e):
        k = i % n
        As = A * jnp.exp2(e[None, :] - e[:, None]) * offdiag
        col = As[:, k].sum()
        row = As[k, :].sum()
        ok = (col > 0) & (row > 0)
        f = jnp.where(ok, jnp.round(0.5 * jnp.log2(jnp.where(ok, row / col, 1.0))), 0.0)
        return e.at[k].add(f)

    return jax.lax.fori_loop(0, sweeps * n, body, jnp.zeros(n))


def expm(A: jax.Array, *, degree: int = 18, max_squarings: int = 64) -> jax.Array:
    """Matrix exponential by scaling and squaring of a Taylor polynomial.

    ``jax.scipy.linalg.expm`` was measured 3e-3 off ``scipy.linalg.expm`` on
    this loop's balanced step matrix (and returns NaN past 16 squarings), so
    the exponential is computed here: A / 2^s with ||A / 2^s||_1 <= 1/2, a
    degree-18 Taylor polynomial (truncation below 1e-22), then s squarings
    (a fixed loop of ``max_squarings`` that skips the unneeded ones, so it
    is reverse-differentiable). Used once per rollout, never per step.
    """
    norm = jax.lax.stop_gradient(jnp.max(jnp.sum(jnp.abs(A), axis=0)))
    s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300) / 0.5)), 0, max_squarings)
    X = A * jnp.exp2(-s)
    eye = jnp.eye(A.shape[0], dtype=A.dtype)
    E = eye
    for k in range(degree, 0, -1):
        E = eye + (X @ E) / k

    def square(i, E):
        return jnp.where(i < s, E @ E, E)

    return jax.lax.fori_loop(0, max_squarings, square, E)


def phi_weights(hA: jax.Array, hB: jax.Array, order: int = _ORDER) -> tuple[jax.Array, jax.Array]:
    """``e^{hA}`` and ``[phi_1(hA) hB, ..., phi_order(hA) hB]`` from one expm.

    Uses the augmented matrix [[hA, hB, 0..], [0, 0, I, ..], ..., [0 ..]]
    (Saad 1992; Al-Mohy & Higham 2011), whose exponential holds
    phi_k(hA) hB in its first block row.

    Args:
      hA: (N, N), already balanced and multiplied by the step.
      hB: (N, p), input directions times the step.

    Returns:
      ``E`` (N, N) and ``P`` (order, N, p).
    """
    N, p = hB.shape
    # Scale each input column (by a power of two, exactly) to the size of hA's
    # entries: unscaled, the road column alone can dominate the norm and force
    # dozens of squarings that ruin e^{hA}.
    col = jax.lax.stop_gradient(jnp.max(jnp.abs(hB), axis=0))
    ref = jax.lax.stop_gradient(jnp.max(jnp.abs(hA)))
    sigma = jnp.exp2(jnp.round(jnp.log2(jnp.where(col > 0, ref / jnp.where(col > 0, col, 1.0), 1.0))))
    size = N + order * p
    aug = jnp.zeros((size, size), dtype=hA.dtype)
    aug = aug.at[:N, :N].set(hA).at[:N, N : N + p].set(hB * sigma[None, :])
    for k in range(order - 1):
        r0 = N + k * p
        aug = aug.at[r0 : r0 + p, r0 + p : r0 + 2 * p].set(jnp.eye(p))
    ex = expm(aug)
    E = ex[:N, :N]
    P = jnp.stack([ex[:N, N + k * p : N + (k + 1) * p] / sigma[None, :] for k in range(order)])
    return E, P


def _node_matrix(nodes: tuple[float, ...]) -> np.ndarray:
    """Map from values at ``nodes`` to scaled Taylor coefficients g_k (f = sum g_k s^k / k!)."""
    V = np.array([[s**k / math.factorial(k) for k in range(len(nodes))] for s in nodes])
    return np.linalg.inv(V)


class EtdWeights(NamedTuple):
    """Per-rollout constants of one exponential-Adams step (balanced coordinates).

    X_next = E @ X + W_road @ zr(nodes) + W_pred @ nl(past) (predictor), and the
    corrector uses W_corr in place of W_pred.
    """

    E: jax.Array  # e^{hA}, (N, N)
    W_road: jax.Array  # (N, 4): road at s = 0, 1/3, 2/3, 1
    W_pred: jax.Array  # (N, 4): nl at s = -3, -2, -1, 0
    W_corr: jax.Array  # (N, 4): nl at s = -2, -1, 0, 1


def etd_weights(A_bal: jax.Array, b_nl: jax.Array, b_road: jax.Array, h: float) -> EtdWeights:
    """Constants of one step of size ``h`` for the balanced loop ``A_bal``."""
    hB = h * jnp.stack([b_nl, b_road], axis=1)
    E, P = phi_weights(h * A_bal, hB)  # P: (4, N, 2) holding h phi_{k+1} b
    P_nl = jnp.moveaxis(P[:, :, 0], 0, 1)  # (N, 4)
    P_road = jnp.moveaxis(P[:, :, 1], 0, 1)
    return EtdWeights(
        E=E,
        W_road=P_road @ jnp.asarray(_node_matrix(ROAD_NODES)),
        W_pred=P_nl @ jnp.asarray(_node_matrix(PREDICTOR_NODES)),
        W_corr=P_nl @ jnp.asarray(_node_matrix(CORRECTOR_NODES)),
    )


class StepMatrix(NamedTuple):
    """One PECE step as a single matrix product (balanced coordinates).

    With ``z = [Xb (N), zr at ROAD_NODES (4), nl history at s = -3..0 (4)]``:
    ``o = G @ z``; ``o[:N] + g_new * nl_pred`` is the corrected state, where
    ``nl_pred = nl(o[N], o[N + 1])`` is the nonlinearity at the predictor's
    suspension deflection ``o[N]`` [m] and deflection rate ``o[N + 1]`` [m/s].
    """

    G: jax.Array  # (N + 2, N + 8), or (N + 4, N + 8) with the velocity rows
    g_new: jax.Array  # (N,): weight of the newest nonlinearity value (s = 1)


def step_matrix(w: EtdWeights, d: jax.Array, velocities: bool = False) -> StepMatrix:
    """Fold the weights of :class:`EtdWeights` into one :class:`StepMatrix`.

    ``d`` is the balancing (X = d * Xb for the plant states 0..3). With
    ``velocities`` two more predictor rows follow, zs' and zu' [m/s] (for a
    nonlinearity that depends on them, the semi-active skyhook).
    """
    N = w.E.shape[0]
    top = jnp.concatenate([w.E, w.W_road, jnp.zeros((N, 1)), w.W_corr[:, :3]], axis=1)
    pred = jnp.concatenate([w.E, w.W_road, w.W_pred], axis=1)
    rows = jnp.zeros((2, N)).at[0, 0].set(d[0]).at[0, 2].set(-d[2]).at[1, 1].set(d[1]).at[1, 3].set(-d[3])
    if velocities:
        rows = jnp.concatenate([rows, jnp.zeros((2, N)).at[0, 1].set(d[1]).at[1, 3].set(d[3])])
    return StepMatrix(G=jnp.concatenate([top, rows @ pred], axis=0), g_new=w.W_corr[:, 3])
