"""Tuning: config validation, the gradient it follows, rejection of bad steps, resume."""

import copy
import csv
import dataclasses
import json
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import qcar_jax as q
from qcar_jax import tune as T
from qcar_jax.cli import main

ROOT = Path(__file__).resolve().parents[1]
BASE = tomllib.loads((ROOT / "configs" / "tune.toml").read_text())


def tiny(**over) -> dict:
    """configs/tune.toml shrunk to seconds: 1.5 s horizon, 3 scenarios, 4 steps."""
    d = copy.deepcopy(BASE)
    d["tuning"].update(steps=4, batch_size=3, T=1.5, validate_every=2, checkpoint_every=2)
    d["objective"]["t_start"] = 0.2
    d["scenarios"]["roads"] = [
        {"kind": "iso8608", "classes": ["C"], "speeds": [20.0]},
        {"kind": "bump", "heights": [0.03, -0.03], "lengths": [0.2]},
    ]
    d["validation"] = {"size": 2, "seed": 3}
    for k, v in over.items():
        table, key = k.split(".")
        d[table][key] = v
    return d


# ---------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["tuning"].update(stepz=3), r"tuning\.stepz: unknown key"),
        (lambda d: d.update(extra={}), r"config\.extra: unknown key"),
        (lambda d: d["objective"]["weights"].update(wk_rms_acc=-1.0), r"objective\.weights\.wk_rms_acc"),
        (
            lambda d: d["objective"].update(weights={"rms_acc": 0.0}),
            r"objective\.weights = \{.rms_acc.: 0\.0\}: at least one weight must be positive",
        ),
        (lambda d: d["objective"]["weights"].update(comfort=1.0), r"objective\.weights\.comfort: unknown cost"),
        (lambda d: d["objective"].update(force_limit=-5.0), r"force_limit"),
        (lambda d: d["objective"].update(penalty_force=-1.0), r"objective\.penalty_force"),
        (lambda d: d["objective"].update(rattle_space=0.0), r"rattle_space"),
        (lambda d: d["scenarios"].update(roads=[]), r"scenarios\.roads: must be a non-empty list"),
        (lambda d: d["scenarios"]["roads"][1].update(classes=["Z"]), r"scenarios\.roads\[1\]\.classes\[0\]"),
        (lambda d: d["tuning"].update(bounds={"wc": [20.0, 40.0]}), r"tuning\.bounds\.wc.*excludes the initial"),
        (lambda d: d["tuning"].update(free=["wq"]), r"tuning\.free: unknown parameter"),
        (lambda d: d["tuning"].update(scheme="passive"), r"tuning\.scheme"),
        (lambda d: d["optimizer"].update(name="newton"), r"optimizer\.name"),
        (lambda d: d["optimizer"].update(learning_rate=0.0), r"optimizer\.learning_rate"),
        (
            lambda d: d["scenarios"].update(perturb={"ms": {"dist": "normal", "mean": 216.0, "std": 30.0}}),
            r"perturb\.ms",
        ),
        (lambda d: d["scenarios"].update(perturb={"mass": {"dist": "uniform", "low": 1, "high": 2}}), r"perturb\.mass"),
        (
            lambda d: d["scenarios"].update(perturb={"ms": {"dist": "uniform", "low": 300, "high": 200}}),
            r"perturb\.ms\.high",
        ),
    ],
)
def test_bad_config_names_the_key(edit, match):
    d = copy.deepcopy(BASE)
    edit(d)
    with pytest.raises(ValueError, match=match):
        T.parse_tune_config(d)


def test_cli_bad_config_exits_2_and_writes_nothing(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    text = (ROOT / "configs" / "tune.toml").read_text().replace("wk_rms_acc = 1.0", "wk_rms_acc = -1.0")
    cfg.write_text(text)
    out = tmp_path / "run"
    assert main(["tune", "--config", str(cfg), "--out", str(out)]) == 2
    assert "objective.weights.wk_rms_acc" in capsys.readouterr().err
    assert not out.exists()


def test_shipped_configs_parse():
    for name in ("tune.toml", "tune_robust.toml"):
        cfg = T.load_tune_config(ROOT / "configs" / name)
        assert cfg.steps > 0 and cfg.scenarios.roads


# ---------------------------------------------------------------------------
# Parameterisation


def test_log_space_parameters_round_trip_and_respect_bounds_and_frozen_poles():
    d = tiny()
    d["tuning"]["free"] = ["wc", "wo", "po"]
    cfg = T.parse_tune_config(d)
    p = T.Params.from_config(cfg)
    th0 = p.theta0()
    P0 = p.poles(jnp.asarray(th0))
    for k in T.POLE_NAMES:
        assert float(getattr(P0, k)) == pytest.approx(float(getattr(cfg.poles, k)), rel=1e-12)
    bounds = {k: (lo, hi) for k, lo, hi in cfg.bounds}
    for big in (-60.0, 60.0):
        P = p.poles(jnp.asarray(th0 + big))
        for k in ("wc", "wo", "po"):
            lo, hi = bounds[k]
            assert lo <= float(getattr(P, k)) <= hi
        for k in ("zc", "zo"):  # frozen
            assert float(getattr(P, k)) == float(getattr(cfg.poles, k))


# ---------------------------------------------------------------------------
# The tuning gradient against finite differences


def _fd_check(tuner, theta, batch, passive):
    """Central differences in theta at steps 0.08, 0.04, 0.02, 0.01, Richardson-extrapolated;
    the converged pair is chosen by the convergence study (as in test_grad.py)."""
    _, out, g = tuner.value_and_grad(theta, batch, passive)
    g = np.asarray(g)
    assert np.all(np.isfinite(g))
    stable = bool(np.all(np.asarray(out["costs"]["stable"]) > 0.5))
    # Where the stability penalty is active its gradient is that of the spectral
    # abscissa, which is not Lipschitz where the rightmost eigenvalue is (nearly)
    # repeated - as the chapter's design roots are - so neither autodiff nor finite
    # differences are meaningful there; the abscissa's derivative is tested at simple
    # eigenvalues in test_stability.py.
    inactive = bool(np.all(np.asarray(out["penalties"]["stability"]) == 0))
    if not (stable and inactive):
        return g, None
    steps = (8e-2, 4e-2, 2e-2, 1e-2)
    errs = []
    for i in range(5):
        D = []
        for h in steps:
            e = np.zeros(5)
            e[i] = h
            fp = float(tuner.value(theta + e, batch, passive)[0])
            fm = float(tuner.value(theta - e, batch, passive)[0])
            D.append((fp - fm) / (2 * h))
        R = [(4 * D[k + 1] - D[k]) / 3 for k in range(3)]
        k = int(np.argmin([abs(R[k] - R[k + 1]) for k in range(2)]))
        scale = max(abs(g[i]), 1e-3 * np.max(np.abs(g)))
        errs.append(abs(R[k + 1] - g[i]) / scale)
    return g, errs


def test_tuning_gradient_matches_finite_differences_at_paper_and_random_poles():
    d = tiny()
    d["scenarios"]["perturb"] = {"ms": {"dist": "uniform", "low": 214.0, "high": 219.0}}
    cfg = T.parse_tune_config(d)
    tuner = T.Tuner(cfg)
    batch, passive = tuner.batch(0)
    box = {"wc": (2, 40), "zc": (0.3, 2), "wo": (30, 1000), "zo": (0.7, 30), "po": (30, 1000)}
    rng = np.random.default_rng(0)
    candidates = [q.Poles.paper()]
    while len(candidates) < 12:
        candidates.append(q.Poles(**{k: float(np.exp(rng.uniform(np.log(a), np.log(b)))) for k, (a, b) in box.items()}))
    checked = 0
    for P in candidates:
        # theta of these poles under the same bounds (all poles free: one Tuner serves all)
        init = tuple(float(getattr(P, k)) for k in T.POLE_NAMES)
        theta = jnp.asarray(dataclasses.replace(tuner.params, init=init).theta0())
        assert tuner.params.poles(theta).wc == pytest.approx(float(P.wc))
        g, errs = _fd_check(tuner, theta, batch, passive)
        if errs is None:
            continue  # diverging, or stability term active: the gradient must still be finite (checked above)
        assert max(errs) <= 1e-3, (P, errs)
        checked += 1
        if checked == 4:
            break
    assert checked == 4


# ---------------------------------------------------------------------------
# Running, rejecting, resuming


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_rejected_steps_are_reported_and_not_applied(tmp_path, monkeypatch):
    cfg = T.parse_tune_config(tiny(**{"tuning.steps": 3}))
    orig = T.Tuner.value_and_grad

    def poisoned(self, theta, batch, passive):
        loss, out, g = orig(self, theta, batch, passive)
        return loss, out, g * jnp.nan  # every step's gradient is non-finite

    monkeypatch.setattr(T.Tuner, "value_and_grad", poisoned)
    r = T.run_tune(cfg, tmp_path / "run", progress=False, report=False)
    rows = _rows(tmp_path / "run" / "history.csv")
    assert [x["accepted"] for x in rows] == ["0", "0", "0"]
    assert all(x["reason"] == "non-finite" for x in rows)
    assert r["rejected"]["non-finite"] == 3
    assert r["best_poles"] == pytest.approx({k: float(getattr(cfg.poles, k)) for k in T.POLE_NAMES})
    assert [float(x["step_scale"]) for x in rows] == [1.0, 0.5, 0.25]


def test_a_step_that_destabilises_the_batch_is_rejected(tmp_path):
    # A huge plain-SGD step in log space: the trial poles diverge and are refused.
    d = tiny(**{"tuning.steps": 2})
    d["optimizer"] = {"name": "sgd", "learning_rate": 300.0, "clip_norm": 0.0}
    d["tuning"].pop("bounds")
    cfg = T.parse_tune_config(d)
    T.run_tune(cfg, tmp_path / "run", progress=False, report=False)
    rows = _rows(tmp_path / "run" / "history.csv")
    assert rows[0]["accepted"] == "0" and rows[0]["reason"] in ("unstable", "non-finite")
    assert float(rows[1]["wc"]) == float(rows[0]["wc"])  # not applied


def test_resume_after_a_kill_ends_exactly_like_an_uninterrupted_run(tmp_path):
    cfg = T.parse_tune_config(tiny())
    full = T.run_tune(cfg, tmp_path / "full", progress=False, report=False)
    with pytest.raises(T.Interrupted):
        T.run_tune(cfg, tmp_path / "killed", progress=False, report=False, stop_after=3)
    # the kill came after step 3; the last checkpoint is at step 2
    with pytest.raises(ValueError, match="holds an earlier `qcar-jax tune` run"):
        T.run_tune(cfg, tmp_path / "killed", progress=False, report=False)
    resumed = T.run_tune(cfg, tmp_path / "killed", resume=True, progress=False, report=False)
    assert resumed["best_poles"] == full["best_poles"]  # bit for bit
    assert resumed["best_val_loss"] == full["best_val_loss"]
    a, b = _rows(tmp_path / "full" / "history.csv"), _rows(tmp_path / "killed" / "history.csv")
    drop = lambda r: {k: v for k, v in r.items() if k != "step_time_s"}  # noqa: E731
    assert [drop(r) for r in a] == [drop(r) for r in b]
    assert json.loads((tmp_path / "killed" / "best_poles.json").read_text())["poles"] == full["best_poles"]


def test_resume_refuses_a_different_config(tmp_path):
    cfg = T.parse_tune_config(tiny())
    with pytest.raises(T.Interrupted):
        T.run_tune(cfg, tmp_path / "run", progress=False, report=False, stop_after=2)
    other = T.parse_tune_config(tiny(**{"tuning.seed": 5}))
    with pytest.raises(ValueError, match="different config"):
        T.run_tune(other, tmp_path / "run", resume=True, progress=False, report=False)


def test_cli_tune_writes_the_run_directory_and_plots(tmp_path, capsys):
    out = tmp_path / "run"
    sets = [
        "tuning.steps=2",
        "tuning.batch_size=2",
        "tuning.T=1.5",
        "tuning.validate_every=1",
        'scenarios.roads=[{kind = "bump", heights = [0.03], lengths = [0.2]}, {kind = "paper"}]',
        "validation.size=2",
        "objective.t_start=0.2",
    ]
    argv = ["tune", "--config", str(ROOT / "configs" / "tune.toml"), "--out", str(out), "--quiet"]
    for s_ in sets:
        argv += ["--set", s_]
    assert main(argv) == 0
    for name in ("config.json", "history.csv", "best_poles.json", "checkpoint.npz", "summary.md", "summary.json"):
        assert (out / name).is_file(), name
    for name in ("loss.png", "terms.png", "responses.png", "comfort_vs_road_holding.png"):
        assert (out / name).stat().st_size > 10_000, name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["config"]["tuning"]["steps"] == 2 and "versions" in cfg["provenance"]
    rows = _rows(out / "history.csv")
    assert len(rows) == 2 and {"loss", "grad_norm", "ratio_wk_rms_acc", "pen_stability", "wc", "po"} <= set(rows[0])
    best = json.loads((out / "best_poles.json").read_text())
    assert set(best["poles"]) == set(T.POLE_NAMES)
    assert "Tuning result" in capsys.readouterr().out
    # A second run into the same directory without --resume is refused (exit 2), nothing changes.
    before = (out / "history.csv").read_text()
    assert main(argv) == 2
    assert (out / "history.csv").read_text() == before


def test_cli_set_rejects_unknown_keys(tmp_path, capsys):
    argv = [
        "tune",
        "--config",
        str(ROOT / "configs" / "tune.toml"),
        "--out",
        str(tmp_path / "r"),
        "--set",
        "tuning.stepz=2",
    ]
    assert main(argv) == 2
    assert "tuning.stepz" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_diverging_scenarios_give_a_finite_penalty_and_a_gradient_towards_stability():
    """The paper's poles on bodies 10-80 % heavier than the controller assumes diverge:
    the loss is the divergence penalty plus the stability term, never NaN, and the
    gradient (finite) lowers the spectral abscissa."""
    d = tiny()
    d["scenarios"]["perturb"] = {"ms": {"dist": "uniform", "low": 240.0, "high": 390.0}}
    cfg = T.parse_tune_config(d)
    tu = T.Tuner(cfg)
    batch, passive = tu.batch(0)
    theta = jnp.asarray(tu.params.theta0())
    loss, out, g = tu.value_and_grad(theta, batch, passive)
    assert np.all(np.asarray(out["costs"]["stable"]) == 0.0)
    g = np.asarray(g)
    assert np.isfinite(float(loss)) and np.all(np.isfinite(g)) and np.any(g != 0)
    alpha = np.asarray(out["alpha"])
    sigma = np.asarray(out["sigma"])  # the penalty's measure (objective.stability_measure)
    want = cfg.objective.divergence_penalty + cfg.objective.stability_weight * np.mean(
        np.asarray(q.objective.stability_penalty(jnp.asarray(sigma), cfg.objective.stability_margin))
    )
    assert float(loss) == pytest.approx(want, rel=1e-12)
    # a small step against the gradient lowers the largest abscissa
    _, out2, _ = tu.value_and_grad(theta - 1e-3 * g / np.linalg.norm(g), batch, passive)
    assert np.mean(np.asarray(out2["alpha"])) < np.mean(alpha)


def test_tuning_from_the_paper_poles_reaches_poles_stable_from_150_to_400_kg(tmp_path):
    """configs/tune_robust.toml, shrunk: the paper's poles are unstable for almost every
    mass in 150-400 kg; the stability term must lead the tuner to poles stable for all."""
    d = tomllib.loads((ROOT / "configs" / "tune_robust.toml").read_text())
    d["tuning"].update(steps=50, batch_size=6, T=2.0, validate_every=10, checkpoint_every=50)
    d["objective"]["t_start"] = 0.2
    d["scenarios"]["roads"] = [
        {"kind": "iso8608", "classes": ["C"], "speeds": [20.0]},
        {"kind": "bump", "heights": [0.03, -0.03], "lengths": [0.2]},
    ]
    d["validation"] = {"size": 6, "seed": 1}
    cfg = T.parse_tune_config(d)
    r = T.run_tune(cfg, tmp_path / "run", progress=False, report=False)
    masses = np.linspace(150.0, 400.0, 101)
    car = q.QuarterCar.paper()
    a_paper = np.asarray(q.stability.abscissa_over_mass(car, car, q.Poles.paper(), "model", masses))
    a_tuned = np.asarray(q.stability.abscissa_over_mass(car, car, q.Poles(**r["best_poles"]), "model", masses))
    assert np.mean(a_paper > 0) > 0.9  # the starting point: unstable almost everywhere
    assert np.all(a_tuned < 0), a_tuned.max()
