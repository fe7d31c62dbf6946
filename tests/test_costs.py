"""Independent checks of :mod:`qcar_jax.costs` against numpy / scipy from first principles.

Every expected value is built here: the ISO 2631-1 Wk weighting from the
standard's four analog sections (scipy.signal), its time response with
``scipy.signal.lsim`` (first-order hold, from rest), and every cost as a
numpy sample mean / max over the window ``ok & t >= t_start``. None of the
module's private helpers (``_wk_sections``, ``_wk_state_space``,
``wk_filter_matrices``) is used to form an expectation.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal as sg
from scipy.special import logsumexp

import qcar_jax  # switches JAX to float64 on import, before any array below is made
from qcar_jax import costs
from qcar_jax.simulate import Trajectory

G = 9.80665
CAR = qcar_jax.QuarterCar.paper()
STATIC = float(CAR.ms + CAR.mu) * G  # static wheel load [N]
KT = float(CAR.kt)

# ISO 2631-1 (1997), table 3: Wk weighting factors x 1000 at the 1/3-octave band centres [Hz].
ISO_WK_TABLE = {
    0.5: 418,
    0.63: 459,
    0.8: 477,
    1.0: 482,
    1.25: 484,
    1.6: 494,
    2.0: 531,
    2.5: 631,
    3.15: 804,
    4.0: 967,
    5.0: 1039,
    6.3: 1054,
    8.0: 1036,
    10.0: 988,
    12.5: 902,
    16.0: 768,
    20.0: 636,
    25.0: 513,
    31.5: 405,
    40.0: 314,
    50.0: 246,
    63.0: 186,
    80.0: 132,
}


# ---------------------------------------------------------------------------
# Reference Wk filter, written from the standard's definition


def _w(f):
    return 2 * math.pi * f


def ref_sections():
    """(num, den) of the four ISO 2631-1 Wk sections, descending powers of s, in the standard's form."""
    w1, w2, w3, w4, w5, w6 = map(_w, (0.4, 100.0, 12.5, 12.5, 2.37, 3.35))
    q1 = q2 = 1 / math.sqrt(2)
    q4, q5, q6 = 0.63, 0.91, 0.91
    high = ([1.0, 0.0, 0.0], [1.0, w1 / q1, w1**2])  # s^2 / (s^2 + w1 s / Q1 + w1^2)
    low = ([w2**2], [1.0, w2 / q2, w2**2])  # w2^2 / (s^2 + w2 s / Q2 + w2^2)
    trans = ([1 / w3, 1.0], [1 / w4**2, 1 / (q4 * w4), 1.0])  # (1 + s/w3) / (1 + s/(Q4 w4) + s^2/w4^2)
    k = (w5 / w6) ** 2
    step = ([k / w5**2, k / (q5 * w5), k], [1 / w6**2, 1 / (q6 * w6), 1.0])
    return [high, low, trans, step]


def ref_response(f):
    """Complex Wk response at f [Hz]: product of the sections' analog responses."""
    om = 2 * np.pi * np.atleast_1d(np.asarray(f, dtype=float))
    h = np.ones(om.shape, dtype=complex)
    for num, den in ref_sections():
        h = h * sg.freqs(num, den, worN=om)[1]
    return h


def ref_state_space():
    """Series connection of the sections (each by scipy's tf2ss): 8-state (A, B, C, D)."""
    A = np.zeros((0, 0))
    B = np.zeros((0, 1))
    C = np.zeros((1, 0))
    D = np.eye(1)
    for num, den in ref_sections():
        A2, B2, C2, D2 = sg.tf2ss(num, den)
        n1, n2 = A.shape[0], A2.shape[0]
        An = np.zeros((n1 + n2, n1 + n2))
        An[:n1, :n1] = A
        An[n1:, :n1] = B2 @ C
        An[n1:, n1:] = A2
        B = np.vstack([B, B2 @ D])
        C = np.hstack([D2 @ C, C2])
        D = D2 @ D
        A = An
    return A, B, C, D


REF_SYS = sg.StateSpace(*ref_state_space())


def ref_filter(a, dt):
    """Wk-weighted a (1-D, spacing dt), from rest at t = 0, input linear between samples."""
    a = np.asarray(a, dtype=float)
    t = np.arange(a.size) * dt
    _, y, _ = sg.lsim(REF_SYS, a, t, interp=True)
    return np.asarray(y)


# ---------------------------------------------------------------------------
# Synthetic trajectories

DT = 1e-3
T_END = 6.0
T_START = 1.0  # a whole number of samples; the window [1, 6] s holds whole periods of every sine below
N = int(round(T_END / DT)) + 1
TT = np.arange(N) * DT
K0 = int(round(T_START / DT))

R_AMP = 1.5  # amplitude of the tyre load ratio; lift-off (r < -1) on part of each period
F_R = 2.0


def make_traj(t, dt, **sig):
    n = t.size
    fields = dict(
        zs=np.zeros(n),
        zs_dot=np.zeros(n),
        zu=np.zeros(n),
        zu_dot=np.zeros(n),
        zr=np.zeros(n),
        zr_dot=np.zeros(n),
        u=np.zeros(n),
        zs_ddot=np.zeros(n),
        zu_ddot=np.zeros(n),
        disturbance=np.zeros(n),
        disturbance_hat=np.zeros(n),
        flat=np.zeros((n, 4)),
        flat_hat=np.zeros((n, 4)),
        ok=np.ones(n, dtype=bool),
    )
    fields.update(sig)
    arrays = {k: jnp.asarray(v) for k, v in fields.items()}
    return Trajectory(t=jnp.asarray(t), save_dt=float(dt), **arrays)


def base_signals(t=TT):
    """Known signals: acceleration, travel, relative velocity, force, tyre load ratio."""
    s = np.sin
    acc = 2.0 * s(2 * np.pi * 1.4 * t) + 0.7 * s(2 * np.pi * 7.0 * t + 0.3)
    zu = 0.01 * s(2 * np.pi * 2.0 * t + 0.1)
    travel = 0.03 * s(2 * np.pi * 1.2 * t)
    zu_dot = 0.1 * s(3.0 * t)
    rel_vel = 0.25 * s(2 * np.pi * 0.8 * t + 0.4)
    u = 400.0 + 900.0 * s(2 * np.pi * 0.8 * t)
    ratio = R_AMP * s(2 * np.pi * F_R * t)
    return dict(
        zs_ddot=acc,
        zu=zu,
        zs=zu + travel,
        zu_dot=zu_dot,
        zs_dot=zu_dot + rel_vel,
        u=u,
        zr=zu + ratio * STATIC / KT,
    )


def expected_costs(sig, mask, dt, acc_for_filter=None):
    """Every cost by numpy sample means / maxima over ``mask`` (and lsim for the weighted ones)."""
    acc = sig["zs_ddot"]
    aw = ref_filter(acc if acc_for_filter is None else acc_for_filter, dt)[mask]
    ratio = KT * (sig["zr"] - sig["zu"]) / STATIC
    travel = sig["zs"] - sig["zu"]
    power = sig["u"] * (sig["zs_dot"] - sig["zu_dot"])
    rms = lambda x: np.sqrt(np.mean(x[mask] ** 2))
    peak = lambda x: np.max(np.abs(x[mask]))
    return {
        "rms_acc": rms(acc),
        "wk_rms_acc": np.sqrt(np.mean(aw**2)),
        "vdv": (np.sum(aw**4) * dt) ** 0.25,
        "rms_tyre": rms(ratio),
        "peak_tyre": peak(ratio),
        "lift_off": np.count_nonzero(ratio[mask] < -1.0) / np.count_nonzero(mask),
        "rms_travel": rms(travel),
        "peak_travel": peak(travel),
        "rms_force": rms(sig["u"]),
        "peak_force": peak(sig["u"]),
        "rms_power": rms(power),
    }


def individual_costs(traj, t_start):
    return {
        "rms_acc": costs.rms_acceleration(traj, t_start),
        "wk_rms_acc": costs.wk_rms_acceleration(traj, t_start),
        "vdv": costs.vdv(traj, t_start),
        "rms_tyre": costs.rms_tyre_load(traj, CAR, t_start),
        "peak_tyre": costs.peak_tyre_load(traj, CAR, t_start),
        "lift_off": costs.lift_off_fraction(traj, CAR, t_start),
        "rms_travel": costs.rms_travel(traj, t_start),
        "peak_travel": costs.peak_travel(traj, t_start),
        "rms_force": costs.rms_force(traj, t_start),
        "peak_force": costs.peak_force(traj, t_start),
        "rms_power": costs.rms_power(traj, t_start),
    }


# tolerances: plain sample statistics are exact up to round-off; the weighted ones
# depend on two different exact discretisations of the same filter
REL = {"wk_rms_acc": 1e-9, "vdv": 1e-9}


def assert_costs(got, want, label=""):
    assert set(want) <= set(got)
    for name, value in want.items():
        g = float(got[name])
        assert np.isfinite(g), (label, name)
        assert g == pytest.approx(value, rel=REL.get(name, 1e-12), abs=1e-300), (label, name, g, value)


# ---------------------------------------------------------------------------
# 1. The Wk weighting


def test_float64_enabled():
    assert jnp.asarray(1.0).dtype == jnp.float64


def test_reference_state_space_matches_sections():
    """Sanity of the reference itself: C (jwI - A)^-1 B + D equals the product of the sections."""
    A, B, C, D = ref_state_space()
    f = np.geomspace(0.05, 500.0, 60)
    h_ss = np.array([(C @ np.linalg.solve(2j * np.pi * fk * np.eye(A.shape[0]) - A, B) + D)[0, 0] for fk in f])
    np.testing.assert_allclose(h_ss, ref_response(f), rtol=1e-11)


def test_wk_response_matches_standard_definition():
    f = np.concatenate([np.geomspace(0.01, 2000.0, 400), list(ISO_WK_TABLE)])
    h = np.asarray(costs.wk_response(f))
    ref = ref_response(f)
    np.testing.assert_allclose(np.abs(h), np.abs(ref), rtol=1e-10)
    np.testing.assert_allclose(h, ref, rtol=1e-10)  # the phase too


def test_wk_response_matches_iso_table():
    f = np.array(list(ISO_WK_TABLE))
    table = np.array(list(ISO_WK_TABLE.values())) / 1000.0
    mag = np.abs(np.asarray(costs.wk_response(f)))
    np.testing.assert_allclose(mag, table, rtol=1e-2)
    np.testing.assert_allclose(np.abs(ref_response(f)), table, rtol=1e-2)  # the reference too
    # and a scalar argument
    assert abs(complex(np.asarray(costs.wk_response(5.0)))) == pytest.approx(1.039, rel=1e-2)


# ---------------------------------------------------------------------------
# 2. The Wk filter in time


def _multisine(t, seed):
    rng = np.random.default_rng(seed)
    fr = rng.uniform(0.3, 80.0, 8)
    ph = rng.uniform(0.0, 2 * np.pi, 8)
    am = rng.uniform(0.2, 2.0, 8)
    return np.sum(am[:, None] * np.sin(2 * np.pi * fr[:, None] * t + ph[:, None]), axis=0) + 0.3


def _steplike(t):
    return 3.0 * (t >= 0.5) - 5.0 * (t >= 2.2) + 2.0 * np.clip((t - 3.0) / 0.05, 0.0, 1.0)


@pytest.mark.parametrize("dt", [1e-3, 2e-3])
@pytest.mark.parametrize("kind", ["multisine", "step"])
def test_wk_filter_matches_lsim(dt, kind):
    t = np.arange(int(round(4.0 / dt)) + 1) * dt
    a = _multisine(t, seed=7) if kind == "multisine" else _steplike(t)
    got = np.asarray(costs.wk_filter(jnp.asarray(a), dt))
    want = ref_filter(a, dt)
    assert got.shape == a.shape
    assert got[0] == pytest.approx(want[0], abs=1e-12)  # at rest: only the direct term (zero here)
    err = np.max(np.abs(got - want)) / np.max(np.abs(a))
    assert err < 1e-9, err
    assert np.max(np.abs(want)) > 0.1 * np.max(np.abs(a))  # a non-trivial output


def test_wk_filter_batches_over_leading_axes():
    dt = 1e-3
    t = np.arange(3001) * dt
    a = np.stack([_multisine(t, 1), _steplike(t), _multisine(t, 2) * np.exp(-t)])
    batch = np.asarray(costs.wk_filter(jnp.asarray(a), dt))
    assert batch.shape == a.shape
    for k in range(3):
        single = np.asarray(costs.wk_filter(jnp.asarray(a[k]), dt))
        np.testing.assert_allclose(batch[k], single, rtol=0, atol=1e-12 * np.max(np.abs(a[k])))
        np.testing.assert_allclose(batch[k], ref_filter(a[k], dt), rtol=0, atol=1e-9 * np.max(np.abs(a[k])))
    a3 = np.stack([a, 2 * a])  # (2, 3, n)
    out3 = np.asarray(costs.wk_filter(jnp.asarray(a3), dt))
    assert out3.shape == a3.shape
    np.testing.assert_allclose(out3[1], 2 * batch, rtol=0, atol=1e-12 * np.max(np.abs(a)))


@pytest.mark.parametrize("f", [5.0, 40.0])
@pytest.mark.parametrize("dt", [1e-4, 1e-3])
def test_wk_filter_steady_state_sine(f, dt):
    """Steady-state RMS of a unit sine = |Wk(f)| / sqrt 2 (after 5 s; the transient has decayed).

    With an input linear between samples the filter sees the samples' linear
    interpolation, whose component at f is attenuated by sinc^2(f dt) (the
    triangle's transform): 0.5 % at 40 Hz and dt = 1 ms, so at dt = 1 ms that
    factor is applied; at dt = 0.1 ms it is 5e-5 and the plain value is used.
    """
    t = np.arange(int(round(8.0 / dt)) + 1) * dt  # the window [5, 8] s holds whole periods
    a = np.sin(2 * np.pi * f * t)
    aw = np.asarray(costs.wk_filter(jnp.asarray(a), dt))
    rms = np.sqrt(np.mean(aw[t >= 5.0 - 1e-9] ** 2))
    mag = abs(ref_response(f)[0])
    want = mag / math.sqrt(2) * (np.sinc(f * dt) ** 2 if dt > 5e-4 else 1.0)
    assert rms == pytest.approx(want, rel=1e-3)


# ---------------------------------------------------------------------------
# 3. Costs of a synthetic trajectory


def test_all_costs_synthetic_trajectory():
    sig = base_signals()
    traj = make_traj(TT, DT, **sig)
    mask = TT >= T_START
    want = expected_costs(sig, mask, DT)
    got = costs.all_costs(traj, CAR, T_START)
    assert set(got) == set(costs.COST_NAMES) | {"stable", "saturated"}
    assert_costs(got, want, "all_costs")
    assert_costs(individual_costs(traj, T_START), want, "individual")
    assert float(got["stable"]) == 1.0

    # first-principles values of the chosen signals (whole periods in the window; one extra end sample)
    assert float(got["rms_acc"]) == pytest.approx(math.sqrt((2.0**2 + 0.7**2) / 2), rel=1e-3)
    assert float(got["rms_travel"]) == pytest.approx(0.03 / math.sqrt(2), rel=1e-3)
    assert float(got["peak_travel"]) == pytest.approx(0.03, rel=1e-6)
    assert float(got["rms_force"]) == pytest.approx(math.sqrt(400.0**2 + 900.0**2 / 2), rel=1e-3)
    assert float(got["peak_force"]) == pytest.approx(1300.0, rel=1e-5)
    assert float(got["rms_tyre"]) == pytest.approx(R_AMP / math.sqrt(2), rel=1e-3)
    assert float(got["peak_tyre"]) == pytest.approx(R_AMP, rel=1e-9)
    # R_AMP sin < -1 on (pi - 2 asin(1 / R_AMP)) / (2 pi) of each period
    frac = (math.pi - 2 * math.asin(1 / R_AMP)) / (2 * math.pi)
    assert float(got["lift_off"]) == pytest.approx(frac, abs=2e-3)
    # Wk-weighted: steady-state part of the two sines (1.4 Hz, 7 Hz); the window starts after 1 s, so
    # the 0.4 Hz high-pass transient is still visible: only a loose check
    wk_ss = math.sqrt(((2.0 * abs(ref_response(1.4)[0])) ** 2 + (0.7 * abs(ref_response(7.0)[0])) ** 2) / 2)
    assert float(got["wk_rms_acc"]) == pytest.approx(wk_ss, rel=0.1)


def test_tyre_load_sign_convention():
    """Compression (zr > zu) is positive: a large positive ratio never counts as lift-off."""
    t = np.arange(2001) * DT
    zr = 3.0 * STATIC / KT * np.ones_like(t)  # ratio +3 throughout
    traj = make_traj(t, DT, zr=zr)
    np.testing.assert_allclose(np.asarray(costs.tyre_load_ratio(traj, CAR)), 3.0, rtol=1e-12)
    assert float(costs.lift_off_fraction(traj, CAR)) == 0.0
    assert float(costs.peak_tyre_load(traj, CAR)) == pytest.approx(3.0, rel=1e-12)
    traj_lift = make_traj(t, DT, zr=-zr)  # ratio -3: lifted off everywhere
    assert float(costs.lift_off_fraction(traj_lift, CAR)) == 1.0
    # the threshold is -1 itself: just above it is not lift-off, just below it is (alternate samples)
    ratio = np.where(np.arange(t.size) % 2 == 0, -1.0 + 1e-7, -1.0 - 1e-7)
    traj_edge = make_traj(t, DT, zr=ratio * STATIC / KT)
    np.testing.assert_allclose(np.asarray(costs.tyre_load_ratio(traj_edge, CAR)), ratio, rtol=1e-12)
    assert float(costs.lift_off_fraction(traj_edge, CAR)) == pytest.approx(1000 / 2001, abs=1e-12)


def test_rms_power_constant_force():
    """u = U0, zs' - zu' = V sin: RMS power U0 V / sqrt 2; with u = 0 every force cost is exactly 0."""
    sig = base_signals()
    sig["u"] = np.full(N, -750.0)
    traj = make_traj(TT, DT, **sig)
    assert float(costs.rms_power(traj, T_START)) == pytest.approx(750.0 * 0.25 / math.sqrt(2), rel=1e-3)
    assert float(costs.rms_force(traj, T_START)) == pytest.approx(750.0, rel=1e-12)
    assert float(costs.peak_force(traj, T_START)) == pytest.approx(750.0, rel=1e-12)
    sig["u"] = np.zeros(N)
    c = costs.all_costs(make_traj(TT, DT, **sig), CAR, T_START)
    for name in ("rms_force", "peak_force", "rms_power"):
        assert float(c[name]) == 0.0


# ---------------------------------------------------------------------------
# 4. Windows and masks


HUGE = 1e6


def test_samples_before_t_start_are_excluded():
    """Huge values before t_start change no cost except through the filter, which runs from t = 0."""
    clean = base_signals()
    dirty = {k: v.copy() for k, v in clean.items()}
    early = TT < T_START
    for k in ("zs", "zs_dot", "zr", "u", "zs_ddot"):
        dirty[k][early] = HUGE * (1 + np.arange(np.count_nonzero(early)) % 3)
    mask = ~early
    got = costs.all_costs(make_traj(TT, DT, **dirty), CAR, T_START)
    want_clean = expected_costs(clean, mask, DT)
    plain = {k: v for k, v in want_clean.items() if k not in ("wk_rms_acc", "vdv")}
    assert_costs(got, plain, "plain costs ignore early samples")
    # the weighted ones: the filter saw the huge early input (state carried into the window)
    want_dirty = expected_costs(dirty, mask, DT)
    assert_costs(got, {k: want_dirty[k] for k in ("wk_rms_acc", "vdv")}, "filter from t = 0")
    assert float(got["wk_rms_acc"]) > 10 * want_clean["wk_rms_acc"]


def test_filter_runs_from_t0_not_from_t_start():
    """Filter state at t_start comes from the signal before it (not a restart from rest at t_start)."""
    t_start = 2.0
    acc = 1.5 * np.sin(2 * np.pi * 1.1 * TT) + 0.4 * (TT >= 0.3)
    traj = make_traj(TT, DT, zs_ddot=acc)
    mask = TT >= t_start - 1e-9
    aw_full = ref_filter(acc, DT)[mask]
    aw_restart = ref_filter(acc[mask], DT)
    want = np.sqrt(np.mean(aw_full**2))
    restart = np.sqrt(np.mean(aw_restart**2))
    assert abs(want / restart - 1) > 1e-2  # the two readings differ: the check discriminates
    assert float(costs.wk_rms_acceleration(traj, t_start)) == pytest.approx(want, rel=1e-9)
    assert float(costs.vdv(traj, t_start)) == pytest.approx((np.sum(aw_full**4) * DT) ** 0.25, rel=1e-9)
    # t_start = 0 counts every sample
    all_rms = np.sqrt(np.mean(ref_filter(acc, DT) ** 2))
    assert float(costs.wk_rms_acceleration(traj)) == pytest.approx(all_rms, rel=1e-9)


def test_failed_tail_is_excluded():
    """ok False from some sample on (a frozen, diverged rollout) with huge values there: masked out."""
    clean = base_signals()
    k_fail = 4321
    dirty = {k: v.copy() for k, v in clean.items()}
    for k in dirty:
        dirty[k][k_fail:] = -HUGE
    ok = np.arange(N) < k_fail
    got = costs.all_costs(make_traj(TT, DT, ok=ok, **dirty), CAR, T_START)
    mask = ok & (TT >= T_START)
    # causal filter: the huge tail cannot reach earlier outputs, so the clean signals give the expectation
    assert_costs(got, expected_costs(clean, mask, DT), "failed tail")
    assert float(got["stable"]) == 0.0
    assert_costs(individual_costs(make_traj(TT, DT, ok=ok, **dirty), T_START), expected_costs(clean, mask, DT))


def test_isolated_bad_samples_are_excluded():
    """ok False at scattered samples: excluded from every mean, max and the lift-off count's denominator."""
    rng = np.random.default_rng(3)
    clean = base_signals()
    bad = rng.random(N) < 0.07
    dirty = {k: v.copy() for k, v in clean.items()}
    for k in ("zs", "zs_dot", "zu_dot", "u"):
        dirty[k][bad] = HUGE
    dirty["zr"][bad] = dirty["zu"][bad] - 50 * STATIC / KT  # ratio -50: lift-off if it were counted
    # zs'' is left clean at the bad samples: the filter runs through every sample
    mask = ~bad & (TT >= T_START)
    got = costs.all_costs(make_traj(TT, DT, ok=~bad, **dirty), CAR, T_START)
    assert_costs(got, expected_costs(clean, mask, DT), "isolated bad samples")
    n_lift = np.count_nonzero((R_AMP * np.sin(2 * np.pi * F_R * TT) < -1.0) & mask)
    assert float(got["lift_off"]) == pytest.approx(n_lift / np.count_nonzero(mask), abs=1e-12)


# ---------------------------------------------------------------------------
# 5. soft_peak and limit penalties


def test_soft_peak_bounds():
    rng = np.random.default_rng(11)
    x = rng.normal(size=(3, 2000))
    w = (rng.random((3, 2000)) < 0.4).astype(float)
    x_dirty = np.where(w > 0, x, 1e3)  # large values where not counted
    for tau in (0.01, 0.1, 1.0):
        sp = np.asarray(costs.soft_peak(jnp.asarray(x_dirty), jnp.asarray(w), tau=tau))
        true_max = np.max(np.where(w > 0, x, -np.inf), axis=-1)
        count = np.sum(w > 0, axis=-1)
        assert sp.shape == (3,)
        assert np.all(sp >= true_max - 1e-12)
        assert np.all(sp <= true_max + tau * np.log(count) + 1e-12)
        want = tau * logsumexp(np.where(w > 0, x / tau, -np.inf), axis=-1)
        np.testing.assert_allclose(sp, want, rtol=1e-12)
    # default tau = 0.01
    sp = float(costs.soft_peak(jnp.asarray(x_dirty[0]), jnp.asarray(w[0])))
    assert sp == pytest.approx(0.01 * logsumexp(x[0][w[0] > 0] / 0.01), rel=1e-12)
    # a flat signal attains the upper bound: c + tau log k
    k = 37
    flat = np.full(100, 0.8)
    wf = np.zeros(100)
    wf[:k] = 1.0
    flat[k:] = 50.0
    assert float(costs.soft_peak(jnp.asarray(flat), jnp.asarray(wf))) == pytest.approx(0.8 + 0.01 * math.log(k))
    # one dominant sample: soft peak ~ max
    spike = np.zeros(500)
    spike[123] = 5.0
    assert float(costs.soft_peak(jnp.asarray(spike), jnp.ones(500))) == pytest.approx(5.0, abs=1e-12)


def _limit_traj(force_scale, rattle_scale, lift_scale, limits, early_junk=True):
    """u, travel, and -ratio peaking at (scale x limit) inside the window; junk before t_start."""
    t = TT
    u = force_scale * limits.force_limit * np.sin(2 * np.pi * 1.3 * t)
    travel = rattle_scale * limits.rattle_space * np.cos(2 * np.pi * 0.9 * t)
    ratio = 0.5 - (lift_scale + 0.5) * (0.5 + 0.5 * np.sin(2 * np.pi * 1.7 * t))  # in [-lift_scale, 0.5]
    zu = 0.002 * np.sin(2 * np.pi * 3.0 * t)
    sig = dict(u=u, zu=zu, zs=zu + travel, zr=zu + ratio * STATIC / KT)
    if early_junk:
        early = t < limits.t_start
        sig["u"][early] = 100 * limits.force_limit
        sig["zs"][early] = zu[early] + 100 * limits.rattle_space
        sig["zr"][early] = zu[early] - 100 * STATIC / KT
    return make_traj(t, DT, **sig), sig


def _p(e):
    e = max(e, 0.0)
    return e**2 / (1 + e)


def test_limit_penalties_zero_inside_limits():
    limits = costs.CostLimits(t_start=T_START, rattle_space=0.06, force_limit=2500.0)
    traj, _ = _limit_traj(0.89, 0.89, 0.89, limits)
    pen = costs.limit_penalties(traj, CAR, limits)
    assert set(pen) == {"force", "rattle", "lift_off"}
    for name, v in pen.items():
        assert float(v) == 0.0, name
    # large positive tyre load (compression) is not lift-off
    sig = dict(zr=np.full(N, 5.0 * STATIC / KT))
    pen = costs.limit_penalties(make_traj(TT, DT, **sig), CAR, limits)
    assert float(pen["lift_off"]) == 0.0


@pytest.mark.parametrize("which", ["force", "rattle", "lift_off"])
def test_limit_penalties_grow_past_limits(which):
    limits = costs.CostLimits(t_start=T_START, rattle_space=0.06, force_limit=2500.0)
    values = []
    mask = TT >= T_START
    for scale in (1.1, 1.3, 1.6, 3.0):
        scales = {k: (scale if k == which else 0.5) for k in ("force", "rattle", "lift_off")}
        traj, sig = _limit_traj(scales["force"], scales["rattle"], scales["lift_off"], limits)
        pen = {k: float(v) for k, v in costs.limit_penalties(traj, CAR, limits).items()}
        for other in set(pen) - {which}:
            assert pen[other] == 0.0, (which, scale, other)
        x = {
            "force": np.abs(sig["u"]) / limits.force_limit,
            "rattle": np.abs(sig["zs"] - sig["zu"]) / limits.rattle_space,
            "lift_off": -KT * (sig["zr"] - sig["zu"]) / STATIC,
        }[which][mask]
        peak = np.max(x)
        assert peak == pytest.approx(scale, rel=1e-5)
        # soft peak between max and max + tau log(count); the penalty x^2/(1+x) is increasing
        assert _p(peak - 1) - 1e-12 <= pen[which] <= _p(peak - 1 + 0.01 * math.log(x.size)) + 1e-12
        assert pen[which] > 0.0
        values.append(pen[which])
    assert np.all(np.diff(values) > 0), values


# ---------------------------------------------------------------------------
# 6. Differentiability


def test_grad_rms_force_at_zero_force_is_finite():
    sig = base_signals()
    shape = sig.pop("u")

    def f(scale, u_shape):
        traj = make_traj(TT, DT, u=scale * jnp.asarray(u_shape), **sig)
        return costs.all_costs(traj, CAR, T_START)["rms_force"]

    for u_shape in (np.zeros(N), shape):  # u identically zero: by a zero shape, or by a zero scale
        val, g = jax.value_and_grad(f)(0.0, u_shape)
        assert float(val) == 0.0
        assert np.isfinite(float(g))
        assert float(g) == 0.0
    # away from zero: d/ds RMS(s u) = RMS(u)
    g1 = float(jax.grad(f)(0.7, shape))
    assert g1 == pytest.approx(np.sqrt(np.mean(shape[TT >= T_START] ** 2)), rel=1e-12)


def test_grad_wk_rms_matches_finite_difference():
    a1 = np.sin(2 * np.pi * 3.0 * TT)
    a2 = 0.8 * np.sin(2 * np.pi * 9.0 * TT + 0.5) + 0.3 * np.sin(2 * np.pi * 3.0 * TT + 1.0)
    sig = base_signals()
    sig.pop("zs_ddot")

    def f(amp):
        traj = make_traj(TT, DT, zs_ddot=amp * jnp.asarray(a1) + jnp.asarray(a2), **sig)
        return costs.wk_rms_acceleration(traj, T_START)

    amp = 1.7
    g = float(jax.grad(f)(amp))
    h = 1e-4 * amp
    fd = (float(f(amp + h)) - float(f(amp - h))) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-6)
    # analytic: d/dA sqrt(mean((A y1 + y2)^2)) = mean((A y1 + y2) y1) / rms, y = Wk-filtered (lsim)
    mask = TT >= T_START
    y1, y2 = ref_filter(a1, DT)[mask], ref_filter(a2, DT)[mask]
    y = amp * y1 + y2
    assert g == pytest.approx(np.mean(y * y1) / np.sqrt(np.mean(y**2)), rel=1e-9)
    assert float(f(amp)) == pytest.approx(np.sqrt(np.mean(y**2)), rel=1e-9)


# ---------------------------------------------------------------------------
# 7. CostLimits validation


@pytest.mark.parametrize(
    "field, value",
    [
        ("rattle_space", 0.0),
        ("rattle_space", -0.05),
        ("force_limit", 0.0),
        ("force_limit", -100.0),
        ("t_start", -0.1),
    ],
)
def test_cost_limits_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        costs.CostLimits(**{field: value})


def test_cost_limits_accepts_valid_values():
    lim = costs.CostLimits(t_start=0.0, rattle_space=0.05, force_limit=1500.0)
    assert (lim.t_start, lim.rattle_space, lim.force_limit) == (0.0, 0.05, 1500.0)
