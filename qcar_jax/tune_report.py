"""Plots and tables of a tuning run: initial vs tuned poles on the validation set."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .costs import COST_NAMES, GRAVITY  # noqa: E402
from .evaluate import batch_objective, batch_rollouts, limit_cycle_figures  # noqa: E402
from .io import write_text  # noqa: E402
from .model import Poles  # noqa: E402
from .objective import PENALTIES  # noqa: E402
from .stability import stable_mass_range  # noqa: E402

__all__ = ["write_report", "validation_table"]


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def validation_table(cfg, poles: Poles, val_batch, val_passive) -> dict[str, Any]:
    """Means over the validation set of every cost, ratio and penalty; stability figures."""
    out = batch_objective(
        poles,
        val_batch,
        cfg.nominal,
        val_passive,
        scheme=cfg.scheme,
        objective=cfg.objective,
        m=cfg.m,
        digital=cfg.digital,
    )
    stable = np.asarray(out["costs"]["stable"]) > 0.5
    row: dict[str, Any] = {"objective": float(np.mean(out["total"]))}
    for k in COST_NAMES:
        v = np.asarray(out["costs"][k])
        row[k] = float(np.mean(v[stable])) if stable.any() else float("nan")
    for k in PENALTIES:
        row[f"pen_{k}"] = float(np.mean(out["penalties"][k]))
    for k, _ in cfg.objective.weights:
        v = np.asarray(out["ratios"][k])
        row[f"ratio_{k}"] = float(np.mean(v[stable])) if stable.any() else float("nan")
    row["diverged"] = int((~stable).sum())
    row.update(limit_cycle_figures(out))
    row["n"] = int(stable.size)
    lim = cfg.objective.limits
    row["force_limit_exceeded"] = int(np.sum(np.asarray(out["costs"]["peak_force"]) > lim.force_limit))
    row["rattle_exceeded"] = int(np.sum(np.asarray(out["costs"]["peak_travel"]) > lim.rattle_space))
    lo, hi = stable_mass_range(cfg.nominal, cfg.nominal, poles, cfg.scheme, cfg.m)
    row["stable_ms_low"], row["stable_ms_high"] = lo, hi  # continuous loop
    if cfg.digital is not None:
        from .digital import sampled_abscissa

        row["sampled_abscissa"] = float(
            sampled_abscissa(cfg.nominal, cfg.nominal, poles, cfg.scheme, cfg.digital, cfg.m)
        )
    row["_per_scenario"] = out
    return row


def _fmt(v: Any) -> str:
    if isinstance(v, (int, np.integer)):
        return str(v)
    if isinstance(v, float):
        return "nan" if not np.isfinite(v) else f"{v:.4g}"
    return str(v)


def write_report(cfg, tuner, out: Path, history, initial: Poles, best: Poles, val_batch, val_passive) -> dict[str, Any]:
    """Write plots and ``summary.md``; return the validation figures (initial, tuned, passive)."""
    out = Path(out)
    init_row = validation_table(cfg, initial, val_batch, val_passive)
    best_row = validation_table(cfg, best, val_batch, val_passive)
    init_out, best_out = init_row.pop("_per_scenario"), best_row.pop("_per_scenario")
    passive_row = {k: float(np.mean(np.asarray(val_passive[k]))) for k in COST_NAMES}

    steps = np.array([r["step"] for r in history])
    # Loss curves
    fig, ax = plt.subplots(figsize=(7, 4))
    if len(history):
        loss = np.array([r["loss"] for r in history])
        acc = np.array([r["accepted"] for r in history], bool)
        ax.semilogy(steps, loss, "-", color="C0", lw=1, label="mini-batch loss")
        if (~acc).any():
            ax.semilogy(steps[~acc], loss[~acc], "x", color="C3", label="rejected step")
        vs = [(r["step"] + 1, r["val_loss"]) for r in history if "val_loss" in r]
        if vs:
            ax.semilogy(*zip(*vs, strict=True), "o-", color="C1", ms=3, label="validation loss")
    ax.axhline(init_row["objective"], color="0.5", ls=":", label=f"initial {what_is_tuned(initial)} (validation)")
    ax.set_xlabel("step")
    ax.set_ylabel("objective (passive car's terms = 1 each)")
    ax.set_title(f"Tuning, {cfg.scheme} scheme")
    ax.legend(fontsize=8)
    _save(fig, out / "loss.png")

    # Each term
    terms = [f"ratio_{k}" for k, _ in cfg.objective.weights] + [f"pen_{k}" for k in PENALTIES]
    fig, axs = plt.subplots(int(np.ceil(len(terms) / 3)), 3, figsize=(11, 2.4 * np.ceil(len(terms) / 3)), squeeze=False)
    for ax, k in zip(axs.ravel(), terms, strict=False):
        v = np.array([r.get(k, np.nan) for r in history])
        ax.plot(steps, v, lw=1)
        ax.set_title(
            k.replace("ratio_", "").replace("pen_", "penalty: ") + (" / passive" if k.startswith("ratio_") else ""),
            fontsize=9,
        )
        ax.set_xlabel("step", fontsize=8)
    for ax in axs.ravel()[len(terms) :]:
        ax.axis("off")
    _save(fig, out / "terms.png")

    # Time responses on validation roads
    show = _pick_examples(val_batch)
    tr_i = batch_rollouts(initial, val_batch, cfg.nominal, scheme=cfg.scheme, m=cfg.m, digital=cfg.digital)
    tr_b = batch_rollouts(best, val_batch, cfg.nominal, scheme=cfg.scheme, m=cfg.m, digital=cfg.digital)
    tr_p = batch_rollouts(Poles.paper(), val_batch, cfg.nominal, scheme="passive", m=cfg.m)
    fig, axs = plt.subplots(len(show), 2, figsize=(11, 2.6 * len(show)), squeeze=False)
    t = np.asarray(tr_b.t[0])
    for row, i in zip(axs, show, strict=True):
        for tr, lab, c, lw in ((tr_i, "initial", "C3", 1.0), (tr_b, "tuned", "C0", 1.0), (tr_p, "passive", "k", 0.8)):
            ok = np.asarray(tr.ok[i])
            acc = np.where(ok, np.asarray(tr.zs_ddot[i]), np.nan)
            row[0].plot(t, acc, color=c, lw=lw, label=lab)
            ratio = np.where(ok, float(val_batch.cars.kt[i]) * (np.asarray(tr.zr[i]) - np.asarray(tr.zu[i])), np.nan)
            ratio = ratio / ((float(val_batch.cars.ms[i]) + float(val_batch.cars.mu[i])) * GRAVITY)
            row[1].plot(t, ratio, color=c, lw=lw, label=lab)
        ms_i = float(val_batch.cars.ms[i])
        row[0].set_title(f"{val_batch.labels[i]}, ms = {ms_i:.1f} kg: body acceleration", fontsize=9)
        row[1].set_title("dynamic tyre load ratio", fontsize=9)
        row[0].set_ylabel("zs'' [m/s^2]")
        lim = np.nanpercentile(np.abs(np.asarray(tr_p.zs_ddot[i])), 99.9) * 4
        row[0].set_ylim(-lim, lim)
        row[1].set_ylim(-1.5, 1.5)
        row[0].legend(fontsize=7, loc="upper right")
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    _save(fig, out / "responses.png")

    # Comfort vs road holding, per validation scenario
    fig, ax = plt.subplots(figsize=(6, 5))
    word = what_is_tuned(initial)
    for o, lab, c, mk in ((init_out, f"initial {word}", "C3", "x"), (best_out, f"tuned {word}", "C0", "o")):
        st = np.asarray(o["costs"]["stable"]) > 0.5
        x = np.asarray(o["costs"]["rms_tyre"]) / np.asarray(val_passive["rms_tyre"])
        y = np.asarray(o["costs"]["wk_rms_acc"]) / np.asarray(val_passive["wk_rms_acc"])
        ax.scatter(x[st], y[st], marker=mk, color=c, s=18, label=f"{lab} ({(~st).sum()} diverged, not shown)")
    ax.plot([1], [1], "ks", label="passive car")
    ax.axhline(1, color="0.7", lw=0.8)
    ax.axvline(1, color="0.7", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("RMS dynamic tyre load / passive")
    ax.set_ylabel("RMS Wk-weighted body acceleration / passive")
    ax.set_title("Comfort vs road holding, validation scenarios", fontsize=10)
    ax.legend(fontsize=8)
    _save(fig, out / "comfort_vs_road_holding.png")

    keys = ["objective"] + [f"ratio_{k}" for k, _ in cfg.objective.weights] + list(COST_NAMES)
    keys += [f"pen_{k}" for k in PENALTIES] + [
        "diverged",
        "limit_cycles",
        "saturated",
        "force_limit_exceeded",
        "rattle_exceeded",
        "stable_ms_low",
        "stable_ms_high",
    ]
    lines = [
        f"# Tuning result ({cfg.scheme} scheme)",
        "",
        f"Validation set: {init_row['n']} scenarios (seed {cfg.validation_seed}); costs and ratios (per-scenario",
        "cost / passive cost) are means over the scenarios that did not diverge (`diverged` counts the others);",
        "penalties and the objective are means over all of them. `limit_cycles`: rollouts that stayed bounded",
        "with an unstable linearised loop (held by the force limit: not working); `saturated`: mean fraction of",
        "the time the command sat at the force limit (digital loop).",
        "",
        f"Initial parameters: {_poles_str(initial)}  ",
        f"Tuned parameters:   {_poles_str(best)}",
        "",
        "| quantity | initial | tuned | passive |",
        "|---|---|---|---|",
    ]
    for k in keys:
        p = passive_row.get(k, "")
        lines.append(f"| {k} | {_fmt(init_row[k])} | {_fmt(best_row[k])} | {_fmt(p) if p != '' else ''} |")
    improvement = 1 - best_row["objective"] / init_row["objective"] if init_row["objective"] > 0 else float("nan")
    lines += [
        "",
        f"Validation objective: {init_row['objective']:.4g} -> {best_row['objective']:.4g} "
        f"({100 * improvement:.1f} % lower).",
    ]
    write_text(out / "summary.md", "\n".join(lines) + "\n")
    return {"validation": {"initial": init_row, "tuned": best_row, "passive": passive_row}, "improvement": improvement}


def what_is_tuned(p: Any) -> str:
    """The words for a structure's parameters: "poles" for the chapter's five, else "parameters"
    (an Extended's roots and settings, a baseline's weights, a FixedOrder's modes and gains)."""
    return "poles" if isinstance(p, Poles) else "parameters"


def _poles_str(p: Any) -> str:
    from .params import flat_values

    return ", ".join(f"{k} = {v:.4g}" for k, v in flat_values(p).items())


def _pick_examples(batch) -> list[int]:
    """Up to three validation scenarios with different road labels (paper road first)."""
    seen, out = set(), []
    order = sorted(range(len(batch.labels)), key=lambda i: (batch.labels[i] != "paper road", i))
    for i in order:
        kind = batch.labels[i].split()[0]
        if kind not in seen:
            seen.add(kind)
            out.append(i)
        if len(out) == 3:
            break
    return out
