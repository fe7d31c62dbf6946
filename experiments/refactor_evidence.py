"""Evidence for refactors: save trajectories, costs and stability numbers, then compare.

    PYTHONPATH=$PWD python experiments/refactor_evidence.py save /work/iface_before
    PYTHONPATH=$PWD python experiments/refactor_evidence.py compare /work/iface_before [--objects]

Cases: both chapter schemes with the paper poles and a tuned set (configs/tuned_poles.json),
one with a nominal-model mismatch, ``Extended`` (distinct roots + kappa + low-pass, and one
with the flat-output reference), every baseline, and the digital chapter loop (ZOH and
Tustin with noise, quantisation, saturation, actuator lag; one with a delay), each on the
paper road and on one ISO 8608 class C road joined with EXPLICIT ``interp="linear"`` and
``interp="bspline"`` (the road's samples are saved and rebuilt from the file, so the
comparison depends on no default). ``compare`` prints the largest relative difference
(max |a - b| / max |a| per array) and exits 1 above 1e-12. ``--objects`` runs the
comparison through the controller objects (``simulate(car, controller, road, T=...)``)
where they exist.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np

import qcar_jax as q
from qcar_jax.baselines import KalmanNoise
from qcar_jax.digital import Digital, sampled_spectral_radius
from qcar_jax.extended import Extended
from qcar_jax.roads import SampledRoad
from qcar_jax.stability import closed_loop_abscissa

ROOT = Path(__file__).resolve().parents[1]
RTOL = 1e-12
T_PAPER, T_ISO = 8.0, 3.0
CAR = q.QuarterCar.paper()
DIGITAL_POLES = q.Poles(wc=11.0, zc=1.2, wo=33.0, zo=1.9, po=160.0)  # configs/digital_05ms.toml


def _tuned(scheme: str) -> q.Poles:
    return q.Poles(**json.loads((ROOT / "configs/tuned_poles.json").read_text())[scheme])


def _designs():
    """``(name, scheme, params, nominal, digital)``."""
    P = q.Poles.paper()
    ex = Extended(
        wc=[5.0, 8.0],
        zc=[0.9, 1.3],
        wo=[300.0, 400.0, 500.0, 600.0],
        zo=[3.0, 5.0, 8.0, 12.0],
        po=250.0,
        kappa=0.8,
        w_xi=150.0,
        lowpass=True,
    )
    ex_ref = Extended.from_poles(_tuned("model"), 4, reference=True, lam_s=1.0, w_lo=6.0, lam_u=1.0, w_hi=300.0)
    noise = KalmanNoise.iso8608("C", 20.0)
    w = q.LQRWeights.default()
    out = [
        ("model_paper", "model", P, None, None),
        ("lumped_paper", "lumped", P, None, None),
        ("model_tuned", "model", _tuned("model"), None, None),
        ("lumped_tuned", "lumped", _tuned("lumped"), None, None),
        ("model_mismatch", "model", _tuned("model"), CAR.replace(ms=1.1 * CAR.ms, cs=0.8 * CAR.cs), None),
        ("passive", "passive", P, None, None),
        ("extended_distinct", "model", ex, None, None),
        ("extended_lumped", "lumped", ex, None, None),
        ("extended_reference", "model", ex_ref, None, None),
        ("skyhook", "skyhook", q.Skyhook(c_sky=2500.0, c_ground=300.0), None, None),
        ("skyhook_semi", "skyhook_semi", q.Skyhook(c_sky=2500.0), None, None),
        ("lqr", "lqr", w, None, None),
        ("lqg", "lqg", q.LQG(w, noise), None, None),
    ]
    key = jax.random.PRNGKey(7)
    common = dict(noise_rms_zs=1e-4, noise_rms_zu=1e-4, quant_step=1e-5, umax=3000.0, actuator_hz=20.0, key=key)
    for method in ("zoh", "tustin"):
        out.append((f"digital_{method}", "model", DIGITAL_POLES, None, Digital(Ts=5e-4, method=method, **common)))
    out.append(
        (
            "digital_zoh_delay_lumped",
            "lumped",
            DIGITAL_POLES,
            None,
            Digital(Ts=5e-4, method="zoh", delay=True, **common),
        )
    )
    out.append(("digital_euler_clean", "model", DIGITAL_POLES, None, Digital(Ts=2.5e-4, method="euler")))
    return out


def _roads(store: Path, save: bool):
    f = store / "iso_road.npz"
    if save:
        r = q.roads.iso8608(jax.random.PRNGKey(3), "C", 20.0, T_ISO + 0.01, interp="linear")
        np.savez(f, t=np.asarray(r.t), zr=np.asarray(r.zr), spacing=r.spacing)
    d = np.load(f)
    iso = {
        interp: SampledRoad(t=d["t"], zr=d["zr"], spacing=float(d["spacing"]), start=0.0, interp=interp)
        for interp in ("linear", "bspline")
    }
    return [
        ("paper", q.roads.paper(), T_PAPER),
        ("iso_linear", iso["linear"], T_ISO),
        ("iso_bspline", iso["bspline"], T_ISO),
    ]


def _run(scheme, params, nominal, digital, road, T, objects: bool):
    if objects and hasattr(q, "controllers"):
        ctrl = q.controllers.from_scheme(scheme, params)
        tr = q.simulate(CAR, ctrl, road, T=T, nominal=nominal, digital=digital)
    else:
        tr = q.simulate(CAR, params, road, scheme=scheme, T=T, nominal=nominal, digital=digital)
    arrays = {
        f.name: np.asarray(getattr(tr, f.name))
        for f in tr.__dataclass_fields__.values()
        if f.name != "save_dt" and getattr(tr, f.name) is not None
    }
    for k, v in q.costs.all_costs(tr, CAR, t_start=0.5).items():
        arrays[f"cost_{k}"] = np.asarray(v)
    nom = CAR if nominal is None else nominal
    if digital is None:
        arrays["abscissa"] = np.asarray(closed_loop_abscissa(CAR, nom, params, scheme))
    else:
        arrays["sampled_radius"] = np.asarray(sampled_spectral_radius(CAR, nom, params, scheme, digital))
    return arrays


def main(argv):
    mode, store = argv[1], Path(argv[2])
    objects = "--objects" in argv
    store.mkdir(parents=True, exist_ok=True)
    roads = _roads(store, mode == "save")
    worst = (0.0, "")
    for name, scheme, params, nominal, digital in _designs():
        for rname, road, T in roads:
            tag = f"{name}__{rname}"
            arrays = _run(scheme, params, nominal, digital, road, T, objects)
            f = store / f"{tag}.npz"
            if mode == "save":
                np.savez(f, **arrays)
                print(f"saved {tag}: stable {bool(arrays['ok'][-1])}", flush=True)
                continue
            old = np.load(f)
            case_worst = (0.0, "")
            for k in old.files:
                a, b = old[k].astype(float), arrays[k].astype(float)
                scale = max(float(np.max(np.abs(a))), 1e-300)
                rel = float(np.max(np.abs(a - b))) / scale if a.size else 0.0
                if not np.array_equal(np.isnan(a), np.isnan(b)):
                    rel = np.inf
                if rel > case_worst[0]:
                    case_worst = (rel, k)
            missing = set(old.files) ^ set(arrays)
            note = f" MISSING {sorted(missing)}" if missing else ""
            print(f"{tag}: max rel diff {case_worst[0]:.3e} ({case_worst[1]}){note}", flush=True)
            if case_worst[0] > worst[0]:
                worst = (case_worst[0], f"{tag}.{case_worst[1]}")
    if mode == "compare":
        print(f"WORST max rel diff {worst[0]:.3e} at {worst[1]}")
        return 0 if worst[0] <= RTOL else 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
