"""The comparison helpers (qcar_jax.compare) and the experiment's smoke run."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import qcar_jax as q
from qcar_jax import compare as cmp

CAR = q.QuarterCar.paper()
ROOT = Path(__file__).resolve().parents[1]


def test_pareto_keeps_exactly_the_non_dominated_points():
    pts = [(1.0, 1.0), (0.5, 2.0), (2.0, 0.5), (1.5, 1.5), (1.0, 1.2), (math.nan, 0.1), (0.5, 2.0)]
    keep = cmp.pareto(pts)
    assert [pts[i] for i in keep] == [(0.5, 2.0), (0.5, 2.0), (1.0, 1.0), (2.0, 0.5)]
    rng = np.random.default_rng(0)
    pts = [tuple(x) for x in rng.random((40, 2))]
    keep = set(cmp.pareto(pts))
    for i, (x, y) in enumerate(pts):
        dominated = any(a <= x and b <= y and (a, b) != (x, y) for a, b in pts)
        assert (i in keep) == (not dominated)


def test_evaluate_reports_ratios_to_the_passive_car_on_the_same_roads():
    sets = cmp.road_sets(CAR, ("C",), (20.0,), 2, 3.0, seed=3)
    assert set(sets) == {"C@20", "paper"} and sets["C@20"].road_interp == "bspline"
    pas = cmp.evaluate("passive", q.Poles.paper(), sets, CAR, t_start=1.0)
    for name in sets:
        for k in cmp.RATIO_COSTS:
            assert pas[name][f"ratio_{k}"] == pytest.approx(1.0, rel=1e-12)
        assert pas[name]["max_peak_force"] == 0.0 and pas[name]["stable"] == 1.0
    sky = cmp.evaluate("skyhook", q.Skyhook(3000.0), sets, CAR, t_start=1.0)
    # the same numbers from single rollouts
    road = sets["C@20"].road(1)
    from qcar_jax.costs import all_costs

    c_s = all_costs(q.simulate(CAR, q.Skyhook(3000.0), road, scheme="skyhook", T=3.0), CAR, 1.0)
    c_p = all_costs(q.simulate(CAR, q.Poles.paper(), road, scheme="passive", T=3.0), CAR, 1.0)
    road0 = sets["C@20"].road(0)
    c_s0 = all_costs(q.simulate(CAR, q.Skyhook(3000.0), road0, scheme="skyhook", T=3.0), CAR, 1.0)
    c_p0 = all_costs(q.simulate(CAR, q.Poles.paper(), road0, scheme="passive", T=3.0), CAR, 1.0)
    want = 0.5 * (float(c_s["wk_rms_acc"] / c_p["wk_rms_acc"]) + float(c_s0["wk_rms_acc"] / c_p0["wk_rms_acc"]))
    assert sky["C@20"]["ratio_wk_rms_acc"] == pytest.approx(want, rel=1e-9)
    assert sky["C@20"]["max_peak_force"] == pytest.approx(max(float(c_s["peak_force"]), float(c_s0["peak_force"])))


def test_mass_range_of_the_paper_poles_is_narrow_and_of_lqr_wide():
    lo, hi = cmp.mass_range(CAR, q.Poles.paper(), "model", 100.0, 500.0)
    assert 205.0 < lo < 216.75 < hi < 220.0
    lo, hi = cmp.mass_range(CAR, q.LQRWeights.default(), "lqr", 100.0, 500.0)
    assert lo == pytest.approx(100.0) and hi == pytest.approx(500.0)


@pytest.mark.slow
def test_compare_controllers_quick_run(tmp_path):
    """The experiment end to end in its smoke mode (minutes): every output written, passive = 1."""
    out = tmp_path / "cmp"
    subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "compare_controllers.py"), "--quick", "--out", str(out)],
        check=True,
        env={"JAX_PLATFORMS": "cpu", **__import__("os").environ},
    )
    import json

    res = json.loads((out / "compare.json").read_text())
    assert (out / "compare_pareto.png").stat().st_size > 10_000
    pas = next(d for d in res["designs"] if d["label"] == "passive")
    assert pas["eval"]["C@20"]["ratio_wk_rms_acc"] == pytest.approx(1.0)
    assert "The H2 bound" in (out / "compare.md").read_text()
