"""Run a configuration end to end: simulate each scheme, save, plot, summarise."""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any

import jax

from .config import RunConfig
from .io import atomic_dir, check_out, provenance, save_trajectory, write_json, write_text
from .plotting import scheme_figures, summary_markdown, summary_rows
from .simulate import simulate

__all__ = ["run_config"]

STARTUP = 0.05  # [s] excluded from the summary (the observer's initial transient)


def run_config(
    cfg: RunConfig, out: str | Path, *, log: Any = print, verb: str = "simulate", overwrite: bool = False
) -> dict[str, Any]:
    """Simulate every scheme of ``cfg`` (plus the passive car), write ``out`` atomically.

    ``out`` must not exist, or be an empty directory, or (with ``overwrite``) an
    earlier output directory of ``verb`` holding only the files it wrote; anything
    else is a ``ValueError`` raised before simulating, and nothing is touched.

    ``out`` receives ``<scheme>.npz`` / ``<scheme>.csv`` trajectories, the
    chapter-style figures for each active scheme (active vs passive),
    ``summary.md`` / ``summary.csv`` (peak and RMS of each signal after
    t = 0.05 s) and ``provenance.json`` (config, versions, timings).
    Returns the trajectories by scheme.
    """
    check_out(out, verb, overwrite=overwrite)  # fail before simulating
    road = cfg.road()
    schemes = list(cfg.schemes)
    if "passive" not in schemes:
        schemes.append("passive")  # every design is reported against the passive car
    results: dict[str, Any] = {}
    timings: dict[str, float] = {}
    for scheme in schemes:
        t0 = time.perf_counter()
        tr = simulate(
            cfg.car,
            cfg.params(scheme),
            road,
            scheme=scheme,
            T=cfg.T,
            nominal=cfg.nominal,
            save_dt=cfg.save_dt,
            dt=cfg.dt,
            m=cfg.m,
        )
        jax.block_until_ready(tr)
        timings[scheme] = time.perf_counter() - t0
        stable = bool(tr.stable)
        log(
            f"  {scheme:8s} simulated {cfg.T:g} s in {timings[scheme]:.2f} s (incl. compile)"
            + ("" if stable else "  DIVERGED (ok = False): values frozen at the last good state")
        )
        results[scheme] = tr

    with atomic_dir(out, verb, overwrite=overwrite) as tmp:
        for scheme, tr in results.items():
            save_trajectory(tr, tmp, scheme)
        first = {"model": 3, "lumped": 10}
        extra = 17
        for scheme in schemes:
            if scheme == "passive":
                continue
            n = first.get(scheme, extra)
            scheme_figures(results[scheme], results["passive"], scheme, tmp, n)
        order = [s for s in ("passive", "model", "lumped") if s in results]
        order += [s for s in results if s not in order]  # baselines, in the config's order
        rows = summary_rows({s: results[s] for s in order}, t_start=STARTUP)
        write_text(tmp / "summary.md", f"Peak and RMS after t = {STARTUP} s\n\n" + summary_markdown(rows, order))
        with open(tmp / "summary.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        stable = {s: bool(tr.stable) for s, tr in results.items()}
        write_json(tmp / "provenance.json", provenance(config=cfg.raw) | {"wall_s": timings, "stable": stable})
    return results
