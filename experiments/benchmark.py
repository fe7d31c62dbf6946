"""The benchmark harness, full version, written to docs/benchmarks.md (+ .json).

    python experiments/benchmark.py                      # every section (about an hour here)
    python experiments/benchmark.py --only solvers,dfo   # re-measure some sections, keep the rest
    python experiments/benchmark.py --from-json docs/benchmarks.json   # re-render only

The measurements live in :mod:`qcar_jax.bench` (``qcar-jax bench`` runs the quick version).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from qcar_jax.bench.harness import add_arguments, bench

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    # This script's job is to rewrite its own report (still refused for a file that is not one).
    ap.set_defaults(out=str(REPO / "docs" / "benchmarks.md"), overwrite=True)
    args = ap.parse_args()
    args.full = True  # this script is the full version; `qcar-jax bench` is the quick one
    try:
        return bench(args)
    except ValueError as e:
        print(f"benchmark: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
