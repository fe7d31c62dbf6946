"""The default method against the independent SciPy Radau reference (tests/reference.py).

Criterion (issue 2): after t = 0.05 s, max|x - x_ref| <= 1e-3 max|x_ref| for
x in (u, zs, zs_ddot). Measured margins are printed on failure; on the paper
case the method is ~50x inside the bound (numbers in docs/benchmarks.md).
"""

import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import qcar_jax as q

sys.path.insert(0, str(Path(__file__).parent))
import reference as R  # noqa: E402

TOL = 1e-3
T0 = 0.05
SIGNALS = ("u", "zs", "zs_ddot")


def _car_dict(car):
    return {k: float(getattr(car, k)) for k in ("ms", "mu", "ks", "cs", "kt", "kns", "cns")}


def _pole_dict(p):
    return {k: float(getattr(p, k)) for k in ("wc", "zc", "wo", "zo", "po")}


def _check(tr, ref, scheme):
    t = np.asarray(tr.t)
    late = t >= T0
    report = {}
    for name in SIGNALS:
        a = np.asarray(getattr(tr, name))[late]
        b = np.asarray(ref[name])[late]
        if name == "u" and scheme == "passive":
            assert np.all(a == 0.0)
            continue
        report[name] = float(np.max(np.abs(a - b)) / np.max(np.abs(b)))
    assert all(v <= TOL for v in report.values()), report
    return report


@pytest.fixture(scope="module")
def paper_refs():
    t = np.arange(15001) * 1e-3
    return {s: R.paper_reference(s, t, rtol=1e-7) for s in ("model", "lumped", "passive")}


@pytest.mark.parametrize("scheme", ["model", "lumped", "passive"])
def test_paper_case_matches_reference(paper_refs, scheme):
    tr = q.simulate(q.QuarterCar.paper(), q.Poles.paper(), q.roads.paper(), scheme=scheme, T=15.0)
    assert bool(tr.stable)
    _check(tr, paper_refs[scheme], scheme)


# A case of our own: another car, a random ISO 8608 road, a plant that differs
# from the nominal in every spring and damper and the tyre, and a lighter body
# (a heavier one destabilises the chosen poles, numerics.md), with slower poles.
PLANT = q.QuarterCar(ms=190.0, mu=34.0, ks=25000.0, cs=950.0, kt=200000.0, kns=4000.0, cns=180.0)
NOMINAL = q.QuarterCar(ms=200.0, mu=32.0, ks=23000.0, cs=1100.0, kt=190000.0, kns=3000.0, cns=150.0)
POLES = q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0)
T_OWN = 3.0


@pytest.mark.parametrize("scheme", ["model", "lumped", "passive"])
def test_own_case_random_road_mismatched_plant_matches_reference(scheme):
    # samples every 10 ms joined by straight lines (as the reference joins them): linear inside each 1 ms step
    road = q.roads.iso8608(jax.random.PRNGKey(11), "C", 20.0, T_OWN, dt=0.01, fade_in=0.2, interp="linear")
    tr = q.simulate(PLANT, POLES, road, scheme=scheme, T=T_OWN, nominal=NOMINAL)
    assert bool(tr.stable)
    ref = R.reference_simulate(
        _car_dict(PLANT),
        _pole_dict(POLES),
        ("samples", np.asarray(road.t), np.asarray(road.zr)),
        scheme=scheme,
        T=T_OWN,
        t_eval=np.asarray(tr.t),
        nominal=_car_dict(NOMINAL),
        rtol=1e-7,
    )
    _check(tr, ref, scheme)


def _scipy_bspline_road(t_samples, zr_samples):
    """The uniform cubic B-spline with the samples as control points (ends clamped by repeating
    the end samples), built with SciPy's BSpline: an independent form of the default road joins."""
    from scipy.interpolate import BSpline

    t_s, c = np.asarray(t_samples, dtype=float), np.asarray(zr_samples, dtype=float)
    h = t_s[1] - t_s[0]
    cc = np.concatenate([c[:1], c, c[-1:], c[-1:]])
    knots = t_s[0] + (np.arange(cc.size + 4) - 3) * h
    spl = BSpline(knots, cc, 3, extrapolate=True)
    d1, d2 = spl.derivative(1), spl.derivative(2)

    def road(t):
        return spl(t), d1(t), d2(t)

    return road


@pytest.mark.parametrize("scheme", ["model", "passive"])
def test_default_smooth_road_matches_reference(scheme):
    """The default (B-spline) joins of a sampled road, against SciPy's BSpline in the reference."""
    road = q.roads.iso8608(jax.random.PRNGKey(11), "C", 20.0, T_OWN, dt=0.01, fade_in=0.2)
    assert road.interp == "bspline"
    tr = q.simulate(PLANT, POLES, road, scheme=scheme, T=T_OWN, nominal=NOMINAL)
    assert bool(tr.stable)
    t_s = np.asarray(road.t)
    ref = R.reference_simulate(
        _car_dict(PLANT),
        _pole_dict(POLES),
        _scipy_bspline_road(t_s, np.asarray(road.zr)),
        scheme=scheme,
        T=T_OWN,
        t_eval=np.asarray(tr.t),
        nominal=_car_dict(NOMINAL),
        knots=t_s[(t_s > 0) & (t_s < T_OWN)],
        rtol=1e-7,
    )
    np.testing.assert_allclose(np.asarray(tr.zr), ref["zr"], rtol=0, atol=1e-12 * np.abs(ref["zr"]).max())
    _check(tr, ref, scheme)
