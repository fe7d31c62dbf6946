"""qcar_jax.bench.solvers on a tiny case: the harness runs, and its accuracy matching is honest.

Honest means: the tolerance ``match_tolerance`` picks for a baseline really
reaches the target (0.1 % of peak u and of peak zs after t = 0.05 s), checked
against the independent reference of tests/reference.py (exact-arithmetic
coordinates, its own code), not only against the harness's own tight
reference; and a tolerance that is too loose is reported as not meeting it.
No timing assertions (the machine is shared).

The two references differ slightly: the harness integrates qcar_jax's loop
matrix, built in floating point in original coordinates, while
tests/reference.py builds its matrix in exact arithmetic; its docstring puts
that rounding floor at ~5e-5 of peak zs. So the bound against
tests/reference.py is TARGET + 2 * gap, gap being the measured distance
between the two references (itself asserted << TARGET): by the triangle
inequality, err_indep <= err_ref * max|ref| / max|indep| + gap
<= TARGET (1 + gap) + gap <= TARGET + 2 gap.
"""

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from reference import PAPER_KNOTS, PAPER_POLES, TABLE1_CAR, paper_road, reference_simulate

import qcar_jax as q
from qcar_jax.bench import solvers as S

T = 1.0  # short horizon (before the first knot at 3.5 s): keeps the file well under a minute
SCHEME = "model"
LADDER = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)


def _rel_err(x, x_ref, t):
    late = t >= S.T_SKIP - 1e-12
    return float(np.max(np.abs(np.asarray(x)[late] - x_ref[late])) / np.max(np.abs(x_ref[late])))


@pytest.fixture(scope="module")
def refs():
    ref = S.reference(SCHEME, T)
    indep = reference_simulate(
        dict(TABLE1_CAR),
        dict(PAPER_POLES),
        paper_road,
        scheme=SCHEME,
        T=T,
        t_eval=ref.t,
        knots=PAPER_KNOTS,
        rtol=1e-10,
    )
    gap = {name: _rel_err(getattr(ref, name), indep[name], ref.t) for name in ("u", "zs")}
    return ref, indep, gap


def test_numpy_paper_road_equals_jax_road():
    assert S.KNOTS == q.roads.paper().knots
    t = np.concatenate([np.linspace(0.0, 15.0, 15001), np.array(PAPER_KNOTS), np.nextafter(PAPER_KNOTS, 0.0)])
    jax_road = [np.asarray(v) for v in q.roads.paper(1.3).evaluate(jnp.asarray(t))]
    for a, b in zip(S.paper_road_np(t, 1.3), jax_road, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    scalar = np.array([S._paper_zr_scalar(float(v)) for v in t])
    np.testing.assert_allclose(scalar, np.asarray(q.roads.paper().evaluate(jnp.asarray(t))[0]), rtol=0, atol=1e-15)


def test_tight_reference_agrees_with_independent_reference(refs):
    ref, indep, gap = refs
    assert np.array_equal(ref.t, indep["t"])
    # << TARGET: measured ~9e-6 (u) and ~7e-5 (zs), the float rounding of the loop matrix
    assert gap["u"] <= 1e-4 and gap["zs"] <= 2e-4, gap
    # its own tolerance error is far smaller still: rtol 1e-8 vs 1e-10
    eu, ez = S.errors(S.reference(SCHEME, T, 1e-8), ref)
    assert eu <= 1e-5 and ez <= 1e-5


RUNNERS = {
    "scipy Radau": lambda r, **k: S.run_scipy("Radau", r, scheme=SCHEME, T=T, **k),
    "scipy LSODA": lambda r, **k: S.run_scipy("LSODA", r, scheme=SCHEME, T=T, **k),
    "python-control Radau (exact road)": lambda r, **k: S.run_control(
        r, "Radau", scheme=SCHEME, T=T, road="exact", **k
    ),
    "diffrax Kvaerno5": lambda r, **k: S.run_diffrax(r, scheme=SCHEME, T=T, **k),
}


@pytest.mark.parametrize("name", list(RUNNERS))
def test_matched_tolerance_really_reaches_the_target(refs, name):
    ref, indep, gap = refs
    m = S.match_tolerance(RUNNERS[name], ref, LADDER)
    assert m["met"] and m["rtol"] in LADDER, m["tried"]
    run = m["run"]
    assert run.rtol == m["rtol"] and run.ok and run.t.shape == ref.t.shape
    assert all(w > 0 for w in run.wall_s)
    # the reported errors, recomputed here against the harness's reference ...
    own = {name_: _rel_err(getattr(run, name_), getattr(ref, name_), ref.t) for name_ in ("u", "zs")}
    assert math.isclose(own["u"], m["err_u"], rel_tol=1e-12) and math.isclose(own["zs"], m["err_zs"], rel_tol=1e-12)
    assert own["u"] <= S.TARGET and own["zs"] <= S.TARGET
    # ... and against the independent one
    for x in ("u", "zs"):
        err = _rel_err(getattr(run, x), indep[x], ref.t)
        assert err <= S.TARGET + 2 * gap[x], (name, x, err, gap)
    # the loosest: the ladder brackets it, and the rung above was tried and missed
    i = LADDER.index(m["rtol"])
    assert i > 0, m["tried"]
    prev = [tr for tr in m["tried"] if tr[0] == LADDER[i - 1]]
    assert prev and max(prev[0][1], prev[0][2]) > S.TARGET
    # confirmed: the next tighter rung was run and met the target too
    nxt = [tr for tr in m["tried"] if tr[0] == LADDER[i + 1]]
    assert nxt and max(nxt[0][1], nxt[0][2]) <= S.TARGET


def test_loose_tolerance_is_reported_as_not_met(refs):
    ref = refs[0]
    m = S.match_tolerance(RUNNERS["scipy Radau"], ref, ladder=(1e-2,))
    assert not m["met"] and m["rtol"] is None
    assert max(m["err_u"], m["err_zs"]) > S.TARGET
    assert len(m["tried"]) == 1 and m["note"]


def test_sampled_road_input_plateaus_and_is_not_met():
    # python-control interpolates the 1 ms road samples linearly: the loop sees a
    # piecewise-linear road, and u differs from the smooth road's by ~2 % at any rtol.
    T_s = 0.3
    ref = S.reference(SCHEME, T_s, 1e-9)
    m = S.match_tolerance(
        lambda r: S.run_control(r, "LSODA", scheme=SCHEME, T=T_s, road="sampled"), ref, ladder=(1e-4, 1e-5, 1e-6)
    )
    assert not m["met"] and m["rtol"] is None and "plateau" in m["note"], m
    # the plateau is the road, not the harness: qcar_jax on the same piecewise-linear road agrees
    road = q.roads.from_samples(jnp.asarray(ref.t), jnp.asarray(S.paper_road_np(ref.t)[0]), interp="linear")
    tr = q.simulate(q.QuarterCar.paper(), q.Poles.paper(), road, scheme=SCHEME, T=T_s)
    assert _rel_err(m["run"].u, np.asarray(tr.u), ref.t) <= 1e-4


def test_qcar_batch_run(refs):
    ref = refs[0]
    run = S.run_qcar(SCHEME, T, repeats=1, batch=2)
    assert run.ok and run.compile_s > 0 and len(run.wall_s) == 1
    eu, ez = S.errors(run, ref)
    assert eu <= 1e-4 and ez <= 2e-4  # the first of the batch is the paper road itself


def test_solver_comparison_rows_and_table(refs):
    rows = S.solver_comparison(
        T=T,
        schemes=(SCHEME,),
        repeats=1,
        batch=1,
        ladder=(1e-5,),
        control_methods=(),
        sampled_control=(),
        log=lambda msg: None,
    )
    json.dumps(rows)  # JSON-able, for the benchmark harness
    methods = [r["method"] for r in rows]
    assert methods == ["qcar_jax", "scipy Radau", "scipy LSODA", "diffrax Kvaerno5"]
    qc = rows[0]
    assert qc["rtol"] is None and qc["met"] and qc["speedup_vs_qcar"] == 1.0 and qc["compile_s"] > 0
    for r in rows[1:]:
        assert r["met"] == (r["rtol"] is not None)
        if r["met"]:
            assert r["err_u"] <= S.TARGET and r["err_zs"] <= S.TARGET
            assert r["speedup_vs_qcar"] == pytest.approx(r["median_s"] / qc["median_s"])
    assert rows[-1]["compile_s"] > 0 and rows[-1]["steps"] > 0
    lines = S.render_solver_table(rows)
    assert lines[0].startswith("## ") and sum(line.startswith(f"| {SCHEME} |") for line in lines) == len(rows)
