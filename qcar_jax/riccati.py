"""Continuous-time algebraic Riccati and Lyapunov equations, differentiable, in JAX.

:func:`care` returns the stabilising solution X of

    A'X + X A - (X B + N) R^-1 (B'X + N') + Q = 0

(the LQR equation with a cross term N; the Kalman filter's is its dual,
:func:`kalman_care`). Forward pass: the matrix sign function of the
Hamiltonian (Roberts 1971; Newton's iteration with determinant scaling, a
fixed number of steps, a fixed point once converged), its invariant subspace
read off by least squares, then Newton-Kleinman steps (each one Lyapunov
solve) polish X to full accuracy. The derivative is not taken through these
iterations: it comes from the implicit function theorem (``jax.custom_jvp``):
with K = R^-1 (B'X + N') and A_c = A - B K,

    A_c' dX + dX A_c + dQ + dA'X + X dA - (X dB + dN) K - K'(dB'X + dN') + K' dR K = 0,

one more Lyapunov solve with the primal A_c (linear in the tangents, so
reverse mode works too).

The problems here are small (n <= 5), so the Lyapunov equation is solved
through its Kronecker form (an n^2 x n^2 dense system). No scaling is done
here: callers pass well-scaled matrices (see :mod:`qcar_jax.baselines`).
Whether a stabilising solution exists is checked eagerly, on concrete values,
by :func:`hamiltonian_margin` (the callers do it, to name the field at fault);
inside traced code a problem without one gives a meaningless X, not an error.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["care", "kalman_care", "lyapunov", "hamiltonian", "hamiltonian_margin"]

SIGN_ITERATIONS = 40  # Newton steps of the sign function (quadratic: ~10 suffice here)
KLEINMAN_STEPS = 3  # polishing Newton steps on the Riccati equation itself


@jax.jit
def lyapunov(A: jax.Array, M: jax.Array) -> jax.Array:
    """X with A'X + X A + M = 0 (A: (n, n) with no eigenvalue pair summing to zero)."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    # Row-major vec: vec(A'X) = (A' kron I) vec(X), vec(X A) = (I kron A') vec(X).
    L = jnp.kron(A.T, eye) + jnp.kron(eye, A.T)
    X = jnp.linalg.solve(L, -M.reshape(n * n)).reshape(n, n)
    return 0.5 * (X + X.T)


def _reduce(A, B, Q, R, N):
    """Remove the cross term: A_r = A - B R^-1 N', Q_r = Q - N R^-1 N', G = B R^-1 B'."""
    Ri_Bt = jnp.linalg.solve(R, B.T)
    Ri_Nt = jnp.linalg.solve(R, N.T)
    Ar = A - B @ Ri_Nt
    Qr = Q - N @ Ri_Nt
    G = B @ Ri_Bt
    return Ar, 0.5 * (Qr + Qr.T), 0.5 * (G + G.T)


def hamiltonian(A, B, Q, R, N=None):
    """The Hamiltonian matrix [[A_r, -G], [-Q_r, -A_r']] of the CARE (2n x 2n)."""
    A, B, Q, R = (jnp.asarray(x, dtype=jnp.float64) for x in (A, B, Q, R))
    N = jnp.zeros(B.shape, dtype=A.dtype) if N is None else jnp.asarray(N, dtype=jnp.float64)
    Ar, Qr, G = _reduce(A, B, Q, R, N)
    return jnp.block([[Ar, -G], [-Qr, -Ar.T]])


def hamiltonian_margin(A, B, Q, R, N=None) -> float:
    """Distance of the Hamiltonian's eigenvalues from the imaginary axis, relative to their size.

    NumPy, on concrete values. A stabilising solution exists iff (A, B) is
    stabilisable and the Hamiltonian has no imaginary-axis eigenvalue (which
    happens when a mode on the axis is unobservable in the reduced cost
    Q_r). Near zero (below ~1e-9) means: no stabilising solution.
    """
    A, B, Q, R = (np.asarray(x, dtype=float) for x in (A, B, Q, R))
    N = np.zeros(B.shape) if N is None else np.asarray(N, dtype=float)
    Ar = A - B @ np.linalg.solve(R, N.T)
    Qr = Q - N @ np.linalg.solve(R, N.T)
    G = B @ np.linalg.solve(R, B.T)
    lam = np.linalg.eigvals(np.block([[Ar, -G], [-Qr, -Ar.T]]))
    size = max(1.0, float(np.max(np.abs(lam))))
    return float(np.min(np.abs(lam.real))) / size


def _sign(H: jax.Array) -> jax.Array:
    """Matrix sign function by the scaled Newton iteration Z <- (Z / c + c Z^-1) / 2."""
    n2 = H.shape[0]

    eye = jnp.eye(n2, dtype=H.dtype)

    def body(_, Z):
        lu, piv = jax.scipy.linalg.lu_factor(Z)  # one LU for both the inverse and |det|
        Zi = jax.scipy.linalg.lu_solve((lu, piv), eye)
        logdet = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(lu))))
        c = jnp.exp(logdet / n2)  # determinant scaling: |det(Z / c)| = 1
        c = jnp.where(jnp.isfinite(c) & (c > 0), c, 1.0)
        return 0.5 * (Z / c + c * Zi)

    return jax.lax.fori_loop(0, SIGN_ITERATIONS, body, H)


def _care_solve(A, B, Q, R, N):
    n = A.shape[0]
    Ar, Qr, G = _reduce(A, B, Q, R, N)
    H = jnp.block([[Ar, -G], [-Qr, -Ar.T]])
    W = _sign(H)
    # The stable invariant subspace is the null space of W + I: [W11 + I, W12; W21, W22 + I] [I; X] = 0.
    eye = jnp.eye(n, dtype=A.dtype)
    lhs = jnp.concatenate([W[:n, n:], W[n:, n:] + eye], axis=0)
    rhs = -jnp.concatenate([W[:n, :n] + eye, W[n:, :n]], axis=0)
    q, r = jnp.linalg.qr(lhs)  # least squares (lhs has full column rank n)
    X = jax.scipy.linalg.solve_triangular(r, q.T @ rhs)
    X = 0.5 * (X + X.T)

    def kleinman(_, X):
        Ac = Ar - G @ X
        return lyapunov(Ac, Qr + X @ G @ X)

    return jax.lax.fori_loop(0, KLEINMAN_STEPS, kleinman, X)


@jax.custom_jvp
def _care(A, B, Q, R, N):
    return _care_solve(A, B, Q, R, N)


@_care.defjvp
def _care_jvp(primals, tangents):
    A, B, Q, R, N = primals
    dA, dB, dQ, dR, dN = tangents
    X = _care(A, B, Q, R, N)
    K = jnp.linalg.solve(R, B.T @ X + N.T)
    Ac = A - B @ K
    M = dQ + dA.T @ X + X @ dA - (X @ dB + dN) @ K - K.T @ (dB.T @ X + dN.T) + K.T @ dR @ K
    return X, lyapunov(Ac, 0.5 * (M + M.T))


@jax.jit
def _care_jit(A, B, Q, R, N):
    return _care(A, B, 0.5 * (Q + Q.T), 0.5 * (R + R.T), N)


def care(A, B, Q, R, N=None) -> jax.Array:
    """Stabilising solution X (n, n) of A'X + XA - (XB + N) R^-1 (B'X + N') + Q = 0.

    Args:
      A: (n, n); B: (n, p); Q: (n, n) symmetric; R: (p, p) symmetric positive
        definite; N: (n, p) cross weight (default 0).

    The LQR gain is K = R^-1 (B'X + N') (u = -K x). Differentiable in every
    argument (forward and reverse mode) where the solution exists.
    """
    A, B, Q, R = (jnp.asarray(x, dtype=jnp.float64) for x in (A, B, Q, R))
    N = jnp.zeros(B.shape, dtype=A.dtype) if N is None else jnp.asarray(N, dtype=jnp.float64)
    return _care_jit(A, B, Q, R, N)


def kalman_care(A, C, W, V) -> jax.Array:
    """Steady-state error covariance P of the Kalman-Bucy filter: A P + P A' - P C'V^-1 C P + W = 0.

    ``W`` is the process-noise intensity mapped into the state (G W_w G'),
    ``V`` the measurement-noise intensity; the gain is L = P C' V^-1.
    """
    A, C = jnp.asarray(A, dtype=jnp.float64), jnp.asarray(C, dtype=jnp.float64)
    return care(A.T, C.T, W, V)
