"""Gradient vs derivative-free tuning benchmark (qcar_jax.bench.dfo), quick mode."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax.bench import dfo
from qcar_jax.evaluate import batch_objective
from qcar_jax.tune import POLE_NAMES


@pytest.fixture(scope="module")
def result():
    return dfo.dfo_comparison(quick=True, seed=0)


@pytest.fixture(scope="module")
def prob(result):
    return dfo.make_problem(quick=True, seed=0)  # cached: the one the comparison used


def test_quick_comparison_finite_traces(result, tmp_path):
    assert [r["method"] for r in result["summary"]] == list(dfo.METHODS)
    for m in dfo.METHODS:
        run = result["runs"][m]
        tr = run["trace"]
        assert len(tr["rollouts"]) >= 2
        assert len({len(v) for v in tr.values()}) == 1
        assert np.all(np.diff(tr["rollouts"]) > 0)
        assert np.all(np.diff(tr["wall_s"]) >= 0)
        assert np.all(np.isfinite(tr["train"])) and np.all(np.isfinite(tr["val"]))
        assert np.all(np.diff(tr["train"]) <= 0)  # the incumbent only improves on the training batch
        assert tr["val"][0] == pytest.approx(result["start_val"])  # every method starts at the start poles
        assert math.isfinite(run["final_val"]) and run["final_val"] == tr["val"][-1]
    for key in ("val", "train"):
        assert result["targets"][key]["gradient final"] == result["runs"]["gradient"][f"final_{key}"]
    assert result["grad_cost_ratio"] > 0
    assert set(result["noise"]) == {"start", *dfo.METHODS}
    assert all(math.isfinite(v) and v >= 0 for v in result["noise"].values())
    lines = dfo.render_dfo_table(result)
    assert sum(line.startswith("| ") for line in lines) == 2 * (1 + len(dfo.METHODS))
    for m in dfo.METHODS:
        assert any(dfo.LABELS[m] in line for line in lines)
    png = dfo.plot_dfo(result, tmp_path / "fig" / "dfo.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in png.parent.iterdir()) == ["dfo.png"]  # no temporary file left


def test_rollout_counts(result, prob):
    B = prob.batch_size
    assert B == 3
    for m in dfo.METHODS:
        run = result["runs"][m]
        assert run["rollouts"] == run["evals"] * B == run["trace"]["rollouts"][-1]
        assert run["evals"] == run["value_evals"] + run["grad_evals"]
        assert len(run["evaluated_poles"]) == len(run["evaluated_train"]) == run["evals"]
        if m != "gradient":
            assert run["grad_evals"] == 0
            assert run["rollouts"] <= run["budget_rollouts"]
    nm = result["runs"]["nelder_mead"]
    assert nm["rollouts"] == nm["nfev"] * B
    assert nm["nfev"] == nm["maxfev"] == prob.budgets["nelder_mead"] // B
    g = result["runs"]["gradient"]
    steps = prob.cfg.steps
    assert g["grad_evals"] == steps
    assert g["value_evals"] == steps  # one trial evaluation per step (no non-finite gradient here)
    assert g["rollouts"] == 2 * steps * B
    row = next(r for r in result["summary"] if r["method"] == "gradient")
    assert row["value_equiv_rollouts"] == pytest.approx(steps * B * (1 + result["grad_cost_ratio"]))
    cma = result["runs"]["cma_es"]
    assert cma["evals"] == 1 + cma["generations"] * cma["popsize"]
    assert result["runs"]["random_search"]["rollouts"] == prob.budgets["random_search"]


def test_every_evaluated_pole_set_inside_the_bounds(result, prob):
    bounds = {k: (lo, hi) for k, lo, hi in prob.cfg.bounds}
    assert set(bounds) == set(POLE_NAMES)
    lo = np.array([bounds[k][0] for k in POLE_NAMES])
    hi = np.array([bounds[k][1] for k in POLE_NAMES])
    for m in dfo.METHODS:
        p = np.asarray(result["runs"][m]["evaluated_poles"])
        assert p.shape[1] == len(POLE_NAMES)
        assert np.all(p >= lo * (1 - 1e-12)) and np.all(p <= hi * (1 + 1e-12)), m
    # random search spreads over the box (not only near the start)
    rs = np.log(np.asarray(result["runs"]["random_search"]["evaluated_poles"])[1:])
    frac = (rs - np.log(lo)) / (np.log(hi) - np.log(lo))
    assert frac.min() < 0.3 and frac.max() > 0.7


def test_objective_is_the_projects(result, prob):
    """The function the methods minimise is the project's objective of the poles of theta.

    Compared at the same theta, both sides computing the poles inside jit: the objective
    carries rounding noise (result["noise"]; one ulp of wo moves it by ~1e-6 relative), so
    poles one ulp apart (the map evaluated eagerly instead of jitted) would already differ
    by more than the 1e-10 asked here.
    """
    cfg = prob.cfg

    @jax.jit
    def project_objective(theta):
        out = batch_objective(
            prob.params.poles(theta), prob.batch, cfg.nominal, prob.passive, scheme=cfg.scheme, objective=cfg.objective
        )
        return jnp.mean(out["total"])

    assert cfg.m == 4  # batch_objective's default
    rng = np.random.default_rng(3)
    theta = prob.theta0 + rng.normal(0.0, 0.5, size=5)
    rec = dfo._Recorder(prob, "check", None)
    v_rec, _ = rec.value(theta)
    assert v_rec == float(prob.tuner.value(jnp.asarray(theta), prob.batch, prob.passive)[0])
    assert v_rec == pytest.approx(float(project_objective(jnp.asarray(theta))), rel=1e-10)
    # a recorded evaluation of a method is that function at its theta, and its poles are the project's map
    nm = result["runs"]["nelder_mead"]
    i = int(np.argmin(nm["evaluated_train"]))
    th = nm["best_theta"]
    assert nm["evaluated_train"][i] == nm["final_train"]
    assert nm["evaluated_train"][i] == pytest.approx(float(project_objective(jnp.asarray(th))), rel=1e-10)
    p = prob.params.poles(jnp.asarray(th))
    np.testing.assert_allclose(nm["evaluated_poles"][i], [float(getattr(p, k)) for k in POLE_NAMES], rtol=1e-15)


def test_same_seed_same_result(result, prob):
    again = dfo.dfo_comparison(quick=True, seed=0)
    for m in dfo.METHODS:
        a, b = result["runs"][m], again["runs"][m]
        for k in ("rollouts", "evals", "train", "val"):
            assert a["trace"][k] == b["trace"][k], (m, k)
        np.testing.assert_array_equal(a["evaluated_poles"], b["evaluated_poles"])
        np.testing.assert_array_equal(a["evaluated_train"], b["evaluated_train"])
    other = dfo.run_random_search(prob, seed=1)
    assert not np.array_equal(other["evaluated_poles"][1:], result["runs"]["random_search"]["evaluated_poles"][1:])
    other_cma = dfo.run_cma_es(prob, seed=1)
    assert not np.array_equal(other_cma["evaluated_poles"][1:], result["runs"]["cma_es"]["evaluated_poles"][1:])


def test_cli_quick(result, tmp_path, capsys):
    assert dfo.main(["--quick", "--out", str(tmp_path)]) == 0
    assert {p.name for p in tmp_path.iterdir()} == {"dfo.json", "dfo.md", "dfo_comparison.png"}
    assert "Nelder-Mead" in (tmp_path / "dfo.md").read_text()
    assert "| method |" in capsys.readouterr().out
