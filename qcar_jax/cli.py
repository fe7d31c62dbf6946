"""Command line: ``qcar-jax reproduce | simulate | tune | sweep | bench``.

Errors in the input print one line ``qcar-jax: error: ...`` and exit with
status 2; nothing is left behind in the output directory.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main"]


def _reproduce(args: argparse.Namespace) -> int:
    from .config import PAPER_CONFIG, load_config, parse_config
    from .runs import run_config

    cfg = load_config(args.config) if args.config else parse_config(PAPER_CONFIG)
    print(f"Reproducing the chapter's simulation (section 5) into {args.out}/")
    run_config(cfg, args.out, verb="reproduce", overwrite=args.overwrite)
    print(f"Wrote figures fig03-fig16, summary.md and trajectories to {args.out}/")
    print((Path(args.out) / "summary.md").read_text())
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from .config import load_config
    from .runs import run_config

    cfg = load_config(args.config)
    print(f"Simulating {args.config} into {args.out}/")
    run_config(cfg, args.out, verb="simulate", overwrite=args.overwrite)
    print((Path(args.out) / "summary.md").read_text())
    return 0


def _overrides(items: list[str] | None) -> dict:
    import tomllib

    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: expected table.key=VALUE (VALUE in TOML syntax)")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"--set {item!r}: VALUE is not valid TOML ({e})") from None
    return out


def _tune(args: argparse.Namespace) -> int:
    from .tune import load_tune_config, run_tune
    from .tune_report import what_is_tuned

    cfg = load_tune_config(args.config, _overrides(args.set))
    action = "Resuming" if args.resume else "Tuning"
    word = what_is_tuned(cfg.poles)
    print(
        f"{action} {cfg.scheme} {word} from {args.config} into {args.out}/ ({cfg.steps} steps, batch {cfg.batch_size})"
    )
    r = run_tune(cfg, args.out, resume=args.resume, overwrite=args.overwrite, progress=not args.quiet)
    print((Path(args.out) / "summary.md").read_text())
    rej = r["rejected"]
    print(
        f"Rejected steps: {rej['non-finite']} non-finite, {rej['unstable']} unstable. "
        f"Best {word}: {args.out}/best_poles.json"
    )
    return 0


def _sweep(args: argparse.Namespace) -> int:
    if args.distributed:  # multi-host: the same command on every host
        import jax

        kw = {}
        if args.coordinator:
            kw = dict(coordinator_address=args.coordinator, num_processes=args.num_processes)
            kw["process_id"] = args.process_id
        jax.distributed.initialize(**kw)  # no arguments: detected from Slurm, Open MPI or a TPU pod
    from .sweep import load_sweep_config, run_sweep

    cfg = load_sweep_config(args.config, _overrides(args.set))
    runs = len(cfg.designs) * len(cfg.roads)
    print(f"Sweep {args.config}: {cfg.n} scenarios x {runs} design/road runs into {args.out}/")
    run_sweep(cfg, args.out, resume=args.resume, overwrite=args.overwrite, progress=not args.quiet)
    print((Path(args.out) / "summary.md").read_text())
    return 0


BENCH_EXTRAS = ("scipy", "control", "diffrax", "cma")  # the `bench` extra of pyproject.toml


def _bench(args: argparse.Namespace) -> int:
    import importlib.util

    missing = [m for m in BENCH_EXTRAS if importlib.util.find_spec(m) is None]
    if missing and not args.from_json:
        raise ValueError(
            f"bench: needs {', '.join(missing)} (the bench extra): pip install 'qcar_jax[bench]' "
            '(from a clone: pip install -e ".[bench]")'
        )
    from .bench.harness import bench

    return bench(args)


OVERWRITE_HELP = (
    "replace --out if it is an earlier `qcar-jax {verb}` output directory holding only its own files "
    "(anything else at --out is never deleted: an error instead)"
)


DESCRIPTION = """Simulate, tune and stress-test a nonlinear quarter-car active suspension under the
chapter's flatness-based controller and GPI disturbance observers (and baselines)."""
EPILOG = """examples:
  qcar-jax reproduce --out results/paper          the chapter's Figs. 3-16 and a summary
  qcar-jax simulate --config configs/paper.toml --out results/case
  qcar-jax tune --config configs/tune.toml --out results/tune_model
  qcar-jax sweep --config configs/mc_sprung_mass.toml --out results/mc
  qcar-jax bench                                  the quick benchmark (needs the bench extra)

--out is never a path holding anything qcar-jax did not write: an existing file or a
foreign directory is an error (exit 2). Re-running into an earlier output needs --overwrite;
tune and sweep continue an interrupted run with --resume. Errors in the input print one line
"qcar-jax: error: ..." and exit with status 2."""


CACHE_HELP = (
    "keep XLA's compiled programs in DIR (JAX's persistent compilation cache, created if missing): a "
    "rerun of the same study skips most of its compilation, with the same results bit for bit"
)


def _add_compile_cache(sp: argparse.ArgumentParser) -> None:
    sp.add_argument("--compile-cache", metavar="DIR", default=None, help=CACHE_HELP)


def _use_compile_cache(path: str) -> None:
    """JAX's persistent compilation cache in ``path`` (programs that took >= 1 s to compile)."""
    p = Path(path).expanduser()
    if p.exists() and not p.is_dir():
        raise ValueError(f"--compile-cache {path}: exists and is not a directory")
    p.mkdir(parents=True, exist_ok=True)
    import jax

    jax.config.update("jax_compilation_cache_dir", str(p))


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("qcar_jax")
    except metadata.PackageNotFoundError:  # run from a source tree without installing
        from . import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="qcar-jax",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"qcar-jax {_version()}")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reproduce", help="reproduce the chapter's Figs. 3-16 and a summary table")
    r.add_argument("--out", default="results/paper", help="output directory (default: results/paper)")
    r.add_argument("--config", default=None, help="TOML config (default: the built-in paper case)")
    r.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP.format(verb="reproduce"))
    _add_compile_cache(r)
    r.set_defaults(func=_reproduce)
    s = sub.add_parser("simulate", help="simulate a configured case, write trajectories and figures")
    s.add_argument("--config", required=True, help="TOML config, e.g. configs/paper.toml")
    s.add_argument("--out", required=True, help="output directory (must not exist yet, or be empty)")
    s.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP.format(verb="simulate"))
    _add_compile_cache(s)
    s.set_defaults(func=_simulate)
    t = sub.add_parser("tune", help="tune the poles by gradient descent over batches of scenarios")
    t.add_argument("--config", required=True, help="TOML tuning config, e.g. configs/tune.toml")
    t.add_argument("--out", required=True, help="run directory (history, checkpoints, plots, best poles)")
    t_mode = t.add_mutually_exclusive_group()
    t_mode.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    t_mode.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP.format(verb="tune"))
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument(
        "--set",
        action="append",
        metavar="TABLE.KEY=VALUE",
        help="override a config value (TOML syntax), e.g. --set tuning.scheme='\"lumped\"' (repeatable)",
    )
    _add_compile_cache(t)
    t.set_defaults(func=_tune)
    w = sub.add_parser("sweep", help="robustness sweep / Monte Carlo study over plants and roads")
    w.add_argument("--config", required=True, help="TOML sweep config, e.g. configs/mc_sprung_mass.toml")
    w.add_argument("--out", required=True, help="run directory (chunks, summary, figures)")
    w_mode = w.add_mutually_exclusive_group()
    w_mode.add_argument("--resume", action="store_true", help="skip the chunks already in --out")
    w_mode.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP.format(verb="sweep"))
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.add_argument(
        "--set",
        action="append",
        metavar="TABLE.KEY=VALUE",
        help="override a config value (TOML syntax), e.g. --set sweep.n=100 (repeatable)",
    )
    w.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() first (multi-host)")
    w.add_argument("--coordinator", default=None, help="with --distributed: host:port of process 0")
    w.add_argument("--num-processes", type=int, default=None, help="with --coordinator: number of processes")
    w.add_argument("--process-id", type=int, default=None, help="with --coordinator: this process's index")
    _add_compile_cache(w)
    w.set_defaults(func=_sweep)
    b = sub.add_parser("bench", help="benchmark against SciPy, python-control, diffrax and derivative-free tuning")
    from .bench.harness import add_arguments

    add_arguments(b)
    b.set_defaults(func=_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if getattr(args, "compile_cache", None):
            _use_compile_cache(args.compile_cache)
        return args.func(args)
    except ValueError as e:
        print(f"qcar-jax: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
