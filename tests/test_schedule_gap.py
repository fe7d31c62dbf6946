"""The gap step of the load-scheduled study (experiments/buildable_scheduled.py): from the sampled
bound with the mass known, one departure at a time to the shipped rule, each at an equal tyre load."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from qcar_jax import h2bound as hb

ROOT = Path(__file__).resolve().parents[1]
# the bound's weights the bank scales (any positive q_tyre makes a valid bank: these tests check
# properties that hold for every one)
BOUNDS = {"S2|0.1": {"bound": {"q_tyre": 20.0, "q_travel": 0.0}}}
CHOICE = dict(r_force=0.1, noise_scale=2.0, q_tyre_scale=1.25, q_travel=3.0, bias_steps=4)


@pytest.fixture(scope="module")
def bs(experiment):
    return experiment("buildable_scheduled")


@pytest.fixture(scope="module")
def setting(bs):
    c = bs.bd.load_config(ROOT / "configs" / "buildable.toml")
    return c, bs.sched_cfg(c)


@pytest.fixture(scope="module")
def row(bs, setting):
    c, s = setting
    return bs.gap_linear(c, s, BOUNDS, CHOICE, False, 180.0)


def test_every_row_sits_at_the_shipped_rules_tyre_load(bs, row):
    target = row["tyre_target"]
    assert 0.5 < target <= 1.0
    assert abs(row["shipped"]["tyre"] - target) < 1e-12 or row["shipped"]["tyre"] > 1.0
    for name, _ in bs.GAP_ROWS:
        assert target - 5e-3 <= row[name]["tyre"] <= target, name


def test_the_bound_is_below_every_departure(bs, row):
    """At an equal tyre load no controller with these sensors beats the mass-known LQG (the discrete
    separation theorem); the bisection's resolution is far below the margin."""
    for name, _ in bs.GAP_ROWS[1:]:
        assert row["bound"]["wk"] <= row[name]["wk"] + 1e-3, name


def test_the_bound_row_is_h2bounds_sampled_bound(bs, setting, row):
    """The same number by h2bound.sampled_bound's own bisection (over q_tyre 1e-3..1e5)."""
    c, s = setting
    kw = bs.design_kwargs(c, BOUNDS, s, 0.1, 1.0, 1.0, 0.0, False)
    sensors, lin = bs._linear_setting(kw)
    car = bs.NOMINAL.replace(ms=180.0)
    b = hb.sampled_bound(car, sensors, tyre_ratio=row["tyre_target"], r_force=0.1, Ts=kw["Ts"], iters=30, **lin)
    assert abs(b["aw_ratio"] - row["bound"]["wk"]) < 2e-3


def test_the_last_row_is_the_shipped_rule(bs, setting, row):
    """Re-bisecting q_tyre to the shipped rule's own tyre ratio, with its design mass, finds the
    shipped rule again: its q_tyre and its Wk."""
    c, s = setting
    assert row["error"]["design_ms"] == row["shipped"]["design_ms"]
    assert abs(row["error"]["wk"] - row["shipped"]["wk"]) < 2e-3
    assert abs(row["error"]["q_tyre"] / row["shipped"]["q_tyre"] - 1.0) < 0.05
    # the bank's grid, then bias_steps heavier, then the load error's entry
    grid, bias = row["grid"]["design_ms"], row["bias"]["design_ms"]
    assert abs(grid / 180.0 - 1.0) <= 0.5 * s["grid_step"] + 1e-12
    assert bias / grid == pytest.approx((1 + s["grid_step"]) ** CHOICE["bias_steps"], rel=1e-12)
    assert row["bound"]["design_ms"] == row["noise"]["design_ms"] == 180.0


@pytest.mark.parametrize(
    "given, field",
    [
        ({"whatif_errors": [0.6]}, "schedule.whatif_errors"),
        ({"whatif_errors": 0.02}, "schedule.whatif_errors"),
        ({"whatif_grid": {"noise": [1.0]}}, "schedule.whatif_grid"),
        ({"delay_grid": {"bias": [4]}}, "schedule.delay_grid"),
        ({"more_grids": {"noise_scale": [1.0]}}, "schedule.more_grids"),
        (
            {"more_grids": [{"noise_scale": [1.0]}, {"forcenoise": [1e4]}]},
            r"schedule.more_grids\[1\]: unknown key forcenoise",
        ),
    ],
)
def test_bad_what_if_settings_name_the_field(bs, setting, given, field):
    c, _ = setting
    with pytest.raises(SystemExit, match=field):
        bs.sched_cfg(c | {"schedule": c["schedule"] | given})


def test_the_choice_is_the_best_eligible_candidate(bs, setting):
    """chosen() is the lowest design-road Wk among eligible(); a candidate over a limit (here the
    rough road's travel, or unstable rollouts) is not eligible however comfortable."""
    c, s = setting
    base = dict(delay=False, max_radius=0.9, stable=True, tyre=0.98, travel=0.03, saturated=0.0)
    base |= dict(rough_travel=0.09, rough_saturated=0.0)
    rows = {
        "a": base | {"wk": 0.90},
        "b": base | {"wk": 0.88},
        "c": base | {"wk": 0.80, "rough_travel": c["evaluation"]["peak_travel_max"] + 0.01},
        "d": base | {"wk": 0.79, "stable": False},
        "e": base | {"wk": 0.70, "delay": True},
    }
    assert [r["wk"] for r in bs.eligible(c, s, rows)] == [0.90, 0.88]
    assert bs.chosen(c, s, rows)["wk"] == 0.88
    assert bs.chosen(c, s, rows, delay=True)["wk"] == 0.70
    assert bs.failures(c, s, rows["c"]) == ["rough-road travel"]
    assert bs.failures(c, s, rows["d"]) == bs.failures(c, s, rows["a"] | {"max_radius": 1.0}) == ["unstable"]
    g = bs.whatif_setting(s, 0.0)
    sizes = [len(g[k]) for k in ("r_force", "noise_scale", "force_noise", "q_tyre_scale", "q_travel", "bias_steps")]
    cands = bs._candidates(g, (False,))
    assert len(cands) == len(set(cands)) == math.prod(sizes) and not any(x[-1] for x in cands)


def test_rollouts_take_another_plant_and_force_limit(bs, setting):
    """run_costs' ``base`` reaches the plant and ``umax`` the actuator (the gap step's rows 9-11 rest on
    them): a 1-N limit holds the command at the limit nearly all the time, a linear car (kns = cns
    = 0) on a rough road gives other costs than the Table 1 car, and 3 kN vs an unlimited force on a
    smooth road changes nothing (never reached)."""
    import jax

    c, s = setting
    kw = bs.design_kwargs(c, BOUNDS, s, 0.1, 2.0, 1.25, 3.0, False)
    bank = jax.tree.map(lambda *a: jax.numpy.stack(a), *[bs.bank_entry(kw, m) for m in bs.bank_masses(s)])
    rough = bs.bd._iso_batch([jax.random.PRNGKey(3)], "D", 20.0, 2.0)
    smooth = bs.bd._iso_batch([jax.random.PRNGKey(4)], "A", 10.0, 2.0)
    keys = jax.random.split(jax.random.PRNGKey(5), 1)
    args = (c, s, bank, 4, False, [216.75], [0.0])

    def run(zr, **kw):
        return bs.run_costs(*args, zr, keys, 0.5, **kw)

    assert run(rough, umax=1.0)["saturated"][0] > 0.9
    lin = run(rough, base=bs.NOMINAL.replace(kns=0.0, cns=0.0))
    nom = run(rough)
    assert abs(lin["wk_rms_acc"][0] / nom["wk_rms_acc"][0] - 1.0) > 1e-4
    a, b = run(smooth), run(smooth, umax=bs.UNLIMITED)
    assert a["saturated"][0] == 0.0
    assert a["wk_rms_acc"][0] == b["wk_rms_acc"][0]


# ------------------------------------------------------------ the filter scheduled on road roughness


def test_on_the_bound_road_the_road_scheduled_bank_is_the_shipped_one(bs, setting):
    """Designed for the bound's own road, the 'scheduled' bank is the rule's bank: re-bisecting its
    q_tyre to the rule's tyre ratio finds the rule's Wk again; on a rougher road the rule's bank is
    unchanged (the same Wk ratio within the sensor noise's share) while the scheduled one differs."""
    c, s = setting
    B = c["bound"]
    on = bs.road_scheduled(c, s, BOUNDS, CHOICE, s["error"], 260.0, (B["road_class"], B["speed"]))
    assert abs(on["scheduled"]["wk"] - on["shipped"]["wk"]) < 2e-3
    assert on["scheduled"]["tyre"] <= on["shipped"]["tyre"] + 1e-12
    rough = bs.road_scheduled(c, s, BOUNDS, CHOICE, s["error"], 260.0, ("D", B["speed"]))
    assert abs(rough["shipped"]["wk"] - on["shipped"]["wk"]) < 1e-3
    assert abs(rough["scheduled"]["wk"] - rough["shipped"]["wk"]) > 2e-3


def _rough_cache(bs, c, s, ch, err, cell):
    ev = c["evaluation"]
    return {
        f"{bs.tag(ch)}|e{err:g}|{cl}|{float(v):g}|{float(m):g}": cell(cl, float(v), float(m))
        for cl in ev["classes"]
        for v in ev["speeds"]
        for m in ev["masses"]
    }


def test_the_roughness_summary_takes_the_better_design_per_road(bs, setting):
    """Synthetic rows: on ISO D the scheduled bank is better, on ISO B unstable at one mass; the
    summary's per-road choice keeps the better design and names the unstable roads."""
    c, s = setting

    def cell(cl, v, m):
        sched = {"D": 0.80, "C": 0.87, "B": math.inf if m == 180.0 and v == 10.0 else 0.88}[cl]
        return {"shipped": {"wk": 0.85 + v / 1000, "tyre": 0.99}, "scheduled": {"wk": sched, "tyre": 0.99}}

    rough = _rough_cache(bs, c, s, CHOICE, s["error"], cell)
    text = "\n".join(bs._roughness_section(c, s, CHOICE, {}, rough))
    assert "Worst over the 9 roads: 0.880 as it is" in text
    assert "on 1 roads (B 10 m/s) no stable bank" in text
    # the better per road: B and C keep the rule (0.86-0.88), D takes 0.80: the worst is the rule's 0.880
    assert "the worst over the roads: 0.880 (+0.000)" in text
    assert "| ISO D, 30 m/s | 0.880 -> 0.800 |" in text
    assert "worst 0.880 (B 30 m/s, C 30 m/s, D 30 m/s), with the better design per road 0.880 (misses it)" in text


def test_the_roughness_step_resumes_from_its_cache(bs, setting, monkeypatch):
    c, s = setting
    rough = _rough_cache(bs, c, s, CHOICE, s["error"], lambda *a: {"shipped": {}, "scheduled": {}})

    class Cache:
        def get(self, step):
            assert step == "schedule_roughness"
            return dict(rough)

        def put(self, step, data):
            raise AssertionError("nothing to compute")

    monkeypatch.setattr(bs, "road_scheduled", lambda *a: pytest.fail("recomputed a cached case"))
    assert bs.roughness_step(c, Cache(), s, CHOICE, BOUNDS, {}) == rough


# ------------------------------------------------ the filter trusting its actuator model less


def test_a_force_noise_schedule_keeps_the_old_keys_and_carries_its_margin(bs, setting):
    """Candidates without force noise keep the cache keys and design arguments they had (the cached
    results stay valid); with it, the key, the tag and the bank's arguments carry it."""
    c, s = setting
    assert bs.cand_key(0.1, 2.0, 1.25, 4, False, 3.0) == bs.cand_key(0.1, 2.0, 1.25, 4, False, 3.0, 0.0)
    assert bs.cand_key(0.1, 2.0, 1.25, 4, False, 3.0) == "False|0.1|2|1.25|4|qt3"
    assert bs.tag(CHOICE) == "0.1|2|1.25|4|qt3"
    fn = CHOICE | {"noise_scale": 1.0, "force_noise": 1.5e4}
    assert bs.tag(fn) == "0.1|1|1.25|4|qt3|fn15000"
    assert "force_noise" not in bs.rule_kwargs(c, BOUNDS, s, CHOICE, False)
    kw = bs.rule_kwargs(c, BOUNDS, s, fn, False)
    assert kw["force_noise"] == 1.5e4
    assert bs.margins(fn) == "noise x1, force noise 15000 N^2/s" and bs.margins(CHOICE) == "noise x2"
    a, b = (
        bs.bank_entry(kw, 216.75),
        bs.bank_entry(bs.rule_kwargs(c, BOUNDS, s, fn | {"force_noise": 0.0}, False), 216.75),
    )
    assert float(abs(a.By - b.By).max()) > 1e-3 * float(abs(b.By).max())
    cands = bs._candidates(s | {"force_noise": [0.0, 1e4], "more_grids": []}, (False,))
    assert {x[5] for x in cands} == {0.0, 1e4}


def test_more_grids_join_the_no_delay_choice_once(bs, setting):
    """The candidates: the main grid and each of more_grids without the delay (a candidate in two grids
    once), delay_grid's with it; the what-if keeps its own grid only."""
    c, s = setting
    main = s | {"more_grids": []}
    extra = {"noise_scale": [1.0, 2.0], "force_noise": [1e4], "bias_steps": [2]}
    both = bs._candidates(s | {"more_grids": [extra, extra]}, (False, True))
    n_main, n_delay = len(bs._candidates(main, (False,))), len(bs._candidates(main, (True,)))
    n_extra = len(bs._candidates(main | extra, (False,)))
    assert len(both) == len(set(both)) == n_main + n_extra + n_delay
    assert all(not x[-1] for x in both if x[5] > 0)  # force noise only where a no-delay grid has it
    assert bs.whatif_setting(s | {"more_grids": [extra]}, 0.01)["more_grids"] == []


def test_the_gap_rows_start_from_the_bound_without_the_force_noise(bs, setting):
    """The bound rows (1-2) are the LQG with the true noise model: no force noise; the margins row
    (3) has it, and costs comfort at an equal tyre load."""
    c, s = setting
    fn = CHOICE | {"noise_scale": 1.0, "force_noise": 1.5e4, "bias_steps": 3, "q_tyre_scale": 1.15}
    row = bs.gap_linear(c, s, BOUNDS, fn, False, 216.75)
    plain = bs.gap_linear(c, s, BOUNDS, CHOICE | {"bias_steps": 3, "q_tyre_scale": 1.15}, False, 216.75)
    assert row["tyre_target"] != plain["tyre_target"]  # another rule, another tyre ratio to match
    assert row["bound"]["wk"] < row["noise"]["wk"]
    for name, _ in bs.GAP_ROWS[1:]:
        assert row["bound"]["wk"] <= row[name]["wk"] + 1e-3, name


def test_the_force_noise_section_counts_and_compares_with_the_choice(bs, setting):
    """Synthetic select rows: the section counts the force-noise candidates, the stable and the
    eligible ones, names the best eligible against the choice, and is empty without such rows."""
    c, s = setting
    base = dict(delay=False, max_radius=0.9, stable=True, tyre=0.98, travel=0.03, saturated=0.0)
    base |= dict(rough_travel=0.09, rough_saturated=0.0, r_force=0.1, q_travel=3.0, q_tyre_scale=1.2)
    fn = dict(noise_scale=1.0, force_noise=2e4, bias_steps=2)
    ch = base | {"wk": 0.878, "noise_scale": 2.0, "bias_steps": 4}
    rows = {
        "chosen": ch,
        "a": base | fn | {"wk": 0.881},
        "b": base | fn | {"wk": 0.870, "tyre": 1.01},  # over the tyre limit
        "c": base | fn | {"max_radius": 1.01},  # unstable
    }
    text = "\n".join(bs._force_noise_section(c, s, rows, ch))
    assert "3 candidates" in text and "2 stable for every (ms, e), with the filter trusting its sensors" in text
    assert "1 eligible: 1 miss tyre" in text
    assert "design road worst Wk 0.881, tyre 0.980, against the choice's 0.878 and 0.980" in text
    assert "The most comfortable stable one: Wk 0.870 at tyre 1.010" in text
    assert bs._force_noise_section(c, s, {"chosen": ch}, ch) == []
