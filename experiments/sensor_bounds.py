"""The comfort limit of each sensor set: H2 / LQG bounds per body mass -> docs/sensor_bounds.md (+ .json).

    python experiments/sensor_bounds.py [--iters N] [--masses 180,216.75,...]

For the linearised Table 1 car (body mass ms varied, known exactly to the controller), the
iso8608 generator's band at 20 m/s (0.22-56.6 Hz) and ISO C intensity, a first-order 20 Hz
actuator, and RMS dynamic tyre load equal to the passive car's: the lowest Wk-weighted RMS body
acceleration (ratio to passive) of any causal controller with

- full information (every state, the road filter's included),
- S1: zs and zu with 0.1 mm RMS white noise sampled at 1 kHz,
- S2: a body accelerometer (0.02 m/s^2 RMS) and a suspension-deflection sensor (0.1 mm RMS),

each without a travel limit and with RMS travel <= 30 mm (peak travel 0.12 m at 4 sigma).
Results are cached in the JSON as they are computed (rerun to resume).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import qcar_jax as q
from qcar_jax import h2bound as hb
from qcar_jax.io import provenance, write_json, write_text

REPO = Path(__file__).resolve().parents[1]
SPEED = 20.0
BAND = (0.011 * SPEED, 2.83 * SPEED)  # the generator's spatial band [cycles/m] times the speed [Hz]
TRAVEL_RMS = 0.03  # [m]
SENSORS = {"full information": None, "S1 (zs, zu; 0.1 mm)": "S1", "S2 (acc 0.02 m/s^2, travel 0.1 mm)": "S2"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=20, help="bisection steps on log q_tyre")
    ap.add_argument("--masses", default="216.75,180,260,320,150,400")
    ap.add_argument("--out", default=str(REPO / "docs" / "sensor_bounds.md"))
    args = ap.parse_args()
    masses = [float(m) for m in args.masses.split(",")]
    out = Path(args.out)
    cache_path = out.with_suffix(".json")
    cache = json.loads(cache_path.read_text()).get("rows", {}) if cache_path.is_file() else {}
    w = hb.iso_road_intensity("C", SPEED)
    for ms in masses:
        car = q.QuarterCar.paper().replace(ms=ms)
        for label, sensors in SENSORS.items():
            for travel in (None, TRAVEL_RMS):
                key = f"{ms:g}|{label}|{travel}"
                if key in cache:
                    continue
                t0 = time.perf_counter()
                r = hb.sensor_bound(car, sensors, band=BAND, w_road=w, travel_rms_max=travel, iters=args.iters)
                r["wall_s"] = time.perf_counter() - t0
                cache[key] = r
                print(
                    f"ms {ms:g} {label:40s} travel<= {travel}: Wk {r['aw_ratio']:.3f}, tyre {r['tyre_ratio']:.3f}, "
                    f"travel {r['travel'] * 1e3:.0f} mm, force {r['u']:.0f} N ({r['wall_s']:.0f} s)",
                    flush=True,
                )
                write_json(cache_path, {"rows": cache, "provenance": provenance({"band": BAND, "speed": SPEED}, None)})

    L = ["# Comfort limits of the sensor sets (H2 / LQG bounds)", ""]
    L.append("Produced by `python experiments/sensor_bounds.py` (`qcar_jax.h2bound.sensor_bound`). Linearised")
    L.append(
        f"Table 1 car at each body mass (known exactly), ISO 8608 class C at {SPEED:g} m/s through the generator's"
    )
    L.append(f"band ({BAND[0]:.2f}-{BAND[1]:.1f} Hz), first-order 20 Hz actuator, RMS dynamic tyre load = passive,")
    L.append("force weight r_force = 1e-4 (nearly free force). Sensor noise: white, sampled at 1 kHz, as the")
    L.append("continuous intensity rms^2 Ts. Each entry: Wk-weighted RMS body acceleration / passive, and in")
    L.append("brackets the RMS travel [mm] and RMS force [N] of the optimal design. No controller with these")
    L.append("measurements does better on this linear model (separation theorem); sampling, hold, delay,")
    L.append("saturation and the nonlinear springs only make it worse.")
    L.append("")
    L.append(
        "| body mass [kg] | "
        + " | ".join(f"{s}{' ' if t is None else ', RMS travel <= 30 mm'}" for s in SENSORS for t in (None, TRAVEL_RMS))
        + " |"
    )
    L.append("|---|" + "---|" * (2 * len(SENSORS)))
    for ms in masses:
        cells = []
        for label in SENSORS:
            for travel in (None, TRAVEL_RMS):
                r = cache.get(f"{ms:g}|{label}|{travel}")
                cells.append("-" if r is None else f"{r['aw_ratio']:.3f} ({r['travel'] * 1e3:.0f} mm, {r['u']:.0f} N)")
        L.append(f"| {ms:g} | " + " | ".join(cells) + " |")
    L.append("")
    L.append("Issue 17 quotes an outside computation for the nominal car: full information 0.65, S1 0.87-0.88,")
    L.append("S2 0.82 (travel and force limits not stated); compare the nominal row.")
    write_text(out, "\n".join(L) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
