"""Baselines (skyhook, semi-active skyhook, LQR, LQG) against SciPy and closed forms.

The reference closed loops below are built here from the definitions in the
docstring of :mod:`qcar_jax.baselines` (plant equations of model.md, the
dimensionless LQR cost, the Kalman filter's model), with SciPy's Riccati
solver and ``scipy.signal.lsim``; they share no code with the package.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
import scipy.signal as ss

import qcar_jax as q
from qcar_jax import baselines as bl
from qcar_jax.riccati import care, kalman_care, lyapunov

G = 9.80665
CAR = q.QuarterCar.paper()
LIN = CAR.replace(kns=0.0, cns=0.0)  # linear plant: lsim is exact on a piecewise-linear road
W_SETS = [
    q.LQRWeights(q_acc=1.0, q_tyre=1.0, q_travel=0.1, r_force=1e-3),
    q.LQRWeights(q_acc=1.0, q_tyre=0.1, q_travel=0.01, r_force=0.01),
    q.LQRWeights(q_acc=0.0, q_tyre=10.0, q_travel=1.0, r_force=1.0),
    q.LQRWeights(q_acc=1e-3, q_tyre=1e3, q_travel=1e-2, r_force=1e-4),
]
NOISE = q.KalmanNoise(w_road=1e-5, v_zs=1e-11, v_zu=1e-11, w_force=10.0)


def _car(c):
    return {k: float(getattr(c, k)) for k in ("ms", "mu", "ks", "cs", "kt")}


def _plant_abs(c):
    """x = [zs, zs', zu, zu'], inputs u and zr: x' = A x + B u + E zr."""
    p = _car(c)
    ms, mu, ks, cs, kt = p["ms"], p["mu"], p["ks"], p["cs"], p["kt"]
    A = np.array(
        [
            [0, 1, 0, 0],
            [-ks / ms, -cs / ms, ks / ms, cs / ms],
            [0, 0, 0, 1],
            [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu],
        ]
    )
    B = np.array([0, 1 / ms, 0, -1 / mu])
    E = np.array([0, 0, 0, kt / mu])
    return A, B, E


def _scipy_lqr(c, w):
    """Gain on [zs - zu, zs', zu - zr, zu'] from the cost written as |C_z x + D_z u|^2."""
    p = _car(c)
    ms, mu, ks, cs, kt = p["ms"], p["mu"], p["ks"], p["cs"], p["kt"]
    F0 = (ms + mu) * G
    A = np.array(
        [[0, 1, 0, -1], [-ks / ms, -cs / ms, 0, cs / ms], [0, 0, 0, 1], [ks / mu, cs / mu, -kt / mu, -cs / mu]]
    )
    B = np.array([[0], [1 / ms], [0], [-1 / mu]])
    s = {k: math.sqrt(float(getattr(w, k))) for k in ("q_acc", "q_tyre", "q_travel", "r_force")}
    Cz = np.array(
        [
            s["q_acc"] * A[1] / G,
            [0, 0, s["q_tyre"] * kt / F0, 0],
            [s["q_travel"] / 0.1, 0, 0, 0],
            [0, 0, 0, 0],
        ]
    )
    Dz = np.array([[s["q_acc"] / (ms * G)], [0], [0], [s["r_force"] / 1000.0]])
    Q, N, R = Cz.T @ Cz, Cz.T @ Dz, Dz.T @ Dz
    X = sl.solve_continuous_are(A, B, Q, R, s=N)
    return (A, B, Q, R, N), X, np.linalg.solve(R, B.T @ X + N.T)[0]


def _scipy_kalman(c, noise):
    """Filter on [zs, zs', zu, zu', zr] with zr' and a body force as white noise; gain L (5, 2)."""
    A4, B4, E4 = _plant_abs(c)
    A = np.zeros((5, 5))
    A[:4, :4] = A4
    A[:4, 4] = E4
    Bf = np.append(B4, 0.0)
    Gn = np.zeros((5, 2))
    Gn[4, 0] = 1.0  # road velocity
    Gn[1, 1] = B4[1]  # a force on the body: 1/ms
    W = Gn @ np.diag([float(noise.w_road), float(noise.w_force)]) @ Gn.T
    V = np.diag([float(noise.v_zs), float(noise.v_zu)])
    C = np.array([[1.0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0]])
    s = math.sqrt(V[0, 0] * V[1, 1])  # scale W and V together (P scales, L does not)
    P = sl.solve_continuous_are(A.T, C.T, W / s, V / s)
    return A, Bf, C, P @ C.T @ np.linalg.inv(V / s)


def _iso_road(seconds=2.0, seed=0):
    return q.roads.iso8608(jax.random.PRNGKey(seed), "C", 20.0, seconds, interp="linear")  # lsim joins samples so


def _lsim(Acl, Bcl, Ccl, Dcl, road):
    t = np.asarray(road.t)
    _, y, x = ss.lsim((Acl, Bcl[:, None], Ccl, Dcl[:, None]), np.asarray(road.zr), t)
    return y


def _close(a, b, rtol):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b)) <= rtol * np.max(np.abs(b))


# ---------------------------------------------------------------------------
# Riccati / Lyapunov


def test_lyapunov_matches_scipy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 5)) - 4 * np.eye(5)
    M = rng.normal(size=(5, 5))
    M = M @ M.T
    X = np.asarray(lyapunov(A, M))
    np.testing.assert_allclose(X, sl.solve_continuous_lyapunov(A.T, -M), rtol=1e-11, atol=1e-13)


def test_care_random_systems_with_cross_term():
    rng = np.random.default_rng(1)
    for n, p in [(3, 1), (5, 2)]:
        A = rng.normal(size=(n, n))
        B = rng.normal(size=(n, p))
        Cz = rng.normal(size=(n + p, n))
        Dz = np.vstack([rng.normal(size=(n, p)), np.eye(p)])
        Q, N, R = Cz.T @ Cz, Cz.T @ Dz, Dz.T @ Dz
        X_ref = sl.solve_continuous_are(A, B, Q, R, s=N)
        np.testing.assert_allclose(np.asarray(care(A, B, Q, R, N)), X_ref, rtol=1e-9, atol=1e-12 * np.abs(X_ref).max())


@pytest.mark.parametrize("car", [CAR, q.QuarterCar.electromagnetic()], ids=["paper", "electromagnetic"])
@pytest.mark.parametrize("k", range(len(W_SETS)))
def test_lqr_riccati_matches_scipy(car, k):
    w = W_SETS[k]
    mats, X_ref, K_ref = _scipy_lqr(car, w)
    for a, b in zip(jax.jit(bl.lqr_problem)(car, w), mats, strict=True):
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-12, atol=1e-14)
    X = np.asarray(care(*mats))
    np.testing.assert_allclose(X, X_ref, rtol=1e-9, atol=1e-10 * np.abs(X_ref).max())
    np.testing.assert_allclose(np.asarray(bl.lqr_gain(car, w)), K_ref, rtol=1e-8)


def test_kalman_gain_matches_scipy():
    for noise in [NOISE, q.KalmanNoise.iso8608("C", 20.0), q.KalmanNoise(w_road=1.0, v_zs=1e-6, v_zu=1e-2)]:
        A, Bf, C, L_ref = _scipy_kalman(CAR, noise)
        np.testing.assert_allclose(
            np.asarray(bl.kalman_gain(CAR, noise)), L_ref, rtol=1e-8, atol=1e-10 * np.abs(L_ref).max()
        )
        assert np.max(np.linalg.eigvals(A - L_ref @ C).real) < 0
    # the dual problem through the generic entry point
    A, _, C, W, V = (np.asarray(x) for x in bl.kalman_problem(CAR, NOISE))
    s = math.sqrt(V[0, 0] * V[1, 1])
    P_ref = sl.solve_continuous_are(A.T, C.T, W / s, V / s)
    np.testing.assert_allclose(
        np.asarray(kalman_care(A, C, W / s, V / s)), P_ref, rtol=1e-9, atol=1e-12 * np.abs(P_ref).max()
    )


def test_iso8608_noise_is_the_road_velocity_intensity():
    n = q.KalmanNoise.iso8608("C", 20.0, position_rms=1e-4, sample_dt=1e-3)
    # one-sided velocity PSD 4 pi^2 Gd(n0) n0^2 v = 2 x the two-sided intensity
    assert float(n.w_road) == pytest.approx(0.5 * 4 * math.pi**2 * 256e-6 * 0.01 * 20.0, rel=1e-12)
    assert float(n.v_zs) == pytest.approx(1e-11, rel=1e-12)
    assert bl.GRAVITY == q.costs.GRAVITY


# ---------------------------------------------------------------------------
# Gradients


def _fd(f, x, rel=1e-5):
    h = rel * abs(x)
    return (f(x + h) - f(x - h)) / (2 * h)


def test_lqr_gain_gradient_matches_finite_differences():
    w0 = W_SETS[0]
    c = jnp.array([1e-4, 1e-3, 1e-4, 1e-3])  # weights the four gains to similar size

    def f(w):
        return jnp.sum(c * bl.lqr_gain(CAR, w))

    g = jax.jit(jax.grad(f))(w0)
    jac = jax.jit(jax.jacfwd(lambda w: bl.lqr_gain(CAR, w)))(w0)
    for name in ("q_acc", "q_tyre", "q_travel", "r_force"):
        x0 = float(getattr(w0, name))
        fd = _fd(lambda x, name=name: float(f(w0.replace(**{name: x}))), x0)
        assert float(getattr(g, name)) == pytest.approx(fd, rel=1e-6), name
        fdK = _fd(lambda x, name=name: np.asarray(bl.lqr_gain(CAR, w0.replace(**{name: x}))), x0)
        np.testing.assert_allclose(np.asarray(getattr(jac, name)), fdK, rtol=1e-5, atol=1e-7 * np.abs(fdK).max())


def test_kalman_gain_gradient_matches_finite_differences():
    def f(n):
        return jnp.sum(bl.kalman_gain(CAR, n)[:, 0])

    g = jax.jit(jax.grad(f))(NOISE)
    for name in ("w_road", "v_zs", "w_force"):
        fd = _fd(lambda x, name=name: float(f(NOISE.replace(**{name: x}))), float(getattr(NOISE, name)))
        assert float(getattr(g, name)) == pytest.approx(fd, rel=1e-5), name


def test_batch_objective_gradient_wrt_lqr_weights():
    """The tuning objective is differentiable in the LQR weights (same machinery as the poles)."""
    from qcar_jax.evaluate import batch_objective, passive_costs
    from qcar_jax.objective import Objective
    from qcar_jax.scenarios import Batch

    zr = jnp.stack([_iso_road(1.0, 0).zr, _iso_road(1.0, 1).zr])
    cars = jax.tree.map(lambda a, b: jnp.stack([a, b]), CAR, CAR.replace(ms=240.0))
    batch = Batch(cars=cars, zr=zr, road_id=jnp.arange(2), dt=1e-3, labels=())
    passive = passive_costs(batch, CAR)
    obj = Objective()

    p0 = W_SETS[0]

    def loss(p):
        return jnp.mean(batch_objective(p, batch, CAR, passive, scheme="lqr", objective=obj)["total"])

    # one compiled function for the gradient and the finite differences' values
    vg = jax.jit(jax.value_and_grad(loss))
    _, g = vg(p0)
    for name in ("q_tyre", "r_force"):
        x0 = float(getattr(p0, name))
        fd = _fd(lambda x, name=name: float(vg(p0.replace(**{name: x}))[0]), x0, rel=1e-4)
        assert abs(fd) > 0
        assert float(getattr(g, name)) == pytest.approx(fd, rel=1e-4), name


def test_abscissa_gradient_wrt_skyhook_damping():
    """c_sky and c_ground enter the loop like the LQR gains (u = F X); the linearised loop's derivative."""
    sky = q.Skyhook(c_sky=2500.0, c_ground=300.0)

    @jax.jit
    def alpha(p):
        return q.stability.closed_loop_abscissa(CAR, CAR, p, "skyhook")

    g = jax.jit(jax.grad(alpha))(sky)
    for name in ("c_sky", "c_ground"):
        fd = _fd(lambda x, name=name: float(alpha(sky.replace(**{name: x}))), float(getattr(sky, name)), rel=1e-4)
        assert abs(fd) > 0
        assert float(getattr(g, name)) == pytest.approx(fd, rel=1e-5), name


# ---------------------------------------------------------------------------
# Closed loops against lsim (linear plant, piecewise-linear road: both exact)

_OUT = np.array([[1.0, 0, 0, 0]])  # zs


def test_skyhook_linear_loop_matches_lsim():
    road = _iso_road()
    sky = q.Skyhook(c_sky=3000.0, c_ground=500.0)
    tr = q.simulate(LIN, sky, road, scheme="skyhook", T=2.0)
    A, B, E = _plant_abs(LIN)
    Fx = np.array([0, -3000.0, 0, 500.0])  # u = -c_sky zs' + c_ground zu'
    Acl = A + np.outer(B, Fx)
    C = np.vstack([_OUT, Acl[1], Fx])  # zs, zs'', u
    D = np.array([0.0, E[1], 0.0])
    y = _lsim(Acl, E, C, D, road)
    assert _close(tr.zs, y[:, 0], 1e-8)
    assert _close(tr.zs_ddot, y[:, 1], 1e-8)
    assert _close(tr.u, y[:, 2], 1e-8)
    assert np.all(np.asarray(tr.flat_hat) == 0) and np.all(np.asarray(tr.disturbance_hat) == 0)
    assert tr.x_hat is None


@pytest.mark.parametrize("nominal", [LIN, LIN.replace(ms=250.0)], ids=["nominal", "mass-mismatch"])
def test_lqr_linear_loop_matches_lsim(nominal):
    road = _iso_road()
    w = W_SETS[0]
    tr = q.simulate(LIN, w, road, scheme="lqr", T=2.0, nominal=nominal)
    _, _, K = _scipy_lqr(nominal, w)
    A, B, E = _plant_abs(LIN)
    # [zs - zu, zs', zu - zr, zu'] = P x + p zr
    P = np.array([[1.0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    p = np.array([0, 0, -1.0, 0])
    Fx, fr = -K @ P, -K @ p
    Acl = A + np.outer(B, Fx)
    Bcl = E + B * fr
    C = np.vstack([_OUT, Acl[1], Fx])
    D = np.array([0.0, Bcl[1], fr])
    y = _lsim(Acl, Bcl, C, D, road)
    assert _close(tr.zs, y[:, 0], 1e-8)
    assert _close(tr.zs_ddot, y[:, 1], 1e-8)
    assert _close(tr.u, y[:, 2], 1e-8)
    alpha = float(q.stability.closed_loop_abscissa(LIN, nominal, w, "lqr"))
    assert alpha == pytest.approx(np.max(np.linalg.eigvals(Acl).real), rel=1e-9)


def test_lqg_linear_loop_matches_lsim():
    road = _iso_road()
    p = q.LQG(W_SETS[1], NOISE)
    tr = q.simulate(LIN, p, road, scheme="lqg", T=2.0)
    _, _, K = _scipy_lqr(LIN, p.weights)
    Af, Bf, Cf, L = _scipy_kalman(LIN, p.noise)
    A, B, E = _plant_abs(LIN)
    Pa = np.array([[1.0, 0, -1, 0, 0], [0, 1, 0, 0, 0], [0, 0, 1, 0, -1], [0, 0, 0, 1, 0]])
    Fh = -K @ Pa  # u = Fh x_hat
    Cm = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])  # measured zs, zu of the plant
    Acl = np.block([[A, np.outer(B, Fh)], [L @ Cm, Af - L @ Cf + np.outer(Bf, Fh)]])
    Bcl = np.concatenate([E, np.zeros(5)])
    C = np.vstack([np.eye(9)[[0]], Acl[1], np.concatenate([np.zeros(4), Fh]), np.eye(9)[4:]])
    D = np.concatenate([[0.0, E[1], 0.0], np.zeros(5)])
    y = _lsim(Acl, Bcl, C, D, road)
    assert _close(tr.zs, y[:, 0], 1e-8)
    assert _close(tr.zs_ddot, y[:, 1], 1e-7)
    assert _close(tr.u, y[:, 2], 1e-7)
    assert _close(tr.x_hat, y[:, 3:], 1e-7)
    assert np.all(np.asarray(tr.flat_hat) == 0)
    # the linearised loop, Kalman filter included (separation: the LQR's and the filter's poles)
    alpha = jax.jit(lambda p: q.stability.closed_loop_abscissa(LIN, LIN, p, "lqg"))(p)
    assert float(alpha) == pytest.approx(np.max(np.linalg.eigvals(Acl).real), rel=1e-9)


def test_lqg_estimate_converges_to_the_true_state():
    """Road rises 5 cm and stays: the only error source (the unknown zr') stops, the error decays."""
    t = np.arange(2001) * 1e-3  # the shapes of the lsim test: the compiled rollout is reused
    s = np.clip((t - 0.1) / 0.4, 0, 1)
    road = q.roads.from_samples(t, 0.05 * s**2 * (3 - 2 * s))
    tr = q.simulate(LIN, q.LQG(W_SETS[1], NOISE), road, scheme="lqg", T=2.0)
    truth = np.stack([tr.zs, tr.zs_dot, tr.zu, tr.zu_dot, tr.zr], axis=1)
    err = np.max(np.abs(np.asarray(tr.x_hat) - truth) / np.max(np.abs(truth), axis=0), axis=1)
    assert err[300] > 1e-4  # a real error while the road moves
    assert err[1800:].max() < 1e-6 * err.max()


# ---------------------------------------------------------------------------
# Semi-active skyhook


def _rk4_semi(c_sky, road_fn, T, dt):
    """Independent fixed-step RK4 of the nonlinear car with the clipped skyhook force (save every 1 ms)."""
    p = _car(CAR)
    ms, mu, ks, cs, kt = p["ms"], p["mu"], p["ks"], p["cs"], p["kt"]
    kns, cns = float(CAR.kns), float(CAR.cns)

    def f(t, x):
        zs, vs, zu, vu = x
        d, v = zs - zu, vs - vu
        u = -c_sky * vs if vs * v > 0 else 0.0
        Fs = ks * d + kns * d**3 + cs * v + cns * v * abs(v)
        return (vs, (u - Fs) / ms, vu, (Fs - u - kt * (zu - road_fn(t))) / mu)

    n, every = round(T / dt), round(1e-3 / dt)
    x, out = (0.0, 0.0, 0.0, 0.0), [(0.0, 0.0, 0.0, 0.0)]
    for i in range(n):
        t = i * dt
        k1 = f(t, x)
        k2 = f(t + dt / 2, tuple(a + dt / 2 * b for a, b in zip(x, k1, strict=True)))
        k3 = f(t + dt / 2, tuple(a + dt / 2 * b for a, b in zip(x, k2, strict=True)))
        k4 = f(t + dt, tuple(a + dt * b for a, b in zip(x, k3, strict=True)))
        x = tuple(a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True))
        if (i + 1) % every == 0:
            out.append(x)
    return np.array(out)


def test_semi_active_skyhook_clips_and_matches_reference():
    c_sky, T = 3000.0, 2.0
    road = q.roads.bump(height=0.05, start=0.2, length=0.3)

    def bump(t):
        s = t - 0.2
        return 0.025 * (1 - math.cos(2 * math.pi * s / 0.3)) if 0 <= s < 0.3 else 0.0

    tr = q.simulate(CAR, q.Skyhook(c_sky), road, scheme="skyhook_semi", T=T, dt=2.5e-4)
    vs, vu, u = np.asarray(tr.zs_dot), np.asarray(tr.zu_dot), np.asarray(tr.u)
    on = vs * (vs - vu) > 0
    assert on.any() and (~on).any()
    assert np.all(u[~on] == 0.0)  # exactly zero where a damper cannot push
    np.testing.assert_allclose(u[on], -c_sky * vs[on], rtol=1e-14)
    # accelerations include the clipped force
    ms = float(CAR.ms)
    d, v = np.asarray(tr.zs - tr.zu), vs - vu
    Fs = float(CAR.ks) * d + float(CAR.kns) * d**3 + float(CAR.cs) * v + float(CAR.cns) * v * np.abs(v)
    np.testing.assert_allclose(np.asarray(tr.zs_ddot), (u - Fs) / ms, atol=1e-10)
    # independent RK4 at 2e-5 s (itself good to ~2e-6 m); the switching is resolved to the step
    ref = _rk4_semi(c_sky, bump, T, 2e-5)
    X = np.stack([tr.zs, tr.zs_dot, tr.zu, tr.zu_dot], axis=1)
    err = np.max(np.abs(X - ref), axis=0) / np.max(np.abs(ref), axis=0)
    assert np.all(err[[0, 2]] < 1e-3), err
    assert np.all(err[[1, 3]] < 1e-2), err
    # linearisation: the clipped law is left out (the passive car's abscissa)
    a_semi = q.stability.closed_loop_abscissa(CAR, CAR, q.Skyhook(c_sky), "skyhook_semi")
    A, _, _ = _plant_abs(CAR)
    assert float(a_semi) == pytest.approx(np.max(np.linalg.eigvals(A).real), rel=1e-9)


# ---------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize("field", ["q_acc", "q_tyre", "q_travel", "r_force"])
@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf")])
def test_lqr_weights_out_of_range(field, value):
    with pytest.raises(ValueError, match=rf"LQRWeights\.{field} = .* allowed range"):
        W_SETS[0].replace(**{field: value})


def test_lqr_weights_degenerate():
    with pytest.raises(ValueError, match=r"LQRWeights: all weights are 0"):
        q.LQRWeights(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"LQRWeights\.r_force = 0 with q_acc = 0"):
        q.LQRWeights(q_acc=0.0, q_tyre=1.0, q_travel=1.0, r_force=0.0)
    with pytest.raises(ValueError, match=r"LQRWeights: q_acc = q_tyre = q_travel = 0"):
        q.LQRWeights(q_acc=0.0, q_tyre=0.0, q_travel=0.0, r_force=1.0)


@pytest.mark.parametrize(
    "car,w,match",
    [
        # The quarter car's (A, B) is controllable, so the failing case is an undetectable
        # one: with only comfort weighted (and the force free), u = ks d + cs d' cancels
        # the body's acceleration at no cost and leaves the wheel hop undamped and unseen.
        (CAR, q.LQRWeights(1.0, 0.0, 0.0, 0.0), r"make LQRWeights\.q_tyre or LQRWeights\.q_travel > 0"),
        (q.QuarterCar.electromagnetic(), q.LQRWeights(1.0, 0.0, 0.0, 0.0), r"no stabilising solution"),
    ],
)
def test_lqr_not_stabilisable(car, w, match):
    with pytest.raises(ValueError, match=match):
        q.simulate(car, w, q.roads.paper(), scheme="lqr", T=1.0)
    with pytest.raises(ValueError, match=match):
        q.simulate(car, q.LQG(w, NOISE), q.roads.paper(), scheme="lqg", T=1.0)


@pytest.mark.parametrize(
    "field,value",
    [("w_road", 0.0), ("w_road", -1e-5), ("v_zs", 0.0), ("v_zu", -1.0), ("v_zu", float("nan")), ("w_force", -1.0)],
)
def test_kalman_noise_out_of_range(field, value):
    with pytest.raises(ValueError, match=rf"KalmanNoise\.{field} = .* allowed range"):
        NOISE.replace(**{field: value})


def test_skyhook_and_parameter_types():
    with pytest.raises(ValueError, match=r"Skyhook\.c_sky = -1 .*allowed range"):
        q.Skyhook(c_sky=-1.0)
    with pytest.raises(ValueError, match=r"Skyhook\.c_ground = -5 .*allowed range"):
        q.Skyhook(c_sky=1000.0, c_ground=-5.0)
    with pytest.raises(ValueError, match=r"LQG\.noise must be a qcar_jax\.KalmanNoise"):
        q.LQG(W_SETS[0], W_SETS[0])
    road = q.roads.paper()
    with pytest.raises(ValueError, match=r"poles for scheme 'lqr' must be a qcar_jax\.LQRWeights, got Skyhook"):
        q.simulate(CAR, q.Skyhook(1000.0), road, scheme="lqr", T=1.0)
    with pytest.raises(
        ValueError, match=r"scheme = 'lqg'; allowed: one of model, lumped, passive with qcar_jax\.Poles"
    ):
        q.simulate(CAR, q.Poles.paper(), road, scheme="lqg", T=1.0)
    with pytest.raises(
        ValueError,
        match=r"poles must be a qcar_jax\.Poles or qcar_jax\.extended\.Extended for scheme 'model', got LQRWeights",
    ):
        q.simulate(CAR, W_SETS[0], road, scheme="model", T=1.0)


# ---------------------------------------------------------------------------
# Configuration files (qcar-jax simulate): the baseline tables


def test_config_baseline_tables():
    from pathlib import Path

    from qcar_jax.config import PAPER_CONFIG, load_config, parse_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "baselines.toml")
    assert cfg.params("lqg").noise.w_road == pytest.approx(float(q.KalmanNoise.iso8608("C", 20.0).w_road), rel=1e-4)
    assert isinstance(cfg.params("skyhook_semi"), q.Skyhook) and isinstance(cfg.params("model"), q.Poles)

    def parse(schemes=("lqr",), **tables):
        data = {**PAPER_CONFIG, **tables}
        data["simulation"] = {**PAPER_CONFIG["simulation"], "schemes": list(schemes)}
        return parse_config(data)

    lqr = {"q_acc": 1.0, "q_tyre": 0.3, "q_travel": 0.3, "r_force": 0.01}
    with pytest.raises(ValueError, match=r"'lqr' needs a \[lqr\] table \(q_acc, q_travel, q_tyre, r_force\)"):
        parse()
    with pytest.raises(ValueError, match=r"'lqg' needs a \[kalman\] table"):
        parse(lqr=lqr, schemes=["lqg"])
    with pytest.raises(ValueError, match=r"lqr\.q_tyr: unknown key"):
        parse(lqr={**lqr, "q_tyr": 1.0})
    with pytest.raises(ValueError, match=r"LQRWeights\.r_force = -1 .*allowed range"):
        parse(lqr={**lqr, "r_force": -1.0})
    with pytest.raises(ValueError, match=r"make LQRWeights\.q_tyre or LQRWeights\.q_travel > 0"):
        parse(lqr={"q_acc": 1.0, "q_tyre": 0.0, "q_travel": 0.0, "r_force": 0.0})
    with pytest.raises(ValueError, match=r"skyhook\.c_sky: missing key"):
        parse(skyhook={"c_ground": 100.0}, schemes=["skyhook"])
    assert float(parse(lqr=lqr).params("lqr").q_tyre) == 0.3
