"""qcar_jax.interop.to_control: the loop linearised at rest as a python-control StateSpace.

Independent references: the chapter's loop assembled in exact rational arithmetic by
``tests/reference.py`` (its own coordinates, observer gains and balancing; its
eigenvalues and frequency response computed here by SciPy / NumPy), the loop closed in
the frequency domain from each controller's realisation (no loop assembly), the
closed-form static response of the chapter's loop (y = ms_nom zs + mu_nom zu regulated to
zero), and :func:`qcar_jax.digital.sampled_loop_delta` for the sampled loop.
"""

import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

import qcar_jax as q
from qcar_jax import interop, stability
from qcar_jax.controllers import FixedOrder, from_scheme
from qcar_jax.digital import Digital, sampled_loop_delta
from qcar_jax.extended import Extended
from qcar_jax.loop import signal_matrix

control = pytest.importorskip("control")

sys.path.insert(0, str(Path(__file__).parent))
from reference import PAPER_POLES, TABLE1_CAR, _build_system  # noqa: E402

CAR = q.QuarterCar.paper()
POLES = q.Poles.paper()
SLOW = q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0)
HEAVY = CAR.replace(ms=1.1 * CAR.ms, mu=25.0)  # plant != nominal: the design's repeated roots split
LQG = q.LQG(q.LQRWeights.default(), q.KalmanNoise.iso8608("C", 20.0))
FO = FixedOrder(
    log_rate=[np.log(20.0)],
    log_wn=[np.log(40.0)],
    zeta_logit=[0.5],
    B=[[5e-4, -5e-4], [1.25e-4, 5e-5], [0.0, 7.5e-5]],
    D=[-0.02, 0.005],
)


def _matched_relative(a, b):
    """Largest |a_i - b_pi(i)| / |b_pi(i)| over a greedy nearest matching (sorted by |b|)."""
    a = list(np.asarray(a))
    worst = 0.0
    for x in sorted(np.asarray(b), key=abs):
        i = int(np.argmin(np.abs(np.array(a) - x)))
        worst = max(worst, abs(a[i] - x) / abs(x))
        a.pop(i)
    return worst


def _reference_response(plant, poles, scheme, s):
    """Exact-rational loop of tests/reference.py: road -> [zs'', kt (zr - zu), zs - zu, u] at s."""
    pd = {k: float(getattr(plant, k)) for k in TABLE1_CAR}
    po = {k: float(getattr(poles, k)) for k in PAPER_POLES}
    sy = _build_system(pd, dict(TABLE1_CAR), po, scheme, 4, 2170.0)
    N = len(sy.M)
    Y = np.linalg.solve(s * np.eye(N) - sy.M, sy.H @ np.array([1.0, s, s * s]))
    X = sy.T @ Y + sy.Q @ np.array([1.0, s])
    kt = float(plant.kt)
    return np.array([s * s * X[0], kt * (1.0 - X[2]), X[0] - X[2], sy.ku @ X]), scipy.linalg.eigvals(sy.M)


def _realisation_response(plant, nominal, ctrl, s):
    """Plant and controller realisation closed in the frequency domain (no loop assembly)."""
    real = ctrl.realisation(nominal)
    ms, mu, ks, cs, kt = (float(x) for x in (plant.ms, plant.mu, plant.ks, plant.cs, plant.kt))
    Ap = np.array(
        [
            [0, 1, 0, 0],
            [-ks / ms, -cs / ms, ks / ms, cs / ms],
            [0, 0, 0, 1],
            [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu],
        ]
    )
    bf, br = np.array([0, 1 / ms, 0, -1 / mu]), np.array([0, 0, 0, kt / mu])
    M, mr = (np.asarray(x) for x in signal_matrix(ctrl.measures))
    Ac, Bu, By, Cc, Dc, Cy = (np.asarray(x, dtype=float) for x in real[:6])
    n = Ac.shape[0]
    L = np.zeros((5 + n, 5 + n), complex)  # unknowns [x (4), x_c (n), u]
    r = np.zeros(5 + n, complex)
    L[:4, :4], L[:4, -1], r[:4] = s * np.eye(4) - Ap, -bf, br
    L[4:-1, 4:-1], L[4:-1, -1], L[4:-1, :4], r[4:-1] = s * np.eye(n) - Ac, -Bu, -By @ Cy @ M, By @ Cy @ mr
    L[-1, 4:-1], L[-1, -1], L[-1, :4], r[-1] = -Cc, 1.0, -Dc @ Cy @ M, Dc @ Cy @ mr
    z = np.linalg.solve(L, r)
    return np.array([s * s * z[0], kt * (1.0 - z[2]), z[0] - z[2], z[-1]])


def _response(sys, s):
    return np.asarray(sys(s)).ravel()


# Each output's size on a 1 m road step's scale (|H| near 1 Hz): acc, tyre, travel, u.
TYPICAL = np.array([40.0, 1e4, 1.0, 2e4])


def _close(ours, ref, rtol):
    """Per output: |ours - ref| <= rtol max(|ref|, 1e-6 x its typical size) (the floor for outputs that are
    exactly zero, such as the static body acceleration)."""
    scale = 1e-6 * TYPICAL
    return np.all(np.abs(ours - ref) <= rtol * np.maximum(np.abs(ref), scale)), np.abs(ours - ref) / np.maximum(
        np.abs(ref), scale
    )


@pytest.mark.parametrize(
    "params, scheme",
    [
        (q.LQRWeights.default(), "lqr"),
        (LQG, "lqg"),
        (q.Skyhook(c_sky=3000.0, c_ground=500.0), "skyhook"),
        (
            Extended.from_poles(SLOW, 4, kappa=0.8, w_xi=150.0, lowpass=True, reference=True, lam_s=1.0, lam_u=0.5),
            "model",
        ),
        (FO, None),
        (POLES, "model"),  # the chapter's: the same matrix since loop_matrix is built from error_loop_matrix
        (POLES, "lumped"),
    ],
)
def test_poles_are_closed_loop_eigenvalues(params, scheme):
    sys = interop.to_control(CAR, params, scheme=scheme)
    ctrl = from_scheme(scheme, params) if scheme else params
    ev = np.asarray(stability.closed_loop_eigenvalues(CAR, CAR, ctrl, ctrl.scheme))
    assert sys.nstates == ev.size and sys.ninputs == 1 and sys.noutputs == 4 and sys.dt == 0
    assert _matched_relative(sys.poles(), ev) <= 1e-9


@pytest.mark.parametrize(
    "scheme, plant, poles",
    [
        ("model", HEAVY, POLES),
        ("lumped", HEAVY, POLES),
        ("model", CAR.replace(ms=0.99 * CAR.ms), POLES),
        ("lumped", HEAVY, SLOW),
    ],
)
def test_chapter_poles_and_response_match_exact_reference(scheme, plant, poles):
    """Simple eigenvalues (plant != nominal) and the frequency response at 0.5, 3 and 20 Hz."""
    sys = interop.to_control(plant, poles, scheme=scheme, nominal=CAR)
    _, ev_ref = _reference_response(plant, poles, scheme, 1j)
    assert _matched_relative(sys.poles(), ev_ref) <= 1e-8
    for f in (0.5, 3.0, 20.0):
        s = 2j * np.pi * f
        ref, _ = _reference_response(plant, poles, scheme, s)
        ok, err = _close(_response(sys, s), ref, 1e-6)
        assert ok, (f, err)


def test_chapter_nominal_plant_places_the_design_polynomial():
    """Separation: at the nominal plant the poles are the controller's and the observer's design roots
    (fourfold, so compare the characteristic polynomial's coefficients, relative to each)."""
    p = SLOW
    sys = interop.to_control(CAR, p, scheme="model")
    ctrl = np.polynomial.polynomial.polypow([p.wc**2, 2 * p.zc * p.wc, 1.0], 2)
    obs = np.polynomial.polynomial.polymul(
        [p.po, 1.0], np.polynomial.polynomial.polypow([p.wo**2, 2 * p.zo * p.wo, 1.0], 4)
    )
    want = np.polynomial.polynomial.polymul(ctrl, obs)
    got = np.real(np.polynomial.polynomial.polyfromroots(sys.poles()))
    assert np.all(np.abs(got - want) <= 1e-7 * np.abs(want))


@pytest.mark.parametrize("scheme", ["model", "lumped"])
def test_chapter_dc_gain_closed_form(scheme):
    """A constant road height: y = ms_nom zs + mu_nom zu is regulated to 0 and the wheel rests on
    the road, so zs = -(mu_nom/ms_nom) zr, travel -(1 + mu_nom/ms_nom) zr, u = ks travel, no tyre load."""
    sys = interop.to_control(HEAVY, SLOW, scheme=scheme, nominal=CAR)
    travel = -(1.0 + float(CAR.mu) / float(CAR.ms))
    want = np.array([0.0, 0.0, travel, float(HEAVY.ks) * travel])
    ok, err = _close(np.asarray(sys.dcgain()).ravel(), want, 1e-6)
    assert ok, err


@pytest.mark.parametrize(
    "params, scheme",
    [(q.LQRWeights.default(), "lqr"), (LQG, "lqg"), (q.Skyhook(c_sky=3000.0), "skyhook"), (POLES, "passive")],
)
def test_baseline_response_matches_realisation_closed_by_hand(params, scheme):
    plant = CAR.replace(ms=240.0)
    sys = interop.to_control(plant, params, scheme=scheme, nominal=CAR)
    ctrl = from_scheme(scheme, params)
    for f in (0.3, 2.0, 12.0):
        s = 2j * np.pi * f
        ok, err = _close(_response(sys, s), _realisation_response(plant, CAR, ctrl, s), 1e-8)
        assert ok, (f, err)


@pytest.mark.parametrize(
    "params, scheme, digital",
    [
        (SLOW, "model", Digital(Ts=1e-4, method="zoh")),
        (POLES, "lumped", Digital(Ts=1e-3, method="tustin", delay=True)),
        (q.LQRWeights.default(), "lqr", Digital(Ts=2e-3, method="zoh", actuator_hz=30.0, delay=True)),
    ],
)
def test_digital_is_the_sampled_loop(params, scheme, digital):
    """State matrix = I + Ts sampled_loop_delta (same coordinates), and the DC gain equals the
    continuous loop's (ZOH plant and any of the three controller maps keep the static gain)."""
    sysd = interop.to_control(HEAVY, params, scheme=scheme, nominal=CAR, digital=digital)
    assert sysd.dt == digital.Ts
    Delta = np.asarray(sampled_loop_delta(HEAVY, CAR, params, scheme, digital))
    Phi = np.eye(Delta.shape[0]) + digital.Ts * Delta
    assert sysd.A.shape == Phi.shape
    assert np.max(np.abs(sysd.A - Phi)) <= 1e-13 * np.max(np.abs(Phi))
    assert _matched_relative(sysd.poles(), np.linalg.eigvals(Phi)) <= 1e-9
    sysc = interop.to_control(HEAVY, params, scheme=scheme, nominal=CAR)
    ok, err = _close(np.asarray(sysd.dcgain()).ravel(), np.asarray(sysc.dcgain()).ravel(), 1e-5)
    assert ok, err


def test_digital_converges_to_continuous():
    """Tustin at 10 and 20 kHz: the 2 Hz response converges to the continuous loop's at first order
    (the road held over each sample)."""
    sysc = interop.to_control(CAR, SLOW, scheme="model")
    s = 2j * np.pi * 2.0
    errs = []
    for Ts in (1e-4, 5e-5):
        sysd = interop.to_control(CAR, SLOW, scheme="model", digital=Digital(Ts=Ts, method="tustin"))
        z = np.exp(s * Ts)
        errs.append(np.max(np.abs(_response(sysd, z) - _response(sysc, s)) / np.abs(_response(sysc, s))))
    assert errs[1] < 5e-3 and 0.4 < errs[1] / errs[0] < 0.6, errs


def test_bad_input_names_the_field():
    with pytest.raises(ValueError, match="scheme"):
        interop.to_control(CAR, POLES, scheme="pid")
    with pytest.raises(ValueError, match="car"):
        interop.to_control("paper", POLES, scheme="model")
    with pytest.raises(ValueError, match="nominal"):
        interop.to_control(CAR, POLES, scheme="model", nominal=3.0)
    with pytest.raises(ValueError, match="digital"):
        interop.to_control(CAR, POLES, scheme="model", digital=1e-3)


def test_semi_active_skyhook_linearises_to_the_passive_car():
    """Its clipped force is not differentiable at rest and is left out (as in qcar_jax.stability):
    the poles are the passive plant's, the force output is zero."""
    sys = interop.to_control(CAR, q.Skyhook(c_sky=3000.0), scheme="skyhook_semi")
    ms, mu, ks, cs, kt = (float(x) for x in (CAR.ms, CAR.mu, CAR.ks, CAR.cs, CAR.kt))
    Ap = np.array(
        [
            [0, 1, 0, 0],
            [-ks / ms, -cs / ms, ks / ms, cs / ms],
            [0, 0, 0, 1],
            [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu],
        ]
    )
    assert _matched_relative(sys.poles(), scipy.linalg.eigvals(Ap)) <= 1e-12
    assert np.all(sys.C[3] == 0.0) and sys.D[3, 0] == 0.0
