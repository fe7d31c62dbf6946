"""The documentation: the site builds strictly, every Python example runs, every CLI example is valid.

- ``mkdocs build --strict`` (skipped where the docs extra is not installed; CI installs it).
- Every ```` ```python ```` block of README.md and docs/*.md runs, the blocks of one page in
  order in one namespace (a page's set-up block serves the blocks after it). A block
  preceded by ``<!-- docs-test: skip (reason) -->`` is skipped, the reason shown in the
  test report.
- Every ``qcar-jax ...`` line of a ```` ```bash ```` / ```` ```console ```` block parses with the
  CLI's own parser and its ``--config`` (with the line's ``--set`` overrides) loads with the
  verb's own loader. ``reproduce`` and ``simulate`` lines also run end to end, with the
  config's ``[simulation] T`` cut to 0.5 s (``reproduce`` without ``--config``: configs/paper.toml,
  the built-in case, cut the same way) and ``--out`` moved into a temporary directory. ``tune``,
  ``sweep`` and ``bench`` lines are parsed and their configs loaded, not run (minutes each).
  The multi-host recipe's placeholders N and I (or ``$i``) become 2 and 0.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.M | re.S)
SKIP = re.compile(r"<!--\s*docs-test:\s*skip\s*\((.+?)\)\s*-->\s*$")


def _blocks(path: Path, langs: tuple[str, ...]):
    """(line number, code, skip reason or None) of each fenced block in one of ``langs``."""
    text = path.read_text()
    out = []
    for m in FENCE.finditer(text):
        if m.group(1) not in langs:
            continue
        before = text[: m.start()].rstrip("\n").splitlines()
        skip = SKIP.search(before[-1]) if before else None
        out.append((text.count("\n", 0, m.start()) + 1, m.group(2), skip.group(1) if skip else None))
    return out


def _python_pages():
    return [p for p in PAGES if _blocks(p, ("python",))]


def test_mkdocs_build_strict(tmp_path):
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("mkdocstrings") is None:
        pytest.skip('the docs extra is not installed (pip install -e ".[docs]")')
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", PYTHONPATH=str(ROOT))
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert (tmp_path / "site" / "api" / "interop" / "index.html").exists()


def test_readme_is_short_and_its_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text) <= 10_000, len(text)
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    missing = [link for link in links if "://" not in link and not (ROOT / link).exists()]
    assert links and not missing, missing


def test_every_page_is_in_the_nav():
    nav = (ROOT / "mkdocs.yml").read_text()
    missing = [p.name for p in (ROOT / "docs").glob("*.md") if f": {p.name}" not in nav]
    assert not missing, missing


@pytest.mark.parametrize("page", _python_pages(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_python_examples_run(page, monkeypatch, capsys):
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(ROOT)
    ns: dict = {"__name__": f"docs_{page.stem}"}
    skipped = []
    for line, code, skip in _blocks(page, ("python",)):
        if skip:
            skipped.append(f"line {line}: {skip}")
            continue
        try:
            exec(compile(code, f"{page.name}:{line}", "exec"), ns)
        except Exception as e:  # name the block that failed
            raise AssertionError(f"{page.name}, block at line {line}: {type(e).__name__}: {e}") from e
    if skipped:
        with capsys.disabled():
            print(f"\n{page.name}: skipped blocks: {'; '.join(skipped)}")


def _cli_lines():
    out = []
    for page in PAGES:
        for line, code, _ in _blocks(page, ("bash", "console", "sh", "shell")):
            for i, raw in enumerate(code.replace("\\\n", " ").splitlines()):
                cmd = raw.split(" #", 1)[0].strip().removeprefix("$ ")
                for part in cmd.split("&&"):
                    part = part.strip()
                    if part.startswith("qcar-jax "):
                        out.append(pytest.param(part, id=f"{page.name}:{line + 1 + i}"))
    return out


def _argv(command):
    # Placeholders of the multi-host recipe (docs/multihost.md): N processes, this one's index I.
    command = re.sub(r"--num-processes N\b", "--num-processes 2", command)
    command = re.sub(r"--process-id (I|\$i)\b", "--process-id 0", command)
    return shlex.split(command)[1:]


def _overrides(argv):
    from qcar_jax.cli import _overrides

    return _overrides([argv[i + 1] for i, a in enumerate(argv) if a == "--set"])


@pytest.mark.parametrize("command", _cli_lines())
def test_cli_examples(command, tmp_path, monkeypatch):
    from qcar_jax.cli import build_parser, main

    monkeypatch.chdir(ROOT)
    argv = _argv(command)
    args = build_parser().parse_args(argv)  # exits (fails the test) on an unknown option
    verb = argv[0]
    config = getattr(args, "config", None)
    if config is not None:
        assert (ROOT / config).is_file(), f"{command}: no such config {config}"
        if verb == "tune":
            from qcar_jax.tune import load_tune_config

            load_tune_config(config, _overrides(argv))
        elif verb == "sweep":
            from qcar_jax.sweep import load_sweep_config

            load_sweep_config(config, _overrides(argv))
        else:
            from qcar_jax.config import load_config

            load_config(config)
    if verb not in ("reproduce", "simulate"):
        return
    # Run it: the same command on a 0.5-s horizon, --out in tmp_path.
    # reproduce without --config runs the built-in paper case, which configs/paper.toml spells out.
    src = (ROOT / (config or "configs/paper.toml")).read_text()
    short = re.sub(r"(?m)^T\s*=\s*[0-9.eE+-]+", "T = 0.5", src)
    assert short != src, "no [simulation] T to shorten"
    cfg = tmp_path / "short.toml"
    cfg.write_text(short)
    out = tmp_path / "out"
    new = list(argv)
    if "--out" in new:
        new[new.index("--out") + 1] = str(out)
    else:
        new += ["--out", str(out)]
    if "--config" in new:
        new[new.index("--config") + 1] = str(cfg)
    else:
        new += ["--config", str(cfg)]
    assert main(new) == 0
    assert (out / "summary.md").is_file() and (out / "provenance.json").is_file()


# What a tune / sweep example runs as in the end-to-end test: its own command plus these.
SMALL = {
    "tune": [
        "tuning.steps=2",
        "tuning.batch_size=2",
        "tuning.T=1.0",
        "tuning.validate_every=1",
        "tuning.checkpoint_every=1",
    ],
    "sweep": ["sweep.n=4", "sweep.chunk_size=2", "sweep.T=1.0", "sweep.t_start=0.1"],  # t_start below the cut T
}


@pytest.mark.slow
def test_tune_and_sweep_examples_run_small(tmp_path, monkeypatch):
    """By hand (pytest -m slow, minutes): every tune / sweep line of the docs, in page order (so a
    --resume follows its run), with SMALL's --set overrides appended and each --out moved into
    tmp_path; a --distributed line runs without --distributed (one process)."""
    from qcar_jax.cli import main

    monkeypatch.chdir(ROOT)
    outs: dict[str, Path] = {}
    ran = 0
    for param in _cli_lines():
        argv = _argv(param.values[0])
        if argv[0] not in SMALL:
            continue
        if "--distributed" in argv:  # one process here: drop the multi-host options and their values
            kept, drop_next = [], False
            for a in argv:
                if drop_next:
                    drop_next = False
                elif a in ("--coordinator", "--num-processes", "--process-id"):
                    drop_next = True
                elif a != "--distributed":
                    kept.append(a)
            argv = kept
        k = argv.index("--out") + 1
        resume = "--resume" in argv
        out = outs.setdefault(argv[k], tmp_path / f"run{len(outs)}")
        if not resume and out.exists():  # the same --out written again by a later example
            out = outs[argv[k]] = tmp_path / f"run{len(outs)}b"
        argv[k] = str(out)
        for item in SMALL[argv[0]]:
            argv += ["--set", item]
        argv.append("--quiet")
        assert main(argv) == 0, (param.id, argv)
        assert (out / "summary.md").is_file()
        ran += 1
    assert ran >= 4
