"""Sweep results as one tidy table (qcar_jax.tables): rows, columns, NaN costs, CSV / pandas / Parquet."""

import copy
import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from qcar_jax import sweep as S
from qcar_jax import tables as TB
from qcar_jax.io import RUN_MARKER

ROOT = Path(__file__).resolve().parents[1]

BASE = {  # as tests/test_sweep.py's
    "car": {"ms": 216.75, "mu": 28.85, "ks": 21700.0, "cs": 1200.0, "kt": 184000.0, "kns": 2170.0, "cns": 120.0},
    "sweep": {"kind": "montecarlo", "n": 3, "seed": 3, "chunk_size": 2, "T": 1.0, "t_start": 0.2},
    "roads": [{"kind": "iso8608", "road_class": "C", "speed": 20.0, "seed": 2}, {"kind": "paper"}],
}


def _cfg(kind="montecarlo"):
    d = copy.deepcopy(BASE)
    # two fields, not in alphabetical order (config.json saves its keys sorted; the draws follow this order)
    d["sweep"]["perturb"] = {
        "ms": {"dist": "uniform", "low": 205.0, "high": 240.0},
        "cs": {"dist": "uniform", "low": 1000.0, "high": 1400.0},
    }
    if kind == "grid":
        d["sweep"] = {k: v for k, v in d["sweep"].items() if k not in ("n", "perturb")}
        d["sweep"].update(kind="grid", grid={"car.ms": {"values": [210.0, 222.0]}, "car.cs": {"values": [1e3, 1.3e3]}})
    # the chapter's poles: bounded near the nominal 216.75 kg, diverging a few kg away (scenario 2 here)
    d["designs"] = {"schemes": ["model"], "poles": {"paper": "paper"}}
    return S.parse_sweep_config(d, base_dir=ROOT / "configs")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    cfg = _cfg()
    out = tmp_path_factory.mktemp("tables") / "run"
    S.run_sweep(cfg, out, progress=False, report=False)
    return cfg, out, TB.sweep_table(out), S.load_results(out)


def test_rows_fields_and_costs(run):
    cfg, out, tb, res = run
    roads, designs = [r.name for r in cfg.roads], [d.key for d in cfg.designs]
    assert designs == ["passive", "paper/model"] and len(roads) == 2
    n = cfg.n
    assert {len(v) for v in tb.values()} == {n * len(roads) * len(designs)}
    fields = S.scenario_table(cfg)
    assert list(tb) == ["scenario", "road", "design", "scheme", *fields, *S.RECORDED]
    assert list(fields) == ["car.ms", "car.cs"]
    # ordered by (road, design, scenario), in the config's order
    np.testing.assert_array_equal(tb["road"], np.repeat(roads, n * len(designs)))
    np.testing.assert_array_equal(tb["design"], np.tile(np.repeat(designs, n), len(roads)))
    np.testing.assert_array_equal(tb["scheme"], np.tile(np.repeat(["passive", "model"], n), len(roads)))
    np.testing.assert_array_equal(tb["scenario"], np.tile(np.arange(n), len(roads) * len(designs)))
    assert tb["stable"].dtype == bool and tb["scenario"].dtype == np.int64
    for f, v in fields.items():
        np.testing.assert_array_equal(tb[f], v[tb["scenario"]])
    diverged_seen = False
    for road in roads:
        for des in designs:
            sel = (tb["road"] == road) & (tb["design"] == des)
            pre = f"{road}|{des}|"
            st = res[pre + "stable"] > 0.5
            np.testing.assert_array_equal(tb["stable"][sel], st)
            diverged_seen |= not st.all()
            for k in S.RECORDED:
                got, rec = tb[k][sel], res[pre + k]
                if k in TB.NAN_IF_DIVERGED:
                    np.testing.assert_array_equal(got[st], rec[st])
                    assert np.isnan(got[~st]).all(), k
                    if st.any():  # a plain mean of the column is the mean over the bounded rollouts
                        assert np.nanmean(got) == pytest.approx(float(np.mean(rec[st])), rel=1e-12), k
                else:  # stable, alpha, over_force, over_rattle, lifts_off: as recorded
                    np.testing.assert_array_equal(got, rec)
    assert diverged_seen and tb["stable"][tb["design"] == "paper/model"].any()  # both kinds of rows are there


def test_csv_round_trips_and_is_the_runs_own_file(run):
    cfg, out, tb, _ = run
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == list(tb) and len(rows) == 1 + len(tb["scenario"])
    for j, name in enumerate(rows[0]):
        col = [r[j] for r in rows[1:]]
        v = tb[name]
        if v.dtype == bool:
            assert col == [str(bool(x)) for x in v], name
        elif v.dtype.kind in "US":
            assert col == list(v), name
        else:
            back = np.array([float(x) for x in col])
            np.testing.assert_allclose(back, v.astype(float), rtol=1e-12, atol=0, equal_nan=True, err_msg=name)
    # listed in the run marker, so --overwrite removes it with the run's other files
    assert "results.csv" in json.loads((out / RUN_MARKER).read_text())["files"]


def test_to_pandas_and_parquet(run):
    pd = pytest.importorskip("pandas")
    _, out, tb, _ = run
    df = TB.to_pandas(tb)
    assert list(df.columns) == list(tb) and len(df) == len(tb["scenario"])
    assert df["stable"].dtype == bool
    np.testing.assert_array_equal(df["wk_rms_acc"].to_numpy(), tb["wk_rms_acc"])
    back = pd.read_csv(out / "results.csv")
    assert list(back.columns) == list(tb)
    np.testing.assert_allclose(back["alpha"].to_numpy(), tb["alpha"], rtol=1e-12)
    assert back["rms_acc"].isna().to_numpy().tolist() == np.isnan(tb["rms_acc"]).tolist()
    pytest.importorskip("pyarrow")
    pq = pd.read_parquet(out / "results.parquet")
    assert list(pq.columns) == list(tb)
    for k, v in tb.items():
        np.testing.assert_array_equal(pq[k].to_numpy(), v, err_msg=k)


def test_to_pandas_without_pandas_names_the_extra(run, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas raises ImportError
    with pytest.raises(ImportError, match=r"qcar_jax\[tables\]"):
        TB.to_pandas(run[2])


def test_killed_run_has_no_table_and_resumed_one_the_same(run, tmp_path):
    cfg, _, tb, _ = run
    out = tmp_path / "killed"
    with pytest.raises(S.SweepInterrupted):
        S.run_sweep(cfg, out, progress=False, report=False, stop_after_chunks=1)
    assert not (out / "results.csv").exists() and not (out / "results.parquet").exists()
    part = TB.sweep_table(out)  # what has run so far: the first chunk's scenarios
    np.testing.assert_array_equal(np.unique(part["scenario"]), np.arange(cfg.chunk_size))
    S.run_sweep(cfg, out, resume=True, progress=False, report=False)
    with open(out / "results.csv", newline="") as f:
        assert len(list(csv.reader(f))) == 1 + len(tb["scenario"])
    again = TB.sweep_table(out)
    for k, v in tb.items():
        np.testing.assert_array_equal(again[k], v, err_msg=k)


def test_grid_fields_follow_the_axes_order(tmp_path):
    cfg = _cfg("grid")
    S.run_sweep(cfg, tmp_path / "grid", progress=False, report=False)
    tb = TB.sweep_table(tmp_path / "grid")
    fields = S.scenario_table(cfg)
    assert list(fields) == ["car.ms", "car.cs"] and cfg.n == 4
    for f, v in fields.items():
        np.testing.assert_array_equal(tb[f], v[tb["scenario"]])
    assert tb["car.ms"][:2].tolist() == [210.0, 210.0]  # the first axis slowest


def test_not_a_sweep_directory(tmp_path):
    with pytest.raises(ValueError, match="config.json"):
        TB.sweep_table(tmp_path)
