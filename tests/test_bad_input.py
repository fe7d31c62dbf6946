"""Bad input: a ValueError naming the field and its allowed range; CLI exit 2, nothing left behind."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import qcar_jax as q
from qcar_jax.cli import main

CAR = q.QuarterCar.paper()
POLES = q.Poles.paper()
ROAD = q.roads.paper()
REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "field,value",
    [
        ("ms", 0.0),
        ("ms", -1.0),
        ("mu", 0.0),
        ("ks", -5.0),
        ("kt", 0.0),
        ("cs", -1.0),
        ("kns", -1.0),
        ("cns", -0.1),
        ("ms", float("nan")),
    ],
)
def test_car_fields(field, value):
    with pytest.raises(ValueError, match=rf"QuarterCar\.{field} .*allowed range"):
        CAR.replace(**{field: value})


@pytest.mark.parametrize("field", ["wc", "zc", "wo", "zo", "po"])
@pytest.mark.parametrize("value", [0.0, -3.0, float("inf")])
def test_pole_fields(field, value):
    with pytest.raises(ValueError, match=rf"Poles\.{field} .*allowed range"):
        POLES.replace(**{field: value})


def test_electromagnetic_variant_is_valid():
    em = q.QuarterCar.electromagnetic()
    assert float(em.cs) == 0.0 and float(em.cns) == 0.0


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(T=0.0), r"T = 0 .*allowed range"),
        (dict(T=-1.0), r"T = -1 .*allowed range"),
        (dict(T=1.0005), r"whole multiple of save_dt"),
        (dict(T=1.0, save_dt=0.0), r"save_dt = 0 .*allowed range"),
        (dict(T=1.0, dt=3e-4), r"dt = 0.0003 s must divide save_dt"),
        (dict(T=1.0, dt=-1e-3), r"dt = -0.001 .*allowed range"),
        (dict(T=1.0, m=1), r"m .* allowed: integer >= 2"),
    ],
)
def test_simulate_arguments(kwargs, match):
    kwargs.setdefault("scheme", "model")
    with pytest.raises(ValueError, match=match):
        q.simulate(CAR, POLES, ROAD, **kwargs)


def test_unknown_scheme():
    with pytest.raises(ValueError, match=r"scheme = 'sky_hook'; allowed: one of model, lumped, passive, skyhook"):
        q.simulate(CAR, POLES, ROAD, scheme="sky_hook", T=1.0)


def test_poles_given_to_a_baseline_scheme():
    with pytest.raises(ValueError, match=r"scheme = 'skyhook'.*takes its own parameters"):
        q.simulate(CAR, POLES, ROAD, scheme="skyhook", T=1.0)


@pytest.mark.parametrize(
    "t,z,match",
    [
        ([0.0, 0.5, 0.5, 1.0], [0, 0, 0, 0], "strictly increasing"),
        ([0.0, 0.6, 0.5, 1.0], [0, 0, 0, 0], "strictly increasing"),
        ([0.0, np.nan, 1.0], [0, 0, 0], "finite"),
        ([0.0, 0.5, 1.0], [0, np.inf, 0], "finite"),
        ([0.0], [0.0], "at least 2 samples"),
        ([0.0, 0.5, 1.0], [0.0, 1.0], "shape"),
    ],
)
def test_road_samples(t, z, match):
    with pytest.raises(ValueError, match=rf"road (t|zr): .*{match}"):
        q.roads.from_samples(np.array(t, dtype=float), np.array(z, dtype=float))


def test_road_shorter_than_horizon():
    road = q.roads.from_samples(np.linspace(0, 1.0, 11), np.zeros(11))
    with pytest.raises(ValueError, match=r"road: defined up to t = 1 s, shorter than the horizon T = 2 s"):
        q.simulate(CAR, POLES, road, scheme="model", T=2.0)


def test_iso8608_arguments():
    import jax

    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="road_class = 'Z'; allowed: one of A, B"):
        q.roads.iso8608(key, "Z", 20.0, 1.0)
    with pytest.raises(ValueError, match=r"iso8608 speed = 0 .*allowed range"):
        q.roads.iso8608(key, "C", 0.0, 1.0)


PAPER_TOML = (REPO / "configs" / "paper.toml").read_text()


def _cli(tmp_path, text):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    out = tmp_path / "out"
    code = main(["simulate", "--config", str(cfg), "--out", str(out)])
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "bad.toml"]
    return code, leftovers


@pytest.mark.parametrize(
    "edit,match",
    [
        (("ms  = 216.75", "mss = 216.75"), "car.mss: unknown key"),
        (("kns = 2170.0", ""), "car.kns: missing key"),
        (("wo = 300.0", "wo = -300.0"), r"Poles.wo = -300 .*allowed range"),
        (('kind = "paper"', 'kind = "cobbles"'), "road.kind = 'cobbles'"),
        (("T = 15.0", "T = 0.0"), r"simulation.T = 0"),
        (('schemes = ["model", "lumped", "passive"]', 'schemes = ["modle"]'), "scheme = 'modle'"),
        (("[poles]", "[pole]"), "config.pole: unknown key"),
    ],
)
def test_cli_bad_config_exit_2_and_no_output(tmp_path, capsys, edit, match):
    assert edit[0] in PAPER_TOML
    code, leftovers = _cli(tmp_path, PAPER_TOML.replace(edit[0], edit[1], 1))
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("qcar-jax: error: ") and "\n" not in err
    assert re.search(match, err), err
    assert leftovers == []


def test_cli_missing_config_file_exits_2(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "qcar_jax.cli",
            "simulate",
            "--config",
            str(tmp_path / "nope.toml"),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "config: no such file" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_failed_run_keeps_previous_output(tmp_path):
    """An error inside the run leaves an existing output directory untouched."""
    from qcar_jax.io import atomic_dir

    out = tmp_path / "out"
    with atomic_dir(out, "simulate") as tmp:
        (tmp / "keep.txt").write_text("old")
    with pytest.raises(RuntimeError), atomic_dir(out, "simulate", overwrite=True) as tmp:
        (tmp / "half.txt").write_text("partial")
        raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert sorted(p.name for p in out.iterdir()) == [".qcar-jax-run.json", "keep.txt"]
    assert (out / "keep.txt").read_text() == "old"


def test_float32_mode_fails_loudly():
    import jax

    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(RuntimeError, match="needs float64"):
            q.simulate(CAR, POLES, ROAD, scheme="model", T=1.0)
    finally:
        jax.config.update("jax_enable_x64", True)
