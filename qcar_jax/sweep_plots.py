"""Figures of a sweep: distributions of comfort and road holding, grid heat maps, stability maps."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["sweep_figures"]


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _style(key: str, i: int):
    if key == "passive":
        return dict(color="k", lw=2.0, ls="-")
    return dict(color=f"C{i}", lw=1.3, ls="-" if key.endswith("/model") else "--")


def sweep_figures(cfg, res: dict[str, np.ndarray], table: dict[str, np.ndarray], out: Path) -> list[Path]:
    """Write the sweep's figures into ``out``; returns their paths."""
    out = Path(out)
    paths = []
    idx = res.get("index")
    if idx is None or idx.size == 0:
        return paths
    # 1. CDFs of comfort and road holding, one row per road.
    fig, axs = plt.subplots(len(cfg.roads), 2, figsize=(11, 3.2 * len(cfg.roads)), squeeze=False)
    for row, road in zip(axs, cfg.roads, strict=True):
        for i, des in enumerate(cfg.designs):
            pre = f"{road.name}|{des.key}|"
            st = res[pre + "stable"] > 0.5
            for ax, k in zip(row, ("wk_rms_acc", "rms_tyre"), strict=True):
                v = np.sort(res[pre + k][st])
                if v.size == 0:
                    continue
                # fraction of ALL scenarios (diverged ones never reach the curve's top)
                y = np.arange(1, v.size + 1) / st.size
                lab = f"{des.key} ({100 * (1 - st.mean()):.0f} % diverged)"
                ax.step(v, y, where="post", label=lab, **_style(des.key, i))
        row[0].set_xlabel("RMS Wk-weighted body acceleration [m/s^2]")
        row[1].set_xlabel("RMS dynamic tyre load ratio [-]")
        for ax in row:
            ax.set_ylabel("fraction of scenarios")
            ax.set_xscale("log")
            ax.set_title(road.name, fontsize=10)
            ax.set_ylim(0, 1.02)
        row[0].legend(fontsize=7, loc="lower right")
    p = out / "cdf_comfort_road_holding.png"
    _save(fig, p)
    paths.append(p)

    # 2. Stability (and comfort) against the sprung mass, or over a 2-D grid.
    ms = table.get("car.ms")
    if ms is not None and (cfg.kind == "montecarlo" or len(cfg.grid) == 1):
        ms = ms[idx]
        bins = np.linspace(ms.min(), ms.max(), 26)
        centre = 0.5 * (bins[1:] + bins[:-1])
        which = np.clip(np.digitize(ms, bins) - 1, 0, len(centre) - 1)
        fig, axs = plt.subplots(1, len(cfg.roads), figsize=(5.5 * len(cfg.roads), 4), squeeze=False)
        for ax, road in zip(axs[0], cfg.roads, strict=True):
            for i, des in enumerate(cfg.designs):
                st = res[f"{road.name}|{des.key}|stable"] > 0.5
                frac = np.array([st[which == b].mean() if np.any(which == b) else np.nan for b in range(len(centre))])
                ax.plot(centre, frac, marker="o", ms=3, label=des.key, **_style(des.key, i))
            ax.axvline(float(cfg.nominal.ms), color="0.5", ls=":", label="controller's ms")
            ax.set_xlabel("sprung mass ms [kg]")
            ax.set_ylabel("fraction of rollouts bounded")
            ax.set_title(f"Stability vs sprung mass: {road.name}", fontsize=10)
            ax.set_ylim(-0.02, 1.05)
        axs[0][0].legend(fontsize=7)
        p = out / "stability_vs_mass.png"
        _save(fig, p)
        paths.append(p)
    if cfg.kind == "grid" and len(cfg.grid) == 2:
        (ax_name, xv), (ay_name, yv) = cfg.grid
        shape = (len(xv), len(yv))
        actives = [d for d in cfg.designs if d.scheme != "passive"]
        for quantity, label, fname in (
            ("stable", "rollout bounded (1) / diverged (0)", "stability_map.png"),
            ("wk_rms_acc", "RMS Wk-weighted zs'' / passive (white: diverged)", "heatmap_comfort.png"),
        ):
            fig, axs = plt.subplots(
                len(cfg.roads), len(actives), figsize=(4.5 * len(actives), 3.8 * len(cfg.roads)), squeeze=False
            )
            for r_i, road in enumerate(cfg.roads):
                for d_i, des in enumerate(actives):
                    ax = axs[r_i][d_i]
                    pre = f"{road.name}|{des.key}|"
                    z = np.full(cfg.n, np.nan)
                    if quantity == "stable":
                        z[idx] = res[pre + "stable"]
                        vmin, vmax, cmap = 0, 1, "RdYlGn"
                    else:
                        st = res[pre + "stable"] > 0.5
                        ref = res.get(f"{road.name}|passive|wk_rms_acc", 1.0)
                        z[idx] = np.where(st, res[pre + "wk_rms_acc"] / ref, np.nan)
                        vmin, vmax, cmap = None, None, "viridis"
                    im = ax.pcolormesh(
                        np.asarray(yv),
                        np.asarray(xv),
                        z.reshape(shape),
                        shading="nearest",
                        cmap=cmap,
                        vmin=vmin,
                        vmax=vmax,
                    )
                    fig.colorbar(im, ax=ax)
                    ax.set_xlabel(ay_name)
                    ax.set_ylabel(ax_name)
                    ax.set_title(f"{des.key}, {road.name}", fontsize=9)
            fig.suptitle(label, fontsize=10)
            p = out / fname
            _save(fig, p)
            paths.append(p)
    return paths
