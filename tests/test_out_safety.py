"""No verb deletes or overwrites what it did not write (--out of reproduce, simulate, tune, sweep, bench).

Each refusal is exit status 2 with one ``qcar-jax: error:`` line naming ``--out``,
raised before any work, and leaves what was at ``--out`` byte for byte as it was.
"""

import json
import os
import stat
import tomllib
from pathlib import Path

import pytest

from qcar_jax.cli import main
from qcar_jax.io import RUN_MARKER, atomic_dir, check_out, seal_run_dir

ROOT = Path(__file__).resolve().parents[1]

SIM_CONFIG = """
[car]
ms = 216.75
mu = 28.85
ks = 21700.0
cs = 1200.0
kt = 184000.0
kns = 2170.0
cns = 120.0

[poles]
wc = 4.0
zc = 0.7
wo = 80.0
zo = 3.0
po = 80.0

[road]
kind = "bump"
height = 0.03
start = 0.2
length = 0.2

[simulation]
schemes = ["model"]
T = 0.6
save_dt = 2e-3
"""

TUNE_SETS = [
    "tuning.steps=1",
    "tuning.batch_size=1",
    "tuning.T=1.0",
    "tuning.validate_every=1",
    'scenarios.roads=[{kind = "paper"}]',
    "validation.size=1",
    "objective.t_start=0.2",
]

SWEEP_CONFIG = """
[car]
ms = 216.75
mu = 28.85
ks = 21700.0
cs = 1200.0
kt = 184000.0
kns = 2170.0
cns = 120.0

[sweep]
kind = "grid"
seed = 0
T = 0.6
t_start = 0.1
chunk_size = 2

[sweep.grid]
"car.ms" = { values = [200.0, 230.0] }

[[roads]]
kind = "paper"

[designs]
schemes = ["model"]
passive = false

[designs.poles]
slow = { wc = 4.0, zc = 0.7, wo = 80.0, zo = 3.0, po = 80.0 }
"""


def _snapshot(path: Path) -> dict:
    """Every file under ``path`` (or ``path`` itself) with its bytes and mode."""
    if path.is_file():
        return {".": (path.read_bytes(), path.stat().st_mode)}
    return {p.relative_to(path).as_posix(): (p.read_bytes(), p.stat().st_mode) for p in path.rglob("*") if p.is_file()}


def _argv(verb: str, tmp_path: Path, out: Path, *extra: str) -> list[str]:
    if verb == "reproduce":
        cfg = tmp_path / "case.toml"
        cfg.write_text(SIM_CONFIG)
        return ["reproduce", "--config", str(cfg), "--out", str(out), *extra]
    if verb == "simulate":
        cfg = tmp_path / "case.toml"
        cfg.write_text(SIM_CONFIG)
        return ["simulate", "--config", str(cfg), "--out", str(out), *extra]
    if verb == "tune":
        argv = ["tune", "--config", str(ROOT / "configs" / "tune.toml"), "--out", str(out), "--quiet", *extra]
        for s in TUNE_SETS:
            argv += ["--set", s]
        return argv
    if verb == "sweep":
        cfg = tmp_path / "sweep.toml"
        cfg.write_text(SWEEP_CONFIG)
        return ["sweep", "--config", str(cfg), "--out", str(out), "--quiet", *extra]
    raise AssertionError(verb)


def _refused(capsys, argv: list[str], *, match: str) -> None:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("qcar-jax: error: --out"), err
    assert match in err[0], err[0]


VERBS = ["reproduce", "simulate", "tune", "sweep"]


@pytest.mark.parametrize("verb", VERBS)
def test_an_existing_file_at_out_is_an_error_and_kept(tmp_path, capsys, verb):
    out = tmp_path / "results.txt"
    out.write_text("a user's file\n")
    before = _snapshot(out)
    _refused(capsys, _argv(verb, tmp_path, out), match="is an existing file")
    assert _snapshot(out) == before


@pytest.mark.parametrize("verb", VERBS)
def test_a_users_directory_is_an_error_and_kept(tmp_path, capsys, verb):
    out = tmp_path / "work"
    (out / "sub").mkdir(parents=True)
    (out / "notes.txt").write_text("do not lose me\n")
    (out / "sub" / "data.csv").write_text("1,2\n")
    before = _snapshot(out)
    _refused(capsys, _argv(verb, tmp_path, out), match="was not written by qcar-jax")
    assert _snapshot(out) == before
    if verb in ("tune", "sweep"):  # --resume of something that is not a run is refused too
        _refused(capsys, _argv(verb, tmp_path, out, "--resume"), match="was not written by qcar-jax")
        assert _snapshot(out) == before
    _refused(capsys, _argv(verb, tmp_path, out, "--overwrite"), match="was not written by qcar-jax")
    assert _snapshot(out) == before


def test_out_dot_never_wipes_the_working_folder(tmp_path, capsys, monkeypatch):
    (tmp_path / "notes.txt").write_text("mine\n")
    monkeypatch.chdir(tmp_path)
    argv = _argv("simulate", tmp_path, Path("."))
    before = _snapshot(tmp_path)
    _refused(capsys, argv, match="was not written by qcar-jax")
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("verb", VERBS)
def test_rerun_needs_overwrite_which_keeps_foreign_files(tmp_path, capsys, verb):
    out = tmp_path / "run"
    os.umask(0o022)
    assert main(_argv(verb, tmp_path, out)) == 0
    # usual permissions: directories 0755, files 0644 under umask 022
    for p in [out, *out.rglob("*")]:
        want = 0o755 if p.is_dir() else 0o644
        assert stat.S_IMODE(p.stat().st_mode) == want, (p, oct(p.stat().st_mode))
    marker = json.loads((out / RUN_MARKER).read_text())
    assert marker["verb"] == verb and set(marker["files"]) == set(_snapshot(out)) - {RUN_MARKER}
    first = _snapshot(out)

    hint = "--overwrite"
    _refused(capsys, _argv(verb, tmp_path, out), match=hint)
    assert _snapshot(out) == first

    # another verb's directory is not this verb's to replace
    other = {"reproduce": "simulate", "simulate": "reproduce", "tune": "sweep", "sweep": "tune"}[verb]
    _refused(capsys, _argv(other, tmp_path, out, "--overwrite"), match=f"`qcar-jax {verb}` output directory")
    assert _snapshot(out) == first

    # a file the user put there: --overwrite refuses and names it
    (out / "my_notes.txt").write_text("keep\n")
    with_notes = _snapshot(out)
    _refused(capsys, _argv(verb, tmp_path, out, "--overwrite"), match="my_notes.txt")
    assert _snapshot(out) == with_notes

    (out / "my_notes.txt").unlink()
    capsys.readouterr()
    assert main(_argv(verb, tmp_path, out, "--overwrite")) == 0
    again = _snapshot(out)
    assert set(again) == set(first)


def test_resume_remembers_files_that_are_not_the_runs(tmp_path, capsys):
    """A file found in a finished run when it is resumed is never claimed by the run."""
    out = tmp_path / "run"
    assert main(_argv("sweep", tmp_path, out)) == 0
    (out / "analysis.txt").write_text("mine\n")
    assert main(_argv("sweep", tmp_path, out, "--resume")) == 0
    assert (out / "analysis.txt").read_text() == "mine\n"
    _refused(capsys, _argv("sweep", tmp_path, out, "--overwrite"), match="analysis.txt")
    assert (out / "analysis.txt").read_text() == "mine\n"


def test_an_unfinished_run_cannot_be_overwritten(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / RUN_MARKER).write_text(json.dumps({"verb": "tune", "files": None}))
    (out / "checkpoint.npz").write_bytes(b"x")
    with pytest.raises(ValueError, match="unfinished"):
        check_out(out, "tune", overwrite=True)
    assert check_out(out, "tune", resume=True) == "resume"
    assert (out / "checkpoint.npz").read_bytes() == b"x"


def test_a_failed_overwrite_keeps_the_previous_run(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out, "simulate") as tmp:
        (tmp / "a.txt").write_text("old")
    before = _snapshot(out)
    with pytest.raises(RuntimeError), atomic_dir(out, "simulate", overwrite=True) as tmp:
        (tmp / "half.txt").write_text("partial")
        raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary left behind
    assert _snapshot(out) == before


def test_a_file_added_during_the_run_stops_the_replacement(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out, "simulate") as tmp:
        (tmp / "a.txt").write_text("old")
    with pytest.raises(ValueError, match="late.txt"), atomic_dir(out, "simulate", overwrite=True) as tmp:
        (tmp / "a.txt").write_text("new")
        (out / "late.txt").write_text("user")  # while the run is writing its temporary directory
    assert (out / "a.txt").read_text() == "old" and (out / "late.txt").read_text() == "user"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_seal_lists_only_what_is_there(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "x.npz").write_bytes(b"1")
    seal_run_dir(tmp_path, "sweep")
    m = json.loads((tmp_path / RUN_MARKER).read_text())
    assert m["files"] == ["d/x.npz"] and m["verb"] == "sweep"


def test_bench_out_refuses_a_file_it_did_not_write(tmp_path, capsys):
    pytest.importorskip("diffrax")
    out = tmp_path / "report.md"
    out.write_text("# My notes\n")
    _refused(capsys, ["bench", "--out", str(out), "--only", "compile"], match="not a qcar-jax benchmark report")
    assert out.read_text() == "# My notes\n"
    report = tmp_path / "bench.md"
    report.write_text("# Benchmarks\n\nold\n")
    _refused(capsys, ["bench", "--out", str(report)], match="--overwrite")
    assert report.read_text() == "# Benchmarks\n\nold\n"
    _refused(capsys, ["bench", "--out", str(tmp_path)], match="is a directory")


def test_sweep_set_overrides_and_a_missing_tuned_file_is_named(tmp_path, capsys):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP_CONFIG)
    capsys.readouterr()
    argv = ["sweep", "--config", str(cfg), "--out", str(tmp_path / "o"), "--set", "sweep.T=-1"]
    assert main(argv) == 2
    assert "sweep.T" in capsys.readouterr().err
    # a config copied away from its tuned_poles.json says which file it looked for
    d = SWEEP_CONFIG.replace("slow = {", 'best = "tuned"\nslow = {').replace(
        "[designs]\n", '[designs]\ntuned_file = "tuned_poles.json"\n'
    )
    tomllib.loads(d)
    cfg.write_text(d)
    assert main(["sweep", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "designs.tuned_file = 'tuned_poles.json': no such file" in err and str(tmp_path) in err
    assert not (tmp_path / "o").exists()
