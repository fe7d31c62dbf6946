"""Digital implementation: which poles survive a sampled-data loop, and what tuning for it buys.

    python experiments/digital.py [--out results/digital] [--reuse] [--quick]

1. Lowest stable sample rate of the paper's poles for both schemes and every observer
   discretisation (:func:`qcar_jax.digital.lowest_stable_rate`, linearised sampled loop),
   confirmed by nonlinear sampled rollouts on the chapter's road just below and above it
   (where that is affordable: a 16 MHz rollout of 12 s is not; there the unstable side's
   growth rate is checked against the predicted one instead).
2. Poles tuned for Ts = 1 ms and 0.5 ms (``configs/digital_1ms.toml``,
   ``configs/digital_05ms.toml``: ZOH observer, 0.1 mm noise, 10 um ADC, 3 kN, 20 Hz
   actuator), their comfort and road holding on the tuning validation set against the
   continuous-time ideal (the continuously tuned poles of ``configs/tuned_poles.json``, the
   paper's poles) and the passive car.
3. Objective vs sample rate for the paper and tuned poles.

Writes ``<out>/summary.md`` / ``summary.json`` (with provenance) and
``docs/figures/digital_*.png``. ``--reuse`` takes tuning runs already in ``<out>/tune_*`` and
the rate study already in ``<out>/rates.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import qcar_jax as q  # noqa: E402
from qcar_jax.digital import METHODS, Digital, lowest_stable_rate, sampled_abscissa, stable_rates  # noqa: E402
from qcar_jax.evaluate import batch_objective  # noqa: E402
from qcar_jax.io import provenance, write_json, write_text  # noqa: E402
from qcar_jax.stability import closed_loop_abscissa  # noqa: E402
from qcar_jax.tune import POLE_NAMES, Tuner, load_tune_config, run_tune  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FIG = REPO / "docs" / "figures"
CAR = q.QuarterCar.paper()
PAPER = q.Poles.paper()
TUNE_RUNS = (("digital_1ms", 1e-3), ("digital_05ms", 5e-4))


def _poles(d: dict) -> q.Poles:
    return q.Poles(**{k: float(d[k]) for k in POLE_NAMES})


def _fmt_rate(r: float) -> str:
    if not math.isfinite(r):
        return "none below 1 GHz"
    for unit, f in (("MHz", 1e6), ("kHz", 1e3)):
        if r >= f:
            return f"{r / f:.3g} {unit}"
    return f"{r:.3g} Hz"


def confirm(poles, scheme, method, rate, T, delay=False) -> dict:
    """A nonlinear sampled rollout on the paper road: bounded?, peak |u| and |zs|, vs the continuous loop."""
    save = max(1e-3, 1.0 / rate)
    save = (1.0 / rate) * round(save * rate)
    n = round(T / save)
    T = n * save
    dig = Digital(Ts=1.0 / rate, method=method, delay=delay)
    t0 = time.perf_counter()
    tr = q.simulate(CAR, poles, q.roads.paper(), scheme=scheme, T=T, save_dt=save, digital=dig)
    ok = np.asarray(tr.ok)
    u = np.abs(np.asarray(tr.u))[ok]
    return {
        "rate_hz": rate,
        "T": T,
        "bounded": bool(tr.stable),
        "diverged_at_s": None if bool(tr.stable) else float(np.asarray(tr.t)[np.argmin(ok)]),
        "peak_u": float(u.max()) if u.size else math.nan,
        "sigma": float(sampled_abscissa(CAR, CAR, poles, scheme, dig)),
        "wall_s": time.perf_counter() - t0,
    }


def part_rates(quick: bool) -> dict:
    out = {}
    cont = {}
    for scheme in ("model", "lumped"):
        cont[scheme] = float(
            np.max(np.abs(np.asarray(q.simulate(CAR, PAPER, q.roads.paper(), scheme=scheme, T=12.0).u)))
        )
        for method in METHODS:
            for delay in (False, True):
                key = f"{scheme}/{method}" + ("/delay" if delay else "")
                thr = lowest_stable_rate(CAR, CAR, PAPER, scheme, Digital(Ts=1e-3, method=method, delay=delay))
                row = {"threshold_hz": thr}
                if not delay and math.isfinite(thr):
                    if thr < 1e5:  # affordable: 12-s rollouts at half and twice the threshold
                        row["below"] = confirm(PAPER, scheme, method, thr / 2, 12.0)
                        row["above"] = confirm(PAPER, scheme, method, thr * 2, 12.0)
                    elif not quick:  # MHz rates: the unstable side only, over a short horizon
                        row["below"] = confirm(PAPER, scheme, method, 1e6, 0.3)
                out[key] = row
                print(f"  {key}: lowest stable rate {_fmt_rate(thr)}", flush=True)
    # The slower poles of numerics.md, ZOH: both sides affordable.
    slow = q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0)
    thr = lowest_stable_rate(CAR, CAR, slow, "model", Digital(Ts=1e-3))
    row = {"threshold_hz": thr}
    if not quick:
        row["below"] = confirm(slow, "model", "zoh", thr / 2, 10.0)
        row["above"] = confirm(slow, "model", "zoh", thr * 2, 10.0)
    out["slow 4/0.7/80/3/80 model/zoh"] = row
    return {"rates": out, "continuous_peak_u": cont}


def figure_stability(path: Path) -> None:
    rates = np.geomspace(10.0, 1e9, 241)
    fig, axs = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, scheme in zip(axs, ("model", "lumped"), strict=True):
        for method, c in zip(METHODS, ("C0", "C1", "C2"), strict=True):
            for delay, ls in ((False, "-"), (True, ":")):
                s = stable_rates(CAR, CAR, PAPER, scheme, Digital(Ts=1e-3, method=method, delay=delay), rates)
                lab = method + (" + 1-sample delay" if delay else "")
                ax.plot(rates, np.sign(s) * np.log10(1 + np.abs(s)), ls, color=c, label=lab, lw=1.2)
        a = float(closed_loop_abscissa(CAR, CAR, PAPER, scheme))
        ax.axhline(np.sign(a) * np.log10(1 + abs(a)), color="k", lw=0.8, ls="--", label="continuous loop")
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_xscale("log")
        ax.set_xlabel("sample rate [Hz]")
        ax.set_title(f"paper poles, scheme {scheme}: sampled loop log(rho)/Ts", fontsize=9)
        ax.grid(alpha=0.3)
    axs[0].set_ylabel("sign(s) log10(1 + |s|),  s = log(rho)/Ts [1/s]\n(> 0: unstable)")
    axs[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def part_tuning(out: Path, reuse: bool, steps: int | None) -> dict:
    res = {}
    for name, Ts in TUNE_RUNS:
        run_dir = out / f"tune_{name.split('_')[1]}"
        over = {} if steps is None else {"tuning.steps": steps}
        cfg = load_tune_config(REPO / "configs" / f"{name}.toml", over)
        if reuse and (run_dir / "summary.json").is_file():
            r = json.loads((run_dir / "summary.json").read_text())
            print(f"  {name}: kept {run_dir}", flush=True)
        else:
            if run_dir.exists():
                shutil.rmtree(run_dir)
            t0 = time.perf_counter()
            r = run_tune(cfg, run_dir, progress=False)
            r["wall_s"] = time.perf_counter() - t0
        res[name] = {"cfg": cfg, "run": r, "Ts": Ts}
    return res


def evaluate_designs(tuned: dict) -> dict:
    """Every design on the validation set of each digital config, digital and continuous."""
    cont_tuned = _poles(json.loads((REPO / "configs" / "tuned_poles.json").read_text())["model"])
    table = {}
    for name, t in tuned.items():
        cfg = t["cfg"]
        tuner = Tuner(cfg)
        vb, vp = tuner.validation_batch()
        best = _poles(t["run"]["best_poles"])
        designs = [
            ("tuned for this loop, digital", best, cfg.digital),
            ("same poles, continuous ideal", best, None),
            ("start poles, digital", cfg.poles, cfg.digital),
            ("continuously tuned (tuned_poles.json), continuous ideal", cont_tuned, None),
            ("continuously tuned, digital", cont_tuned, cfg.digital),
            ("paper poles, continuous ideal", PAPER, None),
            ("paper poles, digital", PAPER, cfg.digital),
        ]
        rows = {}
        for label, poles, dig in designs:
            o = batch_objective(poles, vb, cfg.nominal, vp, scheme=cfg.scheme, objective=cfg.objective, digital=dig)
            st = np.asarray(o["costs"]["stable"]) > 0.5
            row = {
                "poles": {k: float(getattr(poles, k)) for k in POLE_NAMES},
                "objective": float(np.mean(o["total"])),
                "diverged": int((~st).sum()),
                "n": int(st.size),
                "alpha": float(np.max(np.asarray(o["alpha"]))),
            }
            for k, key in (("comfort", "wk_rms_acc"), ("road_holding", "rms_tyre")):
                row[k] = float(np.mean(np.asarray(o["ratios"][key])[st])) if st.any() else math.nan
            pf = np.asarray(o["costs"]["peak_force"])[st]
            row["mean_peak_force"] = float(pf.mean()) if st.any() else math.nan
            row["over_force_limit"] = int(np.sum(pf > cfg.objective.limits.force_limit))
            rows[label] = row
        table[name] = rows
    return table


def objective_vs_rate(tuned: dict, rates: list[float]) -> dict:
    """Validation objective of the paper, start and tuned poles with the 1-ms config's parts at each rate."""
    cfg = tuned["digital_1ms"]["cfg"]
    tuner = Tuner(cfg)
    vb, vp = tuner.validation_batch()
    designs = {"paper": PAPER, **{f"tuned {n}": _poles(t["run"]["best_poles"]) for n, t in tuned.items()}}
    out = {k: [] for k in designs}
    for r in rates:
        dig = cfg.digital.replace(Ts=1.0 / r)
        for k, p in designs.items():
            o = batch_objective(p, vb, cfg.nominal, vp, scheme=cfg.scheme, objective=cfg.objective, digital=dig)
            out[k].append(float(np.mean(o["total"])))
        print(f"  objective at {r:g} Hz: " + ", ".join(f"{k} {v[-1]:.3g}" for k, v in out.items()), flush=True)
    cont = {}
    for k, p in designs.items():
        o = batch_objective(p, vb, cfg.nominal, vp, scheme=cfg.scheme, objective=cfg.objective)
        cont[k] = float(np.mean(o["total"]))
    return {"rates": rates, "digital": out, "continuous": cont}


def figure_objective(path: Path, ovr: dict) -> None:
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for (k, v), c in zip(ovr["digital"].items(), ("C3", "C0", "C2"), strict=False):
        ax.plot(ovr["rates"], v, "o-", color=c, label=f"{k}, digital")
        ax.axhline(ovr["continuous"][k], color=c, ls="--", lw=0.8, label=f"{k}, continuous ideal")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("sample rate [Hz] (ZOH observer, noise, ADC, 3 kN, 20 Hz actuator)")
    ax.set_ylabel("validation objective (1-ms config)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_responses(path: Path, tuned: dict) -> None:
    """The paper road: the 1-ms tuned poles as a digital loop vs the continuous ideal and passive."""
    cfg = tuned["digital_1ms"]["cfg"]
    best = _poles(tuned["digital_1ms"]["run"]["best_poles"])
    road, T = q.roads.paper(), 12.0
    runs = [
        ("passive", q.simulate(CAR, PAPER, road, scheme="passive", T=T), "k"),
        ("paper poles, continuous", q.simulate(CAR, PAPER, road, scheme="model", T=T), "C3"),
        ("tuned 1 ms, continuous ideal", q.simulate(CAR, best, road, scheme="model", T=T), "C1"),
        ("tuned 1 ms, digital 1 kHz", q.simulate(CAR, best, road, scheme="model", T=T, digital=cfg.digital), "C0"),
    ]
    fig, axs = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for lab, tr, c in runs:
        t = np.asarray(tr.t)
        axs[0].plot(t, np.asarray(tr.zs), color=c, lw=1, label=lab)
        axs[1].plot(t, np.asarray(tr.zs_ddot), color=c, lw=0.8, label=lab)
        axs[2].plot(t, np.asarray(tr.u), color=c, lw=0.8, label=lab)
    axs[0].set_ylabel("zs [m]")
    axs[1].set_ylabel("zs'' [m/s^2]")
    axs[2].set_ylabel("force [N]")
    axs[2].set_xlabel("t [s]")
    axs[0].legend(fontsize=7)
    axs[0].set_title("chapter's road; digital: ZOH observer, 0.1 mm noise, 10 um ADC, 3 kN, 20 Hz actuator", fontsize=9)
    for ax in axs:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary_md(rates: dict, table: dict, tuned: dict, ovr: dict) -> str:
    L = ["# Digital implementation: results", ""]
    L += ["## Lowest stable sample rate of the paper's poles (linearised sampled loop; rollouts, chapter's road)", ""]
    L += ["| scheme / observer discretisation | lowest stable rate | rollout below (rate, horizon) | rollout above |"]
    L += ["|---|---|---|---|"]

    def side(d):
        if d is None:
            return "-"
        verdict = "bounded" if d["bounded"] else f"diverged at {d['diverged_at_s']:.3g} s"
        return (
            f"{_fmt_rate(d['rate_hz'])}, {d['T']:.3g} s: {verdict} (peak u {d['peak_u']:.4g} N, s = {d['sigma']:.3g}/s)"
        )

    for k, r in rates["rates"].items():
        L.append(f"| {k} | {_fmt_rate(r['threshold_hz'])} | {side(r.get('below'))} | {side(r.get('above'))} |")
    L += ["", f"Continuous loop, peak |u| on this road: {rates['continuous_peak_u']}", ""]
    for name, rows in table.items():
        t = tuned[name]
        L += [f"## {name} (Ts = {t['Ts'] * 1e3:g} ms), validation set ({next(iter(rows.values()))['n']} scenarios)", ""]
        L += [
            "| design | poles wc/zc/wo/zo/po | objective | Wk comfort / passive | RMS tyre load / passive |"
            " mean peak force [N] | over 3 kN | diverged | linearised decay rate [1/s] (< 0: stable) |"
        ]
        L += ["|---|---|---|---|---|---|---|---|---|"]
        for lab, r in rows.items():
            p = "/".join(f"{r['poles'][k]:.3g}" for k in POLE_NAMES)
            L.append(
                f"| {lab} | {p} | {r['objective']:.4g} | {r['comfort']:.3f} | {r['road_holding']:.3f} | "
                f"{r['mean_peak_force']:.0f} | {r['over_force_limit']} | {r['diverged']} | {r['alpha']:.3g} |"
            )
        L += [
            "",
            f"Tuning run: {t['run'].get('wall_s', float('nan')):.0f} s, best step {t['run']['best_step']}, "
            f"rejected {t['run']['rejected']}.",
            "",
        ]
    L += ["## Objective vs sample rate (1-ms config's parts and validation set)", ""]
    L += ["| design | " + " | ".join(f"{r:g} Hz" for r in ovr["rates"]) + " | continuous ideal |"]
    L += ["|---|" + "---|" * (len(ovr["rates"]) + 1)]
    for k, v in ovr["digital"].items():
        L.append(f"| {k} | " + " | ".join(f"{x:.4g}" for x in v) + f" | {ovr['continuous'][k]:.4g} |")
    return "\n".join(L) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "results" / "digital"))
    ap.add_argument("--reuse", action="store_true", help="keep tuning runs already in <out>/tune_*")
    ap.add_argument("--quick", action="store_true", help="skip the slow confirmations and use fewer rates")
    ap.add_argument("--steps", type=int, default=None, help="override tuning.steps")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    FIG.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    print("1. lowest stable rates", flush=True)
    cache = out / "rates.json"
    if args.reuse and cache.is_file():
        rates = json.loads(cache.read_text())
        print(f"  kept {cache}", flush=True)
    else:
        rates = part_rates(args.quick)
        write_json(cache, rates)
    figure_stability(FIG / "digital_stability_vs_rate.png")
    print("2. tuning", flush=True)
    tuned = part_tuning(out, args.reuse, args.steps)
    cache = out / "designs.json"
    if args.reuse and cache.is_file():
        table = json.loads(cache.read_text())
    else:
        table = evaluate_designs(tuned)
        write_json(cache, table)
    print("3. objective vs rate", flush=True)
    # (sample periods must divide the scenarios' 1-ms grid)
    rate_grid = [1000.0, 2000.0, 4000.0] if args.quick else [1000.0, 2000.0, 4000.0, 8000.0, 16000.0]
    ovr = objective_vs_rate(tuned, rate_grid)
    figure_objective(FIG / "digital_objective_vs_rate.png", ovr)
    figure_responses(FIG / "digital_responses.png", tuned)

    md = summary_md(rates, table, tuned, ovr)
    write_text(out / "summary.md", md)
    cfgs = {n: t["cfg"].raw for n, t in tuned.items()}
    write_json(
        out / "summary.json",
        {
            "rates": rates,
            "designs": table,
            "objective_vs_rate": ovr,
            "tuned_poles": {n: t["run"]["best_poles"] for n, t in tuned.items()},
            "wall_s": time.perf_counter() - t0,
            "provenance": provenance({"configs": cfgs, "argv": sys.argv[1:]}, None),
        },
    )
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
