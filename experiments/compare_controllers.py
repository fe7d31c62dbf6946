"""Every controller family side by side: tuned fronts, baselines, held-out roads, the H2 bound.

    python experiments/compare_controllers.py [--config configs/compare.toml] [--out results/compare]
        [--docs] [--quick]

1. Tunes each family of ``[families]`` (the chapter's five poles, the extended
   structure, LQR weights) with the project's tuner once per tyre-load weight
   of ``compare.tyre_weights`` (objective = Wk comfort ratio + w * tyre-load
   ratio + the force / rattle / stability penalties of ``[tune.objective]``),
   into ``OUT/runs/<family>_w<w>``. A finished run is reused, an interrupted
   one resumed from its checkpoint (rerun the same command).
2. Evaluates every tuned design and the fixed ones (passive, the paper's
   poles, skyhook, semi-active skyhook, LQR and LQG with default weights) on
   the tuning family's validation scenarios ("tuning set") and on held-out
   roads: the chapter's road and ISO 8608 classes x speeds of ``[compare]``
   (fresh seeds), plus each design's stable sprung-mass range.
3. Computes the H2 bound (:mod:`qcar_jax.h2bound`): the lowest Wk comfort
   ratio any controller reaches on the linearised car at a given tyre-load
   ratio and RMS force.
4. Writes ``compare.json`` (every number, config, seeds, versions),
   ``compare.md`` (tables, the target verdict) and figures
   ``compare_pareto.png``, ``compare_heldout.png``; ``--docs`` also copies them to
   ``docs/compare_controllers.md`` and ``docs/figures/``.

``--quick``: 2 steps, one weight per family, 2 roads per held-out set (a smoke run, minutes).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import shutil
import sys
import time
import tomllib
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import qcar_jax as q  # noqa: E402
from qcar_jax import compare as cmp  # noqa: E402
from qcar_jax import h2bound  # noqa: E402
from qcar_jax.io import config_hash, provenance, write_json, write_text  # noqa: E402
from qcar_jax.params import design_from_json, design_to_json, flat_values  # noqa: E402
from qcar_jax.scenarios import draw  # noqa: E402
from qcar_jax.tune import fixed_order_table, parse_tune_config, run_tune  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FAMILY_STYLE = {
    "chapter": ("C3", "s"),
    "extended": ("C0", "o"),
    "extended_bw": ("C1", "v"),
    "extended_robust": ("C4", "D"),
    "lqr": ("C2", "^"),
    "fixed_order": ("C5", "P"),
}
C_SKY = 3000.0  # [N s/m] of the fixed skyhook designs


def family_config(cfg: dict, family: str, w_tyre: float, quick: bool, start: object = None) -> dict:
    """The tuning config of one family at one tyre weight, started from ``start`` (a design's
    parameters: the previous weight's result) or from the family's tables."""
    d = copy.deepcopy(cfg["tune"])
    for k, v in cfg["families"][family].items():
        if k == "tyre_weights":  # the family's own weights (read by main)
            continue
        if k == "tuning":
            d["tuning"].update(v)
        else:
            d[k] = copy.deepcopy(v)
    d["objective"]["weights"] = {"wk_rms_acc": 1.0, "rms_tyre": float(w_tyre)}
    if start is not None:
        v = flat_values(start)
        if isinstance(start, q.Poles):
            d["poles"] = v
        elif isinstance(start, q.FixedOrder):
            d["fixed_order"] = fixed_order_table(start)
        elif isinstance(start, q.LQRWeights):
            d["lqr"] = v
        else:  # Extended: every root and setting explicit
            ext = {k: d["extended"][k] for k in ("lowpass", "reference") if k in d["extended"]}
            for name, n in (("wc", 2), ("zc", 2), ("wo", start.m), ("zo", start.m)):
                ext[name] = [v[f"{name}{i + 1}"] for i in range(n)]
            ext.update({k: x for k, x in v.items() if not k[-1].isdigit()})
            d["extended"] = ext
    if quick:
        d["tuning"].update(steps=2, batch_size=2, validate_every=1, checkpoint_every=1, T=3.0)
        d["validation"]["size"] = 2
    return d


def tune_family(
    cfg: dict, family: str, w: float, out: Path, quick: bool, log, start: object = None
) -> tuple[str, object, dict]:
    """Tune (or reuse / resume) one run; returns (scheme, best params, run summary)."""
    run = out / "runs" / f"{family}_w{w:g}"
    tc = parse_tune_config(family_config(cfg, family, w, quick, start))
    if (run / "config.json").is_file():
        prev = json.loads((run / "config.json").read_text()).get("config_hash")
        if prev != config_hash(tc.raw):
            raise ValueError(
                f"{run}: made by a different config (hash {prev} != {config_hash(tc.raw)}); use a new --out"
            )
    if (run / "summary.json").is_file() and (run / "best_poles.json").is_file():
        log(f"  {run.name}: finished earlier, reused")
        summary = json.loads((run / "summary.json").read_text())
    else:
        resume = (run / "checkpoint.npz").is_file()
        log(f"  {run.name}: tuning ({tc.steps} steps{', resumed' if resume else ''})")
        t0 = time.perf_counter()
        summary = run_tune(tc, run, resume=resume, progress=True)
        log(f"  {run.name}: done in {time.perf_counter() - t0:.0f} s, validation {summary['best_val_loss']:.4g}")
    scheme, params = design_from_json(json.loads((run / "best_poles.json").read_text())["design"])
    return scheme, params, summary


def fixed_designs() -> list[tuple[str, str, str, object]]:
    w = q.LQRWeights.default()
    return [
        ("passive", "passive", "passive", q.Poles.paper()),
        ("paper poles", "chapter (fixed)", "model", q.Poles.paper()),
        (f"skyhook {C_SKY:g}", "baseline", "skyhook", q.Skyhook(C_SKY)),
        (f"semi-active skyhook {C_SKY:g}", "baseline", "skyhook_semi", q.Skyhook(C_SKY)),
        ("LQR default", "baseline", "lqr", w),
        ("LQG default", "baseline", "lqg", q.LQG(w, q.KalmanNoise.iso8608("C", 20.0))),
    ]


def bound_curves(car: q.QuarterCar, quick: bool, band: tuple[float, float]) -> dict[str, list[dict]]:
    """H2 fronts (band-limited road) at r_force 1e-3 (force nearly free) and 0.03 (RMS force ~0.7 kN)."""
    qt = np.geomspace(1.0, 100.0, 6 if quick else 24)
    return {f"r={r:g}": h2bound.front(car, q_tyre=qt, r_force=(r,), band=band) for r in (1e-3, 0.03)}


def select(rows: list[dict], where: str, target: dict) -> dict | None:
    """The design of ``rows`` with the lowest Wk ratio on ``where`` within the tyre and force limits."""
    ok = [
        r
        for r in rows
        if r["eval"][where]["stable"] == 1.0
        and r["eval"][where]["ratio_rms_tyre"] <= target["tyre"]
        and r["eval"][where]["max_peak_force"] <= target["force"]
    ]
    return min(ok, key=lambda r: r["eval"][where]["ratio_wk_rms_acc"]) if ok else None


def _rel(path: str) -> str:
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def _pct(gain: float) -> str:
    return f"{100 * gain:.1f} % better" if gain >= 0 else f"{-100 * gain:.1f} % worse"


def _fmt(x: float, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}g}"


def markdown(res: dict) -> str:
    tgt, tr = res["target"], res["target_road"]
    lines = [
        "# Controller comparison",
        "",
        f"Generated by `python experiments/compare_controllers.py` on {res['provenance']['created']} "
        f"(config `{res['config_path']}`; every number in `compare.json`). Car: Table 1 (nonlinear), the "
        "controller knows it. Ratios are per-road ratios to the passive car on the same road, averaged; "
        "`peak u` and `peak travel` are the worst over the set.",
        "",
        f"Target (issue 7): on {tr} a Wk comfort ratio <= {tgt['comfort']:g} with tyre-load ratio <= "
        f"{tgt['tyre']:g} and peak force <= {tgt['force']:g} N.",
        "",
        "## Verdict",
        "",
    ]
    lines += res["verdict"]
    lines += [
        "",
        f"## Every design on the tuning set and on held-out {tr}",
        "",
        "Tuning set: the tuner's validation scenarios (" + res["tuning_set"] + "). "
        "`w` = tyre-load weight of the tuning objective.",
        "",
        f"| design | family | tuning: Wk | tuning: tyre | tuning: peak u [N] | {tr}: Wk | {tr}: tyre | "
        f"{tr}: RMS zs'' | {tr}: travel | {tr}: peak u [N] | {tr}: bounded | stable ms [kg] | fastest mode [rad/s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["designs"]:
        a, b = r["eval"]["tuning"], r["eval"][tr]
        lo, hi = r["mass_range"]
        lines.append(
            f"| {r['label']} | {r['family']} | {_fmt(a['ratio_wk_rms_acc'])} | {_fmt(a['ratio_rms_tyre'])} | "
            f"{_fmt(a['max_peak_force'], 4)} | {_fmt(b['ratio_wk_rms_acc'])} | {_fmt(b['ratio_rms_tyre'])} | "
            f"{_fmt(b['ratio_rms_acc'])} | {_fmt(b['ratio_rms_travel'])} | {_fmt(b['max_peak_force'], 4)} | "
            f"{b['stable']:.0%} | {_fmt(lo, 4)}-{_fmt(hi, 4)} | {_fmt(r['fastest_mode'], 2)} |"
        )
    lines += [
        "",
        "## Held-out roads (Wk comfort ratio / tyre-load ratio; `x`: some rollouts diverged)",
        "",
    ]
    sets = res["sets"]
    lines.append("| design | " + " | ".join(sets) + " |")
    lines.append("|---|" + "---|" * len(sets))
    for r in res["designs"]:
        if not r.get("show_heldout"):
            continue
        cells = []
        for s in sets:
            e = r["eval"][s]
            mark = "" if e["stable"] == 1.0 else " x"
            cells.append(f"{_fmt(e['ratio_wk_rms_acc'])} / {_fmt(e['ratio_rms_tyre'])}{mark}")
        lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
    lines += ["", "## The H2 bound (any controller, linearised car, Gaussian road)", ""]
    lines += res["bound_lines"]
    lines += ["", "![fronts](figures/compare_pareto.png)", "", "![held-out](figures/compare_heldout.png)", ""]
    return "\n".join(lines)


def figures(res: dict, out: Path) -> None:
    tr = res["target_road"]
    fig, axs = plt.subplots(1, 2, figsize=(12, 5), sharey=True)
    for ax, where, title in ((axs[0], "tuning", "tuning set"), (axs[1], tr, f"held-out {tr}")):
        ax.add_patch(
            plt.Rectangle(
                (0, 0), res["target"]["tyre"], res["target"]["comfort"], color="0.9", zorder=0, label="target region"
            )
        )
        for fam, (c, mk) in FAMILY_STYLE.items():
            rows = [r for r in res["designs"] if r["family"] == fam]
            if not rows:
                continue
            pts = [(r["eval"][where]["ratio_rms_tyre"], r["eval"][where]["ratio_wk_rms_acc"]) for r in rows]
            ax.plot(*zip(*pts, strict=True), mk, color=c, alpha=0.5, ms=6)
            keep = cmp.pareto(pts)
            ax.plot([pts[i][0] for i in keep], [pts[i][1] for i in keep], "-" + mk, color=c, label=f"{fam} (tuned)")
        for r in res["designs"]:
            if r["family"] in ("baseline", "chapter (fixed)"):
                e = r["eval"][where]
                ax.plot(e["ratio_rms_tyre"], e["ratio_wk_rms_acc"], "kx" if "LQ" in r["label"] else "k+", ms=9)
                ax.annotate(
                    r["label"],
                    (e["ratio_rms_tyre"], e["ratio_wk_rms_acc"]),
                    fontsize=7,
                    xytext=(4, 2),
                    textcoords="offset points",
                )
        for name, ls in (("r=0.001", ":"), ("r=0.03", "--")):
            b = res["bound"][name]
            ax.plot(
                [p["tyre_ratio"] for p in b], [p["aw_ratio"] for p in b], ls, color="0.3", label=f"H2 bound, {name}"
            )
        ax.plot(1, 1, "ko", label="passive")
        ax.set_xlim(0, 2.2)
        ax.set_ylim(0, 2.2)
        ax.set_xlabel("RMS dynamic tyre load / passive")
        ax.set_title(f"Comfort vs road holding, {title}")
        ax.grid(alpha=0.3)
    axs[0].set_ylabel("Wk-weighted RMS body acceleration / passive")
    axs[1].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "compare_pareto.png", dpi=110)
    plt.close(fig)

    shown = [r for r in res["designs"] if r.get("show_heldout") and r["label"] != "passive"]
    sets = res["sets"]
    fig, axs = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    x = np.arange(len(sets))
    for k, r in enumerate(shown):
        for ax, key in ((axs[0], "ratio_wk_rms_acc"), (axs[1], "ratio_rms_tyre")):
            y = [r["eval"][s][key] if r["eval"][s]["stable"] == 1.0 else np.nan for s in sets]
            ax.plot(x, y, "o-", ms=4, lw=1, label=r["label"], color=f"C{k % 10}")
    for ax, lab in ((axs[0], "Wk comfort / passive"), (axs[1], "tyre load / passive")):
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_ylabel(lab)
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axs[0].axhline(res["target"]["comfort"], color="0.5", ls="--", lw=0.8)
    axs[1].set_xticks(x, sets, rotation=30)
    axs[0].legend(fontsize=7, ncol=2)
    axs[0].set_title("Held-out roads (missing point: some rollouts diverged)")
    fig.tight_layout()
    fig.savefig(out / "compare_heldout.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "compare.toml"))
    ap.add_argument("--out", default="results/compare")
    ap.add_argument("--docs", action="store_true", help="also write docs/compare_controllers.md and its figures")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 steps, one weight, 2 roads per set")
    args = ap.parse_args(argv)
    cfg = tomllib.loads(Path(args.config).read_text())
    cc = cfg["compare"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(msg, flush=True)

    weights = cc["tyre_weights"][:1] if args.quick else cc["tyre_weights"]
    base = parse_tune_config(family_config(cfg, next(iter(cfg["families"])), weights[0], args.quick))
    car, nominal = base.car, base.nominal
    t_start = base.objective.limits.t_start

    designs: list[dict] = []
    t0 = time.perf_counter()
    log("Tuning the families")
    warm = bool(cc.get("warm_start", True))
    for fam in cfg["families"]:
        start = None
        fam_w = cfg["families"][fam].get("tyre_weights", weights)
        fam_w = fam_w[:1] if args.quick else fam_w
        for w in sorted(fam_w, reverse=True):  # continuation: each weight starts from the last result
            scheme, params, summary = tune_family(cfg, fam, w, out, args.quick, log, start if warm else None)
            start = params
            designs.append(
                dict(
                    label=f"{fam} w={w:g}",
                    family=fam,
                    scheme=scheme,
                    params=params,
                    w_tyre=w,
                    tune=dict(
                        best_val_loss=summary["best_val_loss"],
                        initial_val_loss=summary["initial_val_loss"],
                        wall_s=summary.get("wall_s"),
                    ),
                )
            )
    for label, fam, scheme, params in fixed_designs():
        designs.append(dict(label=label, family=fam, scheme=scheme, params=params))

    log("Evaluating")
    n_roads = 2 if args.quick else int(cc["heldout_roads"])
    sets = cmp.road_sets(
        car,
        tuple(cc["heldout_classes"]),
        tuple(float(v) for v in cc["heldout_speeds"]),
        n_roads,
        float(cc["heldout_T"]),
        int(cc["heldout_seed"]),
    )
    tuning_set = draw(
        base.validation,
        car,
        jax.random.PRNGKey(base.validation_seed),
        base.validation_size,
        base.T,
        base.dt,
        base.road_interp,
    )
    sets = {"tuning": tuning_set, **sets}
    passive = cmp.passive_of(sets, nominal, t_start)
    lo_ms, hi_ms = (float(x) for x in cc["mass_range"])
    for d in designs:
        d["eval"] = cmp.evaluate(
            d["scheme"],
            d["params"],
            sets,
            nominal,
            t_start=t_start,
            force_limit=base.objective.limits.force_limit,
            rattle_space=base.objective.limits.rattle_space,
            passive=passive,
        )
        d["mass_range"] = cmp.mass_range(nominal, d["params"], d["scheme"], lo_ms, hi_ms)
        d["fastest_mode"] = cmp.fastest_mode(nominal, d["params"], d["scheme"])
        log(
            f"  {d['label']:32s} tuning Wk {d['eval']['tuning']['ratio_wk_rms_acc']:.3f} "
            f"tyre {d['eval']['tuning']['ratio_rms_tyre']:.3f}"
        )

    tr = cc["target_road"]
    target = {
        "comfort": float(cc["target_comfort"]),
        "tyre": float(cc["target_tyre"]),
        "force": float(cc["target_force"]),
    }
    speed = float(tr.split("@")[1])
    band = (0.011 * speed, 2.83 * speed)  # [Hz]: the ISO generator's spatial band at the target speed
    bound = bound_curves(nominal, args.quick, band)
    b_force = h2bound.at_tyre_ratio(nominal, 0.03, target["tyre"], iters=30, band=band)
    b_free = h2bound.at_tyre_ratio(nominal, 1e-4, target["tyre"], iters=30, band=band)
    b_white = h2bound.at_tyre_ratio(nominal, 0.03, target["tyre"], iters=30)
    bound_lines = [
        f"Road velocity band-limited like the generator ({band[0]:.2f}-{band[1]:.1f} Hz at {speed:g} m/s). At "
        f"tyre-load ratio {target['tyre']:g}: Wk ratio >= {b_free['aw_ratio']:.3f} with unlimited force (RMS u "
        f"{b_free['u']:.0f} N, RMS zs'' {b_free['acc_ratio']:.2f}x passive), >= {b_force['aw_ratio']:.3f} with RMS "
        f"u {b_force['u']:.0f} N (r_force 0.03; a 3 kN peak is ~3.3 RMS). With a white road velocity (no band "
        f"limits) the same bound is {b_white['aw_ratio']:.3f}: above the wheel hop the tyre follows the road "
        "whatever the force, so road content above the band carries tyre load no controller removes.",
        "",
        "The bound is the full-information H2-optimal controller of the linearised car, with the Wk filter and the "
        "road-shaping filter as states: for that Gaussian road model no causal controller, whatever its "
        "measurements, does better. It is not a design: it knows the road filter's states and its force "
        "content is unconstrained in frequency.",
    ]

    best_of = {fam: select([d for d in designs if d["family"] == fam], tr, target) for fam in FAMILY_STYLE}
    for best in best_of.values():
        if best:
            best["show_heldout"] = True
            best["label"] = best["label"] + " (best)"
    for d in designs:
        if d["family"] in ("baseline", "chapter (fixed)", "passive"):
            d["show_heldout"] = True

    verdict = []
    ext_best = best_of["extended"]
    for fam in FAMILY_STYLE:
        fam_rows = [d for d in designs if d["family"] == fam]
        if not fam_rows:
            continue
        b = best_of[fam]
        if b is None:
            best_any = min(
                fam_rows,
                key=lambda d: d["eval"][tr]["ratio_wk_rms_acc"] if d["eval"][tr]["stable"] == 1.0 else math.inf,
            )
            e = best_any["eval"][tr]
            verdict.append(
                f"- **{fam}**: no tuned design keeps tyre load <= {target['tyre']:g} and peak force <= "
                f"{target['force']:g} N on {tr}; lowest Wk ratio {_fmt(e['ratio_wk_rms_acc'])} "
                f"(tyre {_fmt(e['ratio_rms_tyre'])}, peak u {_fmt(e['max_peak_force'], 4)} N, "
                f"{best_any['label']})."
            )
        else:
            e = b["eval"][tr]
            ok = e["ratio_wk_rms_acc"] <= target["comfort"]
            verdict.append(
                f"- **{fam}**: best within the limits {b['label']}: Wk ratio "
                f"{_fmt(e['ratio_wk_rms_acc'])}, tyre {_fmt(e['ratio_rms_tyre'])}, peak u "
                f"{_fmt(e['max_peak_force'], 4)} N: target {'MET' if ok else 'not met'} "
                f"(comfort {_pct(1 - e['ratio_wk_rms_acc'])} than passive); stable for ms "
                f"{_fmt(b['mass_range'][0], 4)}-{_fmt(b['mass_range'][1], 4)} kg (controller at "
                f"{float(nominal.ms):g} kg), fastest closed-loop mode {_fmt(b['fastest_mode'], 2)} rad/s."
            )
    if ext_best is None or ext_best["eval"][tr]["ratio_wk_rms_acc"] > target["comfort"]:
        got = "no design" if ext_best is None else f"Wk ratio {ext_best['eval'][tr]['ratio_wk_rms_acc']:.3f}"
        verdict.append(
            f"- Not a physical limit: the H2 bound (full information) reaches Wk ratio {b_force['aw_ratio']:.3f} "
            f"at tyre ratio {target['tyre']:g} with {b_force['u']:.0f} N RMS force; the extended structure "
            f"(two position sensors, the chapter's observer) reaches {got} within the limits."
        )

    res = dict(
        config_path=_rel(args.config),
        config=cfg,
        quick=args.quick,
        provenance=provenance(cfg, cc["heldout_seed"]),
        target_road=tr,
        target=target,
        tuning_set=f"{base.validation_size} roads ISO 8608 C at 20 m/s, {base.T:g} s, seed {base.validation_seed}",
        sets=[s for s in sets if s != "tuning"],
        designs=[],
        bound={k: v for k, v in bound.items()},
        bound_at_target={"force_limited": b_force, "force_free": b_free},
        bound_lines=bound_lines,
        verdict=verdict,
        wall_s=time.perf_counter() - t0,
    )
    for d in designs:
        row = {k: v for k, v in d.items() if k != "params"}
        row["design"] = design_to_json(d["scheme"], d["params"])
        row["values"] = flat_values(d["params"])
        res["designs"].append(row)
    write_json(out / "compare.json", res)
    figures(res, out)
    md = markdown(res)
    write_text(out / "compare.md", md)
    if args.docs:
        (ROOT / "docs" / "figures").mkdir(parents=True, exist_ok=True)
        for f in ("compare_pareto.png", "compare_heldout.png"):
            shutil.copyfile(out / f, ROOT / "docs" / "figures" / f)
        write_text(ROOT / "docs" / "compare_controllers.md", md)
        write_json(ROOT / "docs" / "compare_controllers.json", res)
    log("\n".join(verdict))
    log(f"Wrote {out}/compare.md, compare.json, compare_pareto.png, compare_heldout.png ({res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
