"""Baselines next to the chapter's design: costs on the paper road and on an ISO 8608 class C road.

    python experiments/baselines_demo.py [--out DIR] [--seed 0]

Prints a Markdown table (the README's "Baselines" table) and, with
``--out``, writes it with the numbers as ``baselines.md`` / ``baselines.json``.
Plant = nominal = Table 1 car (nonlinear); costs from t = 0.5 s on.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

import qcar_jax as q
from qcar_jax.costs import all_costs

T_PAPER = 15.0  # [s]
T_ISO = 10.0  # [s]
T_START = 0.5  # [s] start of the cost window
C_SKY = 3000.0  # [N s/m]

COLUMNS = (  # cost, header, relative to passive?
    ("rms_acc", "RMS zs'' [m/s^2]", True),
    ("wk_rms_acc", "Wk RMS zs'' [m/s^2]", True),
    ("rms_tyre", "RMS tyre load ratio", True),
    ("peak_travel", "peak travel [m]", True),
    ("peak_force", "peak abs(u) [N]", False),
)


def designs() -> list[tuple[str, str, object]]:
    """(label, scheme, parameters) of every design in the table."""
    w = q.LQRWeights.default()
    return [
        ("passive", "passive", q.Poles.paper()),
        (f"skyhook, c_sky = {C_SKY:g} N s/m", "skyhook", q.Skyhook(C_SKY)),
        (f"semi-active skyhook (clipped), c_sky = {C_SKY:g}", "skyhook_semi", q.Skyhook(C_SKY)),
        ("LQR, full state, `LQRWeights.default()`", "lqr", w),
        ("LQG, same weights, `KalmanNoise.iso8608('C', 20)`", "lqg", q.LQG(w, q.KalmanNoise.iso8608("C", 20.0))),
        ("chapter: paper poles, scheme (7)+(14)", "model", q.Poles.paper()),
    ]


def roads(seed: int = 0) -> list[tuple[str, object, float]]:
    return [
        ("paper bump and dip", q.roads.paper(), T_PAPER),
        ("ISO 8608 C, 20 m/s", q.roads.iso8608(jax.random.PRNGKey(seed), "C", 20.0, T_ISO), T_ISO),
    ]


def baselines_table(seed: int = 0) -> list[dict]:
    """One row per (road, design): the costs of :data:`COLUMNS`, ``stable`` and the ratios to passive."""
    car = q.QuarterCar.paper()
    rows = []
    for road_name, road, T in roads(seed):
        passive = None
        for label, scheme, params in designs():
            t0 = time.perf_counter()
            tr = q.simulate(car, params, road, scheme=scheme, T=T)
            c = {k: float(v) for k, v in all_costs(tr, car, T_START).items()}
            if passive is None:
                passive = c
            row = {"road": road_name, "design": label, "scheme": scheme, "stable": bool(c["stable"] > 0.5)}
            for k, _, rel in COLUMNS:
                row[k] = c[k]
                if rel:
                    row[f"{k}_ratio"] = c[k] / passive[k]
            row["wall_s"] = time.perf_counter() - t0
            rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    head = "| road | design | " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for r in rows:
        cells = []
        for k, _, rel in COLUMNS:
            v = r[k]
            s = f"{v:.0f}" if k == "peak_force" else f"{v:.3g}"
            if rel and r["scheme"] != "passive":
                s += f" ({r[k + '_ratio']:.2f})"
            cells.append(s)
        name = r["design"] + ("" if r["stable"] else " (diverged)")
        lines.append(f"| {r['road']} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="directory for baselines.md / baselines.json")
    ap.add_argument("--seed", type=int, default=0, help="seed of the ISO 8608 road")
    args = ap.parse_args(argv)
    rows = baselines_table(args.seed)
    md = markdown(rows)
    print(md)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "baselines.md").write_text(md)
        (out / "baselines.json").write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
