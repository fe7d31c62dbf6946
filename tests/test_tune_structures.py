"""Tuning beyond the five poles: the extended structure and the baselines (LQR weights,
skyhook damping) through the same configs, optimiser step and run directory."""

import copy
import json
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import qcar_jax as q
from qcar_jax import tune as T
from qcar_jax.extended import Extended
from qcar_jax.params import design_from_json, design_to_json, flat_values, from_flat

ROOT = Path(__file__).resolve().parents[1]
BASE = tomllib.loads((ROOT / "configs" / "tune.toml").read_text())
LQR_T = {"q_acc": 1.0, "q_tyre": 0.3, "q_travel": 0.3, "r_force": 0.01}


def tiny(structure=None, scheme=None, **tables) -> dict:
    d = copy.deepcopy(BASE)
    d["tuning"].update(steps=4, batch_size=3, T=1.5, validate_every=2, checkpoint_every=2)
    d["tuning"].pop("bounds")
    d["tuning"].pop("free")
    d["objective"]["t_start"] = 0.2
    d["scenarios"]["roads"] = [{"kind": "iso8608", "classes": ["C"], "speeds": [20.0]}]
    d["validation"] = {"size": 2, "seed": 3}
    if structure:
        d["tuning"]["structure"] = structure
    if scheme:
        d["tuning"]["scheme"] = scheme
        if scheme not in ("model", "lumped"):
            d.pop("poles")
    d.update(copy.deepcopy(tables))
    return d


def test_extended_config_spreads_the_roots_and_bounds_the_linear_parameters():
    cfg = T.parse_tune_config(tiny("extended", extended={"lowpass": True, "reference": True, "kappa": 0.8}))
    ex = cfg.poles
    assert isinstance(ex, Extended) and ex.lowpass and ex.reference
    np.testing.assert_allclose(np.asarray(ex.wc), [9.0, 11.0])
    np.testing.assert_allclose(np.asarray(ex.wo), 300.0 * np.linspace(0.9, 1.1, 4))
    assert float(ex.kappa) == 0.8
    b = {k: (lo, hi) for k, lo, hi in cfg.bounds}
    assert b["kappa"] == (0.0, 2.0) and b["lam_s"] == (-2.0, 2.0)
    p = T.Params.from_config(cfg)
    th0 = jnp.asarray(p.theta0())
    np.testing.assert_allclose(np.asarray(p.values(th0)), list(flat_values(ex).values()), rtol=1e-12, atol=1e-12)
    for big in (-80.0, 80.0):
        v = dict(zip(p.names, np.asarray(p.values(th0 + big)), strict=True))
        assert 0.0 <= v["kappa"] <= 2.0 and -2.0 <= v["lam_u"] <= 2.0 and v["w_lo"] > 0
    same = T.parse_tune_config(tiny("extended", extended={"spread": 0.0})).poles
    np.testing.assert_array_equal(np.asarray(same.wo), 300.0)


def test_tuned_values_stay_inside_what_the_structure_accepts_so_the_design_loads_back():
    """Log-space scalars have no upper bound in the tuner, but Extended refuses a damping ratio
    above 100 or a frequency above W_MAX: the tuner caps them there (found by the comparison:
    an extended run from slow poles wrote zo = 134.5, and its best_poles.json would not load)."""
    from qcar_jax.extended import W_MAX, Z_MAX

    cfg = T.parse_tune_config(tiny("extended", extended={"lowpass": True, "reference": True}))
    p = T.Params.from_config(cfg)
    th0 = jnp.asarray(p.theta0())
    v = dict(zip(p.names, np.asarray(p.values(th0 + 80.0)), strict=True))
    assert max(v[k] for k in v if k.rstrip("0123456789") in ("zc", "zo")) == Z_MAX
    assert max(v[k] for k in v if k.rstrip("0123456789") in ("wc", "wo", "po", "w_xi", "w_lo", "w_hi")) == W_MAX
    d = design_to_json("model", p.poles(th0 + 80.0))
    _, back = design_from_json(json.loads(json.dumps(d)))  # would raise "Extended.zo = ... out of range"
    assert float(np.max(np.asarray(back.zo))) == Z_MAX
    # inside the range the cap changes nothing; the five poles have no cap at all
    np.testing.assert_allclose(np.asarray(p.values(th0)), list(flat_values(cfg.poles).values()), rtol=1e-12)
    pp = T.Params.from_config(T.parse_tune_config(tiny()))
    big = np.asarray(pp.values(jnp.asarray(pp.theta0()) + 10.0))
    paper = np.array(list(flat_values(q.Poles.paper()).values()))
    np.testing.assert_allclose(big, paper * np.exp(10.0), rtol=1e-12)


@pytest.mark.parametrize(
    "d, match",
    [
        (
            tiny("extended", extended={"kappa": 3.0}),
            r"extended: Extended\.kappa = 3 is out of range; allowed range is \[0, 2\]",
        ),
        (tiny("extended", extended={"lowpass": "yes"}), r"extended\.lowpass = 'yes': allowed true or false"),
        (tiny("extended", extended={"wc": [1.0]}), r"extended\.wc = \[1\.0\]: must be a list of 2 numbers"),
        (tiny("extended", extended={"w_hi": -5.0}), r"Extended\.w_hi = -5 is out of range"),
        (tiny("extended", extended={"spread": 0.7}), r"extended\.spread = 0\.7: allowed range is \[0, 0\.5\)"),
        (tiny("extended", extended={"gain": 1.0}), r"extended\.gain: unknown key"),
        (tiny("roots"), r"tuning\.structure = 'roots': allowed one of poles, extended"),
        (tiny(extended={"kappa": 0.5}), r'extended: given, but tuning\.structure = "poles"'),
        (tiny(scheme="lqr"), r"tuning\.scheme: 'lqr' needs a \[lqr\] table"),
        (tiny("extended", scheme="lqr", lqr=LQR_T), r"a baseline scheme \('lqr'\) takes no structure"),
        (tiny(scheme="lqr", lqr={**LQR_T, "q_tyre": -1.0}), r"LQRWeights\.q_tyre = -1 is out of range"),
        (tiny(scheme="lqr", lqr={k: 0.0 for k in LQR_T}), r"LQRWeights: all weights are 0"),
        (
            tiny(scheme="skyhook", skyhook={"c_sky": 2000.0, "c_ground": 0.0}),
            r"tuning\.free: c_ground = 0 is tuned in log space",
        ),
        (tiny(scheme="passive"), r"tuning\.scheme = 'passive'"),
    ],
)
def test_bad_structure_configs_name_the_field(d, match):
    with pytest.raises(ValueError, match=match):
        T.parse_tune_config(d)


def test_bad_bounds_and_free_names():
    d = tiny("extended", extended={"reference": True})
    d["tuning"]["bounds"] = {"lam_s": [0.5, -0.5]}
    with pytest.raises(ValueError, match=r"tuning\.bounds\.lam_s = \[0\.5, -0\.5\]: need low < high"):
        T.parse_tune_config(d)
    d["tuning"]["bounds"] = {"lam_s": [0.5, 1.0]}
    with pytest.raises(ValueError, match=r"excludes the initial value lam_s = 0"):
        T.parse_tune_config(d)
    d = tiny("extended")
    d["tuning"]["free"] = ["wc1", "lam_s"]
    with pytest.raises(ValueError, match=r"tuning\.free: unknown parameter 'lam_s' \(allowed: wc1, wc2"):
        T.parse_tune_config(d)


def _fd(tuner, theta, batch, passive, idx, h=1e-4):
    out = []
    for i in idx:
        e = np.zeros(theta.shape[0])
        e[i] = h
        fp = float(tuner.value(theta + e, batch, passive)[0])
        fm = float(tuner.value(theta - e, batch, passive)[0])
        out.append((fp - fm) / (2 * h))
    return np.array(out)


@pytest.mark.parametrize(
    "d",
    [
        tiny(
            "extended",
            extended={
                "wc": [3.0, 6.0],
                "zc": [0.8, 1.2],
                "wo": [60.0, 80.0, 100.0, 120.0],
                "zo": [1.0, 1.5, 2.0, 2.5],
                "po": 90.0,
                "kappa": 0.7,
                "lowpass": True,
                "w_xi": 50.0,
                "reference": True,
                "lam_s": 0.6,
                "lam_u": 0.4,
            },
        ),
        tiny(scheme="lqr", lqr=LQR_T),
    ],
    ids=["extended", "lqr"],
)
def test_tuning_gradient_matches_finite_differences(d):
    d["scenarios"]["roads"] = [{"kind": "iso8608", "classes": ["B"], "speeds": [10.0]}]
    d["objective"]["stability_margin"] = 0.1  # keep the stability term inactive at these points
    cfg = T.parse_tune_config(d)
    tuner = T.Tuner(cfg)
    batch, passive = tuner.batch(0)
    theta = jnp.asarray(tuner.params.theta0())
    _, out, g = tuner.value_and_grad(theta, batch, passive)
    assert bool(np.all(np.asarray(out["costs"]["stable"]) > 0.5))
    assert bool(np.all(np.asarray(out["penalties"]["stability"]) == 0))
    idx = range(len(tuner.params.names))
    fd = _fd(tuner, np.asarray(theta), batch, passive, idx)
    g = np.asarray(g)
    scale = np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)))
    err = np.abs(g - fd) / scale
    assert np.max(err) < 2e-3, dict(zip(tuner.params.names, err, strict=True))


def test_lqr_run_writes_a_design_that_loads_back(tmp_path):
    cfg = T.parse_tune_config(tiny(scheme="lqr", lqr=LQR_T))
    res = T.run_tune(cfg, tmp_path / "run", progress=False)
    best = json.loads((tmp_path / "run" / "best_poles.json").read_text())
    scheme, w = design_from_json(best["design"])
    assert scheme == "lqr" and isinstance(w, q.LQRWeights)
    assert flat_values(w) == pytest.approx(res["best_poles"])
    header = (tmp_path / "run" / "history.csv").read_text().splitlines()[0].split(",")
    assert {"q_acc", "q_tyre", "q_travel", "r_force"} <= set(header)
    assert "Tuned parameters:   q_acc" in (tmp_path / "run" / "summary.md").read_text()


@pytest.mark.parametrize(
    "scheme, params",
    [
        ("model", q.Poles.paper()),
        ("lumped", Extended.from_poles(q.Poles.paper(), 3, lowpass=True, reference=True, lam_s=0.5)),
        ("lqg", q.LQG(q.LQRWeights.default(), q.KalmanNoise.iso8608("C", 20.0))),
        ("skyhook_semi", q.Skyhook(c_sky=2500.0, c_ground=100.0)),
    ],
)
def test_design_json_round_trip(scheme, params):
    d = json.loads(json.dumps(design_to_json(scheme, params)))
    s2, p2 = design_from_json(d)
    assert s2 == scheme and type(p2) is type(params)
    assert flat_values(p2) == pytest.approx(flat_values(params), rel=1e-15)
    rebuilt = from_flat(params, {k: jnp.asarray(v) for k, v in flat_values(params).items()})
    assert flat_values(rebuilt) == pytest.approx(flat_values(params), rel=1e-15)


def test_design_json_bad_input():
    with pytest.raises(ValueError, match=r"design: must be a table with scheme, structure and values"):
        design_from_json({"values": {}})
    with pytest.raises(ValueError, match=r"design\.scheme = 'fuzzy'"):
        design_from_json({"scheme": "fuzzy", "values": {}})
    with pytest.raises(ValueError, match=r"design\.structure = 'x': allowed one of poles, extended, baseline"):
        design_from_json({"scheme": "model", "structure": "x", "values": {}})
    with pytest.raises(ValueError, match=r"design\.values: .*structure 'poles'"):
        design_from_json({"scheme": "model", "structure": "poles", "values": {"wc": 1.0}})


def test_digital_tuning_takes_every_structure():
    """A [digital] table with the extended structure or a baseline (it was refused for all but the
    chapter's poles) is accepted and carried by the config (the digital tuning gradient itself:
    tests/test_controllers.py, FixedOrder from an accelerometer)."""
    for d in (
        tiny("extended", digital={"rate_hz": 1000.0, "actuator_hz": 20.0}),
        tiny(scheme="lqr", lqr=dict(LQR_T), digital={"rate_hz": 1000.0}),
    ):
        cfg = T.parse_tune_config(d)
        assert cfg.digital is not None and cfg.digital.Ts == pytest.approx(1e-3)
