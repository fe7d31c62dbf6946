"""The StateSpace family (any LTI controller from its matrices) and the digital loop's extra
sensors: a suspension-deflection sensor (travel = zs - zu) and a body accelerometer (zs'').

References: the LQG family's own realisation (the same controller through another code path),
the same law written on (zs, zu) instead of the deflection, the plant's acceleration the
rollout reports, and an independent SciPy discretisation of the linear sampled loop.
"""

import jax
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import trapezoid

import qcar_jax as qj
from qcar_jax import roads
from qcar_jax.controllers import LQG as LQGFamily
from qcar_jax.controllers import StateSpace
from qcar_jax.digital import Digital, sampled_spectral_radius, simulate_samples
from qcar_jax.params import design_from_json, design_to_json

CAR = qj.QuarterCar.paper()
ROAD = roads.iso8608(jax.random.PRNGKey(4), road_class="C", speed=20.0, duration=1.0)
T = 1.0


def _lqg():
    return qj.LQG(qj.LQRWeights(q_acc=1.0, q_tyre=1.0, q_travel=0.1, r_force=1e-3), qj.KalmanNoise.iso8608("C", 20.0))


def _copy(ctrl, nominal=CAR):
    r = ctrl.realisation(nominal)
    return StateSpace(A=r.A, Bu=r.Bu, By=r.By @ r.Cy, C=r.C, D=r.D @ r.Cy, S=r.S, measures=ctrl.measures)


def _close(a, b, rtol):
    for name in ("zs", "zu", "u", "zs_ddot"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * np.max(np.abs(y)), err_msg=name)


def test_a_copy_of_the_lqg_realisation_drives_the_car_like_the_lqg_family():
    fam = LQGFamily(_lqg())
    ss = _copy(fam)
    cont_a = qj.simulate(CAR, fam, ROAD, T=T)
    cont_b = qj.simulate(CAR, ss, ROAD, T=T)
    assert bool(cont_b.stable[()]) and float(np.max(np.abs(cont_b.u))) > 10.0
    _close(cont_b, cont_a, 1e-9)
    dig = Digital(
        Ts=1e-3, noise_rms_zs=1e-4, noise_rms_zu=1e-4, actuator_hz=20.0, umax=3000.0, key=jax.random.PRNGKey(1)
    )
    _close(qj.simulate(CAR, ss, ROAD, T=T, digital=dig), qj.simulate(CAR, fam, ROAD, T=T, digital=dig), 1e-9)


def test_design_json_round_trip_keeps_every_matrix():
    ss = _copy(LQGFamily(_lqg())).replace(label="copy of the LQG family")
    scheme, back = design_from_json(design_to_json("state_space", ss))
    assert scheme == "state_space" and back.measures == ss.measures and back.label == ss.label
    for k in ("A", "Bu", "By", "C", "D", "S"):
        np.testing.assert_array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(ss, k)), err_msg=k)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(A=[[-1.0, 0.0]], Bu=[0.0], By=[[1.0, 0.0]], C=[1.0], D=[0.0, 0.0]), "StateSpace.A"),
        (dict(A=[[-1.0]], Bu=[0.0], By=[[1.0]], C=[1.0], D=[0.0, 0.0]), "StateSpace.By"),
        (dict(A=[[np.nan]], Bu=[0.0], By=[[1.0, 0.0]], C=[1.0], D=[0.0, 0.0]), "StateSpace.A"),
        (dict(A=[[-1.0]], Bu=[0.0], By=[[1.0]], C=[1.0], D=[0.0], measures=("zs_dotdot",)), "StateSpace.measures"),
        (dict(A=[[-1.0]], Bu=[0.0], By=[[1.0, 1.0]], C=[1.0], D=[0.0, 0.0], measures=("zs", "zs")), "repeated"),
    ],
)
def test_bad_matrices_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        StateSpace(**kwargs)


def _static(measures, gains):
    """u = gains . y_m (plus a decoupled stable state that outputs nothing)."""
    p = len(measures)
    return StateSpace(A=[[-50.0]], Bu=[0.0], By=[[0.0] * p], C=[0.0], D=gains, measures=measures)


def test_the_deflection_sensor_is_the_same_law_as_zs_minus_zu():
    dig = Digital(Ts=1e-3, actuator_hz=20.0)
    k = -2.0e4  # [N/m]
    a = qj.simulate(CAR, _static(("travel",), [k]), ROAD, T=T, digital=dig)
    b = qj.simulate(CAR, _static(("zs", "zu"), [k, -k]), ROAD, T=T, digital=dig)
    assert float(np.max(np.abs(b.u))) > 1.0
    _close(a, b, 1e-12)


def test_the_accelerometer_reads_the_plant_acceleration_at_each_sample_and_its_noise():
    g = -40.0  # [N per m/s^2]
    dig = Digital(Ts=1e-3, actuator_hz=20.0)
    traj, s = simulate_samples(CAR, _static(("zs_ddot",), [g]), ROAD, dig, T=T)
    acc = np.asarray(traj.zs_ddot)  # on the same 1-ms grid (save_dt = Ts)
    np.testing.assert_allclose(np.asarray(s.command), g * acc, rtol=1e-9, atol=1e-9 * np.max(np.abs(g * acc)))
    assert np.max(np.abs(acc)) > 0.5
    noisy = dig.replace(noise_rms_acc=0.02, key=jax.random.PRNGKey(7))
    traj2, s2 = simulate_samples(CAR, _static(("zs_ddot",), [g]), ROAD, noisy, T=T)
    err = np.asarray(s2.command) / g - np.asarray(traj2.zs_ddot)
    assert 0.018 < np.std(err[1:]) < 0.022  # 1000 draws: the RMS within 10 %
    # the deflection channel's noise uses its own stream; zs, zu keep theirs
    two = dig.replace(noise_rms_zs=1e-4, noise_rms_travel=1e-4, key=jax.random.PRNGKey(7))
    t3, s3 = simulate_samples(CAR, _static(("zs", "travel"), [1.0, 1.0]), ROAD, two, T=T)
    only_zs = dig.replace(noise_rms_zs=1e-4, key=jax.random.PRNGKey(7))
    t4, s4 = simulate_samples(CAR, _static(("zs",), [1.0]), ROAD, only_zs, T=T)
    n3, n4 = np.asarray(s3.zs_meas - t3.zs), np.asarray(s4.zs_meas - t4.zs)
    assert 0.9e-4 < np.std(n4) < 1.1e-4
    np.testing.assert_allclose(n3, n4, rtol=0, atol=1e-15)


def test_an_accelerometer_needs_the_actuator_model():
    with pytest.raises(ValueError, match="actuator_hz"):
        qj.simulate(CAR, _static(("zs_ddot",), [-40.0]), ROAD, T=T, digital=Digital(Ts=1e-3))
    with pytest.raises(ValueError, match="zs_ddot"):
        qj.simulate(CAR, _static(("zs_ddot",), [-40.0]), ROAD, T=T)


def _scipy_radius(car, ss, Ts, wa):
    """The linear sampled loop, discretised independently: plant [zs, zs', zu, zu', f] with
    f' = wa (c - f) under a held command c; the controller's ZOH; c_k = C w_k + D y_k."""
    ms, mu, ks, cs, kt = car.ms, car.mu, car.ks, car.cs, car.kt
    Ap = np.array(
        [
            [0, 1, 0, 0, 0],
            [-ks / ms, -cs / ms, ks / ms, cs / ms, 1 / ms],
            [0, 0, 0, 1, 0],
            [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu, -1 / mu],
            [0, 0, 0, 0, -wa],
        ]
    )
    Bp = np.array([0, 0, 0, 0, wa])
    rows = {
        "zs": np.array([1.0, 0, 0, 0, 0]),
        "zu": np.array([0, 0, 1.0, 0, 0]),
        "travel": np.array([1.0, 0, -1.0, 0, 0]),
        "zs_ddot": Ap[1],
    }
    Cm = np.stack([rows[m] for m in ss.measures])

    def zoh(A, B):
        n, m = A.shape[0], B.shape[1]
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = A * Ts, B * Ts
        E = sla.expm(M)
        return E[:n, :n], E[:n, n:]

    Phi, Gam = zoh(Ap, Bp[:, None])
    A, Bu, By, C, D = (np.asarray(getattr(ss, k)) for k in ("A", "Bu", "By", "C", "D"))
    Ad, Bd = zoh(A, np.concatenate([Bu[:, None], By], axis=1))
    Bud, Byd = Bd[:, 0], Bd[:, 1:]
    kx, kw = D @ Cm, C  # c = kx x + kw w
    n = A.shape[0]
    M = np.zeros((5 + n, 5 + n))
    M[:5, :5] = Phi + Gam @ kx[None, :]
    M[:5, 5:] = Gam @ kw[None, :]
    M[5:, :5] = Byd @ Cm + np.outer(Bud, kx)
    M[5:, 5:] = Ad + np.outer(Bud, kw)
    return np.max(np.abs(np.linalg.eigvals(M)))


@pytest.mark.parametrize("measures", [("zs_ddot", "travel"), ("zs", "zu")])
def test_sampled_radius_matches_an_independent_scipy_discretisation(measures):
    p = len(measures)
    rng = np.random.default_rng(3)
    # a second-order controller with both input channels and a model input
    A = np.array([[-30.0, 40.0], [-40.0, -30.0]])
    scale = {"zs_ddot": 50.0, "travel": 1e4, "zs": 1e4, "zu": 1e4}
    By = rng.normal(size=(2, p)) * np.array([scale[m] for m in measures])[None, :] * 0.1
    ss = StateSpace(
        A=A, Bu=[1e-3, -2e-3], By=By, C=[0.3, -0.2], D=[-0.5 * scale[m] for m in measures], measures=measures
    )
    for ms in (150.0, 216.75, 400.0):
        car = CAR.replace(ms=ms)
        dig = Digital(Ts=2e-3, actuator_hz=20.0)
        ours = float(sampled_spectral_radius(car, CAR, ss, None, dig))
        ref = _scipy_radius(car, ss, 2e-3, 2 * np.pi * 20.0)
        assert abs(ours - ref) <= 1e-9 * ref, (ms, ours, ref)


# ---- the discrete-time family and the sampled-data LQG


def _zoh_copy(ss, Ts):
    """A DiscreteStateSpace equal to ``ss`` discretised by the digital loop's own ZOH."""
    from qcar_jax.controllers import DiscreteStateSpace
    from qcar_jax.digital import discrete_controller

    dc = discrete_controller(ss.realisation(CAR), Ts, "zoh")
    d = np.asarray(dc.d)
    Ad = d[:, None] * np.asarray(dc.Ad) / d[None, :]
    return DiscreteStateSpace(
        Ad=Ad,
        Bu=d * np.asarray(dc.Bu),
        By=d[:, None] * np.asarray(dc.By),
        C=np.asarray(dc.F) / d,
        D=np.asarray(dc.Dd),
        S=ss.S,
        Ts=Ts,
        measures=ss.measures,
    )


def test_a_discrete_copy_of_a_zoh_controller_drives_the_car_identically():
    ss = _copy(LQGFamily(_lqg()))
    dss = _zoh_copy(ss, 1e-3)
    dig = Digital(
        Ts=1e-3, noise_rms_zs=1e-4, noise_rms_zu=1e-4, actuator_hz=20.0, umax=3000.0, key=jax.random.PRNGKey(2)
    )
    a = qj.simulate(CAR, dss, ROAD, T=T, digital=dig)
    b = qj.simulate(CAR, ss, ROAD, T=T, digital=dig)
    assert bool(a.stable[()])
    _close(a, b, 1e-9)
    for delay in (False, True):
        d2 = Digital(Ts=1e-3, actuator_hz=20.0, delay=delay)
        r1 = float(sampled_spectral_radius(CAR.replace(ms=300.0), CAR, dss, None, d2))
        r2 = float(sampled_spectral_radius(CAR.replace(ms=300.0), CAR, ss, None, d2))
        assert abs(r1 - r2) <= 1e-9 * r2
    scheme, back = design_from_json(design_to_json(dss.scheme, dss))
    assert back.Ts == dss.Ts and np.array_equal(np.asarray(back.Ad), np.asarray(dss.Ad))


def test_a_discrete_controller_refuses_another_period_and_the_continuous_loop():
    dss = _zoh_copy(_copy(LQGFamily(_lqg())), 1e-3)
    with pytest.raises(ValueError, match="designed for Ts = 0.001"):
        qj.simulate(CAR, dss, ROAD, T=T, digital=Digital(Ts=5e-4))
    with pytest.raises(ValueError, match="only in the digital loop"):
        qj.simulate(CAR, dss, ROAD, T=T)


def test_dare_matches_scipy_with_a_cross_term():
    from qcar_jax.h2bound import _dare

    rng = np.random.default_rng(0)
    n, m = 6, 2
    A = rng.normal(size=(n, n)) * 0.6
    B = rng.normal(size=(n, m))
    Cq = rng.normal(size=(n + m, n + m))
    W = Cq @ Cq.T + 0.1 * np.eye(n + m)
    Q, N, R = W[:n, :n], W[:n, n:], W[n:, n:]
    X = _dare(A, B, Q, R, N)
    ref = sla.solve_discrete_are(A, B, Q, R, s=N)
    np.testing.assert_allclose(X, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_van_loan_cost_and_noise_match_quadrature():
    from qcar_jax.h2bound import _van_loan_cost, _van_loan_noise

    rng = np.random.default_rng(1)
    n = 4
    A = rng.normal(size=(n, n)) - 2 * np.eye(n)
    B = rng.normal(size=(n, 1))
    Wc = np.diag(rng.uniform(0.5, 2.0, n + 1))
    Ts = 0.05
    Phi, Gam, M = _van_loan_cost(A, B, Wc, Ts)
    F = np.zeros((n + 1, n + 1))
    F[:n, :n], F[:n, n:] = A, B
    ts = np.linspace(0, Ts, 2001)
    vals = np.array([sla.expm(F * t).T @ Wc @ sla.expm(F * t) for t in ts])
    ref = trapezoid(vals, ts, axis=0)
    np.testing.assert_allclose(M, ref, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(Phi, sla.expm(A * Ts), rtol=1e-12, atol=1e-14)
    En = rng.normal(size=(n, 1))
    Qn = _van_loan_noise(A, En @ En.T, Ts)
    valsn = np.array([sla.expm(A * t) @ En @ En.T @ sla.expm(A * t).T for t in ts])
    refn = trapezoid(valsn, ts, axis=0)
    np.testing.assert_allclose(Qn, refn, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("delay", [False, True])
def test_the_sampled_lqg_is_stable_at_1khz_where_the_continuous_design_is_not(delay):
    from qcar_jax import h2bound as hb

    band = (0.22, 56.6)
    w = hb.iso_road_intensity("C", 20.0)
    kw = dict(band=band, w_road=w, Ts=1e-3)
    cont = hb.sensor_controller(CAR, "S2", 20.0, 0.1, **kw)
    samp = hb.sampled_controller(CAR, "S2", 20.0, 0.1, delay=delay, **kw)
    dig = Digital(Ts=1e-3, actuator_hz=20.0, delay=delay)
    assert float(sampled_spectral_radius(CAR, CAR, cont, None, dig)) > 1.5
    assert float(sampled_spectral_radius(CAR, CAR, samp, None, dig)) < 1.0
    assert samp.measures == ("zs_ddot", "travel") and samp.order(CAR) == cont.order(CAR) + int(delay)
