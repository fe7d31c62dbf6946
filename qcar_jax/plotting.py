"""Figures of the chapter (Figs. 3-16) and of any configured run."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .baselines import BASELINES  # noqa: E402

__all__ = ["scheme_figures", "summary_rows", "summary_markdown", "SIGNALS"]

SCHEME_LABEL = {
    "model": "controller (7) + observer (14)",
    "lumped": "controller (20) + observer (23)",
    "passive": "passive",
    "skyhook": "skyhook (ideal)",
    "skyhook_semi": "semi-active skyhook (clipped)",
    "lqr": "full-state LQR",
    "lqg": "LQG (Kalman filter from zs, zu)",
}
# (key, label, unit, function of a trajectory)
SIGNALS = (
    ("zs", "sprung mass displacement", "m", lambda tr: tr.zs),
    ("zs_ddot", "sprung mass acceleration", "m/s^2", lambda tr: tr.zs_ddot),
    ("travel", "suspension deflection zs - zu", "m", lambda tr: tr.zs - tr.zu),
    ("tyre", "tyre deflection zu - zr", "m", lambda tr: tr.zu - tr.zr),
    ("u", "control force", "N", lambda tr: tr.u),
)
_DIST_NAME = {"model": "perturbation xi(t)", "lumped": "lumped perturbation eps(t)"}


def _np(tr: Any) -> SimpleNamespace:
    """A trajectory's fields as NumPy arrays."""
    return SimpleNamespace(**{k: (None if v is None else np.asarray(v)) for k, v in vars(tr).items()})


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def scheme_figures(active: Any, passive: Any | None, scheme: str, out: Path, first_fig: int) -> list[Path]:
    """The seven figures of one scheme (chapter: Figs. 3-9 or 10-16); returns their paths.

    Baselines have no disturbance observer: their figures skip the estimated
    perturbation and flat output (five figures).
    """
    a = _np(active)
    p = _np(passive) if passive is not None else None
    out = Path(out)
    paths = []
    n = first_fig
    label = SCHEME_LABEL[scheme]
    for key, title, unit, f in SIGNALS[:4]:
        fig, ax = plt.subplots(figsize=(8, 3.6))
        ax.plot(a.t, f(a), color="C0", lw=1.2, label="active")
        if p is not None:  # on top, so a larger active response cannot hide it
            ax.plot(p.t, f(p), color="k", lw=0.9, alpha=0.75, label="passive")
        ax.set(xlabel="t [s]", ylabel=f"[{unit}]", title=f"Fig. {n}: {title}, {label}")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right")
        path = out / f"fig{n:02d}_{scheme}_{key}.png"
        _save(fig, path)
        paths.append(path)
        n += 1

    if scheme in BASELINES:  # no disturbance estimate to plot
        return paths + _force_figure(a, label, out, scheme, n)

    fig, (ax, ax_e) = plt.subplots(2, 1, figsize=(8, 5.4), sharex=True, height_ratios=(3, 2))
    ax.plot(a.t, a.disturbance, color="0.3", lw=2.0, label="actual")
    ax.plot(a.t, a.disturbance_hat, "--", color="C3", lw=1.2, label="estimated")
    ax.set(ylabel="[kg m/s^4]", title=f"Fig. {n}: {_DIST_NAME.get(scheme, 'perturbation')}, {label}")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
    _limit_startup(ax, a.t, a.disturbance, a.disturbance_hat)
    _error_axis(ax_e, a.t, a.disturbance - a.disturbance_hat, "[kg m/s^4]")
    ax_e.set_xlabel("t [s]")
    path = out / f"fig{n:02d}_{scheme}_disturbance.png"
    _save(fig, path)
    paths.append(path)
    n += 1

    fig, axes = plt.subplots(4, 2, figsize=(11, 8), sharex=True)
    names = ["L", "L'", "L''", "L'''"]
    units = ["kg m", "kg m/s", "kg m/s^2", "kg m/s^3"]
    for k in range(4):
        ax = axes[k, 0]
        ax.plot(a.t, a.flat[:, k], color="0.3", lw=2.0, label="actual")
        ax.plot(a.t, a.flat_hat[:, k], "--", color="C3", lw=1.2, label="estimated")
        ax.set_ylabel(f"{names[k]} [{units[k]}]")
        ax.grid(alpha=0.3)
        _limit_startup(ax, a.t, a.flat[:, k], a.flat_hat[:, k])
        _error_axis(axes[k, 1], a.t, a.flat[:, k] - a.flat_hat[:, k], f"[{units[k]}]")
    axes[0, 0].legend(loc="upper right")
    fig.suptitle(f"Fig. {n}: flat output and its derivatives, {label}")
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    path = out / f"fig{n:02d}_{scheme}_flat_output.png"
    _save(fig, path)
    paths.append(path)
    n += 1

    return paths + _force_figure(a, label, out, scheme, n)


def _error_axis(ax: Any, t: np.ndarray, err: np.ndarray, unit: str) -> None:
    """The estimation error (actual - estimated) on its own axis, start-up peak off scale."""
    ax.plot(t, err, color="C3", lw=1.0)
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_ylabel(f"error {unit}")
    ax.grid(alpha=0.3)
    _limit_startup(ax, t, err)


def _limit_startup(ax: Any, t: np.ndarray, *ys: np.ndarray, settle: float = 0.02) -> None:
    """Keep a start-up peak from compressing the scale: where the curves' peak exceeds 1.5x their
    peak after the first ``settle`` of the horizon, the y-range covers the later part and the
    start-up peak is named on the axis instead of drawn to scale."""
    later = t >= t[0] + settle * (t[-1] - t[0])
    if not np.any(later) or not np.any(~later):
        return
    lo = min(float(np.min(y[later])) for y in ys)
    hi = max(float(np.max(y[later])) for y in ys)
    span = hi - lo
    peak_y = max(ys, key=lambda y: float(np.max(np.abs(y))))
    i = int(np.argmax(np.abs(peak_y)))
    if span <= 0 or lo - 0.5 * span <= peak_y[i] <= hi + 0.5 * span:
        return
    ax.set_ylim(lo - 0.1 * span, hi + 0.1 * span)
    note = f"start-up peak {peak_y[i]:.3g} at t = {t[i]:.3g} s (off scale)"
    box = dict(facecolor="white", alpha=0.8, edgecolor="none", pad=1.0)  # readable over the curve
    ax.text(0.01, 0.95, note, transform=ax.transAxes, va="top", fontsize=8, color="C3", bbox=box)


def _force_figure(a: Any, label: str, out: Path, scheme: str, n: int) -> list[Path]:
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.plot(a.t, a.u, color="C2", lw=1.2)
    ax.set(xlabel="t [s]", ylabel="u [N]", title=f"Fig. {n}: control force, {label}")
    ax.grid(alpha=0.3)
    path = out / f"fig{n:02d}_{scheme}_force.png"
    _save(fig, path)
    return [path]


def summary_rows(results: dict[str, Any], t_start: float = 0.0) -> list[dict[str, Any]]:
    """Peak and RMS of each signal for each scheme (samples with t >= t_start)."""
    rows = []
    for key, title, unit, f in SIGNALS:
        row: dict[str, Any] = {"signal": key, "description": title, "unit": unit}
        for scheme, tr in results.items():
            a = _np(tr)
            x = np.asarray(f(a))[a.t >= t_start]
            row[f"{scheme}_peak"] = float(np.max(np.abs(x)))
            row[f"{scheme}_rms"] = float(np.sqrt(np.mean(x**2)))
        rows.append(row)
    return rows


def summary_markdown(rows: list[dict[str, Any]], schemes: list[str]) -> str:
    head = "| signal | unit | " + " | ".join(f"{s} peak | {s} RMS" for s in schemes) + " |"
    sep = "|---|---|" + "---|---|" * len(schemes)
    lines = [head, sep]
    for r in rows:
        vals = " | ".join(f"{r[f'{s}_peak']:.4g} | {r[f'{s}_rms']:.4g}" for s in schemes)
        lines.append(f"| {r['description']} | {r['unit']} | {vals} |")
    return "\n".join(lines) + "\n"
