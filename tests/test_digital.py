"""The digital (sampled-data) controller: discretisation, sensors and actuator, stability.

Independent references: the one-period map of the linearised sampled loop
built here from ``tests/reference.py``'s gains with SciPy's ``expm``
(monodromy matrix in the reference's own observer scaling, never the
package's delta form); the continuous simulator as Ts -> 0; long rollouts
for the stability verdicts.
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import qcar_jax as q
from qcar_jax.digital import (
    METHODS,
    Digital,
    continuous_abscissa,
    discrete_observer,
    lowest_stable_rate,
    observer_matrices,
    sampled_abscissa,
    sampled_spectral_radius,
    simulate_samples,
    stable_rates,
)
from qcar_jax.stability import closed_loop_abscissa

sys.path.insert(0, str(Path(__file__).parent))
import reference as R  # noqa: E402

CAR = q.QuarterCar.paper()
CAR_D = {k: float(getattr(CAR, k)) for k in R.TABLE1_CAR}
SLOW = q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0)
# Stable as a ZOH digital loop from ~445 Hz (model scheme): cheap to roll out at kHz rates.
SLOWER = q.Poles(wc=3.0, zc=0.7, wo=40.0, zo=1.0, po=40.0)


def _pd(p: q.Poles) -> dict:
    return {k: float(getattr(p, k)) for k in R.PAPER_POLES}


def reference_monodromy(plant, nom, poles, scheme, Ts, method, delay=False, act_hz=None, m=4):
    """The linearised sampled loop's one-period map, built independently (NumPy/SciPy).

    State [x (plant, + actuator force), z (observer estimate, scaled), (+ the delayed
    command)]; ZOH observer from one expm of the observer with held inputs; Tustin in
    estimate form (trapezoid on the observer ODE, the implicit y_{k+1}, c_{k+1} solved).
    """
    n = 2 * m + 1
    a, b = R.flat_output_coeffs(nom)
    alpha = R.controller_gains(poles["wc"], poles["zc"])
    K = R.observer_gains(nom, poles["wo"], poles["zo"], poles["po"], scheme, m)
    Acl = R.observer_error_matrix(nom, poles["wo"], poles["zo"], poles["po"], scheme, m)
    F = np.zeros(n)
    F[:4] = (a - alpha) if scheme == "model" else -alpha
    F[4] = -1.0
    F /= b
    bu = np.zeros(n)
    bu[3] = b
    S = R.observer_scaling(poles["wo"], poles["zo"], poles["po"], m)
    A_s, K_s, bu_s, F_s = Acl * S[None, :] / S[:, None], K / S, bu / S, F * S
    ms, mu, ks, cs, kt = (plant[k] for k in ("ms", "mu", "ks", "cs", "kt"))
    Ap = np.array(
        [
            [0, 1, 0, 0],
            [-ks / ms, -cs / ms, ks / ms, cs / ms],
            [0, 0, 0, 1],
            [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu],
        ]
    )
    Bp = np.array([0, 1 / ms, 0, -1 / mu])
    if act_hz is not None:
        wa = 2 * np.pi * act_hz
        Ap = np.block([[Ap, Bp[:, None]], [np.zeros((1, 4)), -wa * np.ones((1, 1))]])
        Bp = np.r_[np.zeros(4), wa]
    npl = Ap.shape[0]
    cy = np.zeros(npl)
    cy[0], cy[2] = nom["ms"], nom["mu"]
    Ea = sl.expm(Ts * np.block([[Ap, Bp[:, None]], [np.zeros((1, npl + 1))]]))
    Phi, Gam = Ea[:npl, :npl], Ea[:npl, npl]
    eye = np.eye(n)
    if method in ("zoh", "euler"):
        if method == "zoh":
            aug = np.zeros((n + 2, n + 2))
            aug[:n, :n], aug[:n, n], aug[:n, n + 1] = A_s, bu_s, K_s
            E = sl.expm(Ts * aug)
            Ao, Bu, By = E[:n, :n], E[:n, n], E[:n, n + 1]
        else:
            Ao, Bu, By = eye + Ts * A_s, Ts * bu_s, Ts * K_s
        if not delay:
            return np.block([[Phi, np.outer(Gam, F_s)], [np.outer(By, cy), Ao + np.outer(Bu, F_s)]])
        M = np.zeros((npl + n + 1, npl + n + 1))
        M[:npl, :npl], M[:npl, -1] = Phi, Gam
        M[npl:-1, :npl], M[npl:-1, npl:-1], M[npl:-1, -1] = np.outer(By, cy), Ao, Bu
        M[-1, npl:-1] = F_s
        return M
    h = Ts / 2
    Mt, Pt = eye - h * A_s, eye + h * A_s
    if not delay:  # c = F z at every sample, y_{k+1} = cy (Phi x + Gam F z_k)
        Li = np.linalg.inv(Mt - h * np.outer(bu_s, F_s))
        Rz = Pt + h * np.outer(bu_s, F_s) + h * np.outer(K_s, (cy @ Gam) * F_s)
        Rx = h * np.outer(K_s, cy + cy @ Phi)
        return np.block([[Phi, np.outer(Gam, F_s)], [Li @ Rx, Li @ Rz]])
    Mi = np.linalg.inv(Mt)
    M = np.zeros((npl + n + 1, npl + n + 1))
    M[:npl, :npl], M[:npl, -1] = Phi, Gam
    M[npl:-1, :npl] = Mi @ (h * np.outer(K_s, cy + cy @ Phi))
    M[npl:-1, npl:-1] = Mi @ (Pt + h * np.outer(bu_s, F_s))
    M[npl:-1, -1] = Mi @ (h * bu_s + h * K_s * (cy @ Gam))
    M[-1, npl:-1] = F_s
    return M


def _reference_radius(poles, scheme, Ts, method, delay=False, act=None) -> float:
    M = reference_monodromy(CAR_D, CAR_D, _pd(poles), scheme, Ts, method, delay, act)
    return float(np.max(np.abs(sl.eigvals(sl.matrix_balance(M, permute=False)[0]))))


# ---------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(Ts=0.0), "Digital.Ts"),
        (dict(Ts=-1e-3), "Digital.Ts"),
        (dict(Ts=float("nan")), "Digital.Ts"),
        (dict(Ts=1e-3, actuator_hz=0.0), "Digital.actuator_hz"),
        (dict(Ts=1e-3, actuator_hz=-5.0), "Digital.actuator_hz"),
        (dict(Ts=1e-3, umax=0.0), "Digital.umax"),
        (dict(Ts=1e-3, quant_step=-1e-6), "Digital.quant_step"),
        (dict(Ts=1e-3, noise_rms_zs=-1e-6, key=jax.random.PRNGKey(0)), "Digital.noise_rms_zs"),
        (dict(Ts=1e-3, noise_rms_zs=1e-4), "Digital.key"),
        (dict(Ts=1e-3, noise_rms_zu=1e-4), "Digital.key"),
        (dict(Ts=1e-3, method="bilinear"), "Digital.method"),
        (dict(Ts=1e-3, bias_zs=float("inf")), "Digital.bias_zs"),
    ],
)
def test_bad_settings_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        Digital(**kwargs)


def test_bad_rate_and_grid_name_the_field():
    with pytest.raises(ValueError, match="controller_rate"):
        Digital.at_rate(0.0)
    with pytest.raises(ValueError, match="controller_rate"):
        Digital.at_rate(-100.0)
    road = q.roads.paper()
    with pytest.raises(ValueError, match=r"Digital\.Ts = 0\.0003 s must divide save_dt"):
        q.simulate(CAR, SLOW, road, scheme="model", T=1.0, digital=Digital(Ts=3e-4))
    with pytest.raises(ValueError, match=r"Digital\.Ts = 0\.002 s must divide save_dt"):
        q.simulate(CAR, SLOW, road, scheme="model", T=1.0, digital=Digital(Ts=2e-3))
    with pytest.raises(ValueError, match=r"dt = 0\.0003 s must divide Digital\.Ts"):
        q.simulate(CAR, SLOW, road, scheme="model", T=1.0, dt=3e-4, digital=Digital(Ts=1e-3))
    with pytest.raises(ValueError, match="digital must be"):
        q.simulate(CAR, SLOW, road, scheme="model", T=1.0, digital={"Ts": 1e-3})
    with pytest.raises(ValueError, match="rates_hz"):
        stable_rates(CAR, CAR, SLOW, "model", Digital(Ts=1e-3), [100.0, 0.0])


# ---------------------------------------------------------------------------
# Discretisation


def test_zoh_observer_matches_scipy_expm():
    """Ad and [Bu By] of the ZOH observer (balanced coordinates, own expm) against SciPy's expm
    of the original-coordinate augmented matrix, mapped to the same coordinates."""
    for poles, Ts in ((q.Poles.paper(), 1e-3), (q.Poles.paper(), 1e-5), (SLOW, 1e-3)):
        obs = observer_matrices(CAR, poles, "model")
        dob = discrete_observer(obs, Ts, "zoh")
        n = obs.Acl.shape[0]
        S = R.observer_scaling(*(float(getattr(poles, k)) for k in ("wo", "zo", "po")))
        aug = np.zeros((n + 2, n + 2))
        aug[:n, :n] = np.asarray(obs.Acl) * S[None, :] / S[:, None]
        aug[:n, n], aug[:n, n + 1] = np.asarray(obs.bu) / S, np.asarray(obs.K) / S
        E = sl.expm(Ts * aug)
        d = np.asarray(dob.d)
        T = S / d  # z_b = T * w_reference
        Ad = np.asarray(dob.Ad) * T[None, :] / T[:, None]
        np.testing.assert_allclose(Ad, E[:n, :n], rtol=1e-9, atol=1e-12 * np.abs(E[:n, :n]).max())
        np.testing.assert_allclose(np.asarray(dob.By) / T, E[:n, n + 1], rtol=1e-9, atol=1e-13)
        np.testing.assert_allclose(np.asarray(dob.Bu) / T, E[:n, n], rtol=1e-9, atol=1e-13)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("delay", [False, True])
def test_spectral_radius_matches_independent_monodromy(method, delay):
    """rho(I + Ts Delta) against the eigenvalues of an independently built one-period map
    (both schemes, with and without a 20 Hz actuator; poles with simple dominant modes)."""
    for scheme in ("model", "lumped"):
        for act in (None, 20.0):
            for Ts in (1e-3, 1e-4):
                ref = _reference_radius(SLOW, scheme, Ts, method, delay, act)
                dig = Digital(Ts=Ts, method=method, delay=delay, actuator_hz=act)
                rho = float(sampled_spectral_radius(CAR, CAR, SLOW, scheme, dig))
                # compare the distance from 1, which decides stability
                assert abs(rho - ref) <= 1e-5 * abs(ref - 1) + 1e-13, (scheme, act, Ts, rho, ref)


def test_paper_poles_zoh_radius_matches_independent_monodromy():
    for scheme in ("model", "lumped"):
        for Ts in (1e-3, 1e-4, 1e-5):
            ref = _reference_radius(q.Poles.paper(), scheme, Ts, "zoh")
            rho = float(sampled_spectral_radius(CAR, CAR, q.Poles.paper(), scheme, Digital(Ts=Ts)))
            assert abs(rho - ref) <= 1e-8 * abs(ref - 1), (scheme, Ts, rho, ref)


def test_sampled_abscissa_tends_to_continuous():
    """log(rho) / Ts -> the continuous spectral abscissa as Ts -> 0, first order, where the
    rightmost eigenvalue is simple (a plant 30 % heavier than the model with the paper poles;
    a 10 % lighter one with slow lumped poles), and with a first-order actuator to the
    continuous loop with that actuator."""
    heavy = CAR.replace(ms=1.3 * CAR.ms)
    a_c = float(closed_loop_abscissa(heavy, CAR, q.Poles.paper(), "model"))
    Tss = (1e-5, 1e-6, 1e-7)
    errs = [abs(float(sampled_abscissa(heavy, CAR, q.Poles.paper(), "model", Digital(Ts=Ts))) - a_c) for Ts in Tss]
    order = np.polyfit(np.log(Tss), np.log(errs), 1)[0]
    assert 0.85 < order < 1.15 and errs[-1] < 3e-3 * abs(a_c), (a_c, errs, order)
    light = CAR.replace(ms=0.9 * CAR.ms)
    a_c = float(closed_loop_abscissa(light, CAR, SLOWER, "lumped"))
    s = float(sampled_abscissa(light, CAR, SLOWER, "lumped", Digital(Ts=1e-7)))
    assert abs(s - a_c) < 1e-3 * abs(a_c), (s, a_c)
    a_lag = float(continuous_abscissa(light, CAR, SLOWER, "lumped", actuator_hz=20.0))
    s_lag = float(sampled_abscissa(light, CAR, SLOWER, "lumped", Digital(Ts=1e-7, actuator_hz=20.0)))
    assert abs(a_lag - a_c) > 0.02  # the actuator matters ...
    assert abs(s_lag - a_lag) < 1e-3 * abs(a_lag), (s_lag, a_lag)  # ... and is the same in both


def test_sampled_abscissa_derivative_matches_finite_differences():
    """d sigma / d(poles, Ts) from the custom JVP against central differences (simple eigenvalue)."""
    plant = CAR.replace(ms=1.2 * CAR.ms)

    def f(x):
        p = q.Poles(wc=x[0], zc=x[1], wo=x[2], zo=x[3], po=x[4])
        return sampled_abscissa(plant, CAR, p, "lumped", Digital(Ts=x[5], method="tustin", delay=True))

    x0 = jnp.array([4.0, 0.7, 80.0, 3.0, 80.0, 2e-4])
    g = np.asarray(jax.jit(jax.grad(f))(x0))
    f = jax.jit(f)
    fd = []
    for i in range(6):
        e = 1e-4 * float(x0[i])
        fd.append((float(f(x0.at[i].add(e))) - float(f(x0.at[i].add(-e)))) / (2 * e))
    np.testing.assert_allclose(g, fd, rtol=2e-3, atol=1e-6 * np.max(np.abs(fd)))
    assert abs(fd[5]) > 0  # Ts matters


# ---------------------------------------------------------------------------
# Rollouts


def test_sampled_observer_converges_to_continuous():
    """Digital rollouts approach the continuous loop as Ts -> 0, at first order (measured by a
    fit of log error on log Ts). ZOH's error constant is ~100x Tustin's: it holds the 1e22-gain
    injection K y over the sample, where Euler and Tustin cancel it against K eta1."""
    road = q.roads.sine(0.01, 1.5)
    T = 1.0
    ref = q.simulate(CAR, SLOWER, road, scheme="model", T=T, dt=1e-3 / 8)
    mask = np.asarray(ref.t) >= 0.2
    scale = float(np.max(np.abs(ref.zs)))
    errs = {}
    for method, Tss in (("zoh", (1e-4, 5e-5, 2.5e-5)), ("tustin", (1e-3, 5e-4))):
        errs[method] = []
        for Ts in Tss:
            tr = q.simulate(CAR, SLOWER, road, scheme="model", T=T, digital=Digital(Ts=Ts, method=method))
            assert bool(tr.stable)
            errs[method].append(float(np.max(np.abs(np.asarray(tr.zs - ref.zs))[mask])) / scale)
        order = np.polyfit(np.log(Tss), np.log(errs[method]), 1)[0]
        assert 0.85 < order < 1.2, (method, errs, order)
    assert errs["zoh"][0] < 0.4 and errs["tustin"][0] < 0.03, errs


def test_saturation_quantisation_bias_noise_and_delay_are_what_the_settings_say():
    road = q.roads.bump(0.05, 0.1, 0.2)
    key = jax.random.PRNGKey(3)
    common = dict(scheme="model", T=0.6, save_dt=1e-3)
    # saturation + quantisation + bias, no noise
    dig = Digital(Ts=1e-3, umax=150.0, quant_step=1e-4, bias_zs=2e-3, bias_zu=-1e-3, method="tustin")
    tr, s = simulate_samples(CAR, SLOWER, road, dig, **common)
    zs = np.asarray(tr.zs)
    zu = np.asarray(tr.zu)
    zs_m, zu_m = np.asarray(s.zs_meas), np.asarray(s.zu_meas)
    np.testing.assert_allclose(zs_m / 1e-4, np.round(zs_m / 1e-4), atol=1e-9)  # on the ADC grid
    assert np.all(np.abs(zs_m - (zs + 2e-3)) <= 0.5e-4 + 1e-15)
    assert np.all(np.abs(zu_m - (zu - 1e-3)) <= 0.5e-4 + 1e-15)
    np.testing.assert_allclose(np.asarray(s.y), CAR.ms * zs_m + CAR.mu * zu_m, rtol=1e-14)
    applied, cmd = np.asarray(s.applied), np.asarray(s.command)
    np.testing.assert_array_equal(applied, np.clip(cmd, -150.0, 150.0))
    assert np.max(np.abs(cmd)) > 300.0 and np.max(np.abs(applied)) == 150.0
    np.testing.assert_array_equal(np.asarray(tr.u), applied)  # no actuator lag: force = held command

    # noise: seeded, the configured RMS, white; bias alone otherwise exact
    dig = Digital(Ts=1e-3, noise_rms_zs=1e-3, noise_rms_zu=2e-4, bias_zs=1e-3, key=key)
    tr, s = simulate_samples(CAR, SLOWER, road, dig, **common)
    nz = np.asarray(s.zs_meas) - np.asarray(tr.zs) - 1e-3
    nu = np.asarray(s.zu_meas) - np.asarray(tr.zu)
    assert abs(np.std(nz) / 1e-3 - 1) < 0.1 and abs(np.std(nu) / 2e-4 - 1) < 0.1
    assert abs(np.mean(nz)) < 4 * 1e-3 / np.sqrt(nz.size)
    assert abs(np.corrcoef(nz[1:], nz[:-1])[0, 1]) < 0.15
    _, s2 = simulate_samples(CAR, SLOWER, road, dig, **common)
    np.testing.assert_array_equal(np.asarray(s.zs_meas), np.asarray(s2.zs_meas))
    _, s3 = simulate_samples(CAR, SLOWER, road, dig.replace(key=jax.random.PRNGKey(4)), **common)
    assert not np.allclose(np.asarray(s.zs_meas), np.asarray(s3.zs_meas))

    # one-sample computation delay: the command applied at t_k is the one computed at t_{k-1}
    tr, s = simulate_samples(CAR, SLOWER, road, Digital(Ts=5e-4, delay=True, umax=400.0), **common)
    applied, cmd = np.asarray(s.applied), np.asarray(s.command)
    assert applied[0] == 0.0
    np.testing.assert_array_equal(applied[1:], np.clip(cmd[:-1], -400.0, 400.0))
    assert np.max(np.abs(cmd)) > 1.0


def test_saturated_fraction_counts_the_commands_at_the_limit():
    """``Trajectory.saturated``: per save interval, the fraction of its controller samples whose
    command reached the limit (from the Samples, independently); its cost is the windowed mean,
    the same from the stored trajectory and from the cost-only rollout."""
    road = q.roads.bump(0.05, 0.1, 0.2)
    dig = Digital(Ts=1e-3, umax=150.0, method="tustin")
    for k in (1, 2):
        tr, s = simulate_samples(CAR, SLOWER, road, dig, scheme="model", T=0.6, save_dt=k * 1e-3)
        at = (np.abs(np.asarray(s.command)) >= 150.0).astype(float)
        want = np.concatenate([at[:1], at[1:].reshape(-1, k).mean(axis=1)])
        np.testing.assert_array_equal(np.asarray(tr.saturated), want)
        assert 0.2 < want.mean() < 0.9
        full = q.costs.all_costs(tr, CAR, t_start=0.1)
        red = q.costs.rollout_costs(
            CAR, SLOWER, road, scheme="model", T=0.6, save_dt=k * 1e-3, digital=dig, t_start=0.1
        )
        np.testing.assert_allclose(float(red["saturated"]), float(full["saturated"]), rtol=1e-12)
        np.testing.assert_allclose(float(full["saturated"]), want[np.asarray(tr.t) >= 0.1 - 1e-12].mean(), rtol=1e-12)
    # continuous time has no force limit: 0, and no per-sample field
    tr = q.simulate(CAR, SLOWER, road, scheme="model", T=0.6)
    assert tr.saturated is None and float(q.costs.all_costs(tr, CAR)["saturated"]) == 0.0


def test_a_limit_cycle_is_flagged_not_counted_as_working():
    """The chapter's poles at 1 kHz (ZOH, 20 Hz actuator, 3 kN): the sampled loop is unstable, but
    the saturation holds the rollout bounded (``stable`` 1). The command sits at the limit most of
    the time and ``limit_cycle_figures`` counts the rollout as a limit cycle."""
    from qcar_jax.evaluate import limit_cycle_figures

    dig = Digital(Ts=1e-3, umax=3000.0, actuator_hz=20.0)
    alpha = float(sampled_abscissa(CAR, CAR, q.Poles.paper(), "model", dig))
    assert alpha > 0
    road = q.roads.bump(0.05, 0.1, 0.2)
    c = q.costs.rollout_costs(CAR, q.Poles.paper(), road, scheme="model", T=1.0, digital=dig, t_start=0.5)
    assert float(c["stable"]) == 1.0 and float(c["saturated"]) > 0.5
    fig = limit_cycle_figures({"costs": {k: np.asarray(v)[None] for k, v in c.items()}, "alpha": np.array([alpha])})
    assert fig["limit_cycles"] == 1 and fig["saturated"] == float(c["saturated"])
    dig = Digital(Ts=1e-3, umax=3000.0)  # slow poles, no actuator lag: a working loop
    small = q.roads.bump(0.01, 0.1, 0.2)
    ok = q.costs.rollout_costs(CAR, SLOWER, small, scheme="model", T=1.0, digital=dig, t_start=0.5)
    a_ok = float(sampled_abscissa(CAR, CAR, SLOWER, "model", dig))
    fig = limit_cycle_figures({"costs": {k: np.asarray(v)[None] for k, v in ok.items()}, "alpha": np.array([a_ok])})
    assert a_ok < 0 and fig == {"saturated": 0.0, "limit_cycles": 0}


def test_actuator_lag_is_first_order_with_the_set_bandwidth():
    """With a 20 Hz actuator the force obeys f_{k+1} = c_k + (f_k - c_k) e^{-2 pi 20 Ts} exactly."""
    road = q.roads.bump(0.05, 0.1, 0.2)
    Ts = 1e-3
    tr, s = simulate_samples(
        CAR, SLOWER, road, Digital(Ts=Ts, actuator_hz=20.0), scheme="model", T=0.6, save_dt=Ts, dt=Ts / 4
    )
    f, c = np.asarray(tr.u), np.asarray(s.applied)
    pred = c[:-1] + (f[:-1] - c[:-1]) * np.exp(-2 * np.pi * 20.0 * Ts)
    scale = np.max(np.abs(f))
    assert scale > 1.0
    np.testing.assert_allclose(f[1:], pred, atol=1e-10 * scale)
    assert np.max(np.abs(f - c)) > 0.1 * scale  # the lag is visible


def test_stability_verdict_agrees_with_long_rollouts():
    """Forward Euler, slow poles: the linearised sampled loop's threshold is ~359 Hz. At 350 Hz a
    0.1 um bump grows at the predicted rate (sigma ~ 15.6 1/s) until the rollout diverges; at
    1 kHz a 1 cm bump dies out over 10 s."""
    thr = lowest_stable_rate(CAR, CAR, SLOW, "model", Digital(Ts=1e-3, method="euler"), n=61)
    assert 340.0 < thr < 380.0, thr
    dig = Digital(Ts=1.0 / 350.0, method="euler")
    sig_u = float(sampled_abscissa(CAR, CAR, SLOW, "model", dig))
    assert sig_u > 5.0
    tr = q.simulate(CAR, SLOW, q.roads.bump(1e-7, 0.05, 0.1), scheme="model", T=3.0, save_dt=dig.Ts, digital=dig)
    assert not bool(tr.stable)
    t, zs, ok = np.asarray(tr.t), np.abs(np.asarray(tr.zs)), np.asarray(tr.ok)
    starts = np.arange(0.75, 3.0, 0.25)  # after the other modes' transient
    windows = [(t >= a) & (t < a + 0.25) & ok for a in starts]
    env = np.array([zs[w].max() if w.any() else np.nan for w in windows])
    good = np.isfinite(env) & (env < 5e-3)
    assert good.sum() >= 3, env
    rate = np.polyfit(starts[good], np.log(env[good]), 1)[0]
    assert abs(rate / sig_u - 1) < 0.15, (rate, sig_u)

    dig = Digital(Ts=1e-3, method="euler")
    assert float(sampled_abscissa(CAR, CAR, SLOW, "model", dig)) < 0
    tr = q.simulate(CAR, SLOW, q.roads.bump(0.01, 0.05, 0.1), scheme="model", T=10.0, save_dt=5e-3, digital=dig)
    assert bool(tr.stable)
    zs, t = np.abs(np.asarray(tr.zs)), np.asarray(tr.t)
    assert zs[t > 8.0].max() < 1e-3 * zs.max()


def test_rollout_gradient_matches_finite_differences():
    """d RMS(zs'') / d wo through the digital rollout (Tustin, delay, 20 Hz actuator), without and
    with saturation (which makes the cost piecewise smooth: central differences converge to the
    derivative only for steps small enough not to cross a sample's saturation switch)."""
    road = q.roads.bump(0.03, 0.05, 0.2)

    @jax.jit
    def f(wo, umax):
        dig = Digital(Ts=1e-3, method="tustin", delay=True, actuator_hz=20.0, umax=umax)
        tr = q.simulate(CAR, SLOWER.replace(wo=wo), road, scheme="model", T=0.5, digital=dig)
        return jnp.sqrt(jnp.mean(tr.zs_ddot**2))

    grad = jax.jit(jax.grad(f))
    for umax, e, tol in ((jnp.inf, 0.04, 1e-4), (2000.0, 1e-3, 1e-3)):
        g = float(grad(40.0, umax))
        fd = (float(f(40.0 + e, umax)) - float(f(40.0 - e, umax))) / (2 * e)
        assert abs(g - fd) <= tol * abs(fd), (umax, g, fd)


def test_tuning_config_digital_table():
    """The [digital] table of a tuning config: parsed into a Digital; errors name the key."""
    from qcar_jax.config import read_toml
    from qcar_jax.tune import parse_tune_config

    data = read_toml(Path(__file__).parents[1] / "configs" / "digital_1ms.toml")
    cfg = parse_tune_config(data)
    d = cfg.digital
    assert (d.Ts, d.method, d.delay, float(d.umax), float(d.actuator_hz)) == (1e-3, "zoh", False, 3000.0, 20.0)
    assert d.key is not None and float(d.noise_rms_zs) == 1e-4
    bad = [
        ({"rate_hz": 1000.0, "Ts": 1e-3}, "digital.rate_hz: give exactly one"),
        ({"rate_hz": 0.0}, r"digital.rate_hz = 0"),
        ({"Ts": 3e-4}, r"digital: Digital.Ts = 0.0003 s must divide tuning.dt"),
        ({"Ts": -1e-3}, r"digital: Digital.Ts"),
        ({"Ts": 1e-3, "seed": None, "noise_rms_zs": 1e-4}, r"Digital.key"),
        ({"Ts": 1e-3, "delay": 1}, r"digital.delay"),
        ({"Ts": 1e-3, "actuator_hz": 0.0}, r"Digital.actuator_hz"),
        ({"Ts": 1e-3, "sample_rate": 3.0}, r"digital.sample_rate: unknown key"),
    ]
    for change, msg in bad:
        t = {k: v for k, v in data["digital"].items() if k not in ("Ts", "seed")} | {"seed": 7} | change
        t = {k: v for k, v in t.items() if v is not None}
        with pytest.raises(ValueError, match=msg):
            parse_tune_config({**data, "digital": t})


def test_abscissa_over_a_mass_grid_is_the_sampled_abscissa_at_each_mass():
    """One compiled program for the grid gives what sampled_abscissa gives mass by mass (the
    buildable S1 design with a delay; the noise, ADC and saturation settings do not enter)."""
    from qcar_jax.digital import sampled_abscissa_over_mass
    from qcar_jax.params import load_design_file

    ctrl, dig = load_design_file(Path(__file__).resolve().parents[1] / "configs" / "buildable_design.json", "S1_delay")
    plain = dig.replace(key=None, noise_rms_zs=0.0, noise_rms_zu=0.0, quant_step=0.0, umax=float("inf"))
    ms = np.array([150.0, 216.75, 400.0])
    grid = sampled_abscissa_over_mass(CAR, CAR, ctrl, None, dig, ms)
    each = [float(sampled_abscissa(CAR.replace(ms=x), CAR, ctrl, None, plain)) for x in ms]
    np.testing.assert_allclose(grid, each, rtol=1e-9)
    assert np.all(grid < 0)  # shipped as stable over 150-400 kg
    for bad, match in (([], r"ms: allowed a non-empty 1-D grid"), ([200.0, -1.0], r"ms = -1 is out of range")):
        with pytest.raises(ValueError, match=match):
            sampled_abscissa_over_mass(CAR, CAR, ctrl, None, dig, bad)


def test_sampled_stable_mass_range_tends_to_the_continuous_one():
    """stable_mass_range(..., digital=): the chapter's design is unstable at 1 kHz and at 10 MHz
    (it needs about 16 MHz), and at 20 MHz its stable masses are the continuous loop's."""
    from qcar_jax.stability import stable_mass_range

    P = q.Poles.paper()
    kw = dict(n=201, factors=(0.95, 1.05))
    cont = stable_mass_range(CAR, CAR, P, "model", **kw)
    assert 205.0 < cont[0] < 216.75 < cont[1] < 225.0
    assert np.isnan(stable_mass_range(CAR, CAR, P, "model", digital=Digital(Ts=1e-3), **kw)).all()
    assert np.isnan(stable_mass_range(CAR, CAR, P, "model", digital=Digital(Ts=1e-7), **kw)).all()
    assert stable_mass_range(CAR, CAR, P, "model", digital=Digital(Ts=5e-8), **kw) == cont
