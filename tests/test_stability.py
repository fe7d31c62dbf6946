"""The linearised closed loop's eigenvalues and spectral abscissa, and their derivatives.

Independent reference: the closed loop assembled in exact rational arithmetic
by ``tests/reference.py`` (its own error coordinates and balancing), whose
eigenvalues SciPy computes.
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import qcar_jax as q
from qcar_jax.stability import closed_loop_abscissa, closed_loop_eigenvalues, spectral_abscissa, stable_mass_range

sys.path.insert(0, str(Path(__file__).parent))
from reference import PAPER_POLES, TABLE1_CAR, _build_system  # noqa: E402

CAR = q.QuarterCar.paper()
POLES = q.Poles.paper()
SLOW = q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0)


def _reference_abscissa(plant: q.QuarterCar, poles: q.Poles, scheme: str) -> float:
    pd = {k: float(getattr(plant, k)) for k in TABLE1_CAR}
    po = {k: float(getattr(poles, k)) for k in PAPER_POLES}
    M = _build_system(pd, dict(TABLE1_CAR), po, scheme, 4, 2170.0).M
    return float(np.max(scipy.linalg.eigvals(M).real))


@pytest.mark.parametrize("scheme", ["model", "lumped"])
@pytest.mark.parametrize(
    "plant, poles",
    [
        (CAR.replace(ms=1.3 * CAR.ms), POLES),  # unstable, simple rightmost eigenvalue
        (CAR.replace(ms=0.8 * CAR.ms, kt=2.0e5, cs=1500.0), SLOW),
        (CAR.replace(ms=1.1 * CAR.ms, mu=25.0), SLOW),
    ],
)
def test_abscissa_matches_independent_exact_build(scheme, plant, poles):
    ours = float(closed_loop_abscissa(plant, CAR, poles, scheme))
    ref = _reference_abscissa(plant, poles, scheme)
    assert abs(ours - ref) <= 1e-6 * max(1.0, abs(ref)), (ours, ref)


def test_nominal_model_scheme_places_the_design_roots():
    """Separation principle: at the nominal plant the loop's characteristic polynomial is
    (s^2 + 2 zc wc s + wc^2)^2 (s + po)(s^2 + 2 zo wo s + wo^2)^4. The roots are fourfold
    (so individually ill-conditioned); their symmetric functions are not: compare the
    polynomial's coefficients, relative to the size of each."""
    for poles in (POLES, SLOW):
        ev = np.asarray(closed_loop_eigenvalues(CAR, CAR, poles, "model"))
        p = poles
        ctrl = np.polynomial.polynomial.polypow([p.wc**2, 2 * p.zc * p.wc, 1.0], 2)
        obs = np.polynomial.polynomial.polymul(
            [p.po, 1.0], np.polynomial.polynomial.polypow([p.wo**2, 2 * p.zo * p.wo, 1.0], 4)
        )
        want = np.polynomial.polynomial.polymul(ctrl, obs)[::-1]  # descending
        got = np.real(np.poly(ev))
        # coefficient k scales like (largest root)^k: normalise the roots first
        scale = np.max(np.abs(ev))
        k = np.arange(len(want))
        np.testing.assert_allclose(got / scale**k, want / scale**k, rtol=0, atol=1e-9)


def test_abscissa_derivative_matches_finite_differences():
    plant = CAR.replace(ms=1.3 * CAR.ms)
    g = jax.grad(lambda p: closed_loop_abscissa(plant, CAR, p, "model"))(POLES)
    for name in ("wc", "zc", "wo", "zo", "po"):
        base = float(getattr(POLES, name))
        h = 1e-5 * base
        f = [float(closed_loop_abscissa(plant, CAR, POLES.replace(**{name: base + s * h}), "model")) for s in (1, -1)]
        fd = (f[0] - f[1]) / (2 * h)
        assert abs(float(getattr(g, name)) - fd) <= 1e-5 * abs(fd) + 1e-9, (name, float(getattr(g, name)), fd)


def test_abscissa_derivative_of_a_matrix_and_a_defective_one():
    A = jnp.array([[-1.0, 2.0, 0.0], [0.0, -3.0, 1.0], [0.5, 0.0, -2.0]])
    dA = jnp.array([[0.1, -0.2, 0.3], [0.0, 0.4, -0.1], [0.2, 0.1, 0.0]])
    _, jvp = jax.jvp(spectral_abscissa, (A,), (dA,))
    h = 1e-6
    fd = (float(np.max(np.linalg.eigvals(A + h * dA).real)) - float(np.max(np.linalg.eigvals(A - h * dA).real))) / (
        2 * h
    )
    assert abs(float(jvp) - fd) < 1e-7
    # A Jordan block: not differentiable; the rule must still return something finite.
    J = jnp.array([[-1.0, 1.0], [0.0, -1.0]])
    g = jax.grad(spectral_abscissa)(J)
    assert np.all(np.isfinite(np.asarray(g)))


def test_paper_poles_are_fragile_to_a_heavier_body_and_simulation_agrees():
    """The finding the project is built around: the paper's poles tolerate only a
    few per cent of sprung-mass error; the linearised range must agree with rollouts."""
    lo, hi = stable_mass_range(CAR, CAR, POLES, "model")
    assert lo < CAR.ms < hi
    assert hi < 1.02 * CAR.ms and lo > 0.9 * CAR.ms
    road = q.roads.paper()
    inside = q.simulate(CAR.replace(ms=0.5 * (CAR.ms + hi)), POLES, road, scheme="model", nominal=CAR, T=15.0)
    outside = q.simulate(CAR.replace(ms=1.01 * hi), POLES, road, scheme="model", nominal=CAR, T=15.0)
    assert bool(inside.stable) and float(jnp.max(jnp.abs(inside.zs))) < 0.2
    assert not bool(outside.stable)
    # Slower poles: a wide range.
    lo2, hi2 = stable_mass_range(CAR, CAR, SLOW, "model")
    assert lo2 < 0.7 * CAR.ms and hi2 > 1.4 * CAR.ms
