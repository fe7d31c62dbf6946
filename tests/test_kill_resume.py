"""Kill and resume: ``qcar-jax tune`` and ``qcar-jax sweep`` SIGKILLed at seeded points, then
resumed with ``--resume`` (several kills in one run), end bit for bit where an uninterrupted run
ends: best poles, history, checkpoint, summary numbers; every sweep result array.

A kill point is ``(events, delay)``: SIGKILL ``delay`` s after the process has written ``events``
more progress files (checkpoints, chunks), or, for ``events = 0``, ``delay`` s after its start
(imports, compilation, set-up). CI runs 2 kills per verb on tiny configs; the 10-kill versions
are marked slow (``pytest -m slow tests/test_kill_resume.py``).
"""

import copy
import csv
import time
import tomllib

import killing as K
import numpy as np
import pytest

from qcar_jax import sweep as S

TUNE = tomllib.loads((K.ROOT / "configs" / "tune.toml").read_text())


def tune_config(tmp_path, steps: int):
    d = copy.deepcopy(TUNE)
    d["tuning"].update(steps=steps, batch_size=2, T=1.0, validate_every=2, checkpoint_every=1)
    d["objective"]["t_start"] = 0.1
    d["scenarios"]["roads"] = [
        {"kind": "iso8608", "classes": ["C"], "speeds": [20.0]},
        {"kind": "bump", "heights": [0.03], "lengths": [0.2]},
    ]
    d["validation"] = {"size": 2, "seed": 3}
    return K.write_toml(tmp_path / "tune.toml", d)


def sweep_config(tmp_path, n: int):
    d = {
        "car": {"ms": 216.75, "mu": 28.85, "ks": 21700.0, "cs": 1200.0, "kt": 184000.0, "kns": 2170.0, "cns": 120.0},
        "sweep": {
            "kind": "montecarlo",
            "n": n,
            "seed": 3,
            "chunk_size": 1,
            "T": 1.0,
            "t_start": 0.1,
            "perturb": {"ms": {"dist": "uniform", "low": 150.0, "high": 400.0}},
        },
        "roads": [{"kind": "iso8608", "road_class": "C", "speed": 20.0, "seed": 2}],
        "designs": {
            "schemes": ["model"],
            "passive": False,
            "poles": {"slow": {"wc": 4.0, "zc": 0.7, "wo": 80.0, "zo": 3.0, "po": 80.0}},
        },
    }
    return K.write_toml(tmp_path / "sweep.toml", d)


def tune_cmd(config, out, resume: bool, report: bool) -> list[str]:
    if report:  # the command line, plots included
        return K.cli("tune", "--config", str(config), "--out", str(out), "--quiet", *(["--resume"] if resume else []))
    code = (
        "import sys; from qcar_jax.tune import load_tune_config, run_tune; "
        "run_tune(load_tune_config(sys.argv[1]), sys.argv[2], resume=sys.argv[3] == '1', progress=False, report=False)"
    )
    return [K.sys.executable, "-c", code, str(config), str(out), "1" if resume else "0"]


def sweep_cmd(config, out, resume: bool) -> list[str]:
    return K.cli("sweep", "--config", str(config), "--out", str(out), "--quiet", *(["--resume"] if resume else []))


def kill_and_resume(cmd, out, plan, progress) -> list[bool]:
    """Run ``cmd(resume)`` killing it at each point of ``plan``, then run it to the end with
    ``--resume``. ``progress(out)`` makes a counter of progress files. Returns, per point,
    whether the kill landed (False: the run had already completed). The killed runs pause after
    each file they write (``K.paused``), so every kill lands before the run can finish."""
    landed = []
    for i, (events, delay) in enumerate(plan):
        counter = progress(out)
        p = K.start(K.paused(cmd(i > 0)), log=out.parent / f"{out.name}.kill{i}.log")
        if events == 0:
            # a start-up kill: ``delay`` s after the start, or at the first progress file if the
            # start-up is over sooner (a resumed run near the end can otherwise finish before it)
            t0 = time.monotonic()
            ready = lambda c=counter, t0=t0, d=delay: time.monotonic() - t0 >= d or c() >= 1  # noqa: E731
            landed.append(K.kill_when([p], ready, 0.0))
        else:
            landed.append(K.kill_when([p], lambda c=counter, e=events: c() >= e, delay))
        if not landed[-1]:
            break
    r = K.run(cmd(True))
    assert r.returncode == 0, r.stdout + r.stderr
    return landed


def rows(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "step_time_s"} for r in csv.DictReader(f)]


def check_tune_equal(a, b, report: bool):
    for name in ("best_poles.json", "summary.json"):
        assert K.strip(K.read_json(a / name)) == K.strip(K.read_json(b / name)), name
    assert rows(a / "history.csv") == rows(b / "history.csv")
    with np.load(a / "checkpoint.npz") as za, np.load(b / "checkpoint.npz") as zb:
        assert za.files == zb.files
        for k in za.files:
            if k == "meta":
                ma, mb = K.json.loads(str(za[k])), K.json.loads(str(zb[k]))
                assert K.strip(ma) == K.strip(mb)
            else:
                np.testing.assert_array_equal(za[k], zb[k], err_msg=k)
    if report:
        for name in ("summary.md", "loss.png", "terms.png", "responses.png", "comfort_vs_road_holding.png"):
            assert (b / name).is_file(), name
        assert (a / "summary.md").read_text() == (b / "summary.md").read_text()
    assert not list(b.glob(".checkpoint.*"))  # no temporary file left behind


def check_sweep_equal(a, b):
    ra, rb = S.load_results(a), S.load_results(b)
    assert ra.keys() == rb.keys() and len(ra["index"]) == len(rb["index"])
    for k in ra:
        np.testing.assert_array_equal(ra[k], rb[k], err_msg=k)
    sa, sb = K.read_json(a / "summary.json"), K.read_json(b / "summary.json")
    assert sa["rows"] == sb["rows"] and sa["completed"] == sb["completed"]
    assert (a / "summary.csv").read_text() == (b / "summary.csv").read_text()
    with np.load(a / "scenarios.npz") as za, np.load(b / "scenarios.npz") as zb:
        assert za.files == zb.files and all(np.array_equal(za[k], zb[k]) for k in za.files)


def checkpoints(out):
    return K.file_events(out / "checkpoint.npz")


def chunks(out):
    return K.count_files(out / "chunks", "chunk_*.npz")


def _tune(tmp_path, steps, plan, report):
    config = tune_config(tmp_path, steps)
    ref = K.start(tune_cmd(config, tmp_path / "full", False, report), log=tmp_path / "full.log")  # meanwhile
    landed = kill_and_resume(
        lambda resume: tune_cmd(config, tmp_path / "killed", resume, report), tmp_path / "killed", plan, checkpoints
    )
    assert K.wait([ref]) == [0], (tmp_path / "full.log").read_text()
    assert all(landed) and len(landed) == len(plan), landed  # every kill came before the end
    check_tune_equal(tmp_path / "full", tmp_path / "killed", report)
    return landed


def _sweep(tmp_path, n, plan):
    config = sweep_config(tmp_path, n)
    ref = K.start(sweep_cmd(config, tmp_path / "full", False), log=tmp_path / "full.log")
    landed = kill_and_resume(
        lambda resume: sweep_cmd(config, tmp_path / "killed", resume), tmp_path / "killed", plan, chunks
    )
    assert K.wait([ref]) == [0], (tmp_path / "full.log").read_text()
    assert all(landed) and len(landed) == len(plan), landed
    check_sweep_equal(tmp_path / "full", tmp_path / "killed")
    assert len(S.load_results(tmp_path / "killed")["index"]) == n
    assert not list((tmp_path / "killed" / "chunks").glob(".chunk_*"))  # no temporary file left behind


@pytest.mark.slow  # 300 s on 2 cores; in CI: test_tune's in-process kill and the sweep's SIGKILLs below
def test_tune_killed_twice_resumes_bit_identical(tmp_path):
    _tune(tmp_path, steps=10, plan=K.kill_plan(seed=1, n=2, max_events=2), report=False)


def test_sweep_killed_twice_resumes_bit_identical(tmp_path):
    _sweep(tmp_path, n=8, plan=K.kill_plan(seed=2, n=2, max_events=2))


@pytest.mark.slow
def test_tune_killed_ten_times_resumes_bit_identical(tmp_path):
    # the command line, plots included; kills during start-up too (up to 30 s after the start)
    _tune(tmp_path, steps=24, plan=K.kill_plan(seed=11, n=10, max_events=2, startup=30.0), report=True)


@pytest.mark.slow
def test_sweep_killed_ten_times_resumes_bit_identical(tmp_path):
    _sweep(tmp_path, n=40, plan=K.kill_plan(seed=12, n=10, max_events=3, startup=30.0))
