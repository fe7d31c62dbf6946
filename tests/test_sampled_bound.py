"""The sampled-data bound (h2bound.sampled_loop_rms, h2bound.sampled_bound): the stationary RMS of a
1-kHz LQG loop against a SciPy covariance propagation through substeps, the LQG's optimality in its
own loop, and the continuous bound as the period shrinks."""

import numpy as np
import pytest
import scipy.integrate as si
import scipy.linalg as sl

import qcar_jax as q
from qcar_jax import h2bound as hb

CAR = q.QuarterCar.paper()
BAND = (0.22, 56.6)
W = hb.iso_road_intensity()
QUANT = 1e-5


def _reference_rms(car, ctrl, sensors, delay, n_sub=40):
    """Independent of h2bound's sampled-loop code: SciPy's expm and a dense Kronecker solve for the
    covariance at the samples, then the covariance of [x; c] stepped through ``n_sub`` substeps of the
    period (the command held) and each output's mean square integrated by Simpson's rule."""
    p = hb.sensor_plant(car, BAND, 20.0)
    A, B, E, rows = p["A"], p["B"][:, None], p["E"][:, None], p["rows"]
    n = A.shape[0]
    chans = hb.SENSOR_SETS[sensors]
    Wn = W * E @ E.T

    def zoh(h):
        M = np.zeros((n + 1, n + 1))
        M[:n, :n], M[:n, n:] = A, B
        eM = sl.expm(M * h)
        return eM[:n, :n], eM[:n, n:]

    def noise(h):
        H = np.block([[-A, Wn], [np.zeros((n, n)), A.T]])
        eH = sl.expm(H * h)
        return eH[n:, n:].T @ eH[:n, n:]

    Phi, Gam = zoh(ctrl.Ts)
    Wd = noise(ctrl.Ts)
    Cm = np.stack([rows[name][0] for name, _ in chans])
    var = [r**2 + (QUANT**2 / 12 if name in ("zs", "zu", "travel") else 0.0) for name, r in chans]
    V = np.diag(var)
    Ad, Bu, By, C, D = (np.asarray(getattr(ctrl, k)) for k in ("Ad", "Bu", "By", "C", "D"))
    Bu, C, D = Bu[:, None], C[None, :], D[None, :]
    nc, ny = Ad.shape[0], len(chans)
    if not delay:  # c = C w + D (Cm x + v), applied now
        Fx = np.hstack([Phi + Gam @ D @ Cm, Gam @ C])
        Fw = np.hstack([(Bu @ D + By) @ Cm, Ad + Bu @ C])
        F = np.vstack([Fx, Fw])
        Gv = np.vstack([Gam @ D, Bu @ D + By])
        Gw = np.vstack([np.eye(n), np.zeros((nc, n))])
        Tc, tv = np.hstack([D @ Cm, C]), D
    else:  # state [x; w; c]: c applied now, the new command applied next period
        zx, zw = np.zeros((n, nc)), np.zeros((nc, n))
        F = np.block(
            [
                [Phi, zx, Gam],
                [By @ Cm, Ad, Bu],
                [D @ Cm, C, np.zeros((1, 1))],
            ]
        )
        del zw
        Gv = np.vstack([np.zeros((n, ny)), By, D])
        Gw = np.vstack([np.eye(n), np.zeros((nc + 1, n))])
        Tc, tv = np.hstack([np.zeros((1, n + nc)), np.ones((1, 1))]), np.zeros((1, ny))
    # S = F S F' + Q by one dense Kronecker solve (SciPy's solver, a bilinear map, loses the loop's
    # slowest mode, |1 - radius| ~ 1e-7)
    Q = Gw @ Wd @ Gw.T + Gv @ V @ Gv.T
    # in a balanced basis (the physical states span 1e-5 m to 1e3 N)
    m = F.shape[0]
    Fb, Tb = sl.matrix_balance(F, permute=False)
    ti = 1.0 / np.diag(Tb)
    Qb = ti[:, None] * Q * ti[None, :]
    Sb = np.linalg.solve(np.eye(m * m) - np.kron(Fb, Fb), Qb.reshape(-1)).reshape(m, m)
    S = np.diag(Tb)[:, None] * (0.5 * (Sb + Sb.T)) * np.diag(Tb)[None, :]
    T = np.vstack([np.hstack([np.eye(n), np.zeros((n, F.shape[0] - n))]), Tc])
    t = np.vstack([np.zeros((n, ny)), tv])
    Sig = T @ S @ T.T + t @ V @ t.T
    h = ctrl.Ts / n_sub
    Ph, Gh = zoh(h)
    Mh = np.block([[Ph, Gh], [np.zeros((1, n)), np.ones((1, 1))]])
    Qh = np.zeros((n + 1, n + 1))
    Qh[:n, :n] = noise(h)
    vals = {k: [] for k in ("aw", "acc", "tyre", "travel", "u")}
    for _ in range(n_sub + 1):
        for k in vals:
            c = np.r_[rows[k][0], rows[k][1]]
            vals[k].append(c @ Sig @ c)
        Sig = Mh @ Sig @ Mh.T + Qh
    return {k: float(np.sqrt(si.simpson(v, dx=h) / ctrl.Ts)) for k, v in vals.items()}


@pytest.mark.parametrize(("sensors", "delay", "ms"), [("S1", False, 260.0), ("S2", False, 200.0), ("S2", True, 200.0)])
def test_sampled_loop_rms_matches_a_substep_covariance_propagation(sensors, delay, ms):
    heavy = CAR.replace(ms=ms)  # the plant is not the design car: a general loop, not the LQG's own
    ctrl = hb.sampled_controller(CAR, sensors, 20.0, 0.1, band=BAND, delay=delay, quant_step=QUANT, noise_scale=3.0)
    got = hb.sampled_loop_rms(heavy, ctrl, sensors, band=BAND, delay=delay, quant_step=QUANT)
    want = _reference_rms(heavy, ctrl, sensors, delay)
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=2e-6), k
    assert 0.99 < got["radius"] < 1.0


def _cost(r, q_tyre, r_force):
    return r["aw"] ** 2 + q_tyre * r["tyre"] ** 2 + r_force * (r["u_cmd"] / 1e3) ** 2


@pytest.mark.parametrize("delay", [False, True])
def test_the_sampled_lqg_is_optimal_in_its_own_loop(delay):
    """The design's own weighted cost, evaluated in the exact sampled loop, rises when its gain is
    scaled either way (the discrete LQG minimises it over every controller sampled at Ts)."""
    qt, rf = 20.0, 0.1
    ctrl = hb.sampled_controller(CAR, "S2", qt, rf, band=BAND, delay=delay, quant_step=QUANT)
    kw = dict(band=BAND, delay=delay, quant_step=QUANT)
    J0 = _cost(hb.sampled_loop_rms(CAR, ctrl, "S2", **kw), qt, rf)
    for s in (0.97, 1.03):
        if delay:  # the command state's row of Ad is the gain too
            Ad = np.array(ctrl.Ad)
            Ad[-1] *= s
            pert = ctrl.replace(C=ctrl.C * s, D=ctrl.D * s, Ad=Ad, By=np.vstack([ctrl.By[:-1], ctrl.By[-1:] * s]))
        else:
            pert = ctrl.replace(C=ctrl.C * s, D=ctrl.D * s)
        assert _cost(hb.sampled_loop_rms(CAR, pert, "S2", **kw), qt, rf) > J0 * (1 + 1e-6), s
    # a wrong noise model (the filter trusting the sensors less) costs too
    worse = hb.sampled_controller(CAR, "S2", qt, rf, band=BAND, delay=delay, quant_step=QUANT, noise_scale=2.0)
    assert _cost(hb.sampled_loop_rms(CAR, worse, "S2", **kw), qt, rf) > J0 * (1 + 1e-4)


def test_the_sampled_bound_tends_to_the_continuous_one_as_the_period_shrinks():
    """The continuous bound models each channel as white noise of intensity rms^2 Ts: the same
    information density, so the sampled bound's excess over it is the sampling's own cost and
    shrinks with Ts; a one-period delay costs more."""
    kw = dict(band=BAND, travel_rms_max=0.03, r_force=1.0, iters=14)
    gaps, conts = [], []
    for Ts in (2e-3, 1e-3, 2.5e-4):
        conts.append(hb.sensor_bound(CAR, "S2", Ts=Ts, **kw)["aw_ratio"])
        samp = hb.sampled_bound(CAR, "S2", Ts=Ts, **kw)
        assert samp["tyre_ratio"] == pytest.approx(1.0, abs=2e-3)
        gaps.append(samp["aw_ratio"] - conts[-1])
    assert 0 < gaps[2] < gaps[1] < gaps[0]
    assert gaps[2] < 0.003
    late = hb.sampled_bound(CAR, "S2", Ts=1e-3, delay=True, **kw)["aw_ratio"]
    assert late > gaps[1] + conts[1]


def test_sampled_loop_rms_says_what_is_wrong():
    ctrl = hb.sampled_controller(CAR, "S2", 20.0, 0.1, band=BAND)
    with pytest.raises(ValueError, match="measures"):
        hb.sampled_loop_rms(CAR, ctrl, "S1", band=BAND)
    with pytest.raises(ValueError, match="full information"):
        hb.sampled_loop_rms(CAR, ctrl, None, band=BAND)
    with pytest.raises(ValueError, match="unstable.*spectral radius"):
        hb.sampled_loop_rms(CAR, ctrl.replace(C=ctrl.C * 40.0, D=ctrl.D * 40.0), "S2", band=BAND)


def test_the_study_caches_the_bound_per_mass_and_road_and_compares_a_design_with_it(tmp_path, monkeypatch, experiment):
    bd = experiment("buildable_design")
    c = {
        "spec": {"Ts": 1e-3, "actuator_hz": 20.0, "quant_step": QUANT},
        "sensors": {"S2": {"acc": 0.02, "travel": 1e-4}},
        "bound": {"road_class": "C", "speed": 20.0, "travel_rms_max": 0.03, "iters": 6, "masses": [260.0]},
        "evaluation": {"classes": ["C", "B"], "speeds": [20.0], "masses": [260.0]},
    }
    c["bound"]["mass_r_force"] = [1.0]
    cache = bd.Cache(tmp_path)
    mb = bd.mass_bounds_step(c, cache)
    assert len(mb) == 5  # continuous on the bound's road; sampled with and without the delay on both roads
    car = CAR.replace(ms=260.0)
    for cl, delay in (("C", False), ("B", True)):
        want = hb.sampled_bound(
            car,
            hb.SENSOR_SETS["S2"],
            band=bd.band(20.0),
            w_road=hb.iso_road_intensity(cl, 20.0),
            travel_rms_max=0.03,
            r_force=1.0,
            delay=delay,
            quant_step=QUANT,
            iters=6,
        )["aw_ratio"]
        kind = "sampled, delay" if delay else "sampled"
        assert bd.mass_bound(mb, "S2", 1.0, 260.0, cl, 20.0, kind) == want
    # the smoother road: the same noise hides more, so its bound is higher
    assert bd.mass_bound(mb, "S2", 1.0, 260, "B", 20, "sampled") > bd.mass_bound(mb, "S2", 1.0, 260, "C", 20, "sampled")

    def boom(*a, **k):
        raise AssertionError("recomputed a cached bound")

    monkeypatch.setattr(bd.hb, "sampled_bound", boom)
    monkeypatch.setattr(bd.hb, "sensor_bound", boom)
    assert bd.mass_bounds_step(c, bd.Cache(tmp_path)) == mb  # resumed from the cache
    # a design at 1.02 x the bound on ISO C and 1.1 x on ISO B: the section says so, per mass
    wk = {"C": 1.02 * bd.mass_bound(mb, "S2", 1.0, 260, "C", 20, "sampled")}
    wk["B"] = 1.1 * bd.mass_bound(mb, "S2", 1.0, 260, "B", 20, "sampled")
    held = {
        "passive": {f"{cl}|20|260": {"wk_rms_acc": 2.0} for cl in "CB"},
        "LQG S2|False|x": {f"{cl}|20|260": {"wk_rms_acc": 2.0 * wk[cl]} for cl in "CB"},
    }
    des = {"LQG S2": {"sensors": "S2", "delays": (False,), "note": "x"}}
    text = "\n".join(bd._mass_bound_section(c, des, held, mb))
    assert "| LQG S2 | no | 1.020 / 1.100 (B 20) |" in text


@pytest.mark.parametrize(("estimator", "noise_scale", "ms"), [("model", 10.0, 260.0), ("kinematic", 1.0, 320.0)])
def test_the_linear_sampled_loop_predicts_the_simulated_digital_loop(estimator, noise_scale, ms):
    """The S2 LQG with its one-sample delay on a body it was not designed for, run by the simulator's
    digital loop (noisy sensors sampled at 1 kHz, the 10 um ADC, the 20 Hz actuator; the linear car,
    no saturation): Wk and tyre ratios to the passive car on two 20-s ISO C roads at 20 m/s against
    sampled_loop_rms's stationary ones. The mass-free filter too: what it takes from each sample (the
    acceleration's trapezoid) is what the digital loop gives it."""
    import jax

    from qcar_jax import costs
    from qcar_jax.digital import Digital

    band = (0.011 * 20, 2.83 * 20)
    ctrl = hb.sampled_controller(
        CAR, "S2", 37.0, 1.0, band=band, delay=True, quant_step=QUANT, noise_scale=noise_scale, estimator=estimator
    )
    plant = CAR.replace(ms=ms, kns=0.0, cns=0.0)
    lin = hb.sampled_loop_rms(plant, ctrl, "S2", band=band, delay=True, quant_step=QUANT)
    pas = hb.passive_sensor_rms(plant, band)
    kw = dict(Ts=1e-3, delay=True, actuator_hz=20.0, umax=1e9, quant_step=QUANT, noise_rms_acc=0.02)
    ratios = []
    for i in range(2):
        road = q.roads.iso8608(jax.random.PRNGKey(40 + i), "C", 20.0, 20.0)
        d = Digital(**kw, noise_rms_travel=1e-4, key=jax.random.PRNGKey(50 + i))
        act = costs.all_costs(q.simulate(plant, ctrl, road, T=20.0, nominal=CAR, digital=d), plant, 2.0)
        ref = costs.all_costs(q.simulate(plant, q.Poles.paper(), road, scheme="passive", T=20.0), plant, 2.0)
        ratios.append((float(act["wk_rms_acc"] / ref["wk_rms_acc"]), float(act["rms_tyre"] / ref["rms_tyre"])))
    wk, ty = np.mean(ratios, axis=0)
    assert wk == pytest.approx(lin["aw"] / pas["aw"], rel=0.02)
    assert ty == pytest.approx(lin["tyre"] / pas["tyre"], rel=0.02)


def test_the_study_traces_the_lqg_family_comfort_against_its_stable_mass_range(tmp_path, experiment):
    bd = experiment("buildable_design")
    ms = np.arange(100.0, 301.0, 25.0)
    ok = np.array([False, True, True, True, False, True, True, False, True])  # 216.75 -> index 5 (225)
    assert bd.contiguous_range(ok, ms) == [225.0, 250.0]
    assert bd.contiguous_range(~ok, ms) is None
    c = {
        "spec": {"Ts": 1e-3, "actuator_hz": 20.0, "umax": 3000.0, "quant_step": QUANT, "mass_step": 5.0},
        "sensors": {"S2": {"acc": 0.02, "travel": 1e-4}},
        "bound": {"road_class": "C", "speed": 20.0},
        "evaluation": {"masses": [216.75]},
        "tradeoff": {"mass_range": [150.0, 300.0], "noise_scale": [1.0, 10.0], "r_force": [1.0], "tyre_ratio": 0.98},
    }
    tr = bd.tradeoff_step(c, bd.Cache(tmp_path), {})
    for delay in (False, True):
        trust, doubt = tr[f"lqg|S2|{delay}|1|1"], tr[f"lqg|S2|{delay}|1|10"]
        for r in (trust, doubt):
            assert r["tyre_ratio"] == pytest.approx(0.98, abs=2e-3)
            assert r["range"][0] <= 216.75 <= r["range"][1]
        # trusting the sensors less buys mass range and costs comfort
        assert doubt["range"][0] <= trust["range"][0] and doubt["range"][1] > trust["range"][1]
        assert doubt["wk"] > trust["wk"]
        # each end of the range: the loop's radius crosses 1 there
        ctrl = hb.sampled_controller(
            CAR, "S2", trust["q_tyre"], 1.0, band=bd.band(20.0), delay=delay, quant_step=QUANT, noise_scale=1.0
        )
        kw = dict(band=bd.band(20.0), delay=delay, quant_step=QUANT)
        assert hb.sampled_loop_rms(CAR.replace(ms=trust["range"][1]), ctrl, "S2", **kw)["radius"] < 1
        with pytest.raises(ValueError, match="unstable"):
            hb.sampled_loop_rms(CAR.replace(ms=trust["range"][1] + 5.0), ctrl, "S2", **kw)


def test_the_kinematic_filter_does_not_use_the_body_mass_and_pays_for_it():
    """estimator = "kinematic": the accelerometer drives the body's states as a measured input, so the
    filter (Ad, Bu, By: no gain in them without the delay) is the same whichever body mass the design
    car has, where the model-based filter's changes; the loop is stable on bodies far from the design
    mass that the model-based filter trusting its sensors cannot hold; and in the design car's own loop
    it costs more than the LQG, which no sampled controller beats."""
    qt, rf = 25.0, 0.1
    kw = dict(band=BAND, quant_step=QUANT)
    kin = {
        m: hb.sampled_controller(CAR.replace(ms=m), "S2", qt, rf, estimator="kinematic", **kw) for m in (216.75, 320.0)
    }
    lqg = {m: hb.sampled_controller(CAR.replace(ms=m), "S2", qt, rf, **kw) for m in (216.75, 320.0)}

    def rel(a, b):  # largest change relative to the largest entry
        return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))

    for k in ("Ad", "Bu", "By"):  # measured: <= 7e-15 (rounding)
        assert rel(getattr(kin[320.0], k), getattr(kin[216.75], k)) < 1e-12, k
    assert rel(lqg[320.0].Ad, lqg[216.75].Ad) > 1e-4  # measured 4.6e-4 (Ad is near the identity)
    assert rel(lqg[320.0].By, lqg[216.75].By) > 0.1  # measured 1.75
    assert rel(kin[320.0].C, kin[216.75].C) > 0.1  # the state feedback is the design car's (0.30)
    for m in (150.0, 400.0):
        r = hb.sampled_loop_rms(CAR.replace(ms=m), kin[216.75], "S2", **kw)
        assert r["radius"] < 1.0 and np.isfinite(r["aw"])
        with pytest.raises(ValueError, match="unstable"):
            hb.sampled_loop_rms(CAR.replace(ms=m), lqg[216.75], "S2", **kw)
    J_lqg = _cost(hb.sampled_loop_rms(CAR, lqg[216.75], "S2", **kw), qt, rf)
    J_kin = _cost(hb.sampled_loop_rms(CAR, kin[216.75], "S2", **kw), qt, rf)
    assert J_kin > J_lqg * 1.01


def test_the_kinematic_filter_says_what_it_needs():
    with pytest.raises(ValueError, match="estimator = 'magic'; allowed: 'model', 'kinematic'"):
        hb.sampled_controller(CAR, "S2", 20.0, 0.1, band=BAND, estimator="magic")
    with pytest.raises(ValueError, match="accelerometer"):
        hb.sampled_controller(CAR, "S1", 20.0, 0.1, band=BAND, estimator="kinematic")
    with pytest.raises(ValueError, match="accelerometer"):
        hb.sampled_controller(CAR, (("acc", 0.02),), 20.0, 0.1, band=BAND, estimator="kinematic")


def test_the_mass_information_page_is_what_the_code_gives():
    """docs/mass_information.json (experiments/mass_information.py): the nominal-mass rows of its first
    table redesigned from their stored q_tyre give the stored ratios, at the tyre ratio it states, and
    the mass-free filter's comfort is the worse one (the LQG is optimal for the mass it knows)."""
    import json
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    rows = json.loads((root / "docs" / "mass_information.json").read_text())["rows"]
    spec = tomllib.loads((root / "configs" / "buildable.toml").read_text())["spec"]
    band = (0.011 * 20, 2.83 * 20)
    w = hb.iso_road_intensity("C", 20.0)
    kw = dict(band=band, actuator_hz=spec["actuator_hz"], quant_step=spec["quant_step"], w_road=w)
    pas = hb.passive_sensor_rms(CAR, band, w)
    wk = {}
    for est in ("model", "kinematic"):
        r = rows[f"known|True|0.1|216.75|{est}"]
        ctrl = hb.sampled_controller(CAR, "S2", r["q_tyre"], 0.1, Ts=spec["Ts"], delay=True, estimator=est, **kw)
        got = hb.sampled_loop_rms(CAR, ctrl, "S2", delay=True, **kw)
        assert got["aw"] / pas["aw"] == pytest.approx(r["wk"], rel=1e-9), est
        assert got["tyre"] / pas["tyre"] == pytest.approx(r["tyre"], rel=1e-9), est
        assert 0.97 < r["tyre"] <= 0.98
        wk[est] = r["wk"]
    assert wk["kinematic"] > wk["model"] + 0.01


def test_the_force_noise_filter_is_the_kalman_filter_of_its_noise_model():
    """force_noise: the filter's gain (the controller's By = Phi Mk without the delay) against SciPy's
    discrete Riccati solution for the physical model with the road's noise and a white disturbance of
    that intensity on the applied force's rate (its Van Loan covariance from scipy.linalg.expm)."""
    fn = 3e4
    ctrl = hb.sampled_controller(CAR, "S2", 25.0, 0.1, band=BAND, quant_step=QUANT, force_noise=fn)
    p = hb.sensor_plant(CAR, BAND, 20.0)
    A, B, E, rows = p["A"], p["B"][:, None], p["E"][:, None], p["rows"]
    n, h = A.shape[0], ctrl.Ts
    eF = np.zeros((n, 1))
    eF[-1, 0] = 1.0  # the applied force is the last state
    Wc = W * E @ E.T + fn * eF @ eF.T
    H = np.block([[-A, Wc], [np.zeros((n, n)), A.T]])
    eH = sl.expm(H * h)
    Wd = eH[n:, n:].T @ eH[:n, n:]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n:] = A, B
    Phi = sl.expm(M * h)[:n, :n]
    chans = hb.SENSOR_SETS["S2"]
    Cm = np.stack([rows[name][0] for name, _ in chans])
    V = np.diag([r**2 + (QUANT**2 / 12 if name in ("zs", "zu", "travel") else 0.0) for name, r in chans])
    P = sl.solve_discrete_are(Phi.T, Cm.T, Wd, V)
    Mk = P @ Cm.T @ np.linalg.inv(Cm @ P @ Cm.T + V)
    want = Phi @ Mk
    got = np.asarray(ctrl.By)
    assert np.max(np.abs(got - want)) <= 1e-6 * np.max(np.abs(want))
    plain = hb.sampled_controller(CAR, "S2", 25.0, 0.1, band=BAND, quant_step=QUANT)
    assert np.max(np.abs(np.asarray(plain.By) - want)) > 1e-2 * np.max(np.abs(want))  # it is another filter


def test_the_force_noise_margin_holds_a_heavier_body_the_plain_filter_cannot():
    """A filter that does not trust its actuator model absorbs a body mass it was not designed for: at
    3 % above the design mass the plain S2 filter's loop is unstable and the force-noise one's is not;
    at 15 % below it the force-noise loop is the more comfortable (measured 1.450 vs 1.564 m/s^2)."""
    kw = dict(band=BAND, quant_step=QUANT)
    plain = hb.sampled_controller(CAR, "S2", 25.0, 0.1, **kw)
    margin = hb.sampled_controller(CAR, "S2", 25.0, 0.1, force_noise=3e4, **kw)
    heavy, light = CAR.replace(ms=1.03 * CAR.ms), CAR.replace(ms=0.85 * CAR.ms)
    with pytest.raises(ValueError, match="unstable"):
        hb.sampled_loop_rms(heavy, plain, "S2", **kw)
    assert hb.sampled_loop_rms(heavy, margin, "S2", **kw)["radius"] < 1.0
    a_plain = hb.sampled_loop_rms(light, plain, "S2", **kw)["aw"]
    assert hb.sampled_loop_rms(light, margin, "S2", **kw)["aw"] < 0.95 * a_plain


def test_force_noise_says_what_it_needs():
    with pytest.raises(ValueError, match=r"force_noise .*\[0, inf\] N\^2/s"):
        hb.sampled_controller(CAR, "S2", 20.0, 0.1, band=BAND, force_noise=-1.0)
    with pytest.raises(ValueError, match="force_noise > 0: needs the actuator model"):
        hb.sampled_controller(CAR, "S2", 20.0, 0.1, band=BAND, actuator_hz=None, force_noise=1e4)
    with pytest.raises(ValueError, match="force_noise > 0: allowed only with estimator = 'model'"):
        hb.sampled_controller(CAR, "S2", 20.0, 0.1, band=BAND, estimator="kinematic", force_noise=1e4)
    a = hb.sampled_controller(CAR, "S2", 20.0, 0.1, band=BAND)
    b = hb.sampled_controller(CAR, "S2", 20.0, 0.1, band=BAND, force_noise=0.0)
    for k in ("Ad", "Bu", "By", "C", "D"):
        assert np.array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k))), k
