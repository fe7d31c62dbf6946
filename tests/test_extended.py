"""The extended chapter controller (qcar_jax.extended): closed forms, reduction to the chapter,
gradients, bad input. (An independent SciPy reference of its rollouts is in
tests/test_extended_reference.py.)"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qcar_jax as q
from qcar_jax import costs, stability
from qcar_jax.extended import Extended, filter_block

CAR = q.QuarterCar.paper()
LIN = CAR.replace(kns=0.0, cns=0.0)
DISTINCT = dict(wc=[6.0, 11.0], zc=[0.6, 1.3], wo=[60.0, 80.0, 100.0, 130.0], zo=[1.0, 1.5, 2.0, 3.0], po=90.0)


def _quad_roots(w, z):
    out = []
    for wi, zi in zip(w, z, strict=True):
        out += list(np.roots([1.0, 2 * zi * wi, wi**2]))
    return out


def _match(found, expected, rtol):
    """Every expected root has a distinct found root within rtol (greedy, sorted by size)."""
    found = list(np.asarray(found))
    assert len(found) == len(expected)
    for e in sorted(expected, key=abs, reverse=True):
        k = int(np.argmin([abs(f - e) for f in found]))
        assert abs(found[k] - e) <= rtol * max(abs(e), 1.0), (e, found[k])
        found.pop(k)


@pytest.mark.parametrize("scheme", ["model", "lumped"])
def test_from_poles_reproduces_the_chapter(scheme):
    P = q.Poles.paper()
    a = q.simulate(CAR, P, q.roads.paper(), scheme=scheme, T=12.0)
    b = q.simulate(CAR, Extended.from_poles(P), q.roads.paper(), scheme=scheme, T=12.0)
    for k in ("zs", "zu", "u", "zs_ddot", "disturbance_hat"):
        x, y = np.asarray(getattr(a, k)), np.asarray(getattr(b, k))
        assert np.max(np.abs(x - y)) <= 1e-8 * np.max(np.abs(x)), k
    assert bool(b.stable)


@pytest.mark.parametrize("kappa", [1.0, 0.4])
def test_distinct_roots_are_the_loop_eigenvalues(kappa):
    """Linear plant = nominal, scheme "model": xi = 0 on a flat road, so separation gives
    controller roots U observer roots (U -w_xi) for any kappa. (Not for "lumped": its eps
    = -a . L + xi depends on the state, so its error dynamics are not the design polynomial.)"""
    scheme = "model"
    ex = Extended(**DISTINCT, kappa=kappa)
    expected = _quad_roots(DISTINCT["wc"], DISTINCT["zc"]) + _quad_roots(DISTINCT["wo"], DISTINCT["zo"]) + [-90.0]
    _match(stability.closed_loop_eigenvalues(LIN, LIN, ex, scheme, 4), expected, 1e-5)
    exl = ex.replace(lowpass=True, w_xi=40.0)
    _match(stability.closed_loop_eigenvalues(LIN, LIN, exl, scheme, 4), expected + [-40.0], 1e-5)


def _zero_dynamics(ex, car):
    """With L = R held exactly (zr = 0): zu = -R''/kt drives the two filters (an 8x8 system)."""
    A_lo, b_lo = (np.asarray(x) for x in filter_block(jnp.asarray(ex.w_lo)))
    A_hi, b_hi = (np.asarray(x) for x in filter_block(jnp.asarray(ex.w_hi)))
    g_s, g_u = float(ex.lam_s) * float(car.ms), float(ex.lam_u) * float(car.mu)
    M = np.zeros((8, 8))
    M[:4, :4], M[4:, 4:] = A_lo, A_hi
    row = np.zeros(8)
    row[2], row[6] = -g_s / float(car.kt), -g_u / float(car.kt)
    M += np.outer(np.concatenate([b_lo, b_hi]), row)
    return list(np.linalg.eigvals(M))


@pytest.mark.parametrize("lam", [(1.0, 1.0), (0.5, 0.0), (0.0, 0.8)])
def test_reference_adds_the_zero_dynamics_of_the_tracked_wheel(lam):
    ex = Extended(
        **DISTINCT, kappa=0.7, lowpass=True, w_xi=40.0, reference=True, lam_s=lam[0], w_lo=8.0, lam_u=lam[1], w_hi=250.0
    )
    expected = _quad_roots(DISTINCT["wc"], DISTINCT["zc"]) + _quad_roots(DISTINCT["wo"], DISTINCT["zo"])
    expected += [-90.0, -40.0] + _zero_dynamics(ex, LIN)
    # repeated filter roots (lam = 0: (s + w)^4 exactly) are found to ~eps^(1/4)
    _match(stability.closed_loop_eigenvalues(LIN, LIN, ex, "model", 4), expected, 2e-3)


def test_reference_lets_the_body_follow_the_low_passed_wheel():
    """lam_s = lam_u = 1 on a slow sine road: L = R means zs = p_lo - (mu/ms)(zu - p_hi), the
    filtered wheel (filters recomputed here by scipy.signal.lsim), instead of zs = -(mu/ms) zu."""
    import scipy.signal as ss

    ex = Extended(**DISTINCT, reference=True, lam_s=1.0, w_lo=30.0, lam_u=1.0, w_hi=300.0)
    road = q.roads.sine(0.02, 0.5)
    tr = q.simulate(CAR, ex, road, scheme="model", T=8.0)
    chapter = q.simulate(CAR, Extended(**DISTINCT), road, scheme="model", T=8.0)
    t, zu = np.asarray(tr.t), np.asarray(tr.zu)

    def filt(w):
        return ss.lsim(ss.lti([w**4], np.poly([-w] * 4)), zu, t)[1]

    mu_ms = float(CAR.mu / CAR.ms)
    pred = filt(30.0) - mu_ms * (zu - filt(300.0))
    late = t > 4.0
    zs = np.asarray(tr.zs)
    assert np.max(np.abs(zs - pred)[late]) < 0.02 * np.max(np.abs(zs[late]))
    assert np.max(np.abs(zs[late])) > 0.8 * np.max(np.abs(zu[late]))  # the body rides with the wheel
    zs_c, zu_c = np.asarray(chapter.zs), np.asarray(chapter.zu)
    assert np.max(np.abs(zs_c + mu_ms * zu_c)[late]) < 0.05 * mu_ms * np.max(np.abs(zu_c[late]))


def test_gradients_match_finite_differences():
    road = q.roads.iso8608(jax.random.PRNGKey(3), "C", 15.0, 2.0)
    base = Extended(
        **DISTINCT, kappa=0.8, lowpass=True, w_xi=60.0, reference=True, lam_s=0.6, w_lo=5.0, lam_u=0.5, w_hi=200.0
    )
    names = ("wc1", "zc2", "wo3", "po", "kappa", "w_xi", "lam_s", "w_lo", "lam_u", "w_hi")

    def f(x):
        ex = base.with_flat(dict(zip(names, x, strict=True)))
        tr = q.simulate(CAR, ex, road, scheme="model", T=2.0)
        return costs.wk_rms_acceleration(tr, 0.2) + 1e-4 * costs.rms_force(tr, 0.2) / 100.0

    x0 = jnp.array([base.flat_values()[n] for n in names])
    g = np.asarray(jax.jit(jax.grad(f))(x0))
    fj = jax.jit(f)
    for i, n in enumerate(names):
        h = 1e-5 * max(abs(float(x0[i])), 1.0)
        fd = (float(fj(x0.at[i].add(h))) - float(fj(x0.at[i].add(-h)))) / (2 * h)
        assert abs(g[i] - fd) <= 1e-4 * max(abs(fd), 1e-3 * np.max(np.abs(g))), (n, g[i], fd)


def test_flat_parameters_round_trip():
    ex = Extended(**DISTINCT, lowpass=True, reference=True)
    v = ex.flat_values()
    assert list(v) == list(ex.flat_names())
    assert v["wo3"] == 100.0 and v["zc2"] == 1.3 and v["w_hi"] == 300.0
    ex2 = ex.with_flat({"wo3": 111.0, "kappa": 0.3})
    assert float(ex2.wo[2]) == 111.0 and float(ex2.kappa) == 0.3 and float(ex2.wo[1]) == 80.0
    assert ex2.lowpass and ex2.reference
    assert "w_xi" not in Extended(**DISTINCT).flat_names()


@pytest.mark.parametrize(
    "change,match",
    [
        (dict(wc=[6.0]), r"Extended\.wc: shape \(1,\); allowed: a vector of shape \(2,\)"),
        (dict(zo=[1.0, 1.0]), r"Extended\.zo: shape"),
        (dict(kappa=-0.1), r"Extended\.kappa = -0\.1 is out of range; allowed range is \[0, 2\]"),
        (dict(kappa=2.5), r"Extended\.kappa = 2\.5 is out of range"),
        (dict(w_xi=0.0), r"Extended\.w_xi = 0 is out of range; allowed range is \(0, 100000\] rad/s"),
        (dict(w_lo=-1.0), r"Extended\.w_lo"),
        (dict(w_hi=float("inf")), r"Extended\.w_hi"),
        (dict(lam_s=3.0), r"Extended\.lam_s = 3 is out of range; allowed range is \[-2, 2\]"),
        (dict(zc=[0.7, 0.0]), r"Extended\.zc = 0 is out of range"),
        (dict(po=float("nan")), r"Extended\.po"),
        (dict(lowpass="yes"), r"Extended\.lowpass = 'yes': allowed true or false"),
    ],
)
def test_bad_parameters_name_the_field(change, match):
    with pytest.raises(ValueError, match=match):
        Extended(**{**DISTINCT, **change})


def test_every_range_in_the_table_is_enforced_at_both_ends_and_caps_the_tuner():
    """extended.RANGES is the one table of allowed values: the constructor accepts each scalar's
    top value and refuses just past either end, naming the field; the tuner's ceiling for a
    log-space scalar is that top value."""
    from qcar_jax.extended import RANGES
    from qcar_jax.params import default_bounds, is_linear, value_ceiling

    base = Extended(**DISTINCT, lowpass=True, reference=True)
    assert set(RANGES) == {k.rstrip("0123456789") for k in base.flat_names()}
    for name, r in RANGES.items():
        shape = np.shape(getattr(base, name))
        Extended(**{**DISTINCT, "lowpass": True, "reference": True, name: np.full(shape, r.high)})
        for bad in (r.high * (1 + 1e-9), r.low - 1e-9 if r.low_inclusive else r.low):
            with pytest.raises(ValueError, match=rf"Extended\.{name} = .* is out of range"):
                Extended(**{**DISTINCT, "lowpass": True, "reference": True, name: np.full(shape, bad)})
        flat = next(k for k in base.flat_names() if k.rstrip("0123456789") == name)
        if is_linear(flat):
            assert default_bounds(flat) == (r.low, r.high) and value_ceiling(base, flat) == float("inf")
        else:
            assert value_ceiling(base, flat) == r.high


def test_bad_use_names_the_problem():
    ex = Extended(**DISTINCT)
    with pytest.raises(ValueError, match=r"observer factors, but m = 3"):
        q.simulate(CAR, ex, q.roads.paper(), scheme="model", T=1.0, m=3)
    with pytest.raises(ValueError, match=r"scheme = 'passive' with qcar_jax.extended.Extended; allowed: model, lumped"):
        q.simulate(CAR, ex, q.roads.paper(), scheme="passive", T=1.0)
    with pytest.raises(ValueError, match=r"for scheme 'lqr' must be a qcar_jax.LQRWeights, got Extended"):
        q.simulate(CAR, ex, q.roads.paper(), scheme="lqr", T=1.0)
    from qcar_jax.digital import Digital

    # the digital loop takes the extended structure since the controller interface (it used to refuse it)
    tr = q.simulate(CAR, ex, q.roads.paper(), scheme="model", T=0.2, digital=Digital(Ts=1e-4))
    assert np.all(np.isfinite(np.asarray(tr.zs))) and tr.zs.shape == (201,)
    with pytest.raises(ValueError, match=r"Digital.Ts"):
        q.simulate(CAR, ex, q.roads.paper(), scheme="model", T=0.2, digital=Digital(Ts=3e-4))


def test_m3_extended_runs_and_is_stable():
    ex = Extended(wc=[6.0, 11.0], zc=[0.6, 1.3], wo=[60.0, 80.0, 100.0], zo=[1.0, 1.5, 2.0], po=90.0)
    tr = q.simulate(CAR, ex, q.roads.paper(), scheme="lumped", T=12.0, m=3)
    assert bool(tr.stable)
    assert float(stability.closed_loop_abscissa(CAR, CAR, ex, "lumped", 3)) < 0


def test_simulate_config_with_an_extended_table():
    import tomllib
    from pathlib import Path

    from qcar_jax.config import parse_config

    data = tomllib.loads((Path(__file__).resolve().parents[1] / "configs" / "paper.toml").read_text())
    data["simulation"]["schemes"] = ["model", "passive"]
    data["extended"] = {"spread": 0.0, "lowpass": True, "w_xi": 5000.0}
    cfg = parse_config(data)
    ex = cfg.params("model")
    assert isinstance(ex, Extended) and ex.lowpass and float(ex.wc[0]) == float(ex.wc[1]) == 10.0
    assert isinstance(cfg.params("passive"), q.Poles)
    data["extended"] = {"kappa": -1.0}
    with pytest.raises(ValueError, match=r"extended: Extended\.kappa = -1 is out of range"):
        parse_config(data)
    data["extended"] = {"w_low": 1.0}
    with pytest.raises(ValueError, match=r"extended\.w_low: unknown key"):
        parse_config(data)
