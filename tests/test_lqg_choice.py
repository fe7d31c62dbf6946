"""The buildable study's choice of sampled LQG (experiments/buildable_design.py): the rough design
roads' travel check, the travel-weight grid, and the [lqg] table's bad input."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bd(experiment):
    return experiment("buildable_design")


LQG = {"tyre_max": 0.99, "travel_max": 0.10}
ROUGH = {
    "rough_roads": [{"road_class": "D", "speed": 10.0, "T": 2.0}],
    "rough_masses": [180.0],
    "rough_saturated_max": 0.05,
}


def _row(wk, *, tyre=0.98, travel=0.05, rough_travel=None, rough_sat=0.0, stable=True, **kw):
    r = dict(sensors="S1", delay=False, r_force=0.1, noise_scale=1.0, q_tyre_scale=1.0, q_travel=0.0, max_radius=0.9)
    r |= dict(wk=wk, tyre=tyre, travel=travel, saturated=0.0, stable=stable) | kw
    if rough_travel is not None:
        r |= dict(rough_stable=True, rough_travel=rough_travel, rough_saturated=rough_sat)
    return r


def test_the_rough_roads_reject_a_floating_body_the_design_road_accepts(bd):
    select = {
        "passive": {},
        "a": _row(0.90, rough_travel=0.121),  # the best comfort: floats on the slow rough road
        "b": _row(0.91, rough_travel=0.090),
        "c": _row(0.905, rough_travel=0.080, rough_sat=0.06),  # held by the force limit
        "d": _row(0.89, tyre=0.995, rough_travel=0.05),
    }
    with_rough = {"lqg": LQG | ROUGH}
    assert bd.chosen_lqg(with_rough, select, "S1", False) is select["b"]
    assert bd.lqg_failures(with_rough, select["a"]) == ["rough-road travel 0.1210 m"]
    assert bd.lqg_failures(with_rough, select["c"]) == ["at the force limit 6.0 % of the time"]
    assert bd.lqg_failures(with_rough, select["d"]) == ["tyre 0.9950"]
    # without rough roads in [lqg] the design road alone decides (the earlier choice), as it does
    # for the FixedOrder's "design road" start
    assert bd.chosen_lqg({"lqg": dict(LQG)}, select, "S1", False) is select["a"]
    assert bd.chosen_lqg(with_rough, select, "S1", False, rough=False) is select["a"]
    assert bd.lqg_failures(with_rough, select["a"], rough=False) == []
    # a candidate without the rough figures is not taken once the rough roads are asked for
    select["e"] = _row(0.80)
    assert bd.chosen_lqg(with_rough, select, "S1", False) is select["b"]
    assert bd.lqg_failures(with_rough, select["e"]) == ["no rough-road figures"]
    assert bd.chosen_lqg({"lqg": dict(LQG)}, select, "S1", False) is select["e"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"q_travel": [0.0, -1.0]}, r"lqg\.q_travel = \[0\.0, -1\.0\]: .*allowed range \[0, inf\)"),
        ({"q_travel": {"S9": [1.0]}}, r"lqg\.q_travel\.S9: unknown sensor set; allowed: S1, S2"),
        ({"q_travel": {"S1": 3.0}}, r"lqg\.q_travel\.S1 = 3\.0: a list"),
        ({"rough_masses": []}, r"lqg\.rough_masses: missing"),
        ({"rough_saturated_max": 5.0}, r"lqg\.rough_saturated_max = 5\.0: allowed range \[0, 1\]"),
        (
            {"rough_roads": [{"road_class": "D", "speed": 10.0}]},
            r"lqg\.rough_roads\[0\] = .*give road_class, speed and T",
        ),
    ],
)
def test_bad_lqg_tables_name_the_field(bd, tmp_path, change, message):
    import tomllib

    text = (ROOT / "configs" / "buildable.toml").read_text()
    c = tomllib.loads(text)
    c["lqg"] |= change
    with pytest.raises(SystemExit, match=message):
        bd._check_lqg(c["lqg"], set(c["sensors"]))


def test_the_shipped_config_is_accepted_and_every_candidate_has_its_own_key(bd):
    c = bd.load_config(ROOT / "configs" / "buildable.toml")
    grid = bd._lqg_grid(c)
    keys = [bd._lqg_key(s, rf, ns, qs, qt, d) for s, rf, ns, qs, qt, d in grid]
    assert len(set(keys)) == len(keys)
    assert {qt for *_, qt, _ in grid} == set(c["lqg"]["q_travel"])
    # a table without q_travel keeps the bound's travel weight and the earlier keys
    c2 = copy.deepcopy(c)
    del c2["lqg"]["q_travel"]
    assert {g[4] for g in bd._lqg_grid(c2)} == {None}
    assert bd._lqg_key("S1", 0.1, 1.0, 1.15, None, False) == "S1|False|0.1|1|1.15"


def test_select_records_the_rough_roads_and_a_travel_weight_lowers_their_travel(bd, tmp_path, monkeypatch):
    """A small select step: two candidates differing only in the travel weight. The rough figures are
    the rollouts' own (recomputed here from the same scenarios), the travel weight lowers the rough
    road's peak travel, and a changed rough road starts the cache afresh."""
    c = {
        "spec": {
            "Ts": 1e-3, "actuator_hz": 20.0, "umax": 3000.0, "quant_step": 1e-5, "seed": 17,
            "mass_range": [200.0, 240.0], "mass_step": 20.0,
        },
        "sensors": {"S1": {"zs": 1e-4, "zu": 1e-4}},
        "bound": {"road_class": "C", "speed": 20.0},
        "lqg": LQG
        | ROUGH
        | {
            "r_force": [1.0], "noise_scale": [1.0], "q_tyre_scale": [1.0], "q_travel": [0.0, 10.0],
            "design_road": {"road_class": "C", "speed": 20.0, "T": 2.0}, "design_masses": [216.75],
        },
    }  # fmt: skip
    bounds = {"S1|1": {"bound": {"q_tyre": 31.48, "q_travel": 0.0}}}
    cache = bd.Cache(tmp_path)
    sel = bd.select_step(c, cache, bounds)
    a, b = sel["S1|False|1|1|1|0"], sel["S1|False|1|1|1|10"]
    assert a["max_radius"] < 1.0 and a["rough_stable"] and b["rough_stable"]
    assert b["rough_travel"] < 0.95 * a["rough_travel"]
    rs = bd.rough_scenarios(c, c["lqg"]["rough_roads"], c["lqg"]["rough_masses"])
    ctrl = bd.lqg_candidate(c, bounds, "S1", 1.0, 1.0, 1.0, False, 10.0)
    res = bd.rollout_costs(c, ctrl, "S1", "zoh", False, rs["masses"], rs["zr"], rs["keys"], 1.0)
    assert b["rough_travel"] == float(np.max(res["peak_travel"]))

    # the same setting again: read from the cache, nothing rolled out; another rough road: afresh
    def boom(*a, **k):
        raise AssertionError("recomputed a cached candidate")

    monkeypatch.setattr(bd, "rollout_costs", boom)
    assert bd.select_step(c, cache, bounds) == sel
    monkeypatch.undo()
    c["lqg"]["rough_masses"] = [220.0]
    again = bd.select_step(c, cache, bounds)
    assert again["rough"]["masses"] == [220.0] and again["S1|False|1|1|1|10"]["rough_travel"] != b["rough_travel"]


@pytest.mark.parametrize(
    ("starts", "message"),
    [
        (["chosen", "best"], r"fixed_order\.lqg_starts: 'best'; allowed: 'chosen', 'design road'"),
        ("chosen", r"fixed_order\.lqg_starts = 'chosen': a non-empty list"),
        ([], r"fixed_order\.lqg_starts = \[\]: a non-empty list"),
    ],
)
def test_bad_fixed_order_starts_name_the_field(bd, starts, message, experiment):
    fo = experiment("buildable_fixed_order")
    c = bd.load_config(ROOT / "configs" / "buildable.toml")
    assert fo.settings(c, "S1")["lqg_starts"] == ["chosen", "design road"]
    c["fixed_order"]["lqg_starts"] = starts
    with pytest.raises(SystemExit, match=message):
        fo.settings(c, "S1")
