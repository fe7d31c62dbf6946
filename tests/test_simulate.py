"""The rollout against closed forms, identities, its own convergence, vmap and divergence."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

import qcar_jax as q

CAR = q.QuarterCar.paper()
POLES = q.Poles.paper()
SLOW = q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0)


def _np(tr):
    return {k: np.asarray(v) for k, v in vars(tr).items()}


def test_linear_passive_matches_closed_form_sine_response():
    """kns = cns = 0, u = 0: x(t) = x_p(t) + e^{At}(x0 - x_p(0)), x_p from (i w I - A)^{-1} B."""
    car = CAR.replace(kns=0.0, cns=0.0)
    amp, freq = 0.01, 1.3
    tr = _np(q.simulate(car, POLES, q.roads.sine(amp, freq), scheme="passive", T=5.0))
    ms, mu, ks, cs, kt = 216.75, 28.85, 21700.0, 1200.0, 184000.0
    A = np.array(
        [
            [0, 1, 0, 0],
            [-ks / ms, -cs / ms, ks / ms, cs / ms],
            [0, 0, 0, 1],
            [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu],
        ]
    )
    B = np.array([0, 0, 0, kt / mu])
    w = 2 * np.pi * freq
    G = np.linalg.solve(1j * w * np.eye(4) - A, B) * amp
    t = tr["t"]
    xp = np.imag(G[:, None] * np.exp(1j * w * t)[None, :])
    hom = np.stack([sla.expm(A * tt) @ (-xp[:, 0]) for tt in t], axis=1)
    want = xp + hom
    for k, name in enumerate(["zs", "zs_dot", "zu", "zu_dot"]):
        err = np.max(np.abs(tr[name] - want[k])) / np.max(np.abs(want[k]))
        assert err < 1e-9, (name, err)


@pytest.mark.parametrize("scheme", ["model", "lumped", "passive"])
def test_flat_output_identities(scheme):
    """Plant = nominal: L'' = kt (zr - zu) and L''' = kt (zr' - zu') (eq. (4))."""
    tr = _np(q.simulate(CAR, POLES, q.roads.paper(), scheme=scheme, T=6.0))
    kt = 184000.0
    L2 = kt * (tr["zr"] - tr["zu"])
    L3 = kt * (tr["zr_dot"] - tr["zu_dot"])
    assert np.max(np.abs(tr["flat"][:, 2] - L2)) <= 1e-9 * np.max(np.abs(L2))
    assert np.max(np.abs(tr["flat"][:, 3] - L3)) <= 1e-9 * np.max(np.abs(L3))
    L = 216.75 * tr["zs"] + 28.85 * tr["zu"]
    np.testing.assert_allclose(tr["flat"][:, 0], L, rtol=0, atol=1e-12 * np.max(np.abs(L)))


def test_true_disturbance_is_the_closed_form_xi():
    """model.md: xi = -(kt/mu)[kns d^3 + cns d'^2 sgn d'] + kt zr'' + (kt/ms + kt/mu)(cs zr' + ks zr)."""
    road = q.roads.paper()
    tr = _np(q.simulate(CAR, POLES, road, scheme="model", T=12.0))
    ms, mu, ks, cs, kt, kns, cns = 216.75, 28.85, 21700.0, 1200.0, 184000.0, 2170.0, 120.0
    zr, zr_d, zr_dd = (np.asarray(v) for v in road.evaluate(tr["t"]))
    d = tr["zs"] - tr["zu"]
    dv = tr["zs_dot"] - tr["zu_dot"]
    xi = -(kt / mu) * (kns * d**3 + cns * dv**2 * np.sign(dv))
    xi = xi + kt * zr_dd + (kt / ms + kt / mu) * (cs * zr_d + ks * zr)
    assert np.max(np.abs(tr["disturbance"] - xi)) <= 1e-8 * np.max(np.abs(xi))


@pytest.mark.parametrize("scheme", ["model", "lumped"])
def test_observer_tracks_the_flat_output_and_disturbance(scheme):
    tr = _np(q.simulate(CAR, POLES, q.roads.paper(), scheme=scheme, T=15.0))
    late = tr["t"] > 0.5
    for k in range(4):
        rng = np.ptp(tr["flat"][late, k])
        assert np.max(np.abs(tr["flat_hat"][late, k] - tr["flat"][late, k])) < 1e-2 * rng
    rng = np.ptp(tr["disturbance"][late])
    assert np.max(np.abs(tr["disturbance_hat"][late] - tr["disturbance"][late])) < 1e-2 * rng


def _order(scheme, road):
    car = CAR.replace(kns=2e6, cns=0.0)  # strong, smooth nonlinearity: errors above round-off
    T, sd = 4.0, 4e-3
    ref = np.asarray(q.simulate(car, SLOW, road, scheme=scheme, T=T, save_dt=sd, dt=sd / 64).zs)
    dts = [sd, sd / 2, sd / 4, sd / 8]
    errs = []
    for dt in dts:
        zs = np.asarray(q.simulate(car, SLOW, road, scheme=scheme, T=T, save_dt=sd, dt=dt).zs)
        errs.append(np.max(np.abs(zs - ref)) / np.max(np.abs(ref)))
    return np.polyfit(np.log(dts), np.log(errs), 1)[0], errs


@pytest.mark.parametrize("scheme", ["model", "passive"])
def test_convergence_order_is_four(scheme):
    """Regression of log(error) on log(dt), like diffrax's order tests: slope ~ 4."""
    slope, errs = _order(scheme, q.roads.sine(0.05, 1.7))
    assert 3.6 < slope < 4.6, (slope, errs)
    assert errs[0] < 1e-5


def test_vmap_equals_python_loop():
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    roads = [q.roads.iso8608(k, "C", 15.0, 2.0) for k in keys]
    masses = [200.0, 210.0, 216.75]
    batch_roads = jax.tree.map(lambda *x: jnp.stack(x), *roads)
    batch_cars = jax.tree.map(lambda *x: jnp.stack(x), *[CAR.replace(ms=mv) for mv in masses])

    def run(car, road):
        return q.simulate(car, SLOW, road, scheme="model", T=2.0, nominal=CAR)

    batched = jax.vmap(run)(batch_cars, batch_roads)
    for i, (mv, r) in enumerate(zip(masses, roads, strict=True)):
        single = run(CAR.replace(ms=mv), r)
        for name in ("zs", "u", "zs_ddot", "disturbance_hat"):
            a, b = np.asarray(getattr(batched, name))[i], np.asarray(getattr(single, name))
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.max(np.abs(b)))  # rounding only


def test_heavier_body_diverges_cheaply_without_poisoning_a_batch():
    """numerics.md: a body 20 % heavier than nominal destabilises the paper's poles."""
    masses = jnp.array([216.75, 1.2 * 216.75, 210.0])

    def run(ms):
        return q.simulate(CAR.replace(ms=ms), POLES, q.roads.paper(), scheme="model", T=3.0, nominal=CAR)

    tr = jax.vmap(run)(masses)
    ok = np.asarray(tr.ok)
    assert ok[0].all() and ok[2].all()
    assert not ok[1, -1]
    for name in ("zs", "u", "zs_ddot", "disturbance", "flat_hat"):
        assert np.all(np.isfinite(np.asarray(getattr(tr, name)))), name
    fail = int(np.argmin(ok[1]))
    assert 0 < fail < 3000  # flagged early, and frozen: the state no longer changes
    zs = np.asarray(tr.zs)[1]
    assert np.all(zs[fail:] == zs[fail - 1])
    # the stable members equal their own single runs
    zs2 = np.asarray(run(210.0).zs)
    np.testing.assert_allclose(np.asarray(tr.zs)[2], zs2, rtol=0, atol=1e-9 * np.max(np.abs(zs2)))

    def cost(ms):
        t = run(ms)
        w = t.ok.astype(jnp.float64)
        return jnp.sum(w * t.zs_ddot**2) / jnp.sum(w)

    g = jax.vmap(jax.grad(cost))(masses)
    assert np.all(np.isfinite(np.asarray(g)))


def test_passive_scheme_has_no_force_and_observer_still_estimates():
    tr = _np(q.simulate(CAR, POLES, q.roads.paper(), scheme="passive", T=8.0))
    assert np.all(tr["u"] == 0.0)
    late = tr["t"] > 0.5
    rng = np.ptp(tr["disturbance"][late])
    assert np.max(np.abs(tr["disturbance_hat"][late] - tr["disturbance"][late])) < 1e-2 * rng


@pytest.mark.parametrize("m", [3, 5])
def test_other_taylor_degrees_run_and_estimate(m):
    tr = _np(q.simulate(CAR, SLOW, q.roads.paper(), scheme="model", T=8.0, m=m))
    assert tr["ok"].all()
    late = tr["t"] > 2.0
    err = np.max(np.abs(tr["flat_hat"][late, 0] - tr["flat"][late, 0]))
    assert err < 0.05 * np.ptp(tr["flat"][late, 0])
