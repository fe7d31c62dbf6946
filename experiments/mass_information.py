"""What not knowing the body mass costs the accelerometer's sensor set (S2): docs/mass_information.md (+ .json).

    python experiments/mass_information.py [--config configs/buildable.toml] [--iters N]

Issue 17 asks one S2 controller for bodies of 150-400 kg to reach 0.86 x passive (Wk). The S2 LQG
reaches about 0.84 when it knows the mass (the sampled bound), but trusting its accelerometer it is
stable only a few per cent either side of its design mass: its filter reads the suspension force
from zs'' through the mass. This study separates the two things the unknown mass takes away, in the
exact linear sampled loop (qcar_jax.h2bound.sampled_loop_rms: 1 kHz, the 20 Hz actuator, the ADC
step, the spec's sensor noise; ISO C at 20 m/s, no saturation), at a tyre ratio of 0.98 x passive:

1. the filter's information: the sampled LQG with the mass known (the bound), against the same state
   feedback designed at the true mass behind a filter that does not use the mass (``estimator =
   "kinematic"``: zs'' drives the body's states as a measured input; Kalman-optimal for that model);
2. one controller for every mass: the mass-free filter with the nominal car's state feedback, and
   the model-based filter trusting its sensors 50 times less (the LQG family's robust end), each
   with q_tyre set for a tyre ratio <= 0.98 at every target mass; their worst Wk over those masses
   and whether the loop is stable on the spec's 2.5-kg grid of 150-400 kg.

Rows are cached in the JSON as they are computed (rerun to resume); a progress bar shows each part.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from tqdm import tqdm

import qcar_jax as q
from qcar_jax import h2bound as hb
from qcar_jax.io import provenance, write_json, write_text

REPO = Path(__file__).resolve().parents[1]
SPEED = 20.0
BAND = (0.011 * SPEED, 2.83 * SPEED)  # the iso8608 generator's band at 20 m/s [Hz]
NOMINAL = q.QuarterCar.paper()
TYRE = 0.98
MASSES = (150.0, 180.0, 216.75, 260.0, 320.0, 400.0)
TARGET_MASSES = (180.0, 216.75, 260.0, 320.0)  # issue 17's (b)
R_FORCE = (0.1, 1.0)
ONE = {"mass-free filter": ("kinematic", 1.0), "model-based filter, noise x50": ("model", 50.0)}


def _setting(config: Path) -> dict:
    if not config.is_file():
        raise SystemExit(
            f"--config {str(config)!r}: no such file (allowed: a buildable study config, e.g. configs/buildable.toml)"
        )
    try:
        c = tomllib.loads(config.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SystemExit(f"--config {str(config)!r}: not valid TOML ({e})") from None
    sp = c.get("spec", {})
    s2 = c.get("sensors", {}).get("S2", {})
    missing = [k for k in ("Ts", "actuator_hz", "quant_step", "mass_range", "mass_step") if k not in sp]
    if missing or "acc" not in s2 or len(s2) < 2:
        raise SystemExit(
            f"--config {str(config)!r}: needs [spec] {', '.join(missing) or 'Ts, ...'} and [sensors.S2] with 'acc' and "
            "a position channel (configs/buildable.toml's layout)"
        )
    return {
        "sensors": tuple((k, float(v)) for k, v in s2.items()),
        "Ts": float(sp["Ts"]),
        "actuator_hz": float(sp["actuator_hz"]),
        "quant_step": float(sp["quant_step"]),
        "mass_range": [float(x) for x in sp["mass_range"]],
        "mass_step": float(sp["mass_step"]),
    }


def _bisect(f, iters: int) -> float | None:
    """The smallest q_tyre on [1, 1e3] with f(q) <= TYRE: the first point of a log grid that meets it,
    then log-bisection back to the grid point before (f need not be monotone beyond it: a heavy tyre
    weight can destabilise the loop at some mass, f = inf); None if no grid point meets it."""
    grid = np.geomspace(1.0, 1e3, 25)
    i = next((i for i, qt in enumerate(grid) if f(qt) <= TYRE), None)
    if i is None:
        return None
    if i == 0:
        return float(grid[0])
    lo, hi = float(grid[i - 1]), float(grid[i])
    for _ in range(iters):
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if f(mid) <= TYRE else (mid, hi)
    return hi


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs" / "buildable.toml"))
    ap.add_argument("--iters", type=int, default=20, help="bisection steps on log q_tyre")
    ap.add_argument("--out", default=str(REPO / "docs" / "mass_information.md"))
    args = ap.parse_args(argv)
    if args.iters < 1:
        raise SystemExit(f"--iters = {args.iters}: allowed range is integers >= 1")
    st = _setting(Path(args.config))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cache_path = out.with_suffix(".json")
    cache = json.loads(cache_path.read_text()).get("rows", {}) if cache_path.is_file() else {}
    w = hb.iso_road_intensity("C", SPEED)
    S2 = st["sensors"]
    kw = dict(band=BAND, actuator_hz=st["actuator_hz"], quant_step=st["quant_step"])

    @functools.cache
    def passive_at(m):
        return hb.passive_sensor_rms(NOMINAL.replace(ms=m), BAND, w)

    def design(car, qt, rf, delay, estimator, ns):
        return hb.sampled_controller(
            car, S2, qt, rf, Ts=st["Ts"], delay=delay, w_road=w, estimator=estimator, noise_scale=ns, **kw
        )

    def ratios(ctrl, m, delay):
        try:
            r = hb.sampled_loop_rms(NOMINAL.replace(ms=m), ctrl, S2, delay=delay, w_road=w, **kw)
        except ValueError:  # unstable at this mass
            return math.inf, math.inf
        p = passive_at(m)
        return r["aw"] / p["aw"], r["tyre"] / p["tyre"]

    def save():
        write_json(cache_path, {"rows": cache, "provenance": provenance({"setting": st, "band": BAND}, None)})

    # 1. the filter's information: each design at the true mass
    cases = [(d, rf, m, e) for d in (False, True) for rf in R_FORCE for m in MASSES for e in ("model", "kinematic")]
    for delay, rf, m, est in tqdm(cases, desc="designed at the true mass", disable=None):
        key = f"known|{delay}|{rf:g}|{m:g}|{est}"
        if key in cache:
            continue
        t0 = time.perf_counter()
        car = NOMINAL.replace(ms=m)

        def tyre(qt, car=car, rf=rf, delay=delay, est=est, m=m):
            return ratios(design(car, qt, rf, delay, est, 1.0), m, delay)[1]

        qt = _bisect(tyre, args.iters)
        row = {"q_tyre": qt}
        if qt is not None:
            row["wk"], row["tyre"] = ratios(design(car, qt, rf, delay, est, 1.0), m, delay)
        row["wall_s"] = time.perf_counter() - t0
        cache[key] = row
        save()

    # 2. one controller (designed for the nominal car) for every mass
    lo, hi = st["mass_range"]
    grid = np.arange(lo, hi + 1e-9, st["mass_step"])
    cases = [(d, rf, name) for d in (False, True) for rf in R_FORCE for name in ONE]
    for delay, rf, name in tqdm(cases, desc="one controller for every mass", disable=None):
        key = f"one|{delay}|{rf:g}|{name}"
        if key in cache:
            continue
        t0 = time.perf_counter()
        est, ns = ONE[name]

        def worst_tyre(qt, est=est, ns=ns, delay=delay, rf=rf):
            ctrl = design(NOMINAL, qt, rf, delay, est, ns)
            return max(ratios(ctrl, m, delay)[1] for m in TARGET_MASSES)

        qt = _bisect(worst_tyre, args.iters)
        row = {"q_tyre": qt, "estimator": est, "noise_scale": ns}
        if qt is not None:
            ctrl = design(NOMINAL, qt, rf, delay, est, ns)
            per = {f"{m:g}": ratios(ctrl, m, delay) for m in TARGET_MASSES}
            row["wk_by_mass"] = {k: v[0] for k, v in per.items()}
            row["tyre_by_mass"] = {k: v[1] for k, v in per.items()}
            unstable = [float(m) for m in grid if not np.isfinite(ratios(ctrl, float(m), delay)[0])]
            row["unstable_masses"] = unstable
        row["wall_s"] = time.perf_counter() - t0
        cache[key] = row
        save()

    write_text(out, report(st, cache))
    print(f"wrote {out}")
    return 0


def _f(x, fmt=".3f"):
    return "-" if x is None or not np.isfinite(x) else format(x, fmt)


def report(st: dict, cache: dict) -> str:
    sens = ", ".join(f"{k} {v:g}" for k, v in st["sensors"])
    L = ["# What not knowing the body mass costs the accelerometer (S2)", ""]
    L += [
        "Produced by `python experiments/mass_information.py` from `configs/buildable.toml`'s spec (provenance in",
        "`docs/mass_information.json`). The exact linear sampled loop (`h2bound.sampled_loop_rms`): the Table 1 car",
        f"at each body mass, a controller sampled every {st['Ts'] * 1e3:g} ms (ZOH), the {st['actuator_hz']:g} Hz",
        f"actuator, sensors S2 ({sens}; RMS white noise, m/s^2 and m) with the {st['quant_step'] * 1e6:g} um ADC",
        f"step, ISO C at {SPEED:g} m/s through the generator's band, no saturation. Wk-weighted RMS body",
        f"acceleration / passive at a tyre ratio of {TYRE:g} x passive (q_tyre bisected on it).",
        "",
        "## 1. The filter's information (each design made at the true mass)",
        "",
        "*Mass known*: the sampled LQG (`h2bound.sampled_controller`), the best any controller sampled at this",
        "rate does with these sensors (the sampled bound). *Mass-free filter*: the same state feedback, designed",
        'at the true mass, behind the filter that does not use the mass (`estimator="kinematic"`: the measured',
        "zs'' drives the body's states, the deflection sensor corrects them; the Kalman filter of that model). Its",
        "estimation error evolves the same whatever the body's mass (one such loop is stable at every mass of",
        "the spec's grid: section 2),",
        "but it cannot read the suspension force from zs'' (that takes the mass): the gap below is the price of",
        "that information alone, with the gain perfectly matched to the mass.",
        "",
        "| delay | r_force | " + " | ".join(f"{m:g} kg" for m in MASSES) + " |",
        "|---|---|" + "---|" * len(MASSES),
    ]
    for delay in (False, True):
        for rf in R_FORCE:
            cells = []
            for m in MASSES:
                a = cache.get(f"known|{delay}|{rf:g}|{m:g}|model", {})
                b = cache.get(f"known|{delay}|{rf:g}|{m:g}|kinematic", {})
                cells.append(f"{_f(a.get('wk'))} / {_f(b.get('wk'))}")
            L.append(f"| {'yes' if delay else 'no'} | {rf:g} | " + " | ".join(cells) + " |")
    L += ["", "Each cell: mass known / mass-free filter.", ""]
    L += [
        "## 2. One controller for every mass",
        "",
        f"Designed for the {NOMINAL.ms:g}-kg car, q_tyre set so that the tyre ratio is <= {TYRE:g} x passive at",
        f"every target mass ({', '.join(f'{m:g}' for m in TARGET_MASSES)} kg); Wk there, and the masses of the",
        f"spec's {st['mass_step']:g}-kg grid of {st['mass_range'][0]:g}-{st['mass_range'][1]:g} kg where the loop is",
        "unstable. The model-based filter trusting its sensors (noise x1) is stable only a few per cent",
        "either side of its design mass (docs/buildable_design.md, the trade-off); x50 is the LQG family's",
        "robust end.",
        "",
        "| design | delay | r_force | q_tyre | "
        + " | ".join(f"Wk {m:g} kg" for m in TARGET_MASSES)
        + " | worst Wk | unstable on the grid |",
        "|---|---|---|---|" + "---|" * (len(TARGET_MASSES) + 2),
    ]
    for name in ONE:
        for delay in (False, True):
            for rf in R_FORCE:
                r = cache.get(f"one|{delay}|{rf:g}|{name}")
                if r is None:
                    continue
                head = f"| {name} | {'yes' if delay else 'no'} | {rf:g} |"
                if r["q_tyre"] is None:
                    L.append(head + " no q_tyre reaches it |" + " - |" * (len(TARGET_MASSES) + 2))
                    continue
                wk = [r["wk_by_mass"][f"{m:g}"] for m in TARGET_MASSES]
                bad = r["unstable_masses"]
                where = "none" if not bad else f"{len(bad)} masses, {min(bad):g}-{max(bad):g} kg"
                L.append(
                    head + f" {r['q_tyre']:.3g} | " + " | ".join(_f(x) for x in wk) + f" | {_f(max(wk))} | {where} |"
                )
    best = {}
    for delay in (False, True):
        vals = []
        for name in ONE:
            for rf in R_FORCE:
                r = cache.get(f"one|{delay}|{rf:g}|{name}")
                if r and r["q_tyre"] is not None and not r["unstable_masses"]:
                    vals.append((max(r["wk_by_mass"].values()), name, rf))
        best[delay] = min(vals) if vals else None
    gaps = []
    for delay in (False, True):
        for rf in R_FORCE:
            for m in TARGET_MASSES:
                a = cache.get(f"known|{delay}|{rf:g}|{m:g}|model", {}).get("wk")
                b = cache.get(f"known|{delay}|{rf:g}|{m:g}|kinematic", {}).get("wk")
                if a is not None and b is not None:
                    gaps.append(b - a)
    L += ["", "## What it says", ""]
    if gaps:
        L.append(
            f"- With the state feedback matched to the mass, the mass-free filter costs {min(gaps):.3f}-{max(gaps):.3f}"
            " in Wk x passive at the target masses against the mass known: reading the suspension force from the"
            " accelerometer takes the mass."
        )
    bound = [
        cache.get(f"known|True|0.1|{m:g}|model", {}).get("wk") for m in TARGET_MASSES
    ]  # the delay loop, the cheaper force
    if all(b is not None for b in bound):
        L.append(
            f"- The sampled bound with the delay (r_force 0.1) is {min(bound):.3f}-{max(bound):.3f} at the target"
            f" masses: issue 17's S2 target, 0.86, is {100 * (0.86 / max(bound) - 1):.1f}-"
            f"{100 * (0.86 / min(bound) - 1):.1f} % above it: one controller must do nearly as well as those that"
            " know the mass, at every mass."
        )
    for delay in (False, True):
        b = best[delay]
        if b is not None:
            L.append(
                f"- One controller stable over the whole grid ({'with' if delay else 'without'} the delay): the best"
                f" here is the {b[1]} at r_force {b[2]:g}, worst Wk {b[0]:.3f} x passive at the target masses."
            )
    binding = sorted(
        {
            max(r["tyre_by_mass"], key=r["tyre_by_mass"].get)
            for k, r in cache.items()
            if k.startswith("one|") and r.get("q_tyre") is not None
        }
    )
    flat = [
        max(r["wk_by_mass"].values())
        for k, r in cache.items()
        if k.startswith("one|") and r.get("estimator") == "model" and r.get("q_tyre") is not None
    ]
    L.append(
        "- The mass-free filter keeps every mass stable but not comfortable: its fixed state feedback is too"
        " weak for the heavy body and too strong (tyre load) for the light one, so its q_tyre, set by the"
        f" light body's tyre load (the tyre ratio is highest at {' and '.join(binding)} kg in every row), costs"
        " the heavy body's comfort. The model-based filter keeps its comfort flat"
        " over the masses by trusting its sensors less"
        + (f", at {min(flat):.3f}-{max(flat):.3f} worst." if flat else ".")
        + " A load estimate gives the controller the mass back ([the load-scheduled design](buildable_scheduled.md))."
    )
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
