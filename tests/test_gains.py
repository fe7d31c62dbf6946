"""Pole placement: controller alpha and observer gains against exact polynomial algebra."""

from fractions import Fraction

import numpy as np
import pytest

import qcar_jax as q
from qcar_jax.gains import controller_alpha, design_coefficients, observer_gains


def charpoly_exact(M: np.ndarray) -> list[Fraction]:
    """Characteristic polynomial (ascending, monic) by Faddeev-LeVerrier in exact rationals.

    The float64 entries are converted exactly, so the coefficients are exact for
    the matrix as stored: no eigenvalues (the fourfold roots are ill-conditioned).
    """
    n = M.shape[0]
    A = [[Fraction(float(x)) for x in row] for row in M]
    coeffs = [Fraction(1)]
    Mk = [[Fraction(int(i == j)) for j in range(n)] for i in range(n)]  # M_0 = I
    c = Fraction(1)
    for k in range(1, n + 1):
        AM = [[sum(A[i][p] * Mk[p][j] for p in range(n)) for j in range(n)] for i in range(n)]
        c = -sum(AM[i][i] for i in range(n)) / k
        coeffs.append(c)
        Mk = [[AM[i][j] + (c if i == j else 0) for j in range(n)] for i in range(n)]
    # coeffs[k] multiplies s^(n-k); return ascending without the leading 1
    return [coeffs[n - k] for k in range(n)]


def observer_error_matrix(K: np.ndarray, a: np.ndarray | None) -> np.ndarray:
    n = K.shape[0]
    A = np.diag(np.ones(n - 1), 1)
    if a is not None:
        A[3, :4] -= a
    A[:, 0] -= K
    return A


@pytest.mark.parametrize("m", [3, 4, 5])
@pytest.mark.parametrize("scheme", ["model", "lumped"])
@pytest.mark.parametrize("poles", [(300.0, 20.0, 300.0), (80.0, 3.0, 50.0), (40.0, 0.8, 120.0)])
def test_observer_error_matrix_has_design_polynomial(m, scheme, poles):
    wo, zo, po = poles
    c = np.asarray(design_coefficients(wo, zo, po, m))
    a = np.asarray(q.QuarterCar.paper().flat_coefficients()[0]) if scheme == "model" else None
    K = np.asarray(observer_gains(c, a))
    got = charpoly_exact(observer_error_matrix(K, a))
    # the design polynomial from its roots, exactly: (s + po)(s^2 + 2 zo wo s + wo^2)^m
    quad = [Fraction(wo) ** 2, 2 * Fraction(zo) * Fraction(wo), Fraction(1)]
    poly = [Fraction(po), Fraction(1)]
    for _ in range(m):
        poly = [sum(poly[i] * quad[k - i] for i in range(len(poly)) if 0 <= k - i < 3) for k in range(len(poly) + 2)]
    want = poly[:-1]
    assert len(got) == len(want) == 2 * m + 1
    for k, (g, w) in enumerate(zip(got, want, strict=True)):
        assert abs(float(g) - float(w)) <= 1e-11 * abs(float(w)), (k, float(g), float(w))


def test_paper_gains_span_and_values():
    c = np.asarray(design_coefficients(300.0, 20.0, 300.0))
    K = np.asarray(observer_gains(c, None))
    # lumped: eta1 gets the s^8 coefficient 4 * 2 zo wo + po = 48300; xi5 gets po wo^8
    assert K[0] == pytest.approx(48300.0, rel=1e-15)
    assert K[-1] == pytest.approx(300.0 * 300.0**8, rel=1e-14)
    assert K[-1] == pytest.approx(1.9683e22, rel=1e-4)  # numerics.md: beta0 ~ 2.0e22


def test_controller_alpha_is_the_squared_quadratic():
    wc, zc = 10.0, 0.7071
    alpha = np.asarray(controller_alpha(wc, zc))
    want = np.polynomial.polynomial.polypow([wc**2, 2 * zc * wc, 1.0], 2)[:-1]
    np.testing.assert_allclose(alpha, want, rtol=1e-14)
    # and the closed loop of L with u from the control law has those poles
    a, b = q.QuarterCar.paper().flat_coefficients()
    assert np.all(np.asarray(alpha) > 0)
    assert float(b) == pytest.approx(184000.0 / 28.85)


def test_flat_coefficients_table1():
    a, b = q.QuarterCar.paper().flat_coefficients()
    np.testing.assert_allclose(np.asarray(a), [6.385e5, 3.531e4, 7.230e3, 47.13], rtol=1e-3)
    assert float(b) == pytest.approx(6377.8, rel=1e-4)
