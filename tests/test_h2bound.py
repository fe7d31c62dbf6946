"""The H2 comfort / road-holding bound (qcar_jax.h2bound) against SciPy, frequency-domain
integrals and simulated rollouts."""

import jax
import numpy as np
import pytest
import scipy.integrate as si
import scipy.linalg as sl

import qcar_jax as q
from qcar_jax import costs
from qcar_jax import h2bound as hb
from qcar_jax.baselines import lqr_gain

CAR = q.QuarterCar.paper()
G = 9.80665


def _car():
    return tuple(float(getattr(CAR, k)) for k in ("ms", "mu", "ks", "cs", "kt"))


def test_passive_rms_matches_the_frequency_domain_integral():
    """Passive car, white road velocity of intensity W: E[y^2] = (W / pi) int_0^inf |H_y(jw)|^2 dw."""
    ms, mu, ks, cs, kt = _car()
    W = hb.iso_road_intensity("C", 20.0)

    def responses(w):
        s = 1j * w
        # zr -> (zs, zu) from the two mass equations; zr' = v  =>  zr = v / s
        M = np.array([[ms * s**2 + cs * s + ks, -(cs * s + ks)], [-(cs * s + ks), mu * s**2 + cs * s + ks + kt]])
        zs, zu = np.linalg.solve(M, np.array([0.0, kt]))
        zs, zu = zs / s, zu / s
        acc = s**2 * zs
        return {
            "acc": acc,
            "aw": acc * costs.wk_response(np.array([w / (2 * np.pi)]))[0],
            "tyre": kt * (zu - 1 / s) / ((ms + mu) * G),
            "travel": zs - zu,
        }

    got = hb.stationary_rms(CAR, None, W)
    for k in ("acc", "aw", "tyre", "travel"):
        val = sum(
            si.quad(lambda w, k=k: abs(responses(w)[k]) ** 2, a, b, limit=400)[0]
            for a, b in ((1e-6, 1.0), (1.0, 30.0), (30.0, 300.0), (300.0, 3e3), (3e3, 1e5))
        )
        assert got[k] == pytest.approx(np.sqrt(W * val / np.pi), rel=2e-4), k


@pytest.mark.parametrize("qt,r", [(3.0, 1e-3), (20.0, 0.03), (100.0, 1.0)])
def test_optimal_gain_matches_scipy_and_no_perturbation_does_better(qt, r):
    p = hb.augmented_plant(CAR)
    (ca, da), (ct, _) = p["rows"]["aw"], p["rows"]["tyre"]
    Q = np.outer(ca, ca) + qt * np.outer(ct, ct)
    R = np.array([[da**2 + r / 1e6]])
    N = (ca * da)[:, None]
    X = sl.solve_continuous_are(p["A"], p["B"][:, None], Q, R, s=N)
    K_ref = np.linalg.solve(R, p["B"][None, :] @ X + N.T)[0]
    K = hb.optimal_gain(CAR, qt, r)
    np.testing.assert_allclose(K, K_ref, rtol=1e-6, atol=1e-9 * np.max(np.abs(K_ref)))

    def J(K):
        s = hb.stationary_rms(CAR, K)
        return s["aw"] ** 2 + qt * s["tyre"] ** 2 + r * (s["u"] / 1e3) ** 2

    J0 = J(K)
    rng = np.random.default_rng(1)
    for _ in range(6):
        Kp = K * (1 + 0.05 * rng.standard_normal(K.shape))
        try:
            assert J(Kp) >= J0 * (1 - 1e-9)
        except ValueError:  # the perturbed loop is unstable: infinitely worse
            pass


def test_at_tyre_ratio_lands_on_the_ratio_and_the_bound_tightens_with_force():
    a = hb.at_tyre_ratio(CAR, 0.03, 1.0, iters=30)
    assert a["tyre_ratio"] == pytest.approx(1.0, abs=1e-6)
    b = hb.at_tyre_ratio(CAR, 1.0, 1.0, iters=30)
    assert b["u"] < a["u"] and b["aw_ratio"] > a["aw_ratio"]  # less force, less comfort
    with pytest.raises(ValueError, match="r_force"):
        hb.optimal_gain(CAR, 1.0, 0.0)
    with pytest.raises(ValueError, match="q_tyre"):
        hb.optimal_gain(CAR, -1.0, 0.1)


def test_stationary_ratios_predict_simulated_lqr_rollouts():
    """The 'lqr' scheme's gain in the augmented state (zeros on the Wk states): analytic ratios vs
    the means over 6 simulated 10-s ISO C roads at 20 m/s (band-limited, so a few % apart)."""
    w = q.LQRWeights(q_acc=1.0, q_tyre=0.3, q_travel=0.1, r_force=0.01)
    K = np.r_[np.asarray(lqr_gain(CAR, w)), np.zeros(8)]
    pas, act = hb.stationary_rms(CAR), hb.stationary_rms(CAR, K)
    lin = CAR.replace(kns=0.0, cns=0.0)
    keys = jax.random.split(jax.random.PRNGKey(7), 6)

    def one(k):
        road = q.roads.iso8608(k, "C", 20.0, 10.0)
        out = {}
        for s, params in (("passive", q.Poles.paper()), ("lqr", w)):
            c = costs.all_costs(q.simulate(lin, params, road, scheme=s, T=10.0), lin, 1.0)
            out[s] = (c["wk_rms_acc"], c["rms_tyre"])
        return out

    res = [one(k) for k in keys]
    sim_aw = np.mean([float(r["lqr"][0] / r["passive"][0]) for r in res])
    sim_ty = np.mean([float(r["lqr"][1] / r["passive"][1]) for r in res])
    assert sim_aw == pytest.approx(act["aw"] / pas["aw"], rel=0.05)
    assert sim_ty == pytest.approx(act["tyre"] / pas["tyre"], rel=0.05)


def test_band_limited_road_matches_the_frequency_integral_and_the_generator():
    """Band 0.22-56.6 Hz (the generator's at 20 m/s): passive RMS = the integral with the
    Butterworth shaping, and within 3 % of simulated passive rollouts on generated roads."""
    band = (0.22, 56.6)
    A, B, C, D = hb.road_band_filter(*band)

    def shaping(w):
        return C @ np.linalg.solve(1j * w * np.eye(A.shape[0]) - A, B) + D

    ms, mu, ks, cs, kt = _car()
    W = hb.iso_road_intensity("C", 20.0)

    def tyre(w):
        s = 1j * w
        M = np.array([[ms * s**2 + cs * s + ks, -(cs * s + ks)], [-(cs * s + ks), mu * s**2 + cs * s + ks + kt]])
        zs, zu = np.linalg.solve(M, np.array([0.0, kt])) / s
        return kt * (zu - 1 / s) / ((ms + mu) * G) * shaping(w)

    val = sum(
        si.quad(lambda w: abs(tyre(w)) ** 2, a, b, limit=400)[0]
        for a, b in ((1e-3, 1.0), (1.0, 30.0), (30.0, 300.0), (300.0, 3e3), (3e3, 1e5))
    )
    got = hb.stationary_rms(CAR, None, W, band)
    assert got["tyre"] == pytest.approx(np.sqrt(W * val / np.pi), rel=2e-4)
    sims = []
    for k in jax.random.split(jax.random.PRNGKey(3), 6):
        road = q.roads.iso8608(k, "C", 20.0, 10.0, interp="bspline")
        sims.append(
            float(
                costs.all_costs(q.simulate(CAR, q.Poles.paper(), road, scheme="passive", T=10.0), CAR, 1.0)["rms_tyre"]
            )
        )
    assert np.mean(sims) == pytest.approx(got["tyre"], rel=0.03)


def test_no_lqr_design_beats_the_bound_at_its_own_tyre_load():
    band = (0.22, 56.6)
    pas = hb.stationary_rms(CAR, band=band)
    for w in (q.LQRWeights.default(), q.LQRWeights(q_acc=1.0, q_tyre=3.0, q_travel=0.1, r_force=0.01)):
        s = hb.stationary_rms(CAR, np.asarray(lqr_gain(CAR, w)), band=band)
        b = hb.at_tyre_ratio(CAR, 1e-4, s["tyre"] / pas["tyre"], iters=30, band=band)
        assert b["aw_ratio"] <= s["aw"] / pas["aw"] + 1e-6


# ---------------------------------------------------------------------------
# Sensor-limited bounds (Kalman filter + LQR from noisy measurements)

BAND = (0.22, 56.6)


def test_road_height_filter_realises_the_band_and_the_passive_car_agrees():
    """The height filter's derivative is the velocity band filter; the passive car's RMS from the
    height-filter plant equals the one from the velocity-filter plant (two realisations)."""
    import scipy.signal as ss

    Ar, Br, Cr, Dr = hb.road_height_filter(*BAND)
    Av, Bv, Cv, Dv = hb.road_band_filter(*BAND)
    w = np.geomspace(0.05, 2e3, 400)
    _, Hz = ss.freqs_zpk(*ss.ss2zpk(Ar, Br.reshape(-1, 1), Cr.reshape(1, -1), Dr), worN=w)
    _, Hv = ss.freqs_zpk(*ss.ss2zpk(Av, Bv.reshape(-1, 1), Cv.reshape(1, -1), Dv), worN=w)
    np.testing.assert_allclose(1j * w * Hz, Hv, rtol=1e-7, atol=1e-10)
    a = hb.passive_sensor_rms(CAR, BAND)
    b = hb.stationary_rms(CAR, None, band=BAND)
    for k in ("aw", "acc", "tyre", "travel"):
        assert a[k] == pytest.approx(b[k], rel=1e-8), k
    # zr: RMS from the covariance vs the frequency integral (W / pi) int |H_z|^2 dw
    W = hb.iso_road_intensity()
    wi = np.geomspace(1e-3, 1e4, 200001)
    _, H = ss.freqs_zpk(*ss.ss2zpk(Ar, Br.reshape(-1, 1), Cr.reshape(1, -1), Dr), worN=wi)
    want = np.sqrt(W / np.pi * si.trapezoid(np.abs(H) ** 2, wi))
    assert a["zr"] == pytest.approx(want, rel=1e-4)


def _scipy_lqg(p, sensors, q_tyre, r_force, Ts, W):
    """The same LQG design and its stationary RMS, with SciPy's Riccati and Lyapunov solvers."""
    A, B, E = p["A"], p["B"][:, None], p["E"][:, None]
    P0 = sl.solve_continuous_lyapunov(A, -W * E @ E.T)
    s = np.sqrt(np.diag(P0))
    s[s == 0] = 1e3  # the actuator's force (no variance in the passive car): 1 kN
    S, Si = np.diag(s), np.diag(1 / s)
    A, B, E = Si @ A @ S, Si @ B, Si @ E
    rows = {k: (c @ S, d) for k, (c, d) in p["rows"].items()}
    (ca, da), (ct, _) = rows["aw"], rows["tyre"]
    Q = np.outer(ca, ca) + q_tyre * np.outer(ct, ct)
    N = (ca * da)[:, None]
    R = np.array([[da**2 + r_force / 1e6]])
    X = sl.solve_continuous_are(A, B, Q, R, s=N)
    K = np.linalg.solve(R, B.T @ X + N.T)
    C = np.stack([rows[name][0] / rms for name, rms in sensors])
    V = Ts * np.eye(len(sensors))
    Pf = sl.solve_continuous_are(A.T, C.T, W * E @ E.T, V)
    L = Pf @ C.T @ np.linalg.inv(V)
    n = A.shape[0]
    # states [x; x_hat]
    Acl = np.block([[A, -B @ K], [L @ C, A - B @ K - L @ C]])
    G = np.block([[E, np.zeros((n, len(sensors)))], [np.zeros((n, 1)), L]])
    cov = sl.solve_continuous_lyapunov(Acl, -G @ np.diag(np.r_[W, np.full(len(sensors), Ts)]) @ G.T)
    out = {}
    for k, (c, d) in rows.items():
        cc = np.r_[c, -d * K[0]]
        out[k] = float(np.sqrt(cc @ cov @ cc))
    return out


@pytest.mark.parametrize("sensors", ["S1", "S2"])
def test_sensor_design_matches_scipy(sensors):
    p = hb.sensor_plant(CAR, BAND, 20.0)
    W = hb.iso_road_intensity()
    got = hb.sensor_design(CAR, sensors, 10.0, 1e-3, band=BAND, Ts=1e-3, w_road=W)["rms"]
    want = _scipy_lqg(p, hb.SENSOR_SETS[sensors], 10.0, 1e-3, 1e-3, W)
    for k in ("aw", "acc", "tyre", "travel", "u"):
        assert got[k] == pytest.approx(want[k], rel=1e-6), k


def test_information_orders_the_bounds():
    """At the same weights the optimal cost J = aw^2 + q tyre^2 + r (u_cmd / 1 kN)^2 grows as the
    controller knows less: full information <= any sensor set, and more noise costs more."""
    kw = dict(band=BAND, Ts=1e-3)

    def J(sensors):
        r = hb.sensor_design(CAR, sensors, 10.0, 1e-3, **kw)["rms"]
        return r["aw"] ** 2 + 10.0 * r["tyre"] ** 2 + 1e-3 * (r["u_cmd"] / 1e3) ** 2

    full = J(None)
    quiet = J((("zs", 1e-5), ("zu", 1e-5)))
    s1 = J("S1")
    noisy = J((("zs", 1e-3), ("zu", 1e-3)))
    assert full < quiet < s1 < noisy
    with pytest.raises(ValueError, match="sensors"):
        hb.sensor_design(CAR, (("zr", 1e-4),), 10.0, 1e-3, **kw)
    with pytest.raises(ValueError, match="sensors"):
        hb.sensor_design(CAR, "S3", 10.0, 1e-3, **kw)
