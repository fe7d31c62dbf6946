"""The extended controller structure (qcar_jax.extended) against an independent SciPy reference.

``tests/reference_extended.py`` writes the extended closed loop from the spec
(never importing qcar_jax) and integrates it with Radau at rtol 1e-10 in
well-conditioned error coordinates; its own accuracy is checked here too
(exact right-hand side, matrix-exponential solution of the linear loop, the
chapter's special case against ``tests/reference.py``, the closed-loop
characteristic polynomial).

Criterion: max|x_jax - x_ref| / max|x_ref| < TOL for x in zs, zs_dot, zu, u,
zs_ddot on the 1 ms grid (whole horizon). The reference is converged to ~1e-10
(rtol 1e-10 vs 1e-12); qcar_jax's fixed-step (1 ms) exponential integrator
is what the tolerance measures.

Pole sets: BASE (observer 60..130 rad/s) for "model". The "lumped" loop with
BASE's observer is unstable on the Table 1 car (linear closed-loop eigenvalue
at +1.9 rad/s: the lumped observer must be well faster than the 84 rad/s
wheel hop that eps = -a . L + xi carries), so "lumped" cases use LUMPED
(observer 150..300 rad/s, max Re -3.6).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import reference as R  # noqa: E402
import reference_extended as E  # noqa: E402

TOL = 5e-6
REF_RTOL = 1e-9  # differs from rtol 1e-12 by <= 1.1e-9 (zs_ddot), 1e-10 elsewhere
SIGNALS = ("zs", "zs_dot", "zu", "u", "zs_ddot")
T_PAPER = 12.0
T_SINE = 4.0
SINE = (0.01, 1.3, 0.0)  # amplitude [m], frequency [Hz], phase [rad] (zr(0) = 0: no tyre step at t = 0)

CAR = dict(E.TABLE1)
HEAVY = dict(CAR, ms=CAR["ms"] * 1.05)  # plant 5 % heavier than the nominal (case d)
BASE = dict(wc=(6.0, 11.0), zc=(0.6, 1.3), wo=(60.0, 80.0, 100.0, 130.0), zo=(1.0, 1.5, 2.0, 3.0), po=90.0)
LUMPED = dict(BASE, wo=(150.0, 200.0, 250.0, 300.0), po=200.0)
LOWPASS = dict(kappa=0.6, lowpass=True, w_xi=40.0)
REF = dict(reference=True, lam_s=1.0, w_lo=8.0, lam_u=1.0, w_hi=250.0)
REF_S = dict(reference=True, lam_s=0.5, w_lo=8.0, lam_u=0.0, w_hi=250.0)


def _m3(p: dict) -> dict:
    return dict(p, wo=p["wo"][:3], zo=p["zo"][:3])


# name: (params, scheme, road, plant) -- plant "nominal" or "heavy"
CASES = {
    "a_model_paper": (BASE, "model", "paper", "nominal"),
    "a_lumped_paper": (LUMPED, "lumped", "paper", "nominal"),
    "a_model_sine": (BASE, "model", "sine", "nominal"),
    "a_model_m3_paper": (_m3(BASE), "model", "paper", "nominal"),
    "a_lumped_m3_sine": (_m3(LUMPED), "lumped", "sine", "nominal"),
    "b_lowpass_model_sine": (dict(BASE, **LOWPASS), "model", "sine", "nominal"),
    "b_lowpass_lumped_paper": (dict(LUMPED, **LOWPASS), "lumped", "paper", "nominal"),
    "b_lowpass_kappa1_model_paper": (dict(BASE, **dict(LOWPASS, kappa=1.0)), "model", "paper", "nominal"),
    "c_reference_model_paper": (dict(BASE, **REF), "model", "paper", "nominal"),
    "c_reference_s_model_paper": (dict(BASE, **REF_S), "model", "paper", "nominal"),
    "c_reference_lumped_sine": (dict(LUMPED, **REF), "lumped", "sine", "nominal"),
    "d_heavy_reference_model_paper": (dict(BASE, **REF), "model", "paper", "heavy"),
    "d_heavy_lowpass_lumped_paper": (dict(LUMPED, **LOWPASS), "lumped", "paper", "heavy"),
}


def _ref_road(kind: str):
    return E.paper_road if kind == "paper" else E.sine_road(*SINE)


def _horizon(kind: str) -> float:
    return T_PAPER if kind == "paper" else T_SINE


@functools.cache
def reference_case(name: str) -> dict:
    params, scheme, road, plant = CASES[name]
    T = _horizon(road)
    t = np.arange(round(T / 1e-3) + 1) * 1e-3
    car = HEAVY if plant == "heavy" else CAR
    return E.reference_extended(car, CAR, params, scheme, _ref_road(road), T, t, rtol=REF_RTOL)


def _rel(a: dict, b: dict, keys=SIGNALS) -> dict:
    return {k: float(np.max(np.abs(np.asarray(a[k]) - np.asarray(b[k]))) / np.max(np.abs(b[k]))) for k in keys}


# ----------------------------------------------------------------------------
# The reference's own checks (no qcar_jax)
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("scheme", ["model", "lumped"])
@pytest.mark.parametrize("extra", [{}, LOWPASS, REF, dict(LOWPASS, **REF)], ids=["plain", "lowpass", "ref", "both"])
@pytest.mark.parametrize("nominal", ["same", "light"])
def test_reference_rhs_is_the_spec(scheme, extra, nominal):
    nom = CAR if nominal == "same" else dict(CAR, ms=CAR["ms"] / 1.05, kt=CAR["kt"] * 0.97)
    out = E.self_check(CAR, nom, dict(BASE, **extra), scheme, n_states=4)
    assert out["gain_poly"] < 1e-12 and out["rhs"] < 1e-14 and out["u"] < 1e-14, out


@pytest.mark.parametrize(
    "extra", [{}, LOWPASS, dict(LOWPASS, kappa=1.0)], ids=["distinct", "lowpass_kappa", "lowpass_kappa1"]
)
@pytest.mark.parametrize("m", [4, 3])
def test_linear_closed_loop_is_union_of_design_roots(extra, m):
    """Model scheme, kns = cns = 0, plant == nominal: controller roots, observer roots, -w_xi."""
    params = dict(BASE, **extra) if m == 4 else _m3(dict(BASE, **extra))
    out = E.linear_eigen_check(CAR, params, "model")
    assert out["n_states"] == 4 + 2 * m + 1 + int(bool(extra.get("lowpass")))
    # all roots are simple here: eigenvalues to ~1e-7 relative, the polynomial to ~1e-14
    assert out["roots"] < 1e-5 and out["coeffs"] < 1e-11, out


@pytest.mark.parametrize("ref", [REF, REF_S, dict(REF, lam_s=0.0, lam_u=0.0)], ids=["ref", "ref_s", "ref_zero"])
def test_linear_closed_loop_with_reference(ref):
    """With the reference, the filters' 8 modes close a loop through zu = zr - L''/kt.

    Their characteristic polynomial is D(s) = (s+w_lo)^4 (s+w_hi)^4
    + s^2 [lam_s ms w_lo^4 (s+w_hi)^4 + lam_u mu w_hi^4 (s+w_lo)^4] / kt
    (reference_extended.expected_charpoly), so -w_lo and -w_hi stay 4-fold
    roots only for lam = 0 (lam_u = 0 keeps (s+w_hi)^4).
    """
    params = dict(BASE, **ref)
    out = E.linear_eigen_check(CAR, params, "model")
    assert out["n_states"] == 21
    # repeated roots (4-fold -w_hi when lam_u = 0) move by ~eps^(1/4): 1e-3 relative
    assert out["roots"] < 1e-3 and out["coeffs"] < 1e-10, out
    naive = E.linear_eigen_check(CAR, params, "model", naive=True)
    if ref["lam_s"] == 0.0 and ref["lam_u"] == 0.0:
        assert naive["roots"] < 1e-3, naive
    else:  # the spec's first guess (4-fold -w_lo, -w_hi) is not the closed loop
        assert naive["roots"] > 0.1, naive


def test_lumped_base_poles_are_unstable_on_table1():
    """Why the lumped cases use LUMPED: with BASE's observer the linear loop is unstable."""
    assert E.linear_eigen_check(CAR, BASE, "lumped")["max_real"] > 1.0
    assert E.linear_eigen_check(CAR, LUMPED, "lumped")["max_real"] < -3.0


@pytest.mark.parametrize(
    "params, scheme",
    [(BASE, "model"), (dict(BASE, **LOWPASS, **REF), "model"), (dict(LUMPED, **REF), "lumped")],
    ids=["a_model", "bc_model", "c_lumped"],
)
def test_reference_radau_matches_matrix_exponential(params, scheme):
    lin = dict(CAR, kns=0.0, cns=0.0)
    road = E.sine_road(*SINE)
    exact = E.linear_sine_exact(lin, None, params, scheme, road, 2.0)
    r = E.reference_extended(lin, None, params, scheme, road, 2.0, exact["t"], rtol=1e-10)
    rel = _rel(r, exact)
    assert max(rel.values()) < 1e-9, rel


@pytest.mark.parametrize("scheme, poles", [("model", (80.0, 1.5, 90.0)), ("lumped", (250.0, 2.0, 250.0))])
def test_reference_chapter_case_matches_reference_py(scheme, poles):
    """wc, zc repeated, one wo, zo, kappa 1, no low-pass, no reference: the chapter's loop."""
    wo, zo, po = poles
    params = dict(wc=(6.0, 6.0), zc=(0.6, 0.6), wo=(wo,) * 4, zo=(zo,) * 4, po=po)
    T = 4.0
    t = np.arange(4001) * 1e-3
    a = E.reference_extended(CAR, None, params, scheme, E.paper_road, T, t, rtol=1e-10)
    b = R.reference_simulate(
        CAR,
        dict(wc=6.0, zc=0.6, wo=wo, zo=zo, po=po),
        R.paper_road,
        scheme=scheme,
        T=T,
        t_eval=t,
        knots=R.PAPER_KNOTS,
        rtol=1e-10,
        atol_scale=1e-13,
    )
    rel = _rel(a, b)
    assert max(rel.values()) < 1e-9, rel


# ----------------------------------------------------------------------------
# qcar_jax against the reference
# ----------------------------------------------------------------------------
def _jax_case(name: str):
    import qcar_jax as q
    from qcar_jax.extended import Extended

    params, scheme, road, plant = CASES[name]
    T = _horizon(road)
    ex = Extended(
        wc=list(params["wc"]),
        zc=list(params["zc"]),
        wo=list(params["wo"]),
        zo=list(params["zo"]),
        po=params["po"],
        kappa=params.get("kappa", 1.0),
        lowpass=params.get("lowpass", False),
        w_xi=params.get("w_xi", 100.0),
        reference=params.get("reference", False),
        lam_s=params.get("lam_s", 0.0),
        w_lo=params.get("w_lo", 6.0),
        lam_u=params.get("lam_u", 0.0),
        w_hi=params.get("w_hi", 300.0),
    )
    nominal = q.QuarterCar(**CAR)
    car = q.QuarterCar(**(HEAVY if plant == "heavy" else CAR))
    jroad = q.roads.paper() if road == "paper" else q.roads.sine(*SINE)
    return q.simulate(car, ex, jroad, scheme=scheme, T=T, save_dt=1e-3, nominal=nominal, m=len(params["wo"]))


@pytest.mark.parametrize("name", list(CASES))
def test_extended_matches_reference(name):
    pytest.importorskip("qcar_jax.extended")
    tr = _jax_case(name)
    ref = reference_case(name)
    np.testing.assert_allclose(np.asarray(tr.t), ref["t"], rtol=0, atol=1e-12)
    assert bool(tr.stable)
    rel = _rel({k: np.asarray(getattr(tr, k)) for k in SIGNALS}, ref)
    assert max(rel.values()) < TOL, rel


def test_from_poles_is_the_chapter_loop():
    """Extended.from_poles reproduces simulate with the chapter's Poles (same integrator)."""
    pytest.importorskip("qcar_jax.extended")
    import qcar_jax as q
    from qcar_jax.extended import Extended

    poles = q.Poles(wc=6.0, zc=0.6, wo=80.0, zo=1.5, po=90.0)
    car = q.QuarterCar(**CAR)
    a = q.simulate(car, poles, q.roads.paper(), scheme="model", T=6.0)
    b = q.simulate(car, Extended.from_poles(poles, m=4), q.roads.paper(), scheme="model", T=6.0, m=4)
    rel = _rel({k: np.asarray(getattr(b, k)) for k in SIGNALS}, {k: np.asarray(getattr(a, k)) for k in SIGNALS})
    assert max(rel.values()) < 1e-9, rel
