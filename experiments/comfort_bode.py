"""Comfort transfer of the loop linearised at rest, as a python-control Bode plot.

    python experiments/comfort_bode.py [--out docs/figures/comfort_bode.png]

|Wk(s) zs''(s) / (s zr(s))|: ISO 2631-1 Wk-weighted body acceleration per unit road
*velocity* (the ISO 8608 road's velocity is nearly white, so this is the shape of the
comfort cost's spectrum) for the passive car, the chapter's design (paper poles, both
schemes) and the tuned poles of ``configs/tuned_poles.json``. Every loop comes from
:func:`qcar_jax.interop.to_control`; Wk is the costs' filter (:mod:`qcar_jax.costs`)
as a python-control transfer function. Table 1 car, plant = nominal. Prints the peak
gain of each design and the RMS over 0.5-80 Hz (white road velocity), relative to passive.
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import control
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import qcar_jax as q  # noqa: E402
from qcar_jax.costs import _wk_sections  # noqa: E402
from qcar_jax.interop import to_control  # noqa: E402
from qcar_jax.io import atomic_file  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def wk_tf() -> control.TransferFunction:
    """The costs' Wk filter (four second-order sections) as one transfer function."""
    wk = control.tf([1.0], [1.0])
    for num, den in _wk_sections():
        wk = wk * control.tf(list(num), list(den))
    return wk


def designs() -> list[tuple[str, str, q.Poles]]:
    tuned = json.loads((ROOT / "configs" / "tuned_poles.json").read_text())
    out = [("passive", "passive", q.Poles.paper()), ("paper poles, (7)+(14)", "model", q.Poles.paper())]
    out.append(("paper poles, (20)+(23)", "lumped", q.Poles.paper()))
    for key, scheme, label in (
        ("model", "model", "tuned, (7)+(14)"),
        ("lumped", "lumped", "tuned, (20)+(23)"),
        ("model_robust", "model", "tuned robust (150-400 kg), (7)+(14)"),
    ):
        out.append((label, scheme, q.Poles(**tuned[key])))
    return out


def comfort_systems(car: q.QuarterCar) -> list[tuple[str, control.StateSpace]]:
    wk = wk_tf()
    per_velocity = control.tf([1.0], [1.0, 0.0])  # road height = integral of road velocity
    return [(label, control.series(per_velocity, to_control(car, p, scheme=s)[0, 0], wk)) for label, s, p in designs()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures" / "comfort_bode.png"))
    args = ap.parse_args()
    car = q.QuarterCar.paper()
    f = np.logspace(-1, 2, 600)  # [Hz]
    w = 2 * np.pi * f
    systems = comfort_systems(car)
    fig, axes = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    band = (f >= 0.5) & (f <= 80.0)
    ref = None
    print("| design | peak gain [1/s] at [Hz] | RMS 0.5-80 Hz / passive |\n|---|---|---|")
    for label, sys in systems:
        mag, phase, _ = control.frequency_response(sys, w)
        mag, phase = np.asarray(mag).ravel(), np.asarray(phase).ravel()
        rms = np.sqrt(np.trapezoid(mag[band] ** 2, f[band]))
        ref = rms if ref is None else ref
        k = int(np.argmax(mag))
        print(f"| {label} | {mag[k]:.3g} at {f[k]:.2f} | {rms / ref:.2f} |")
        axes[0].loglog(f, mag, label=label)
        axes[1].semilogx(f, np.degrees(np.unwrap(phase)))
    axes[0].set_ylabel("|Wk zs'' / road velocity| [1/s]")
    axes[0].legend(fontsize=8)
    axes[0].grid(True, which="both", alpha=0.3)
    axes[1].set_ylabel("phase [deg]")
    axes[1].set_xlabel("frequency [Hz]")
    axes[1].grid(True, which="both", alpha=0.3)
    fig.suptitle("Comfort transfer, loop linearised at rest (Table 1 car, plant = nominal)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    with atomic_file(args.out, "wb") as fh:
        fh.write(buf.getvalue())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
