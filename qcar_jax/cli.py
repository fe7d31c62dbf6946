"""Command line: ``qcar-jax reproduce | simulate``.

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
    run_config(cfg, args.out)
    print(f"Wrote figures fig03-fig16, summary.md and trajectories to {args.out}/")
    print((Path(args.out) / "summary.md").read_text())
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from .config import load_config
    from .runs import run_config

    cfg = load_config(args.config)
    print(f"Simulating {args.config} into {args.out}/")
    run_config(cfg, args.out)
    print((Path(args.out) / "summary.md").read_text())
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qcar-jax", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reproduce", help="reproduce the chapter's Figs. 3-16 and a summary table")
    r.add_argument("--out", default="results/paper", help="output directory (default: results/paper)")
    r.add_argument("--config", default=None, help="TOML config (default: the built-in paper case)")
    r.set_defaults(func=_reproduce)
    s = sub.add_parser("simulate", help="simulate a configured case, write trajectories and figures")
    s.add_argument("--config", required=True, help="TOML config, e.g. configs/paper.toml")
    s.add_argument("--out", required=True, help="output directory")
    s.set_defaults(func=_simulate)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as e:
        print(f"qcar-jax: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
