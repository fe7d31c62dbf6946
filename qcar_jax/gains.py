"""Pole placement: controller gains (9)-(10) and GPI observer gains (14), (23).

Polynomial coefficients are stored in ascending order, leading 1 omitted:
``c[k]`` multiplies ``s**k``.

Observer state order (both schemes): ``[eta1..eta4, xi1..xi_r]`` with
eta = (L, L', L'', L''') and xi the disturbance and its r - 1 derivatives,
r = 2 m - 3 (r = 5 for the chapter's m = 4: a Taylor polynomial of degree 4).
The observer has n = 2 m + 1 states and its error dynamics have the design
polynomial (s + po)(s^2 + 2 zo wo s + wo^2)^m as characteristic polynomial.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "controller_alpha",
    "design_coefficients",
    "observer_gains",
    "n_disturbance_states",
]


def _polymul(p: jax.Array, q: jax.Array) -> jax.Array:
    """Product of two ascending coefficient vectors (full, with leading terms)."""
    return jnp.convolve(p, q)


def controller_alpha(wc: jax.Array, zc: jax.Array) -> jax.Array:
    """``[alpha0, alpha1, alpha2, alpha3]`` of (s^2 + 2 zc wc s + wc^2)^2, eq. (10)."""
    return jnp.stack([wc**4, 4 * zc * wc**3, (4 * zc**2 + 2) * wc**2, 4 * zc * wc])


# Largest design exponent accepted: the observer has 2 m + 1 states and its gains come from a
# polynomial of degree 2 m + 1 (the chapter: m = 4).
M_MAX = 16


def n_disturbance_states(m: int) -> int:
    """Number of extended (disturbance) states r = 2 m - 3 for design degree 2 m + 1."""
    if isinstance(m, bool) or not isinstance(m, int) or not 2 <= m <= M_MAX:
        raise ValueError(f"m (design polynomial exponent) = {m!r}; allowed: integer >= 2 (at most {M_MAX})")
    return 2 * m - 3


def design_coefficients(wo: jax.Array, zo: jax.Array, po: jax.Array, m: int = 4) -> jax.Array:
    """Ascending coefficients c_0..c_{2m} of (s + po)(s^2 + 2 zo wo s + wo^2)^m.

    The leading coefficient (of s^{2m+1}) is 1 and omitted. Shape ``(2 m + 1,)``.
    """
    n_disturbance_states(m)
    quad = jnp.stack([wo**2, 2 * zo * wo, jnp.ones_like(wo)])
    poly = jnp.stack([po, jnp.ones_like(po)])
    for _ in range(m):
        poly = _polymul(poly, quad)
    return poly[:-1]


def observer_gains(c: jax.Array, a: jax.Array | None = None) -> jax.Array:
    """Output-injection gains K for the extended-state observer.

    Args:
      c: design coefficients from :func:`design_coefficients`, shape ``(n,)`` with
        n = 4 + r.
      a: ``[a0, a1, a2, a3]`` of the model-based observer (14), or ``None`` for the
        lumped observer (23) (no a_i row).

    Returns:
      K of shape ``(n,)`` in state order ``[eta1..eta4, xi1..xi_r]``, such that
      the error matrix ``A_o - K e1^T`` has characteristic polynomial
      s^n + sum_k c_k s^k.

    Derivation: det(sI - A_o + K e1^T) = q(s) + sum_i K_i n_i(s) with
    q(s) = a(s) s^r, a(s) = s^4 + a3 s^3 + a2 s^2 + a1 s + a0, and n_i the
    numerators of e1^T (sI - A_o)^{-1}: s^{r-j} for xi_j, s^r for eta4,
    (s + a3) s^r for eta3, (s^2 + a3 s + a2) s^r for eta2 and
    (s^3 + a3 s^2 + a2 s + a1) s^r for eta1. Matching coefficients gives a
    triangular system, solved here in closed form (this is Ackermann's formula
    for this chain, without forming the ill-conditioned observability matrix).
    """
    n = c.shape[0]
    r = n - 4
    xi_gains = c[:r][::-1]  # xi_1 gets c_{r-1}, ..., xi_r gets c_0
    if a is None:
        eta_gains = c[r:][::-1]  # eta1 gets c_{r+3}, ..., eta4 gets c_r
    else:
        a0, a1, a2, a3 = a[0], a[1], a[2], a[3]
        k1 = c[r + 3] - a3
        k2 = c[r + 2] - a2 - k1 * a3
        k3 = c[r + 1] - a1 - k2 * a3 - k1 * a2
        k4 = c[r] - a0 - k3 * a3 - k2 * a2 - k1 * a1
        eta_gains = jnp.stack([k1, k2, k3, k4])
    return jnp.concatenate([eta_gains, xi_gains])
