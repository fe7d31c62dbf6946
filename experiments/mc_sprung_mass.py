"""Monte Carlo study of sprung-mass uncertainty (configs/mc_sprung_mass.toml).

    python experiments/mc_sprung_mass.py [--out results/mc_sprung_mass] [--n N] [--resume]

ms ~ U(150, 400) kg while the controller assumes 216.75 kg; every sample on an
ISO 8608 class C road at 20 m/s (own realisation) and on the chapter's road;
the passive car, the paper's poles and the tuned poles of
``configs/tuned_poles.json`` (nominal-mass and robust tunings), both schemes.
Then the same study with the controller given each sample's true mass
(``flat_mass = "true"``, fewer samples), to separate the fragility due to that
one number. Writes each run directory, and the headline figure and table to
``docs/figures/`` and ``docs/mc_sprung_mass.md`` (quoted in the README).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tomllib
from pathlib import Path

# One JAX device per core, before JAX starts: the sweep runs a chunk on each at once.
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

from qcar_jax.io import write_text  # noqa: E402
from qcar_jax.sweep import parse_sweep_config, run_sweep  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "results" / "mc_sprung_mass"))
    ap.add_argument("--n", type=int, default=None, help="override sweep.n (default: the config's 10 000)")
    ap.add_argument("--n-true", type=int, default=2000, help="samples of the flat_mass = 'true' variant")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    cfg_path = REPO / "configs" / "mc_sprung_mass.toml"
    base = tomllib.loads(cfg_path.read_text())
    if args.n is not None:
        base["sweep"]["n"] = args.n
    out = Path(args.out)
    figs = REPO / "docs" / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    texts = []
    for variant, over in (("nominal_mass", {}), ("true_mass", {"flat_mass": "true", "n": args.n_true})):
        data = {**base, "sweep": {**base["sweep"], **over}}
        cfg = parse_sweep_config(data, base_dir=cfg_path.parent)
        run_dir = out / variant
        resume = args.resume and (run_dir / "config.json").is_file()
        if not resume and run_dir.exists():
            shutil.rmtree(run_dir)
        print(f"== {variant}: {cfg.n} samples x {len(cfg.designs) * len(cfg.roads)} runs -> {run_dir}", flush=True)
        run_sweep(cfg, run_dir, resume=resume, progress=not args.quiet)
        for name in ("cdf_comfort_road_holding.png", "stability_vs_mass.png"):
            shutil.copyfile(run_dir / name, figs / f"mc_sprung_mass_{variant}_{name}")
        body = (run_dir / "summary.md").read_text().split("\n", 1)[1]  # drop its title
        texts.append(f"## Controller with the {variant.replace('_', ' ')}\n" + body)
    doc = "# Monte Carlo study of sprung-mass uncertainty\n\nProduced by `python experiments/mc_sprung_mass.py`.\n\n"
    write_text(REPO / "docs" / "mc_sprung_mass.md", doc + "\n".join(texts))
    print(doc + "\n".join(texts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
