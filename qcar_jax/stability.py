"""Stability of the closed loop linearised at rest, differentiably.

At rest the plant nonlinearity kns d^3 + cns d'|d'| has zero derivative, so
the linearisation is the loop matrix ``A`` of :func:`~qcar_jax.closed_loop`.
Its eigenvalues are computed in the balanced observer-error coordinates the
simulator integrates in (an exact similarity: the eigenvalues are the same,
their rounding far smaller; in plain coordinates the observer gains reach
2e22).

:func:`spectral_abscissa` (the largest real part) has a custom derivative:
d alpha = Re(u^T dA v) / (u^T v) for the rightmost eigenvalue (right
eigenvector v, left u), which is the derivative wherever that eigenvalue is
simple. At a repeated eigenvalue (the chapter's design places fourfold
roots) the abscissa is not differentiable; the derivative returned there is
that of one branch and is replaced by 0 if not finite, so a penalty that is
inactive there (the usual case) contributes exactly nothing.

Baselines (:mod:`qcar_jax.baselines`): the same functions take their
parameter pytree in place of the poles. Skyhook, LQR and LQG are linear
laws, linearised exactly (LQG's loop includes the Kalman filter). The
semi-active skyhook's clipped force is not differentiable at rest (it
switches where zs' (zs' - zu') changes sign) and is left out of the
linearisation: its abscissa is the passive car's. The clipped force only
ever dissipates energy (u (zs' - zu') <= 0), so it cannot destabilise a
passive car that is stable; the stability penalty of a tuning objective is
then constant in c_sky.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from .closed_loop import closed_loop
from .integrators import balance
from .model import Poles, QuarterCar

__all__ = [
    "loop_matrix",
    "spectral_abscissa",
    "closed_loop_abscissa",
    "closed_loop_eigenvalues",
    "abscissa_over_mass",
    "stable_mass_range",
    "contiguous_interval",
]


def loop_matrix(car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4) -> jax.Array:
    """The linearised loop matrix in balanced observer-error coordinates (same eigenvalues as ``A``)."""
    cl = closed_loop(car, nominal, poles, scheme, m)
    Tm, Ti = cl.error_coordinates()
    A_y = Tm @ cl.A @ Ti
    d = jnp.exp2(balance(A_y))
    return A_y * d[None, :] / d[:, None]


@jax.custom_jvp
def spectral_abscissa(A: jax.Array) -> jax.Array:
    """max Re(eig(A)) of a real square matrix (batch over leading axes with ``jax.vmap``)."""
    return jnp.max(jnp.linalg.eigvals(A).real)


@spectral_abscissa.defjvp
def _spectral_abscissa_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    w, V = jnp.linalg.eig(A)
    k = jnp.argmax(w.real)
    v = V[:, k]
    # Left eigenvector: row k of V^-1 (u^T V = e_k^T), so u^T v = 1.
    u = jnp.linalg.solve(V.T, jax.nn.one_hot(k, A.shape[0], dtype=V.dtype))
    # d alpha = sum_ij Gr_ij dA_ij, Gr = Re(u v^T) / (u^T v): built from primals only, so
    # the tangent map stays linear (and transposable for reverse mode).
    Gr = jnp.real(jnp.outer(u, v) / (u @ v))
    Gr = jnp.where(jnp.all(jnp.isfinite(Gr)), Gr, 0.0)
    return w[k].real, jnp.sum(Gr * dA)


def closed_loop_eigenvalues(car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4) -> jax.Array:
    """Eigenvalues of the loop linearised at rest [rad/s] (complex, unsorted)."""
    return jnp.linalg.eigvals(loop_matrix(car, nominal, poles, scheme, m))


def closed_loop_abscissa(car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4) -> jax.Array:
    """Largest real part of the linearised loop's eigenvalues [1/s]: < 0 means locally stable."""
    return spectral_abscissa(loop_matrix(car, nominal, poles, scheme, m))


def _with_ms(car: QuarterCar, ms: jax.Array) -> QuarterCar:
    leaves = jax.tree.leaves(car)
    return jax.tree.unflatten(jax.tree.structure(car), [ms] + leaves[1:])


def abscissa_over_mass(
    plant: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, ms: jax.Array, m: int = 4
) -> jax.Array:
    """Spectral abscissa for each sprung mass in ``ms`` (the other plant fields from ``plant``)."""
    return _abscissa_over_mass(plant, nominal, poles, jnp.asarray(ms, dtype=jnp.float64), scheme=scheme, m=m)


@partial(jax.jit, static_argnames=("scheme", "m"))
def _abscissa_over_mass(plant, nominal, poles, ms, *, scheme, m):
    # compiled once per (scheme, m, grid shape), not on every call
    return jax.vmap(lambda x: closed_loop_abscissa(_with_ms(plant, x), nominal, poles, scheme, m))(ms)


def stable_mass_range(
    plant: QuarterCar,
    nominal: QuarterCar,
    poles: Poles,
    scheme: str,
    m: int = 4,
    factors: tuple[float, float] = (0.25, 4.0),
    n: int = 4001,
) -> tuple[float, float]:
    """The interval of sprung masses around ``nominal.ms`` over which the linearised loop is stable.

    Scans ms on a geometric grid ``factors`` x nominal (``n`` points, 0.07 %
    apart by default) and returns the contiguous stable interval containing
    the nominal mass, ``(nan, nan)`` if the nominal mass itself is unstable.
    An end equal to the grid's end means "at least this far".
    """
    import numpy as np

    ms0 = float(nominal.ms)
    grid = ms0 * np.geomspace(factors[0], factors[1], n)
    grid = np.sort(np.append(grid, ms0))
    alpha = np.asarray(abscissa_over_mass(plant, nominal, poles, scheme, grid, m))
    return contiguous_interval(grid, alpha < 0, ms0)


def contiguous_interval(grid, ok, x0: float) -> tuple[float, float]:
    """The run of ``ok`` around the grid point nearest ``x0``: (first, last) grid values, nan if not ok there."""
    import numpy as np

    grid, ok = np.asarray(grid), np.asarray(ok, dtype=bool)
    i0 = int(np.argmin(np.abs(grid - x0)))
    if not ok[i0]:
        return float("nan"), float("nan")
    lo = i0
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = i0
    while hi < len(grid) - 1 and ok[hi + 1]:
        hi += 1
    return float(grid[lo]), float(grid[hi])
