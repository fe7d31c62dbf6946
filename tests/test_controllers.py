"""The controller interface (qcar_jax.controllers): every family through one code path.

Independent references: each family's own loop assembly (moved, unchanged code)
against the generic assembly of its realisation; finite differences for the
gradients; the continuous loop as Ts -> 0 (measured order of the ZOH); the
sampled loop's one-period map written here from SciPy's expm.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import qcar_jax as q
from qcar_jax import controllers as C
from qcar_jax.baselines import kalman_gain, kalman_problem, lqr_gain
from qcar_jax.digital import Digital, continuous_abscissa, sampled_spectral_radius
from qcar_jax.loop import assemble
from qcar_jax.stability import closed_loop_abscissa

ROOT = Path(__file__).resolve().parents[1]
CAR = q.QuarterCar.paper()
NOM = CAR.replace(ms=1.1 * CAR.ms, cs=0.8 * CAR.cs)  # a mismatched nominal car
SLOW = q.Poles(wc=11.0, zc=1.2, wo=33.0, zo=1.9, po=160.0)  # stable as a ZOH loop at 2 kHz
W = q.LQRWeights.default()
NOISE = q.KalmanNoise.iso8608("C", 20.0)
EX = q.Extended.from_poles(SLOW, 4, kappa=0.8, w_xi=150.0, lowpass=True, reference=True, lam_s=1.0, lam_u=0.5)
FO = C.FixedOrder(
    log_rate=[np.log(20.0)],
    log_wn=[np.log(40.0)],
    zeta_logit=[0.5],
    B=[[5e-4, -5e-4], [1.25e-4, 5e-5], [0.0, 7.5e-5]],  # (units of 1 kN/cm, rate-scaled rows)
    D=[-0.02, 0.005],
)

# Every registered family (and the object-only ones), with one design each.
FAMILIES = {
    "model": C.ModelBased(SLOW),
    "lumped": C.Lumped(SLOW),
    "passive": C.Passive(SLOW),
    "extended_model": C.ChapterExtended(EX, "model"),
    "extended_lumped": C.ChapterExtended(EX, "lumped"),
    "extended_lowpass": C.ChapterExtended(EX.replace(reference=False), "model"),
    "skyhook": C.IdealSkyhook(q.Skyhook(2500.0, 300.0)),
    "skyhook_semi": C.SemiActiveSkyhook(q.Skyhook(2500.0, 300.0)),
    "skyhook_estimated": C.EstimatedSkyhook(q.Skyhook(2500.0, 300.0), NOISE),
    "lqr": C.LQR(W),
    "lqg": C.LQG(q.LQG(W, NOISE)),
    "fixed_order": FO,
}
ROAD = q.roads.bump(0.05, 0.1, 0.2)


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return 0.0 if a.size == 0 else float(np.max(np.abs(a - b))) / max(float(np.max(np.abs(a))), 1e-300)


def test_every_scheme_has_a_family():
    assert set(C.FAMILIES) == set(q.SCHEMES)
    for scheme, cls in C.FAMILIES.items():
        assert cls.scheme == scheme


@pytest.mark.parametrize("name", list(FAMILIES))
def test_generic_assembly_matches_each_familys_loop(name):
    """The loop assembled from the realisation == the family's own (moved) loop code."""
    ctrl = FAMILIES[name]
    a = ctrl.loop(CAR, NOM)
    b = assemble(CAR, NOM, ctrl.realisation(NOM), ctrl.measures, ctrl.semi_gains())
    for field in ("A", "b_nl", "b_road", "F", "S", "F_road", "c_y", "semi"):
        assert _rel(getattr(a, field), getattr(b, field)) <= 1e-14, field
    # and the continuous abscissa through the generic path (no actuator) is the loop's
    assert float(continuous_abscissa(CAR, NOM, ctrl, None)) == float(closed_loop_abscissa(CAR, NOM, ctrl, None))


@pytest.mark.parametrize(
    "scheme, params",
    [("model", SLOW), ("lqg", q.LQG(W, NOISE)), ("model", EX)],
)
def test_object_form_is_the_scheme_form(scheme, params):
    a = q.simulate(CAR, params, ROAD, scheme=scheme, T=0.5, nominal=NOM)
    b = q.simulate(CAR, C.from_scheme(scheme, params), ROAD, T=0.5, nominal=NOM)
    for f in ("zs", "zu", "u", "zs_ddot", "disturbance_hat"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))


def _leaf_path(ctrl):
    """The first leaf of the controller pytree with a non-zero value (its gradient is checked)."""
    leaves, treedef = jax.tree.flatten(ctrl)
    for i, x in enumerate(leaves):
        if np.ndim(x) == 0 and float(x) != 0.0:
            return i, leaves, treedef
        if np.ndim(x) > 0 and np.any(np.asarray(x) != 0):
            return i, leaves, treedef
    raise AssertionError("no non-zero leaf")


@pytest.mark.parametrize("name", [n for n in FAMILIES if n != "passive"])
def test_gradient_matches_finite_differences(name):
    """d RMS(zs'') / d (one parameter) by reverse mode vs a central difference, for every family."""
    ctrl = FAMILIES[name]
    i, leaves, treedef = _leaf_path(ctrl)
    x0 = jnp.asarray(leaves[i], dtype=jnp.float64)
    flat0 = jnp.ravel(x0)
    direction = jnp.zeros_like(flat0).at[0].set(1.0)

    def cost(t):
        x = jnp.reshape(flat0 + t * direction, x0.shape)
        c = jax.tree.unflatten(treedef, leaves[:i] + [x] + leaves[i + 1 :])
        tr = q.simulate(CAR, c, ROAD, T=0.3)
        return jnp.sqrt(jnp.mean(tr.zs_ddot**2))

    g = float(jax.grad(cost)(0.0))
    h = 1e-4 * max(abs(float(flat0[0])), 1.0)
    fd = (float(cost(h)) - float(cost(-h))) / (2 * h)
    fd2 = (float(cost(2 * h)) - float(cost(-2 * h))) / (4 * h)
    # the difference's own error, estimated by doubling the step (rounding dominates where the
    # derivative is ~1e-7 of the cost, as for FixedOrder's slowest mode rate)
    fd_err = abs(fd - fd2)
    assert np.isfinite(g)
    # the semi-active clip switches: AD differentiates between switches, the difference across them
    tol = 2e-2 if name == "skyhook_semi" else 1e-5
    assert abs(g - fd) <= tol * abs(fd) + 3 * fd_err + 1e-12, (g, fd, fd2)
    assert abs(fd) > 0


@pytest.mark.parametrize("name", ["extended_lowpass", "lqg", "fixed_order"])
def test_digital_converges_to_the_continuous_loop_at_first_order(name):
    """ZOH digital loop -> continuous loop as Ts -> 0; the measured order of the error is ~1.

    (The extended design with the flat-output reference, w_hi = 300 rad/s and its large
    direct zu feed-through, is not yet in the asymptotic range at these rates: measured
    orders 0.30, 0.42 for Ts = 0.5, 0.25, 0.125 ms.)"""
    ctrl = FAMILIES[name]
    T = 1.0
    ref = q.simulate(CAR, ctrl, ROAD, T=T, dt=1e-3 / 64)
    errs = []
    for Ts in (2.5e-4, 1.25e-4, 6.25e-5, 3.125e-5):
        tr = q.simulate(CAR, ctrl, ROAD, T=T, digital=Digital(Ts=Ts))
        assert bool(tr.stable)
        errs.append(float(np.max(np.abs(np.asarray(tr.zs_ddot) - np.asarray(ref.zs_ddot)))))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    # pre-asymptotic above 1 at the larger Ts (a second-order part), then first order
    assert np.all(orders > 0.85) and 0.85 < orders[-1] < 1.2, (errs, orders)
    assert errs[-1] < 0.05 * float(np.max(np.abs(np.asarray(ref.zs_ddot))))


def _plant(car):
    ms, mu, ks, cs, kt = (float(getattr(car, k)) for k in ("ms", "mu", "ks", "cs", "kt"))
    A = np.array(
        [
            [0, 1, 0, 0],
            [-ks / ms, -cs / ms, ks / ms, cs / ms],
            [0, 0, 0, 1],
            [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu],
        ]
    )
    b = np.array([0, 1 / ms, 0, -1 / mu])
    return A, b


def _zoh(A, B, Ts):
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = sl.expm(Ts * M)
    return E[:n, :n], E[:n, n:]


def _reference_radius(car, Ac, Bu, By, Cc, Dc, Ts):
    """Spectral radius of the ZOH sampled loop (no delay, no lag): plant x (4), controller w; v = (zs, zu)."""
    Ap, bp = _plant(car)
    M = np.zeros((2, 4))
    M[0, 0] = M[1, 2] = 1.0
    Phi_p, G_p = _zoh(Ap, bp[:, None], Ts)
    Phi_c, G_c = _zoh(Ac, np.column_stack([Bu, By]), Ts)
    G_u, G_y = G_c[:, :1], G_c[:, 1:]
    DM = (Dc @ M)[None, :]  # c_k = Cc w_k + Dc v_k
    top = np.hstack([Phi_p + G_p @ DM, G_p @ Cc[None, :]])
    bot = np.hstack([G_u @ DM + G_y @ M, Phi_c + G_u @ Cc[None, :]])
    return float(np.max(np.abs(np.linalg.eigvals(np.vstack([top, bot])))))


def test_sampled_radius_of_lqg_matches_scipy():
    """LQG from the Riccati primitives: x_hat' = (A_f - L C_f) x_hat + B_f u + L (zs, zu), u = -K' x_hat."""
    lqg = q.LQG(W, NOISE)
    A_f, B_f, C_f, _, _ = (np.asarray(x) for x in kalman_problem(NOM, NOISE))
    L = np.asarray(kalman_gain(NOM, NOISE))
    K = np.asarray(lqr_gain(NOM, W))
    Cc = -np.array([K[0], K[1], K[2] - K[0], K[3], -K[2]])
    for Ts in (1e-3, 5e-3, 2e-2):
        want = _reference_radius(CAR, A_f - L @ C_f, B_f, L, Cc, np.zeros(2), Ts)
        got = float(sampled_spectral_radius(CAR, NOM, C.LQG(lqg), None, Digital(Ts=Ts)))
        assert abs(got - want) <= 1e-9 * want, (Ts, got, want)
        # and the scheme form
        assert float(sampled_spectral_radius(CAR, NOM, lqg, "lqg", Digital(Ts=Ts))) == got


def test_sampled_radius_of_extended_matches_scipy():
    """The extended controller (reference filters: a direct zu feed-through) from its realisation."""
    ctrl = C.ChapterExtended(EX, "model")
    r = ctrl.realisation(NOM)
    Ac, Bu, By, Cc, D, Cy = (np.asarray(x) for x in (r.A, r.Bu, r.By, r.C, r.D, r.Cy))
    for Ts in (2.5e-4, 5e-4, 1e-3):
        want = _reference_radius(CAR, Ac, Bu, By @ Cy, Cc, D @ Cy, Ts)
        got = float(sampled_spectral_radius(CAR, NOM, ctrl, None, Digital(Ts=Ts)))
        assert abs(got - want) <= 1e-7 * want, (Ts, got, want)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(B=np.zeros((2, 2))), "FixedOrder.B"),
        (dict(zeta_logit=[0.1, 0.2]), "FixedOrder.zeta_logit"),
        (dict(D=[1.0]), "FixedOrder.D"),
        (dict(log_rate=[20.0]), "FixedOrder.log_rate"),
        (dict(B=[[np.nan, 0.0], [0.0, 0.0], [0.0, 0.0]]), "FixedOrder.B"),
    ],
)
def test_fixed_order_bad_input_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        FO.replace(**kwargs)


def test_simulate_bad_controller_input_names_the_field():
    with pytest.raises(ValueError, match="scheme"):
        q.simulate(CAR, FAMILIES["model"], ROAD, T=0.1, scheme="lumped")
    with pytest.raises(ValueError, match="T"):
        q.simulate(CAR, FAMILIES["model"], ROAD)
    with pytest.raises(ValueError, match="params"):
        q.simulate(CAR, C.LQR(SLOW), ROAD, T=0.1)
    with pytest.raises(ValueError, match="scheme"):
        C.from_scheme("nope", SLOW)


def test_fixed_order_poles_are_stable_for_any_parameters():
    rng = np.random.default_rng(0)
    for _ in range(20):
        fo = C.FixedOrder(
            log_rate=rng.normal(0, 3, 2),
            log_wn=rng.normal(0, 3, 2),
            zeta_logit=rng.normal(0, 5, 2),
            B=rng.normal(size=(6, 2)),
            D=rng.normal(size=2),
        )
        eig = np.linalg.eigvals(np.asarray(fo.realisation(CAR).A))
        assert np.all(eig.real < 0)
        np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(np.asarray(fo.poles())), rtol=1e-12)


def test_flat_namespace_and_version():
    assert q.Extended is q.extended.Extended and q.Digital is q.digital.Digital
    assert q.controllers.FixedOrder is C.FixedOrder
    assert isinstance(q.__version__, str) and q.__version__.count(".") >= 1


def _tiny_fixed_order_config(**fixed_order):
    import copy
    import tomllib
    from pathlib import Path

    d = tomllib.loads((Path(__file__).resolve().parents[1] / "configs" / "tune.toml").read_text())
    d = copy.deepcopy(d)
    d["tuning"].update(scheme="fixed_order", steps=2, batch_size=2, T=1.0, validate_every=2, checkpoint_every=2)
    d["tuning"].pop("bounds")
    d["tuning"].pop("free")
    d.pop("poles")
    d["objective"]["t_start"] = 0.2
    d["objective"]["stability_margin"] = 0.1
    d["scenarios"]["roads"] = [{"kind": "iso8608", "classes": ["B"], "speeds": [10.0]}]
    d["validation"] = {"size": 2, "seed": 3}
    d["fixed_order"] = fixed_order
    return d


def test_fixed_order_tunes_through_the_tuner_with_exact_gradients():
    """tuning.scheme = "fixed_order" with a [fixed_order] table: the tuner's gradient vs central differences."""
    from qcar_jax import tune as T
    from qcar_jax.params import design_from_json, design_to_json, flat_values

    d = _tiny_fixed_order_config(
        n_real=1, n_pair=1, rate=20.0, wn=40.0, zeta=0.6, B=np.asarray(FO.B).tolist(), D=np.asarray(FO.D).tolist()
    )
    cfg = T.parse_tune_config(d)
    assert isinstance(cfg.poles, C.FixedOrder) and cfg.poles.n_real == 1 and cfg.poles.n_pair == 1
    s2, p2 = design_from_json(design_to_json("fixed_order", cfg.poles))
    assert s2 == "fixed_order" and flat_values(p2) == pytest.approx(flat_values(cfg.poles), rel=1e-15)
    tuner = T.Tuner(cfg)
    batch, passive = tuner.batch(0)
    theta = np.asarray(tuner.params.theta0())
    _, out, g = tuner.value_and_grad(jnp.asarray(theta), batch, passive)
    assert bool(np.all(np.asarray(out["costs"]["stable"]) > 0.5))
    names = tuner.params.names
    idx = [names.index(k) for k in ("log_rate1", "log_wn1", "B1_1", "D1", "D2")]
    fd = []
    for i in idx:
        e = np.zeros_like(theta)
        e[i] = 1e-5
        fd.append(
            (float(tuner.value(theta + e, batch, passive)[0]) - float(tuner.value(theta - e, batch, passive)[0])) / 2e-5
        )
    fd, gi = np.array(fd), np.asarray(g)[idx]
    # the criterion of tests/test_tune_structures.py (relative, floored at 1e-3 of the largest)
    err = np.abs(gi - fd) / np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)))
    assert np.max(err) < 2e-3, dict(zip(["log_rate1", "log_wn1", "B1_1", "D1", "D2"], err, strict=True))


@pytest.mark.parametrize(
    "table, match",
    [
        (dict(n_real=-1), r"fixed_order\.n_real"),
        (dict(zeta=1.5), r"fixed_order\.zeta"),
        (dict(wn=-3.0), r"fixed_order\.wn"),
        (dict(B=[[1.0, 2.0]]), r"FixedOrder\.B"),
        (dict(order=3), r"fixed_order\.order"),
    ],
)
def test_fixed_order_config_bad_input_names_the_field(table, match):
    from qcar_jax import tune as T

    with pytest.raises(ValueError, match=match):
        T.parse_tune_config(_tiny_fixed_order_config(**table))


# ---------------------------------------------------------------------------
# FixedOrder: reference units, any measured signals, built from an LTI design


def _tf(A, B, C, D, s):
    A, B, C, D = (np.asarray(x, dtype=complex) for x in (A, B, C, D))
    return C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B) + D


def _fo_tf(fo, s):
    r = fo.realisation(CAR)
    return _tf(r.A, np.asarray(r.By) @ np.asarray(r.Cy), r.C, np.asarray(r.D) @ np.asarray(r.Cy), s)


def _random_stable(rng, n, p, spread=30.0):
    A = rng.normal(size=(n, n)) * spread
    A = A - (np.max(np.linalg.eigvals(A).real) + 5.0) * np.eye(n)
    return A, rng.normal(size=(n, p)) * 1e4, rng.normal(size=n), rng.normal(size=p) * 1e4


def test_fixed_order_gains_are_in_reference_units():
    """A unit B entry of a real mode is its DC gain of 1 kN per reference unit (1 cm; 1 m/s^2 for
    the accelerometer), a unit D entry the same as a feed-through: the transfer function at s = 0."""
    fo = C.FixedOrder(log_rate=[np.log(7.0)], log_wn=[], zeta_logit=[], B=[[0.3, -0.2]], D=[0.05, 0.1])
    np.testing.assert_allclose(_fo_tf(fo, 0.0).real, [1e5 * (0.3 + 0.05), 1e5 * (-0.2 + 0.1)], rtol=1e-12)
    acc = fo.replace(measures=("zs_ddot", "travel"))
    np.testing.assert_allclose(_fo_tf(acc, 0.0).real, [1e3 * (0.3 + 0.05), 1e5 * (-0.2 + 0.1)], rtol=1e-12)
    # a pair's DC gain: its two rows, the second through the rotation of its block
    pair = C.FixedOrder(log_rate=[], log_wn=[np.log(50.0)], zeta_logit=[0.0], B=[[1.0, 0.0], [0.0, 0.0]], D=[0, 0])
    np.testing.assert_allclose(_fo_tf(pair, 0.0).real[0], 1e5 * 0.5 * 1.0, rtol=1e-12)  # zeta 0.5: s^2 / wn^2 = 1/4


@pytest.mark.parametrize("measures", [("zs", "zu"), ("zs_ddot", "travel")])
def test_fixed_order_from_lti_has_the_transfer_function(measures):
    rng = np.random.default_rng(3)
    A, B, Cc, D = _random_stable(rng, 7, 2)
    fo = C.FixedOrder.from_lti(A, B, Cc, D, measures=measures)
    assert fo.measures == measures and fo.n_real + 2 * fo.n_pair == 7
    for w in (0.0, 1.0, 30.0, 300.0, 3e3):
        want = _tf(A, B, Cc, D, 1j * w)
        np.testing.assert_allclose(_fo_tf(fo, 1j * w), want, rtol=0, atol=1e-10 * np.max(np.abs(want)))


def test_fixed_order_balanced_truncation_keeps_its_error_bound():
    """|H - H_r| <= 2 (sum of the dropped Hankel singular values), in reference units, at every
    frequency; and the bound is nearly reached (a truncation that dropped too much would fail)."""
    from qcar_jax.controllers.fixed_order import U_REF, Y_REF, hankel_singular_values

    rng = np.random.default_rng(5)
    A, B, Cc, D = _random_stable(rng, 8, 2)
    hsv = hankel_singular_values(A, B * Y_REF, Cc / U_REF)
    assert np.all(np.diff(hsv) <= 0)
    freqs = np.logspace(-1, 4, 300)
    for order in (3, 5):
        fo = C.FixedOrder.from_lti(A, B, Cc, D, order=order)
        k = fo.n_real + 2 * fo.n_pair
        assert k in (order, order + 1)
        err = max(np.max(np.abs(_tf(A, B, Cc, D, 1j * w) - _fo_tf(fo, 1j * w))) * Y_REF / U_REF for w in freqs)
        bound = 2 * hsv[k:].sum()
        assert err <= bound * (1 + 1e-6), (order, err, bound)
        assert err >= hsv[k] * 0.5, (order, err, hsv[k])  # at least about the first dropped value


def test_fixed_order_from_discrete_inverts_tustin():
    """A discrete controller with its own command input (an LQG's form) -> FixedOrder -> the
    digital loop's "tustin" discretisation: the same z-domain transfer function from the samples
    to the command (Bu closed with the unsaturated command)."""
    from qcar_jax.digital import discrete_controller

    rng = np.random.default_rng(7)
    Ts, n = 1e-3, 6
    Ac, Bc, Cc, Dc = _random_stable(rng, n, 2, spread=100.0)
    Ad = sl.expm(Ac * Ts)
    Bu = rng.normal(size=n) * 1e-4
    dss = C.DiscreteStateSpace(Ad=Ad - np.outer(Bu, Cc), Bu=Bu, By=Bc * Ts, C=Cc, D=Dc, Ts=Ts, measures=("zs", "zu"))
    fo = C.FixedOrder.from_discrete(dss)
    dc = discrete_controller(fo.realisation(CAR), Ts, "tustin")
    A2, B2 = Ad, Bc * Ts + np.outer(Bu, Dc)  # Bu closed: Ad - Bu C + Bu C
    for theta in (0.01, 0.3, 1.0, 2.5):
        z = np.exp(1j * theta)
        want = _tf(A2, B2, Cc, Dc, z)
        F, Cm, By, Dy, Dd, Cy = (np.asarray(x) for x in (dc.F, dc.C, dc.By, dc.Dy, dc.Dd, dc.Cy))
        got = (_tf(dc.Ad, By, F @ Cm, F @ Dy + Dd, z)) @ Cy
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.max(np.abs(want)))


def test_fixed_order_from_lti_bad_input_names_the_call():
    rng = np.random.default_rng(0)
    A, B, Cc, D = _random_stable(rng, 4, 2)
    with pytest.raises(ValueError, match=r"FixedOrder\.from_lti: A has eigenvalues with real part >= 0"):
        C.FixedOrder.from_lti(-A, B, Cc, D)
    with pytest.raises(ValueError, match=r"FixedOrder\.from_lti: shapes"):
        C.FixedOrder.from_lti(A, B[:, :1], Cc, D)
    with pytest.raises(ValueError, match=r"FixedOrder\.from_lti order = 0"):
        C.FixedOrder.from_lti(A, B, Cc, D, order=0)
    with pytest.raises(ValueError, match=r"FixedOrder\.measures: 'zq'"):
        FO.replace(measures=("zs", "zq"))


def test_fixed_order_from_an_accelerometer_runs_as_its_state_space():
    """FixedOrder(measures=(zs_ddot, travel)) in the digital loop (actuator, noise, quantisation)
    equals a StateSpace holding the same matrices: the measured signals and their noise go
    through one code path."""
    fo = FO.replace(measures=("zs_ddot", "travel"), B=np.asarray(FO.B) * [[1e-2, 1.0]], D=[-0.2, 0.05])
    r = fo.realisation(CAR)
    ss = C.StateSpace(
        A=r.A,
        Bu=r.Bu,
        By=np.asarray(r.By) @ np.asarray(r.Cy),
        C=r.C,
        D=np.asarray(r.D) @ np.asarray(r.Cy),
        measures=fo.measures,
    )
    dig = Digital(
        Ts=1e-3,
        actuator_hz=20.0,
        umax=3000.0,
        noise_rms_acc=0.02,
        noise_rms_travel=1e-4,
        quant_step=1e-5,
        key=jax.random.PRNGKey(4),
    )
    road = q.roads.iso8608(jax.random.PRNGKey(2), "C", 20.0, 2.0)
    a = q.simulate(CAR, fo, road, T=2.0, digital=dig)
    b = q.simulate(CAR, ss, road, T=2.0, digital=dig)
    assert float(jnp.max(jnp.abs(a.u))) > 50.0  # an active controller, not the passive car
    np.testing.assert_allclose(np.asarray(a.zs), np.asarray(b.zs), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), rtol=1e-9, atol=1e-9)


def test_fixed_order_design_file_keeps_its_measures():
    from qcar_jax.params import design_from_json, design_to_json

    fo = FO.replace(measures=("zs_ddot", "travel"))
    d = design_to_json("fixed_order", fo)
    assert d["measures"] == ["zs_ddot", "travel"]
    scheme, back = design_from_json(d)
    assert scheme == "fixed_order" and back.measures == fo.measures
    np.testing.assert_array_equal(np.asarray(back.B), np.asarray(fo.B))


def test_fixed_order_tunes_in_the_digital_loop_from_an_accelerometer():
    """[digital] with tuning.scheme = "fixed_order" (any structure tunes as built): a FixedOrder
    reading a noisy accelerometer and deflection sensor at 1 kHz through the 20 Hz actuator; the
    tuner's gradient vs central differences."""
    from qcar_jax import tune as T

    d = _tiny_fixed_order_config(
        n_real=1,
        n_pair=1,
        rate=20.0,
        wn=40.0,
        zeta=0.6,
        measures=["zs_ddot", "travel"],
        B=[[0.005, -0.1], [0.002, 0.05], [0.0, 0.02]],
        D=[-0.2, 0.05],
    )
    d["tuning"]["dt"] = 1e-3
    d["digital"] = {"rate_hz": 1000.0, "actuator_hz": 20.0, "noise_rms_acc": 0.02, "noise_rms_travel": 1e-4, "seed": 1}
    cfg = T.parse_tune_config(d)
    assert cfg.poles.measures == ("zs_ddot", "travel") and cfg.digital is not None
    tuner = T.Tuner(cfg)
    batch, passive = tuner.batch(0)
    theta = np.asarray(tuner.params.theta0())
    _, out, g = tuner.value_and_grad(jnp.asarray(theta), batch, passive)
    assert bool(np.all(np.asarray(out["costs"]["stable"]) > 0.5))
    names = tuner.params.names
    pick = ("log_rate1", "B1_2", "D1", "D2")
    idx = [names.index(k) for k in pick]
    fd = []
    for i in idx:
        e = np.zeros_like(theta)
        e[i] = 1e-5
        fd.append(
            (float(tuner.value(theta + e, batch, passive)[0]) - float(tuner.value(theta - e, batch, passive)[0])) / 2e-5
        )
    fd, gi = np.array(fd), np.asarray(g)[idx]
    err = np.abs(gi - fd) / np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)))
    assert np.max(err) < 2e-3, dict(zip(pick, err, strict=True))


def test_fixed_order_table_takes_a_pole_per_mode():
    """[fixed_order] rate / wn / zeta: one number for every mode, or a list with one per mode."""
    from qcar_jax import tune as T

    fo = T.parse_fixed_order({"n_real": 2, "n_pair": 2, "rate": [0.5, 4.0], "wn": [8.0, 60.0], "zeta": 0.5})
    np.testing.assert_allclose(np.exp(np.asarray(fo.log_rate)), [0.5, 4.0], rtol=1e-12)
    np.testing.assert_allclose(np.exp(np.asarray(fo.log_wn)), [8.0, 60.0], rtol=1e-12)
    np.testing.assert_allclose(1 / (1 + np.exp(-np.asarray(fo.zeta_logit))), [0.5, 0.5], rtol=1e-12)
    with pytest.raises(ValueError, match=r"fixed_order\.wn = \[8\.0\]: a list needs 2 numbers"):
        T.parse_fixed_order({"n_pair": 2, "wn": [8.0]})
    with pytest.raises(ValueError, match=r"fixed_order\.zeta = 1\.5: allowed range is \(0, 1\)"):
        T.parse_fixed_order({"n_pair": 2, "zeta": [0.5, 1.5]})


def test_fixed_order_table_round_trips_and_the_shipped_lqg_start_is_the_lqg():
    """fixed_order_table inverts parse_fixed_order; the [fixed_order] start of configs/compare.toml
    and configs/tune_fixed_order.toml (the default LQG in FixedOrder form, rounded to 4 digits) has
    the LQG controller's frequency response to 4 digits."""
    import tomllib

    import qcar_jax as q
    from qcar_jax import tune as T
    from qcar_jax.controllers import FixedOrder, from_scheme

    fo = T.parse_fixed_order(
        {"n_real": 1, "n_pair": 1, "rate": [3.0], "wn": [40.0], "zeta": 0.3, "B": [[1.0, -2.0], [0.5, 0.1], [0.0, 3.0]]}
    )
    back = T.parse_fixed_order(T.fixed_order_table(fo))
    for f in ("log_rate", "log_wn", "zeta_logit", "B", "D"):
        np.testing.assert_allclose(np.asarray(getattr(back, f)), np.asarray(getattr(fo, f)), rtol=1e-12, atol=1e-15)
    assert back.measures == fo.measures

    car = q.QuarterCar.paper()
    lqg = from_scheme("lqg", q.LQG(q.LQRWeights.default(), q.KalmanNoise.iso8608("C", 20.0)))
    R = lqg.realisation(car)
    A = np.asarray(R.A) + np.outer(np.asarray(R.Bu), np.asarray(R.C))
    By, C = np.asarray(R.By) @ np.asarray(R.Cy), np.asarray(R.C)

    def resp(A, B, C, D, w):  # u / y_m [N/m], one row per frequency
        return np.array([C @ np.linalg.solve(1j * x * np.eye(len(A)) - A, B) + D for x in w])

    w = np.geomspace(1.0, 3000.0, 40)
    ref = resp(A, By, C, np.zeros(2), w)
    for path, table in (
        ("configs/compare.toml", ("families", "fixed_order", "fixed_order")),
        ("configs/tune_fixed_order.toml", ("fixed_order",)),
    ):
        d = tomllib.loads((ROOT / path).read_text())
        for k in table:
            d = d[k]
        shipped = T.parse_fixed_order(dict(d))
        assert isinstance(shipped, FixedOrder)
        Rs = shipped.realisation(car)
        got = resp(np.asarray(Rs.A), np.asarray(Rs.By) @ np.asarray(Rs.Cy), np.asarray(Rs.C), np.asarray(Rs.D), w)
        # the zu channel nearly cancels between modes: compare against the response's scale
        err = np.abs(got - ref) / np.max(np.abs(ref), axis=0)
        assert np.max(err) < 5e-3, (path, np.max(err))
