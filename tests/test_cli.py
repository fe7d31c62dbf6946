"""The CLI as a user runs it: files written, their contents, the figures."""

import csv
import json

import numpy as np

import qcar_jax as q
from qcar_jax.cli import main

CONFIG = """
[car]
ms = 210.0
mu = 30.0
ks = 22000.0
cs = 1100.0
kt = 180000.0
kns = 2000.0
cns = 100.0

[nominal]
ms = 216.75

[poles]
wc = 4.0
zc = 0.7
wo = 80.0
zo = 3.0
po = 80.0

[road]
kind = "iso8608"
road_class = "C"
speed = 20.0
seed = 7

[simulation]
schemes = ["model"]
T = 2.0
save_dt = 2e-3
"""


def _is_png(path):
    data = path.read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_simulate_writes_trajectories_figures_summary(tmp_path, capsys):
    cfg = tmp_path / "case.toml"
    cfg.write_text(CONFIG)
    out = tmp_path / "run"
    assert main(["simulate", "--config", str(cfg), "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    for f in ["model.npz", "model.csv", "passive.npz", "passive.csv", "summary.md", "summary.csv", "provenance.json"]:
        assert f in names
    figs = [p for p in out.iterdir() if p.suffix == ".png"]
    assert len(figs) == 7 and all(_is_png(p) for p in figs)

    # the saved trajectory is the one simulate returns for this config
    car = q.QuarterCar(ms=210.0, mu=30.0, ks=22000.0, cs=1100.0, kt=180000.0, kns=2000.0, cns=100.0)
    nominal = car.replace(ms=216.75)
    import jax

    road = q.roads.iso8608(jax.random.PRNGKey(7), "C", 20.0, 2.0)
    tr = q.simulate(
        car,
        q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0),
        road,
        scheme="model",
        T=2.0,
        nominal=nominal,
        save_dt=2e-3,
    )
    saved = np.load(out / "model.npz")
    np.testing.assert_allclose(saved["u"], np.asarray(tr.u), rtol=1e-12, atol=1e-9)
    with open(out / "model.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1001
    np.testing.assert_allclose([float(r["zs"]) for r in rows], np.asarray(tr.zs), rtol=1e-8, atol=1e-14)
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["config"]["road"]["seed"] == 7 and "jax" in prov["versions"]
    with open(out / "summary.csv") as f:
        summ = {r["signal"]: r for r in csv.DictReader(f)}
    late = np.asarray(tr.t) >= 0.05
    assert np.isclose(float(summ["u"]["model_peak"]), np.max(np.abs(np.asarray(tr.u)[late])), rtol=1e-12)


def test_reproduce_writes_figs_3_to_16(tmp_path):
    out = tmp_path / "paper"
    assert main(["reproduce", "--out", str(out)]) == 0
    figs = sorted(p.name for p in out.glob("fig*.png"))
    assert [f[:5] for f in figs] == [f"fig{n:02d}" for n in range(3, 17)]
    assert all(_is_png(out / f) for f in figs)
    with open(out / "summary.csv") as f:
        summ = {r["signal"]: r for r in csv.DictReader(f)}
    # the chapter's claim: on its bump road the active car moves far less than the passive one
    for scheme in ("model", "lumped"):
        assert float(summ["zs"][f"{scheme}_peak"]) < 0.2 * float(summ["zs"]["passive_peak"])
        assert float(summ["zs_ddot"][f"{scheme}_rms"]) < float(summ["zs_ddot"]["passive_rms"])


def test_version_and_plain_help(capsys):
    import pytest

    from qcar_jax.io import provenance

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("qcar-jax ") and out.split()[1][0].isdigit()
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "``" not in text and "--overwrite" in text  # plain text, not reStructuredText
    git = provenance()["git"]  # this test runs from a checkout
    assert git is None or (len(git["commit"]) == 40 and isinstance(git["dirty"], bool))


def test_compile_cache_reruns_from_the_cache_with_the_same_results(tmp_path):
    """--compile-cache DIR: the first run writes XLA's compiled programs into DIR, a second run (a
    fresh process, as a user reruns a study) reads them back and writes the same trajectory bit for
    bit; a path that is a file is refused with the field named, nothing written."""
    import os
    import subprocess
    import sys

    cfg = tmp_path / "case.toml"
    cfg.write_text(CONFIG)
    cache = tmp_path / "xla"
    env = os.environ | {"PYTHONPATH": os.pathsep.join(sys.path)}

    def run(out):
        cmd = [sys.executable, "-m", "qcar_jax.cli", "simulate", "--config", str(cfg), "--out", str(out)]
        cmd += ["--compile-cache", str(cache)]
        p = subprocess.run(cmd, check=True, env=env, capture_output=True, text=True)
        return np.load(out / "model.npz"), p.stderr.count("Persistent compilation cache hit")

    env["JAX_LOG_COMPILES"] = "1"  # JAX then logs each hit of its persistent cache (as a warning)
    first, hits = run(tmp_path / "a")
    entries = sorted(p.name for p in cache.iterdir() if p.name.endswith("-cache"))  # one per program
    assert entries and hits == 0  # at least the closed-loop rollout took >= 1 s to compile
    second, hits = run(tmp_path / "b")
    assert hits >= len(entries)  # every kept program read back
    assert sorted(first.files) == sorted(second.files)
    for k in first.files:
        assert np.array_equal(first[k], second[k]), k
    not_dir = tmp_path / "file"
    not_dir.write_text("x")
    out = tmp_path / "c"
    rc = main(["simulate", "--config", str(cfg), "--out", str(out), "--compile-cache", str(not_dir)])
    assert rc == 2 and not out.exists() and not_dir.read_text() == "x"
