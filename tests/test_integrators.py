"""The matrix functions behind the step, against SciPy, and the reason for the coordinates."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

import qcar_jax as q
from qcar_jax.integrators import balance, expm, phi_weights

H = 1e-3


def _loop(scheme, coords):
    cl = q.closed_loop(q.QuarterCar.paper(), q.QuarterCar.paper(), q.Poles.paper(), scheme)
    A = np.asarray(cl.A)
    B = np.stack([np.asarray(cl.b_nl), np.asarray(cl.b_road)], axis=1)
    if coords == "error":
        Tm, Ti = (np.asarray(x) for x in cl.error_coordinates())
        A, B = Tm @ A @ Ti, Tm @ B
    d = 2.0 ** np.asarray(balance(jnp.asarray(A)))
    assert np.all(np.log2(d) == np.round(np.log2(d)))  # exact powers of two
    return A * d[None, :] / d[:, None], B / d[:, None]


@pytest.mark.parametrize("scheme", ["model", "lumped", "passive"])
def test_expm_and_phi_functions_match_scipy(scheme):
    A, B = _loop(scheme, "error")
    E, P = phi_weights(jnp.asarray(H * A), jnp.asarray(H * B))
    E_ref = sla.expm(H * A)
    assert np.max(np.abs(np.asarray(E) - E_ref)) <= 1e-12 * np.max(np.abs(E_ref))
    # phi_k(hA) hB from SciPy's expm of the augmented matrix, built independently here
    N, p = B.shape
    aug = np.zeros((N + 4 * p, N + 4 * p))
    aug[:N, :N] = H * A
    aug[:N, N : N + p] = H * B
    for k in range(3):
        aug[N + k * p : N + (k + 1) * p, N + (k + 1) * p : N + (k + 2) * p] = np.eye(p)
    # SciPy's expm of the unscaled augmented matrix is itself inaccurate (the
    # road column dominates its norm), so compare column by column after scaling
    for j in range(p):
        s = np.max(np.abs(H * A)) / np.max(np.abs(H * B[:, j]))
        aug_j = aug.copy()
        aug_j[:N, N : N + p] = 0.0
        aug_j[:N, N + j] = H * B[:, j] * s
        ex = sla.expm(aug_j)
        for k in range(4):
            want = ex[:N, N + k * p + j] / s
            got = np.asarray(P)[k, :, j]
            assert np.max(np.abs(got - want)) <= 1e-11 * np.max(np.abs(want)), (j, k)


def test_plain_expm_matches_scipy_on_a_rough_matrix():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(9, 9)) * 3.0
    np.testing.assert_allclose(np.asarray(expm(jnp.asarray(M))), sla.expm(M), rtol=1e-11, atol=1e-11)


def test_error_coordinates_remove_the_transient_hump():
    """numerics.md's error floor: ||e^{hA}|| is 5.6e4 in balanced X, ~1 in error coordinates."""
    A_x, _ = _loop("model", "x")
    A_y, _ = _loop("model", "error")
    hump_x = np.linalg.norm(sla.expm(H * A_x), 2)
    hump_y = np.linalg.norm(sla.expm(H * A_y), 2)
    assert hump_x > 1e4
    assert hump_y < 2.0
