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

:func:`smoothed_abscissa` (a pure function of a matrix) is the stability measure the
tuning objective penalises (:mod:`qcar_jax.objective`): the smoothed spectral abscissa
of Vanbiervliet, Vandereycken, Michiels, Vandewalle & Diehl (2009), an upper bound of the
abscissa that tends to it as eps -> 0 and is smooth and well conditioned at repeated
roots. :func:`closed_loop_smoothed_abscissa` applies it to :func:`smooth_loop_matrix`:
the loop in error coordinates assembled without the cancellation of the observer gains
(:func:`error_loop_matrix`: the paper design's abscissa -7.0711, the design's own,
where :func:`loop_matrix` gives -6.65) and balanced by a scaling smooth in the matrix
(:func:`frobenius_balance`). :func:`spectral_abscissa` / :func:`closed_loop_abscissa`
stay as they were, for reports.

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

import math
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from .closed_loop import N_PLANT, add_observer, closed_loop, plant_block, true_observer_state
from .gains import controller_alpha, design_coefficients, n_disturbance_states, observer_gains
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
    "SMOOTH_EPS",
    "smoothed_abscissa",
    "frobenius_balance",
    "frobenius_balanced",
    "error_loop_matrix",
    "smooth_loop_matrix",
    "closed_loop_smoothed_abscissa",
]


def loop_matrix(car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4) -> jax.Array:
    """The linearised loop matrix in balanced observer-error coordinates (same eigenvalues as ``A``).

    Built from :func:`error_loop_matrix`: for the chapter's schemes with :class:`~qcar_jax.Poles`
    the observer injection is added after the change of coordinates, so no ~1e24 term cancels
    (forming ``Tm A Ti`` of the assembled loop moved simple eigenvalues by 4e-4 to 6e-3, and
    the paper design's abscissa read -6.65 for the design's -7.071)."""
    A_y = error_loop_matrix(car, nominal, poles, scheme, m)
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


def _chapter_error_matrix(car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, m: int) -> jax.Array:
    """The chapter's loop (``closed_loop``'s assembly) in observer-error coordinates, without the cancellation.

    The observer's injection K (y - eta1) has gains up to 2e22; in the loop matrix it adds
    K c_y (~1e24) to rows whose other entries are O(1) to O(1e5), and ``Tm A Ti`` must then
    cancel it again: rounding leaves errors of ~1e-4 relative in the balanced matrix, noise
    that moves a fourfold root by ~0.5 rad/s under a 1e-12 change of the poles. In error
    coordinates the injection is exactly -K e1 (y = eta1's true value, S's first row is
    c_y): it is added here after the change of coordinates, as an outer product.
    """
    r = n_disturbance_states(m)
    n_obs = 4 + r
    N = N_PLANT + n_obs
    a_nom, b_nom = nominal.flat_coefficients()
    alpha = controller_alpha(poles.wc, poles.zc)
    c = design_coefficients(poles.wo, poles.zo, poles.po, m)
    model_based = scheme in ("model", "passive")
    K = observer_gains(c, a_nom if model_based else None)
    if scheme == "passive":
        F_obs = jnp.zeros(n_obs)
    else:
        eta_part = (a_nom - alpha) if scheme == "model" else -alpha
        F_obs = jnp.concatenate([eta_part, jnp.array([-1.0]), jnp.zeros(r - 1)]) / b_nom
    F = jnp.concatenate([jnp.zeros(N_PLANT), F_obs])
    A, _, _ = plant_block(car, N)
    A = A.at[1, :].add(F / car.ms)
    A = A.at[3, :].add(-F / car.mu)
    A0, c_y = add_observer(A, F, jnp.zeros_like(K), a_nom, b_nom, nominal, n_obs, model_based)
    S = true_observer_state(nominal, scheme, m)
    Tm = jnp.eye(N).at[N_PLANT:, :N_PLANT].set(-S)
    Ti = jnp.eye(N).at[N_PLANT:, :N_PLANT].set(S)
    K_ext = jnp.zeros(N).at[N_PLANT:].set(K)
    w = jnp.zeros(N).at[:N_PLANT].set(c_y[:N_PLANT] - S[0]).at[N_PLANT].set(-1.0)
    return Tm @ A0 @ Ti + jnp.outer(K_ext, w)


def error_loop_matrix(car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4) -> jax.Array:
    """The linearised loop matrix in observer-error coordinates (not balanced).

    The chapter's schemes with :class:`~qcar_jax.Poles`: assembled without the cancellation
    of the observer gains (:func:`_chapter_error_matrix`); other loops (baselines, the
    extended structure): ``Tm @ A @ Ti`` of :func:`~qcar_jax.closed_loop`.
    """
    from .baselines import BASELINES
    from .controllers.chapter import _Chapter

    if isinstance(poles, _Chapter) and type(poles.poles) is Poles:  # the same design as an object
        poles, scheme, m = poles.poles, poles.scheme, poles.m
    if scheme not in BASELINES and type(poles) is Poles:
        return _chapter_error_matrix(car, nominal, poles, scheme, m)
    cl = closed_loop(car, nominal, poles, scheme, m)
    Tm, Ti = cl.error_coordinates()
    return Tm @ cl.A @ Ti


def smooth_loop_matrix(car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4) -> jax.Array:
    """The linearised loop matrix in observer-error coordinates, Frobenius-balanced (smooth in the poles).

    Same eigenvalues as :func:`loop_matrix`; its diagonal scaling (:func:`frobenius_balanced`) is
    a smooth function of the matrix, where :func:`loop_matrix`'s integer scaling is piecewise
    constant: what a coordinate-dependent measure (:func:`smoothed_abscissa`) needs.
    """
    return frobenius_balanced(error_loop_matrix(car, nominal, poles, scheme, m))


def closed_loop_smoothed_abscissa(
    car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4, eps: float = None
) -> jax.Array:
    """:func:`smoothed_abscissa` of :func:`smooth_loop_matrix` [1/s]: an upper bound of
    :func:`closed_loop_abscissa`, smooth in the parameters (``eps`` default :data:`SMOOTH_EPS`)."""
    return smoothed_abscissa(smooth_loop_matrix(car, nominal, poles, scheme, m), SMOOTH_EPS if eps is None else eps)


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
    digital: Any = None,
) -> tuple[float, float]:
    """The interval of sprung masses around ``nominal.ms`` over which the linearised loop is stable.

    Scans ms on a geometric grid ``factors`` x nominal (``n`` points, 0.07 %
    apart by default) and returns the contiguous stable interval containing
    the nominal mass, ``(nan, nan)`` if the nominal mass itself is unstable.
    An end equal to the grid's end means "at least this far". With ``digital``
    (a :class:`~qcar_jax.digital.Digital`) the loop is the sampled-data one: stable
    where its one-period map's spectral radius is < 1
    (:func:`qcar_jax.digital.sampled_abscissa_over_mass`; ``scheme=None`` for a
    controller object).
    """
    import numpy as np

    ms0 = float(nominal.ms)
    grid = ms0 * np.geomspace(factors[0], factors[1], n)
    grid = np.sort(np.append(grid, ms0))
    if digital is None:
        alpha = np.asarray(abscissa_over_mass(plant, nominal, poles, scheme, grid, m))
    else:
        from .digital import sampled_abscissa_over_mass

        alpha = sampled_abscissa_over_mass(plant, nominal, poles, scheme, digital, grid, m)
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


# ---------------------------------------------------------------------------
# A smooth, well-conditioned stability measure: the smoothed spectral abscissa

SMOOTH_EPS = 1e-6  # default eps of the smoothed spectral abscissa [1/s] (see smoothed_abscissa)
BALANCE_REG = 1e-8  # Tikhonov weight that keeps frobenius_balance finite for reducible matrices
_BALANCE_NEWTON = 16  # Newton steps of frobenius_balance (from the integer balance: ~10 to 1e-15 here)
_ROOT_ITERATIONS = 80  # cap on the root find's steps (Newton, safeguarded; ~6-10 used)
_ROOT_RTOL = 1e-12  # stop when a Newton step is below this (relative to 1 + |s|), then one more step
_SIGN_ITERATIONS = 40  # steps of the sign-function Lyapunov solver (converged in ~10-15 here)


def _gramians(M: jax.Array, iterations: int = _SIGN_ITERATIONS):
    """P, R with M^T P + P M + I = 0 and M R + R M^T + I = 0, and the limit S of the sign iteration.

    Newton's iteration for the matrix sign function with determinant scaling (Roberts 1971;
    Benner & Quintana-Orti 1999): M_k -> sign(M) = S, and, carried along, Q_k -> 2P, Q'_k -> 2R;
    until M_k stops changing (1e-14 relative), at most ``iterations`` steps.
    S = -I iff M is Hurwitz (then P, R are the Gramians); otherwise P, R mean nothing. Only
    n x n inverses (no n^2 x n^2 solve); agrees with SciPy's solve_continuous_lyapunov to
    ~1e-13 on this loop (tested).
    """
    n = M.shape[0]
    eye = jnp.eye(n, dtype=M.dtype)

    def cond(c):
        return (c[3] < iterations) & ~c[4]

    def body(c):
        Mk, Q, R, k, _ = c
        lu, piv, _ = jax.lax.linalg.lu(Mk)
        Mi = jax.scipy.linalg.lu_solve((lu, piv), eye)
        ck = jnp.exp(jnp.mean(jnp.log(jnp.abs(jnp.diag(lu)))))  # |det Mk|^(1/n)
        ck = jnp.where(jnp.isfinite(ck) & (ck > 0), ck, 1.0)
        Mn = 0.5 * (Mk / ck + ck * Mi)
        done = jnp.max(jnp.abs(Mn - Mk)) <= 1e-14 * jnp.max(jnp.abs(Mn))  # quadratic: Q, R converge with it
        return Mn, 0.5 * (Q / ck + ck * (Mi.T @ Q @ Mi)), 0.5 * (R / ck + ck * (Mi @ R @ Mi.T)), k + 1, done

    c = jax.lax.while_loop(cond, body, (M, eye, eye, 0, jnp.asarray(False)))
    S, Q, R, _, _ = jax.lax.fori_loop(0, 2, lambda _, c: body(c), c)  # two more: Q, R lag M slightly
    P, R = 0.25 * (Q + Q.T), 0.25 * (R + R.T)
    return P, R, S


def _evaluate(A, s):
    """(valid, g, dg/ds, P, R) at s: valid iff A - s I is Hurwitz (P > 0), g = -log trace P."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    P, R, S = _gramians(A - s * eye)
    f = jnp.trace(P)
    chol = jnp.linalg.cholesky(P)
    valid = (
        jnp.all(jnp.isfinite(chol))
        & jnp.all(jnp.isfinite(R))
        & (jnp.max(jnp.abs(S + eye)) <= 1e-6)
        & jnp.isfinite(f)
        & (f > 0)
    )
    fs = jnp.where(valid, f, 1.0)
    g = -jnp.log(fs)
    dg = 2.0 * jnp.sum(R * P) / fs  # -f'/f, f' = d trace P / ds = -2 tr(R P) < 0
    return valid, g, dg, P, R


def _smoothed_root(A: jax.Array, eps: jax.Array):
    """The root s of trace P(s) = 1/eps, by Newton's method on g(s) = -log trace P(s) inside a bracket.

    Bracket: lo = trace(A)/n <= alpha (the mean real part of the eigenvalues) and
    hi = omega + n eps/2 >= the root (omega = max eig((A + A^T)/2), the numerical abscissa:
    ||e^{At}||_F^2 <= n e^{2 omega t}). Start: the computed spectral abscissa + eps/2 (a lower
    bound of the root if the eigenvalues were exact). A point where A - s I is not Hurwitz
    raises lo and the next point steps right by a growing step (x4); a Newton step leaving
    (lo, hi) is replaced by bisection; one more Newton step from the last point. The
    eigenvalues only choose the start: the result is the root, however inaccurate they are.
    Returns (s, P(s), R(s)).
    """
    n = A.shape[0]
    target = jnp.log(eps)  # g = log(1 / trace P) = log eps at the root
    lo0 = jnp.trace(A) / n
    hi0 = jnp.max(jnp.linalg.eigvalsh(0.5 * (A + A.T))) + 0.5 * n * eps
    s0 = jnp.clip(jnp.max(jnp.linalg.eigvals(A).real) + 0.5 * eps, lo0, hi0)

    def newton(s, valid, g, dg):
        return s + (target - g) / jnp.where(valid & (dg > 0), dg, 1.0)

    def cond(c):
        return (~c["done"]) & (c["it"] < _ROOT_ITERATIONS)

    def body(c):
        s = c["s"]
        valid, g, dg, _, _ = _evaluate(A, s)
        left = (~valid) | (g < target)
        lo = jnp.where(left, jnp.maximum(c["lo"], s), c["lo"])
        hi = jnp.where(left, c["hi"], jnp.minimum(c["hi"], s))
        sn = newton(s, valid, g, dg)
        newton_ok = valid & (dg > 0) & (sn > lo) & (sn < hi)
        mid = 0.5 * (lo + hi)
        step = jnp.where(valid, mid, jnp.minimum(lo + c["d"], mid))
        s_new = jnp.where(newton_ok, sn, step)
        d = jnp.where(valid, c["d"], 4.0 * c["d"])
        tol = _ROOT_RTOL * (1.0 + jnp.abs(s))
        done = (newton_ok & (jnp.abs(s_new - s) <= tol)) | (hi - lo <= tol)
        return {"s": s_new, "lo": lo, "hi": hi, "d": d, "it": c["it"] + 1, "done": done}

    c0 = {"s": s0, "lo": lo0, "hi": hi0, "d": eps + 0.0 * s0, "it": 0, "done": jnp.asarray(False)}
    c = jax.lax.while_loop(cond, body, c0)
    valid, g, dg, P, R = _evaluate(A, c["s"])
    # Fallback where the last point is not valid (no convergence: the root lies within rounding
    # of alpha, e.g. eps ~ 1e-15 |alpha|): the bracket's upper end, the smoothed abscissa of a
    # larger eps' = 1 / trace P(hi) (still an upper bound of alpha, smooth; never nan).
    v_hi, g_hi, dg_hi, P_hi, R_hi = _evaluate(A, c["hi"])
    s = jnp.where(valid, newton(c["s"], valid, g, dg), c["hi"])
    return s, jnp.where(valid, P, P_hi), jnp.where(valid, R, R_hi)


@jax.custom_jvp
def _smoothed(A: jax.Array, eps: jax.Array) -> jax.Array:
    return _smoothed_root(A, eps)[0]


@_smoothed.defjvp
def _smoothed_jvp(primals, tangents):
    A, eps = primals
    dA, deps = tangents
    s, P, R = _smoothed_root(A, eps)
    # (P, R at the last iterate, within ~1e-12 of the root: the derivative's error is of that order.)
    # Implicit function theorem on F(s, A, eps) = trace P(s, A) - 1/eps = 0:
    # d trace P = 2 tr(R P dA) - 2 tr(R P) ds, so ds = tr(R P dA) / tr(R P) + deps / (2 eps^2 tr(R P)).
    RP = jnp.sum(R * P)
    G = (P @ R) / RP  # d s / d A_ij (row-major): tr(R P dA) = sum_ij (P R)_ij dA_ij
    return s, jnp.sum(G * dA) + deps / (2.0 * eps**2 * RP)


def smoothed_abscissa(A: jax.Array, eps: float | jax.Array = SMOOTH_EPS) -> jax.Array:
    """The smoothed spectral abscissa of a real square matrix (Vanbiervliet et al. 2009) [1/s].

    The unique s > alpha(A) with

        integral_0^inf ||exp((A - s I) t)||_F^2 dt = trace P(s) = 1 / eps,
        (A - s I)^T P + P (A - s I) + I = 0,

    found by a safeguarded Newton iteration on log trace P(s) (each step one Lyapunov solve
    by the matrix sign function, n x n inverses only). Properties, alpha the spectral
    abscissa and n the dimension:

    - alpha + eps/2 <= smoothed_abscissa(A, eps) <= alpha + kappa(V)^2 n eps/2 (A = V diag V^-1
      diagonalisable; for a defective eigenvalue with a Jordan block of size k the gap
      shrinks like eps^(1/(2k-1)) instead), so it is an upper bound of alpha that tends to
      alpha as eps -> 0, and < 0 implies stability;
    - it is smooth (analytic) in A wherever it is finite, repeated eigenvalues included, and
      well conditioned there: its gradient, d s / dA = P R / tr(P R) (R the dual Gramian,
      (A - s) R + R (A - s)^T + I = 0), is bounded; the abscissa's, u v^T / (u^T v), is not;
    - it depends on the coordinates (unlike alpha): apply it to a well-scaled matrix whose
      scaling is itself smooth in the parameters (:func:`frobenius_balanced`,
      :func:`smooth_loop_matrix`); it is invariant under orthogonal similarity and shifts
      exactly with A + c I;
    - if the root lies within rounding of alpha (eps below ~1e-14 |alpha|) the iteration
      cannot converge and the value is that of a larger eps (still >= alpha), never nan.

    Derivatives (forward and reverse, in A and eps) come from the implicit function
    theorem at the root, not from the iteration. ``eps`` [1/s] > 0.
    """
    A = jnp.asarray(A, dtype=jnp.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"smoothed_abscissa: A must be a square matrix, got shape {A.shape}")
    if not isinstance(eps, jax.core.Tracer) and not (float(eps) > 0 and math.isfinite(float(eps))):
        raise ValueError(f"smoothed_abscissa: eps must be finite and > 0 [1/s], got {eps}")
    return _smoothed(A, jnp.asarray(eps, dtype=A.dtype))


def _balance_weights(x, A):
    """log-sum-exp pieces of ||D^-1 A D||_F^2 (off-diagonal): (log F, W = entry weights summing to 1)."""
    n = A.shape[0]
    off = ~jnp.eye(n, dtype=bool)
    a2 = jnp.where(off, A * A, 0.0)
    nz = a2 > 0
    z = jnp.where(nz, jnp.log(jnp.where(nz, a2, 1.0)) + 2.0 * (x[None, :] - x[:, None]), -jnp.inf)
    lse = jax.scipy.special.logsumexp(z)
    return lse, jnp.where(nz, jnp.exp(z - lse), 0.0)


def _balance_objective(x: jax.Array, A: jax.Array) -> jax.Array:
    """log ||D^-1 A D||_F^2 (off-diagonal part, D = diag(exp(x))) + BALANCE_REG/2 |x - mean x|^2 + mean(x)^2/2.

    Convex in x (a log-sum-exp of affine functions); the last term fixes the free shift.
    """
    xc = x - jnp.mean(x)
    return _balance_weights(x, A)[0] + 0.5 * BALANCE_REG * jnp.sum(xc * xc) + 0.5 * jnp.mean(x) ** 2


def _balance_grad(x, A):
    """Gradient of :func:`_balance_objective` in x: 2 (column sums - row sums of W) + the regulariser's."""
    n = A.shape[0]
    _, W = _balance_weights(x, A)
    return 2.0 * (W.sum(axis=0) - W.sum(axis=1)) + BALANCE_REG * (x - jnp.mean(x)) + jnp.mean(x) / n


def _balance_hess(x, A):
    """Hessian in x: 4 (diag(r + c) - W - W^T) - g g^T (log-sum-exp) + the regulariser's."""
    n = A.shape[0]
    _, W = _balance_weights(x, A)
    r, c = W.sum(axis=1), W.sum(axis=0)
    g = 2.0 * (c - r)
    ones = jnp.full((n, n), 1.0 / n, dtype=A.dtype)
    return (
        4.0 * (jnp.diag(r + c) - W - W.T)
        - g[:, None] * g[None, :]
        + BALANCE_REG * (jnp.eye(n, dtype=A.dtype) - ones)
        + ones / n
    )


def _balance_solve(A: jax.Array) -> jax.Array:
    x = jax.lax.stop_gradient(jnp.log(2.0) * balance(A))  # integer Osborne: a close start
    x = x - jnp.mean(x)
    A = jax.lax.stop_gradient(A)

    def step(_, x):
        g = _balance_grad(x, A)
        H = _balance_hess(x, A)
        dx = jnp.linalg.solve(H, g)
        lam = jnp.sqrt(jnp.maximum(g @ dx, 0.0))  # Newton decrement: damped while far
        return x - dx / (1.0 + jnp.where(lam > 0.25, lam, 0.0))

    return jax.lax.fori_loop(0, _BALANCE_NEWTON, step, x)


@jax.custom_jvp
def frobenius_balance(A: jax.Array) -> jax.Array:
    """x (n,): log scalings with D = diag(exp(x)) minimising ||D^-1 A D||_F (off-diagonal), mean 0.

    Convex in x (a log-sum-exp); a tiny Tikhonov term (``BALANCE_REG``) keeps it finite for a
    reducible matrix (whose infimum is at infinity). Unlike the integer Osborne scaling of
    :func:`~qcar_jax.integrators.balance` (piecewise constant), x is a smooth function of A
    (where the off-diagonal pattern is fixed; entries enter squared): derivatives by the
    implicit function theorem. For an irreducible A the balanced matrix ``D^-1 A D`` is, up
    to the regulariser, the same for A and for any E^-1 A E, E positive diagonal (tested on
    dense matrices). Caveat: on the chapter's loop the optimum is flat in some directions
    (couplings far below the 1e4-sized entries barely change the norm), the regulariser
    decides there, and the smoothed abscissa of the balanced loop moved by 0.01-0.05 rad/s
    when the input was rescaled at random by e^(+-5): the measure is smooth, not invariant.
    """
    return _balance_solve(A)


@frobenius_balance.defjvp
def _frobenius_balance_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    x = _balance_solve(A)
    H = _balance_hess(x, A)
    _, dg = jax.jvp(lambda M: _balance_grad(x, M), (A,), (dA,))
    return x, -jnp.linalg.solve(H, dg)


def frobenius_balanced(A: jax.Array) -> jax.Array:
    """``D^-1 A D`` with D from :func:`frobenius_balance` (smooth in A)."""
    x = frobenius_balance(A)
    return A * jnp.exp(x[None, :] - x[:, None])
