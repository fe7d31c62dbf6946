"""No recompilation across calls that differ only in values (poles, roads, cars) of the same shape.

A user sweeping poles or tuning calls the same jitted functions thousands of
times; a retrace per call would cost a compile (seconds) each time. These tests
count the entries of each jit cache: a retrace adds one and fails the test.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qcar_jax as q
from qcar_jax import evaluate
from qcar_jax.simulate import _simulate_controller as _simulate  # the jitted rollout simulate() calls
from qcar_jax.tune import Tuner, parse_tune_config

ROOT = Path(__file__).resolve().parents[1]


def _grows(fn, calls) -> int:
    """How many cache entries ``calls`` (a list of thunks) add to jitted ``fn``."""
    calls[0]()
    before = fn._cache_size()
    for c in calls[1:]:
        c()
    return fn._cache_size() - before


def test_simulate_no_retrace_across_poles_cars_roads():
    car, poles = q.QuarterCar.paper(), q.Poles.paper()
    keys = jax.random.split(jax.random.PRNGKey(0), 3)

    def run(c, p, r, scheme="model"):
        return lambda: jax.block_until_ready(q.simulate(c, p, r, scheme=scheme, T=0.2, nominal=car).zs)

    calls = [
        run(car, poles, q.roads.iso8608(keys[0], "C", 20.0, 0.2)),
        run(car.replace(ms=250.0, kt=2.0e5), poles, q.roads.iso8608(keys[1], "C", 20.0, 0.2)),
        run(car, poles.replace(wc=4.0, zo=3.0, po=80.0), q.roads.iso8608(keys[2], "D", 10.0, 0.2)),
        run(car.replace(cs=900.0), q.Poles(5.0, 0.8, 100.0, 5.0, 60.0), q.roads.iso8608(keys[0], "B", 30.0, 0.2)),
    ]
    assert _grows(_simulate, calls) == 0
    # Sanity of the counter itself: a new static setting (another scheme) does add an entry.
    assert _grows(_simulate, [calls[0], run(car, poles, q.roads.iso8608(keys[0], "C", 20.0, 0.2), "lumped")]) == 1


def test_paper_road_scale_is_a_value_not_a_static():
    car, poles = q.QuarterCar.paper(), q.Poles.paper()
    calls = [
        (lambda s=s: jax.block_until_ready(q.simulate(car, poles, q.roads.paper(s), scheme="lumped", T=0.2).u))
        for s in (1.0, 0.5, 2.0)
    ]
    assert _grows(_simulate, calls) == 0


def _small_tune_dict() -> dict:
    d = tomllib.loads((ROOT / "configs" / "tune.toml").read_text())
    d["tuning"].update(steps=2, batch_size=3, T=0.5, validate_every=1, checkpoint_every=1)
    d["objective"]["t_start"] = 0.1
    d["validation"] = {"size": 2, "seed": 3}
    return d


@pytest.fixture(scope="module")
def tuner():
    return Tuner(parse_tune_config(_small_tune_dict()))


def test_an_equal_config_gets_the_tuner_built_before_and_a_changed_one_a_new_one():
    """Tuner.for_config (what run_tune uses): a run repeated or resumed in one process
    reuses the compiled programs; any changed setting, the start included, builds afresh."""
    d = _small_tune_dict()
    a = Tuner.for_config(parse_tune_config(copy.deepcopy(d)))
    assert Tuner.for_config(parse_tune_config(copy.deepcopy(d))) is a  # parsed again: equal, not the same object
    changed = []
    for edit in (
        lambda e: e["tuning"].update(seed=e["tuning"]["seed"] + 1),
        lambda e: e["poles"].update(wc=e["poles"]["wc"] * 1.01),
        lambda e: e["objective"].update(t_start=0.15),
    ):
        e = copy.deepcopy(d)
        edit(e)
        changed.append(Tuner.for_config(parse_tune_config(e)))
    assert all(t is not a for t in changed) and len({id(t) for t in changed}) == 3
    assert Tuner.for_config(parse_tune_config(copy.deepcopy(d)), checkpoint=False) is not a
    assert len(Tuner._built) <= Tuner.KEEP  # only the last few are kept alive


def test_tuning_step_no_retrace_across_batches_and_poles(tuner):
    theta0 = jnp.asarray(tuner.params.theta0())
    rng = np.random.default_rng(0)
    batches = [tuner.batch(k) for k in range(3)]

    def step(theta, bp):
        def f():
            loss, out, g = tuner.value_and_grad(theta, *bp)
            jax.block_until_ready(g)

        return f

    thetas = [theta0, theta0 + 0.1 * rng.standard_normal(theta0.shape), theta0 - 0.2]
    calls = [step(th, bp) for th, bp in zip(thetas, batches, strict=True)]
    assert _grows(tuner._value_and_grad, calls) == 0
    vcalls = [
        lambda th=th, bp=bp: jax.block_until_ready(tuner.value(th, *bp)[0])
        for th, bp in zip(thetas, batches, strict=True)
    ]
    assert _grows(tuner._value, vcalls) == 0


def test_batch_objective_no_retrace_across_poles(tuner):
    batch, passive = tuner.batch(0)
    cfg = tuner.cfg

    def call(p):
        return lambda: jax.block_until_ready(
            evaluate.batch_objective(p, batch, cfg.nominal, passive, scheme=cfg.scheme, objective=cfg.objective)[
                "total"
            ]
        )

    calls = [call(q.Poles.paper()), call(q.Poles(4.0, 0.7, 80.0, 3.0, 80.0)), call(q.Poles(6.0, 1.1, 500.0, 9.0, 40.0))]
    assert _grows(evaluate._objective, calls) == 0
