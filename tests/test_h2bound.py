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
