"""The smoothed spectral abscissa (a stability measure smooth at repeated roots) and its uses.

Independent references: eigenvalues (NumPy) where they are simple; SciPy's
solve_continuous_lyapunov + brentq for the defining equation; central finite
differences for derivatives; the loop assembled in exact rational arithmetic
(tests/reference.py) for the accurate error-coordinate matrix.
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

import qcar_jax as q
from qcar_jax import stability as st
from qcar_jax.objective import Objective, scenario_objective, stability_penalty

sys.path.insert(0, str(Path(__file__).parent))
from reference import PAPER_POLES, TABLE1_CAR, _build_system  # noqa: E402

CAR = q.QuarterCar.paper()
POLES = q.Poles.paper()
NAMES = ("wc", "zc", "wo", "zo", "po")

smoothed = jax.jit(st.smoothed_abscissa)


def _random_stable(seed: int, n: int) -> np.ndarray:
    """A non-normal matrix with simple eigenvalues, shifted to alpha = -0.5 - U(0, 2)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    a = np.max(np.linalg.eigvals(A).real)
    return A - (a + 0.5 + 2.0 * rng.uniform()) * np.eye(n)


def _scipy_smoothed(A: np.ndarray, eps: float) -> float:
    """The root of trace P(s) = 1/eps, P from SciPy, bracketed by the bounds alpha + eps/2 and omega + n eps/2."""
    n = A.shape[0]
    alpha = np.max(np.linalg.eigvals(A).real)
    omega = np.max(np.linalg.eigvalsh(0.5 * (A + A.T)))

    def g(s):
        P = scipy.linalg.solve_continuous_lyapunov((A - s * np.eye(n)).T, -np.eye(n))
        return np.trace(P) * eps - 1.0

    lo = alpha + 0.5 * eps * (1 - 1e-6)  # trace P >= 1 / (2 (s - alpha)) > 1/eps there
    hi = omega + 0.5 * n * eps
    return scipy.optimize.brentq(g, lo, hi, xtol=1e-14, rtol=1e-15, maxiter=500)


@pytest.mark.parametrize("seed, n", [(0, 5), (1, 9), (2, 13)])
def test_bounds_by_the_eigenvalues_and_the_limit_eps_to_zero(seed, n):
    """alpha + eps/2 <= sigma <= alpha + kappa(V)^2 n eps / 2, so sigma -> alpha as eps -> 0."""
    A = _random_stable(seed, n)
    w, V = np.linalg.eig(A)
    alpha = np.max(w.real)
    kappa2 = np.linalg.cond(V) ** 2
    gaps = []
    for eps in (1.0, 1e-2, 1e-4, 1e-6, 1e-8):
        s = float(smoothed(jnp.asarray(A), eps))
        assert s >= alpha + 0.5 * eps * (1 - 1e-9), (eps, s, alpha)
        assert s <= alpha + 0.5 * n * kappa2 * eps * (1 + 1e-9), (eps, s, alpha)
        gaps.append(s - alpha)
    assert np.all(np.diff(gaps) < 0)
    assert gaps[-1] <= 1e-6


@pytest.mark.parametrize("seed, n, eps", [(3, 4, 0.1), (4, 8, 1e-3), (5, 13, 1e-6)])
def test_matches_scipy_lyapunov_and_brentq(seed, n, eps):
    A = _random_stable(seed, n)
    ref = _scipy_smoothed(A, eps)
    assert abs(float(smoothed(jnp.asarray(A), eps)) - ref) <= 1e-11 * max(1.0, abs(ref))


def test_unstable_matrix_and_shift_equivariance():
    """An unstable matrix has a positive measure (>= alpha > 0); A + c I shifts it by c exactly."""
    A = _random_stable(6, 7)
    s0 = float(smoothed(jnp.asarray(A), 1e-3))
    s1 = float(smoothed(jnp.asarray(A + 3.0 * np.eye(7)), 1e-3))
    assert np.max(np.linalg.eigvals(A + 3.0 * np.eye(7)).real) > 0 and s1 > 0
    assert abs(s1 - (s0 + 3.0)) <= 1e-11
    assert abs(s1 - _scipy_smoothed(A + 3.0 * np.eye(7), 1e-3)) <= 1e-11


def test_lyapunov_solver_matches_scipy_on_the_loop():
    B = np.asarray(st.smooth_loop_matrix(CAR, CAR, POLES, "model"))
    for s in (-6.0, -2.0, 5.0):
        M = B - s * np.eye(13)
        P, R, S = st._gramians(jnp.asarray(M))
        Pr = scipy.linalg.solve_continuous_lyapunov(M.T, -np.eye(13))
        Rr = scipy.linalg.solve_continuous_lyapunov(M, -np.eye(13))
        assert np.linalg.norm(np.asarray(P) - Pr) <= 1e-9 * np.linalg.norm(Pr), s
        assert np.linalg.norm(np.asarray(R) - Rr) <= 1e-9 * np.linalg.norm(Rr), s
        np.testing.assert_allclose(np.asarray(S), -np.eye(13), atol=1e-12)


@pytest.mark.parametrize("scheme, eps", [("model", 1e-6), ("model", 1e-2), ("lumped", 1e-6)])
def test_loop_measure_matches_scipy_and_bounds_the_abscissa(scheme, eps):
    B = np.asarray(st.smooth_loop_matrix(CAR, CAR, POLES, scheme))
    ref = _scipy_smoothed(B, eps)
    s = float(st.closed_loop_smoothed_abscissa(CAR, CAR, POLES, scheme, eps=eps))
    assert abs(s - ref) <= 1e-9 * max(1.0, abs(ref)), (s, ref)
    assert s >= np.max(np.linalg.eigvals(B).real) + 0.5 * eps


def test_loop_measure_tends_to_the_abscissa_where_the_roots_are_simple():
    """A car off its nominal (mu = 25 kg, 10 % heavier body) and slower poles: simple roots, so
    alpha + eps/2 <= sigma <= alpha + n kappa(V)^2 eps/2 on the loop matrix too."""
    slow = q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0)
    plant = CAR.replace(ms=1.1 * CAR.ms, mu=25.0)
    B = np.asarray(st.smooth_loop_matrix(plant, CAR, slow, "model"))
    w, V = np.linalg.eig(B)
    alpha, kappa2, n = np.max(w.real), np.linalg.cond(V) ** 2, B.shape[0]
    gaps = []
    for eps in (1e-2, 1e-4, 1e-6, 1e-8):
        s = float(st.closed_loop_smoothed_abscissa(plant, CAR, slow, "model", eps=eps))
        assert alpha + 0.5 * eps - 1e-12 * abs(alpha) <= s <= alpha + 0.5 * n * kappa2 * eps + 1e-12 * abs(alpha)
        gaps.append(s - alpha)
    assert np.all(np.diff(gaps) < 0)


def test_never_nan_when_the_root_is_within_rounding_of_alpha():
    """A 30 % heavier body: alpha = +4.5e4; eps = 1e-10 puts the root 1e-15 |alpha| from alpha."""
    plant = CAR.replace(ms=1.3 * CAR.ms)
    B = np.asarray(st.smooth_loop_matrix(plant, CAR, POLES, "model"))
    alpha = np.max(np.linalg.eigvals(B).real)
    for eps in (1e-6, 1e-10):
        s = float(st.closed_loop_smoothed_abscissa(plant, CAR, POLES, "model", eps=eps))
        g = jax.grad(lambda p, e=eps: st.closed_loop_smoothed_abscissa(plant, CAR, p, "model", eps=e))(POLES)
        # alpha and the root are both computed to ~1e-8 relative here (measured: s - alpha = -6.7e-4)
        assert np.isfinite(s) and s >= alpha * (1 - 1e-7), (eps, s, alpha)
        assert s - alpha <= 1e-6 * alpha
        assert all(np.isfinite(float(getattr(g, k))) for k in NAMES)


def test_gradient_matches_central_differences_in_the_matrix_and_eps():
    A = _random_stable(7, 6)
    rng = np.random.default_rng(8)
    E = rng.normal(size=A.shape)
    for eps in (1e-1, 1e-4):
        gA, ge = jax.grad(st.smoothed_abscissa, argnums=(0, 1))(jnp.asarray(A), eps)
        h = 1e-5
        fd = (float(smoothed(jnp.asarray(A + h * E), eps)) - float(smoothed(jnp.asarray(A - h * E), eps))) / (2 * h)
        assert abs(float(jnp.sum(gA * E)) - fd) <= 1e-7 * max(1.0, abs(fd)), (eps, float(jnp.sum(gA * E)), fd)
        he = 1e-4 * eps
        fde = (float(smoothed(jnp.asarray(A), eps + he)) - float(smoothed(jnp.asarray(A), eps - he))) / (2 * he)
        assert abs(float(ge) - fde) <= 1e-6 * abs(fde), (eps, float(ge), fde)
        # forward mode agrees with reverse mode
        _, jv = jax.jvp(lambda M, e=eps: st.smoothed_abscissa(M, e), (jnp.asarray(A),), (jnp.asarray(E),))
        assert abs(float(jv) - float(jnp.sum(gA * E))) <= 1e-12 * max(1.0, abs(fd))


def _poles_along(t, u):
    return POLES.replace(**{k: getattr(POLES, k) * jnp.exp(t * u[i]) for i, k in enumerate(NAMES)})


def test_loop_gradient_matches_central_differences_in_the_poles():
    """Central differences with a step of 1e-3 relative: the loop matrix's rounding leaves a noise
    floor of ~2e-9 in the measure (see the next tests), so the differences are good to ~1e-6."""
    f = jax.jit(lambda p: st.closed_loop_smoothed_abscissa(CAR, CAR, p, "model"))
    g = jax.grad(lambda p: st.closed_loop_smoothed_abscissa(CAR, CAR, p, "model"))(POLES)
    for name in NAMES:
        base = float(getattr(POLES, name))
        h = 1e-3 * base
        fd = (float(f(POLES.replace(**{name: base + h}))) - float(f(POLES.replace(**{name: base - h})))) / (2 * h)
        assert abs(float(getattr(g, name)) - fd) <= 2e-3 * abs(fd) + 4e-9 / h, (name, float(getattr(g, name)), fd)


def test_smooth_through_a_double_root_where_the_abscissa_is_not():
    """A(theta) = [[-1, 1], [theta, -1]]: eigenvalues -1 +- sqrt(theta), a double root at theta = 0.
    The abscissa is -1 for theta <= 0 and -1 + sqrt(theta) after (infinite slope); the smoothed
    abscissa has one derivative from both sides, and moves by O(theta)."""

    def A(t):
        return jnp.array([[-1.0, 1.0], [t, -1.0]])

    eps = 1e-2
    f = jax.jit(lambda t: st.smoothed_abscissa(A(t), eps))
    df = jax.jit(jax.grad(lambda t: st.smoothed_abscissa(A(t), eps)))
    s0, d0 = float(f(0.0)), float(df(0.0))
    for t in (1e-12, 1e-10, 1e-8, 1e-6):
        for sign in (1.0, -1.0):
            ds = float(f(sign * t)) - s0
            assert abs(ds - d0 * sign * t) <= 1e-14 + 1e-3 * t, (sign * t, ds, d0 * sign * t)
            assert abs(float(df(sign * t)) - d0) <= 1e-3 * abs(d0) * max(t / 1e-6, 1e-6)
        alpha_jump = np.max(np.linalg.eigvals(np.asarray(A(t))).real) + 1.0  # sqrt(t) >> t
        assert alpha_jump >= 0.5 * np.sqrt(t)


def test_smooth_at_the_chapters_repeated_roots_unlike_the_abscissa():
    """Along a random direction of the poles through the paper design (fourfold controller and
    observer roots), perturbations of 1e-12 .. 1e-6 change the measure by O(perturbation), as its
    derivative predicts (to a rounding floor of 2e-9 = 3e-10 relative, from the matrix assembly);
    the spectral abscissa jumps by far more than the perturbation (it jumped by ~0.1-0.5 while
    loop_matrix cancelled the observer injection)."""
    rng = np.random.default_rng(0)
    u = rng.normal(size=5)
    u /= np.linalg.norm(u)
    f = jax.jit(lambda t: st.closed_loop_smoothed_abscissa(CAR, CAR, _poles_along(t, u), "model"))
    df = jax.jit(jax.grad(lambda t: st.closed_loop_smoothed_abscissa(CAR, CAR, _poles_along(t, u), "model")))
    fa = jax.jit(lambda t: st.closed_loop_abscissa(CAR, CAR, _poles_along(t, u), "model"))
    s0, d0, a0 = float(f(0.0)), float(df(0.0)), float(fa(0.0))
    jumps = []
    for t in (1e-12, 1e-11, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6):
        ds = float(f(t)) - s0
        assert abs(ds - d0 * t) <= 2e-9 + 1e-3 * abs(d0) * t, (t, ds, d0 * t)
        assert abs(float(df(t)) - d0) <= 1e-6 * abs(d0) + 1e-4 * abs(d0) * t / 1e-6, t
        jumps.append(abs(float(fa(t)) - a0))
    # For contrast, the spectral abscissa: still not smooth at a fourfold root (rounding splits
    # it; a 1e-12 change moves it by up to ~1e-5, far more than 1e-12), but since loop_matrix is
    # built without the cancellation of the observer gains no longer by 0.1-0.5 (measured 7e-6).
    assert 1e-4 > max(jumps) > 1e-9


def test_error_loop_matrix_places_the_fourfold_root_accurately():
    """Assembled without the 1e24 cancellation, the loop's abscissa at the paper design is the
    design's (-wc zc = -7.0711: the controller's double pair), as the exact rational build says;
    the same matrix up to rounding elsewhere."""
    M = _build_system(dict(TABLE1_CAR), dict(TABLE1_CAR), dict(PAPER_POLES), "model", 4, 2170.0).M
    ref = np.max(scipy.linalg.eigvals(M).real)
    A = np.asarray(st.error_loop_matrix(CAR, CAR, POLES, "model"))
    assert abs(np.max(np.linalg.eigvals(A).real) - ref) <= 1e-3
    assert abs(ref - (-POLES.wc * POLES.zc)) <= 1e-3
    plant = CAR.replace(ms=1.3 * CAR.ms)  # simple rightmost root: both assemblies agree
    a_new = np.max(np.linalg.eigvals(np.asarray(st.error_loop_matrix(plant, CAR, POLES, "lumped"))).real)
    a_old = float(st.closed_loop_abscissa(plant, CAR, POLES, "lumped"))
    assert abs(a_new - a_old) <= 1e-6 * abs(a_old)


def test_frobenius_balance_converges_and_is_smooth_on_the_loop():
    A0 = np.asarray(st.error_loop_matrix(CAR, CAR, POLES, "model"))
    x = st.frobenius_balance(jnp.asarray(A0))
    assert float(jnp.linalg.norm(st._balance_grad(x, jnp.asarray(A0)))) <= 1e-12  # converged
    B = np.asarray(st.frobenius_balanced(jnp.asarray(A0)))
    # a similarity: the same characteristic polynomial (its coefficients, not the fourfold roots)
    ev, ev0 = np.linalg.eigvals(B), np.linalg.eigvals(A0)
    scale, k = np.max(np.abs(ev0)), np.arange(14)
    np.testing.assert_allclose(np.real(np.poly(ev)) / scale**k, np.real(np.poly(ev0)) / scale**k, rtol=0, atol=1e-9)
    assert np.linalg.norm(B) < np.linalg.norm(np.asarray(st.loop_matrix(CAR, CAR, POLES, "model")))
    # derivative of the balanced matrix (implicit function theorem) vs central differences
    E = np.random.default_rng(10).normal(size=A0.shape) * A0
    _, jv = jax.jvp(st.frobenius_balanced, (jnp.asarray(A0),), (jnp.asarray(E),))
    h = 1e-6
    plus = np.asarray(st.frobenius_balanced(jnp.asarray(A0 + h * E)))
    fd = (plus - np.asarray(st.frobenius_balanced(jnp.asarray(A0 - h * E)))) / (2 * h)
    assert np.abs(np.asarray(jv) - fd).max() <= 1e-5 * np.abs(fd).max()


def test_frobenius_balance_is_invariant_under_diagonal_scaling_of_a_dense_matrix():
    rng = np.random.default_rng(12)
    A = rng.normal(size=(8, 8))
    e = np.exp(rng.uniform(-5, 5, size=8))
    B = np.asarray(st.frobenius_balanced(jnp.asarray(A)))
    B2 = np.asarray(st.frobenius_balanced(jnp.asarray(A * e[None, :] / e[:, None])))
    assert np.abs(B2 - B).max() <= 1e-6 * np.abs(B).max()
    # the balanced matrix has equal row and column norms (off-diagonal): the optimum's condition
    off = B - np.diag(np.diag(B))
    np.testing.assert_allclose(np.sum(off**2, axis=0), np.sum(off**2, axis=1), rtol=1e-6)


def test_objective_penalty_uses_the_chosen_measure():
    obj = Objective()
    assert obj.stability_measure in ("smoothed", "abscissa") and obj.stability_eps == st.SMOOTH_EPS
    with pytest.raises(ValueError, match="objective.stability_measure"):
        Objective(stability_measure="pseudospectral")
    with pytest.raises(ValueError, match="objective.stability_eps"):
        Objective(stability_eps=0.0)
    with pytest.raises(ValueError, match="eps"):
        st.smoothed_abscissa(jnp.eye(2) * -1.0, -1.0)


def test_scenario_objective_penalises_sigma_not_alpha():
    from qcar_jax.costs import all_costs
    from qcar_jax.roads import paper
    from qcar_jax.simulate import simulate

    tr = simulate(CAR, POLES, paper(), scheme="model", T=0.5)
    pas = all_costs(simulate(CAR, POLES, paper(), scheme="passive", T=0.5), CAR, 0.0)
    obj = Objective(stability_margin=1.0, stability_weight=10.0)
    alpha, sigma = jnp.asarray(-0.5), jnp.asarray(0.25)
    out = scenario_objective(tr, CAR, pas, alpha, obj, sigma)
    assert float(out["penalties"]["stability"]) == pytest.approx(10.0 * float(stability_penalty(sigma, 1.0)), rel=1e-14)
    old = scenario_objective(tr, CAR, pas, alpha, obj)
    assert float(old["penalties"]["stability"]) == pytest.approx(10.0 * float(stability_penalty(alpha, 1.0)), rel=1e-14)
