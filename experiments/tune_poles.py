"""Tune the poles for both schemes on the two shipped configs; write configs/tuned_poles.json.

    python experiments/tune_poles.py [--out results/tune] [--steps N] [--resume]

Runs ``configs/tune.toml`` (nominal mass, mixed roads) and
``configs/tune_robust.toml`` (sprung mass 150-400 kg, controller at 216.75 kg)
for the "model" and "lumped" schemes, each into its own run directory
(``<out>/<config>_<scheme>``), then

- writes ``configs/tuned_poles.json`` = {"model", "lumped", "model_robust",
  "lumped_robust"} (atomically), with provenance beside it;
- checks every stable mass range found from the linearised loop against
  rollouts: 15 s on the paper road for ms on a 2 kg grid, and reports the
  range the rollouts stay bounded over;
- writes ``<out>/summary.md`` / ``summary.json``: paper vs tuned poles on each
  validation set (every cost term, the objective, limit violations, the
  stable mass range), the table the README quotes.

Each tuning run takes a few minutes on a 2-core CPU (``docs/benchmarks.md``).
``--resume`` continues runs whose directories already hold a checkpoint.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import qcar_jax as q
from qcar_jax.io import provenance, write_json, write_text
from qcar_jax.stability import contiguous_interval, stable_mass_range
from qcar_jax.tune import POLE_NAMES, Tuner, load_tune_config, run_tune
from qcar_jax.tune_report import validation_table

REPO = Path(__file__).resolve().parents[1]
_PAPER = {k: float(getattr(q.Poles.paper(), k)) for k in ("wc", "zc", "wo", "zo", "po")}
RUNS = [("tune", "model"), ("tune", "lumped"), ("tune_robust", "model"), ("tune_robust", "lumped")]
# The lumped scheme cannot be stabilised above ~300 kg by any poles in the tuning box (a random
# search of 4000 pole sets found 302 kg as the best upper end, every one unstable somewhere in
# 150-400 kg), and drawing masses it cannot stabilise drives the tuner to poles that are slightly
# unstable everywhere. Started from the paper's poles, its tuning on 150-290 kg also ended
# unstable everywhere (against the box edge, wo ~ po ~ 30); so it starts from the pole set of that
# random search with the widest stable range (100-302 kg) and draws ms from 150-290 kg.
OVERRIDES = {
    ("tune_robust", "lumped"): {
        "scenarios.perturb": {"ms": {"dist": "uniform", "low": 150.0, "high": 290.0}},
        "poles": {"wc": 15.0, "zc": 0.382, "wo": 30.73, "zo": 14.37, "po": 43.70},
    }
}
COLUMNS = [
    ("objective", "objective", "{:.3g}"),
    ("ratio_wk_rms_acc", "Wk comfort / passive", "{:.3f}"),
    ("ratio_rms_tyre", "RMS tyre load / passive", "{:.3f}"),
    ("rms_acc", "RMS zs'' [m/s^2]", "{:.3f}"),
    ("wk_rms_acc", "Wk RMS [m/s^2]", "{:.3f}"),
    ("vdv", "VDV [m/s^1.75]", "{:.2f}"),
    ("rms_tyre", "RMS tyre ratio", "{:.4f}"),
    ("peak_tyre", "peak tyre ratio", "{:.3f}"),
    ("rms_travel", "RMS travel [m]", "{:.4f}"),
    ("peak_travel", "peak travel [m]", "{:.3f}"),
    ("rms_force", "RMS force [N]", "{:.0f}"),
    ("peak_force", "peak force [N]", "{:.0f}"),
    ("rms_power", "RMS power [W]", "{:.0f}"),
    ("diverged", "diverged", "{}"),
    ("force_limit_exceeded", "over force limit", "{}"),
    ("rattle_exceeded", "over rattle space", "{}"),
]


def simulated_mass_range(
    poles: q.Poles, scheme: str, step: float = 2.0, lo: float = 50.0, hi: float = 700.0, T: float = 60.0
):
    """The contiguous ms interval around nominal over which 60-s rollouts (the paper road's
    bump and dip, then 45 s of the paper road's sines) stay bounded: long enough that an
    instability growing at 0.25 /s leaves the bounds."""
    car = q.QuarterCar.paper()
    grid = np.arange(lo, hi + step / 2, step)
    road = q.roads.paper()

    def one(ms):
        return q.simulate(car.replace(ms=ms), poles, road, scheme=scheme, T=T, nominal=car).stable

    stable = np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(grid)))
    return (*contiguous_interval(grid, stable, car.ms), float(stable.mean()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "results" / "tune"))
    ap.add_argument("--steps", type=int, default=None, help="override tuning.steps (quick looks)")
    ap.add_argument("--resume", action="store_true", help="continue runs that have a checkpoint")
    ap.add_argument("--tuned-json", default=str(REPO / "configs" / "tuned_poles.json"))
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--runs", nargs="*", default=None, help="re-run only these (tune_robust_lumped ...), keep others")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    results, tuned, timings, cfgs, overs = {}, {}, {}, {}, {}
    for cfg_name, scheme in RUNS:
        run_dir = out / f"{cfg_name}_{scheme}"
        key = scheme if cfg_name == "tune" else f"{scheme}_robust"
        if args.runs is not None and f"{cfg_name}_{scheme}" not in args.runs:
            prev = json.loads((run_dir / "summary.json").read_text())  # keep an earlier run
            results[key], tuned[key] = prev, prev["best_poles"]
            timings[f"{cfg_name}_{scheme}"] = prev.get("wall_s", float("nan"))
            cfgs[key], overs[key] = cfg_name, {"tuning.scheme": scheme, **OVERRIDES.get((cfg_name, scheme), {})}
            print(f"== {cfg_name} / {scheme}: kept {run_dir}", flush=True)
            continue
        over = {"tuning.scheme": scheme, **OVERRIDES.get((cfg_name, scheme), {})}
        cfgs[key], overs[key] = cfg_name, over
        if args.steps is not None:
            over["tuning.steps"] = args.steps
        cfg = load_tune_config(REPO / "configs" / f"{cfg_name}.toml", over)
        resume = args.resume and (run_dir / "checkpoint.npz").is_file()
        if not resume and run_dir.exists():
            shutil.rmtree(run_dir)
        print(f"== {cfg_name} / {scheme}: {cfg.steps} steps, batch {cfg.batch_size} -> {run_dir}", flush=True)
        t0 = time.perf_counter()
        r = run_tune(cfg, run_dir, resume=resume, progress=not args.quiet)
        timings[f"{cfg_name}_{scheme}"] = time.perf_counter() - t0
        tuned[key] = r["best_poles"]
        results[key] = r
        print(f"   {timings[f'{cfg_name}_{scheme}']:.0f} s; best poles {r['best_poles']}", flush=True)

    write_json(Path(args.tuned_json), tuned)
    write_json(Path(args.tuned_json).with_suffix(".provenance.json"), provenance({"runs": RUNS}, None))

    # Stable mass ranges: linearised loop and rollouts, paper vs tuned poles.
    car = q.QuarterCar.paper()
    ranges = {}
    for key, r in results.items():
        scheme = r["scheme"]
        rows = [("paper", "paper", r["initial_poles"])]
        if r["initial_poles"] != _PAPER:  # tuning started elsewhere: score the paper's poles too
            cfg = load_tune_config(REPO / "configs" / f"{cfgs[key]}.toml", overs[key])
            tu = Tuner(cfg)
            vb, vp = tu.validation_batch()
            row = validation_table(cfg, q.Poles.paper(), vb, vp)
            row.pop("_per_scenario")
            r["validation"]["paper"] = row
            rows = [("paper", "paper", _PAPER), ("start", "initial", r["initial_poles"])]
        else:
            r["validation"]["paper"] = r["validation"]["initial"]
        rows.append(("tuned", "tuned", r["best_poles"]))
        r["table_rows"] = rows
        for label, _, pd in rows:
            P = q.Poles(**pd)
            lin = stable_mass_range(car, car, P, scheme)
            sim = simulated_mass_range(P, scheme)
            ranges[f"{key}/{label}"] = {"linearised": lin, "simulated": sim[:2]}
            print(f"   {key} {label}: linearised {lin[0]:.1f}-{lin[1]:.1f}, rollouts {sim[0]:.0f}-{sim[1]:.0f}")

    lines = ["# Tuned poles: paper vs tuned on each validation set", ""]
    lines.append("Produced by `python experiments/tune_poles.py`; validation sets and costs as in each run's")
    lines.append("`summary.md` (means over non-diverged scenarios; objective and penalties over all).")
    lines.append("Stable mass range: the interval of sprung masses around 216.75 kg over which the loop linearised")
    lines.append("at rest is stable (4001-point scan), and over which 60-s paper-road rollouts stay bounded")
    lines.append("(2 kg grid, 50-700 kg); the controller always assumes 216.75 kg.")
    lines.append("")
    for cfg_name in ("tune", "tune_robust"):
        lines.append(f"## configs/{cfg_name}.toml")
        lines.append("")
        head = ["scheme", "poles", "wc", "zc", "wo", "zo", "po"] + [c[1] for c in COLUMNS]
        head += ["stable ms (lin.)", "stable ms (sim.)"]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for scheme in ("model", "lumped"):
            key = scheme if cfg_name == "tune" else f"{scheme}_robust"
            r = results[key]
            for label, vkey, pd in r["table_rows"]:
                v = r["validation"][vkey]
                rg = ranges[f"{key}/{label}"]
                cells = [scheme, label] + [f"{pd[k]:.4g}" for k in POLE_NAMES]
                cells += [fmt.format(v[k]) if np.isfinite(v[k]) else "-" for k, _, fmt in COLUMNS]
                for which in ("linearised", "simulated"):
                    a, b = rg[which]
                    cells.append(f"{a:.0f}-{b:.0f}" if np.isfinite(a) else "unstable")
                lines.append("| " + " | ".join(cells) + " |")
            pas = r["validation"]["passive"]
            cells = [scheme, "passive car"] + [""] * 5 + ["-", "1", "1"]
            cells += [fmt.format(pas[k]) for k, _, fmt in COLUMNS[3:13]] + ["-"] * 5
            lines.append("| " + " | ".join(cells) + " |")
        for scheme in ("model", "lumped"):
            key = scheme if cfg_name == "tune" else f"{scheme}_robust"
            r = results[key]
            lines.append("")
            gain = 1 - r["validation"]["tuned"]["objective"] / r["validation"]["paper"]["objective"]
            lines.append(
                f"{scheme}: validation objective {r['validation']['paper']['objective']:.4g} (paper) -> "
                f"{r['validation']['tuned']['objective']:.4g} (tuned), "
                f"{100 * gain:.1f} % lower; "
                f"{r['rejected']['non-finite']} non-finite and {r['rejected']['unstable']} destabilising steps "
                "rejected; "
                f"tuning took {timings[f'{cfg_name}_{scheme}']:.0f} s."
            )
        lines.append("")
    write_text(out / "summary.md", "\n".join(lines) + "\n")
    summary = {"tuned": tuned, "ranges": ranges, "timings_s": timings, "results": _jsonable(results)}
    write_json(out / "summary.json", summary)
    print("\n".join(lines))
    return 0


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.generic,)):
        return x.item()
    return x


if __name__ == "__main__":
    sys.exit(main())
