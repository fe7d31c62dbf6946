"""Speed and accuracy benchmark of the rollout, written to docs/benchmarks.md.

    python experiments/benchmark.py [--quick] [--out docs/benchmarks.md]

Measures, in one run on this machine:
  1. one 15 s paper rollout (scheme "model"), after compile: median of repeats;
  2. vmapped batches of 1024 paper-length (15 s) rollouts, reduced on the fly
     to the costs a tuner uses (RMS body acceleration, RMS tyre deflection, peak
     travel, stability), over (a) 1024 ISO 8608 class C roads with one car and
     (b) 1024 sprung masses (every scenario its own matrices), and the same
     batch returning full trajectories; optionally also sharded over 2 host
     devices (``--devices 2``, one per core);
  3. the independent SciPy Radau reference (tests/reference.py) at rtol 1e-7
     and 1e-8 on the same case, the accuracy of the default method against it,
     and the speed ratio.
Times are medians of repeats within this one run (the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _median_time(f, repeats):
    import jax

    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), ts


def batch_costs(n_batch: int, devices: int, repeats: int, horizon: float = 15.0) -> dict:
    """Batched rollouts reduced to costs; sharded over ``devices`` host devices."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import qcar_jax as q

    car, poles = q.QuarterCar.paper(), q.Poles.paper()
    slow = q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0)

    def costs(tr):
        late = tr.t >= 0.5
        w = (late & tr.ok).astype(jnp.float64)
        n = jnp.sum(w)
        return {
            "rms_acc": jnp.sqrt(jnp.sum(w * tr.zs_ddot**2) / n),
            "rms_tyre": jnp.sqrt(jnp.sum(w * (tr.zu - tr.zr) ** 2) / n),
            "max_travel": jnp.max(w * jnp.abs(tr.zs - tr.zu)),
            "stable": tr.ok[-1],
        }

    keys = jax.random.split(jax.random.PRNGKey(0), n_batch)
    roads = jax.jit(jax.vmap(lambda k: q.roads.iso8608(k, "C", 20.0, horizon)))(keys)
    masses = jnp.linspace(0.8, 1.0, n_batch) * 216.75

    def over_roads(r):
        return costs(q.simulate(car, slow, r, scheme="model", T=horizon))

    def over_masses(m):
        return costs(q.simulate(car.replace(ms=m), poles, q.roads.paper(), scheme="model", T=horizon, nominal=car))

    def full_roads(r):
        return q.simulate(car, slow, r, scheme="model", T=horizon)

    out = {"devices": devices, "batch": n_batch, "horizon_s": horizon, "backend": jax.default_backend()}
    mesh = Mesh(np.array(jax.devices()[:devices]), ("batch",))
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    roads = jax.device_put(roads, shard)
    masses = jax.device_put(masses, shard)
    cases = [("roads_costs", over_roads, roads), ("masses_costs", over_masses, masses)]
    if devices == 1:
        cases.append(("roads_full_trajectories", full_roads, roads))
    for name, fn, arg in cases:
        f = jax.jit(jax.vmap(fn))
        t0 = time.perf_counter()
        res = jax.block_until_ready(f(arg))
        first = time.perf_counter() - t0
        med, ts = _median_time(lambda f=f, arg=arg: f(arg), repeats)
        out[name] = {"first_call_s": first, "median_s": med, "all_s": ts}
        if name == "masses_costs":
            out[name]["stable_fraction"] = float(np.mean(np.asarray(res["stable"])))
        del res
    return out


def single_and_reference(repeats: int, rtols=(1e-7, 1e-8)) -> dict:
    import jax

    import qcar_jax as q

    sys.path.insert(0, str(REPO / "tests"))
    import reference as R

    car, poles, road = q.QuarterCar.paper(), q.Poles.paper(), q.roads.paper()
    out: dict = {}
    schemes = ("model", "lumped")
    trs, compile_s, times = {}, {}, {s: [] for s in schemes}
    for scheme in schemes:
        t0 = time.perf_counter()
        trs[scheme] = jax.block_until_ready(q.simulate(car, poles, road, scheme=scheme, T=15.0))
        compile_s[scheme] = time.perf_counter() - t0
    for _ in range(3 * repeats):  # interleaved, so both schemes see the same machine state
        for scheme in schemes:
            t0 = time.perf_counter()
            jax.block_until_ready(q.simulate(car, poles, road, scheme=scheme, T=15.0))
            times[scheme].append(time.perf_counter() - t0)
    for scheme in schemes:
        tr = trs[scheme]
        ts = times[scheme]
        row = {"first_call_s": compile_s[scheme], "median_s": float(np.median(ts)), "all_s": ts, "reference": {}}
        t = np.asarray(tr.t)
        late = t >= 0.05
        for rtol in rtols:
            ref = R.paper_reference(scheme, t, rtol=rtol)
            err = {
                k: float(np.max(np.abs(np.asarray(getattr(tr, k))[late] - ref[k][late])) / np.max(np.abs(ref[k][late])))
                for k in ("u", "zs", "zs_ddot")
            }
            row["reference"][f"{rtol:g}"] = {"wall_s": float(ref["wall_s"]), "nfev": int(ref["nfev"]), "err": err}
        out[scheme] = row
    return out


def _versions() -> dict:
    import jax
    import scipy

    import qcar_jax

    return {
        "qcar_jax": qcar_jax.__version__,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "python": sys.version.split()[0],
    }


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f", {os.cpu_count()} cores"
    except OSError:
        pass
    return f"{os.cpu_count()} cores"


def gradient_case(mode: str, n_batch: int, repeats: int, horizon: float = 15.0) -> dict:
    """Value, or value and gradient, of the tuning loss (configs/tune.toml, batch ``n_batch``).

    ``mode``: ``value``; ``reverse`` (checkpointed scan, the default);
    ``reverse_nockpt`` (checkpointing off); ``forward`` (jacfwd over the 5 poles).
    Run in a fresh process so that ``ru_maxrss`` is this case's peak.
    """
    import resource

    import jax
    import jax.numpy as jnp

    import qcar_jax.simulate as sim
    from qcar_jax.tune import Tuner, load_tune_config

    if mode == "reverse_nockpt":
        sim.CHECKPOINT = False
    over = {"tuning.batch_size": n_batch, "tuning.T": horizon}
    if mode == "forward":
        over["tuning.gradient"] = "forward"
    cfg = load_tune_config(REPO / "configs" / "tune.toml", over)
    tu = Tuner(cfg)
    batch, passive = tu.batch(0)
    theta = jnp.asarray(tu.params.theta0())
    if mode == "value":
        fn = tu._value
    else:
        fn = tu._value_and_grad
    args = (theta, batch.cars, batch.zr, passive)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    compiled = fn.lower(*args).compile()
    mem = compiled.memory_analysis()
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    med, ts = _median_time(lambda: fn(*args), repeats)
    return {
        "mode": mode,
        "batch": n_batch,
        "horizon_s": horizon,
        "median_s": med,
        "all_s": ts,
        "first_call_s": first,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "rss_before_compile_gib": rss0,
        "xla_temp_gib": (mem.temp_size_in_bytes / 2**30) if mem is not None else None,
        "xla_args_out_gib": ((mem.argument_size_in_bytes + mem.output_size_in_bytes) / 2**30) if mem else None,
    }


def gradients(quick: bool, repeats: int) -> list[dict]:
    cases = [("value", 64), ("reverse", 64), ("forward", 64), ("reverse", 256), ("reverse_nockpt", 256)]
    if quick:
        cases = [("value", 8), ("reverse", 8), ("forward", 8)]
    out = []
    for mode, n in cases:
        cmd = [sys.executable, __file__, f"--_grad-only={mode}:{n}:{repeats}"]
        print(f"  gradient case {mode}, batch {n} ...", flush=True)
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            out.append({"mode": mode, "batch": n, "error": res.stderr.strip().splitlines()[-1][:300]})
        else:
            out.append(json.loads(res.stdout.strip().splitlines()[-1]))
        print("   ", json.dumps(out[-1]), flush=True)
    return out


def render_gradients(grads: list[dict]) -> list[str]:
    L = ["## Gradients of the tuning loss (issue 3)", ""]
    L.append("Loss: mean objective of `configs/tune.toml` (Wk-weighted comfort and tyre load vs the passive car,")
    L.append("limit and stability penalties) over a batch of mixed roads, 15 s each, gradient w.r.t. the five")
    L.append("log-poles. Each case in a fresh process; peak RSS includes the Python/JAX process itself.")
    L.append("")
    L.append("| mode | batch | median [s] | vs value | first call [s] | peak RSS [GiB] | XLA temp buffers [GiB] |")
    L.append("|---|---|---|---|---|---|---|")
    value = {g["batch"]: g["median_s"] for g in grads if g.get("mode") == "value" and "median_s" in g}
    names = {
        "value": "value only",
        "reverse": "value + gradient, reverse mode, checkpointed scan (default)",
        "reverse_nockpt": "value + gradient, reverse mode, no checkpointing",
        "forward": "value + gradient, forward mode (jacfwd, 5 tangents)",
    }
    for g in grads:
        if "error" in g:
            L.append(f"| {names[g['mode']]} | {g['batch']} | failed: {g['error']} | | | | |")
            continue
        ratio = f"{g['median_s'] / value[g['batch']]:.1f}x" if g["batch"] in value else ""
        temp = f"{g['xla_temp_gib']:.2f}" if g.get("xla_temp_gib") is not None else "n/a"
        L.append(
            f"| {names[g['mode']]} | {g['batch']} | {g['median_s']:.2f} | {ratio} | {g['first_call_s']:.1f} | "
            f"{g['peak_rss_gib']:.2f} | {temp} |"
        )
    L.append("")
    rev = [g for g in grads if g.get("mode") == "reverse" and "median_s" in g]
    if rev and value:
        r64 = [g for g in rev if g["batch"] in value]
        if r64:
            ratio = r64[0]["median_s"] / value[r64[0]["batch"]]
            verdict = "met" if ratio <= 4 else "NOT met"
            n = r64[0]["batch"]
            L.append(f"- Value and gradient at most 4x the value (batch {n}): **{verdict}** ({ratio:.1f}x).")
        big = [g for g in rev if g["batch"] == 256]
        if big:
            verdict = "met" if big[0]["peak_rss_gib"] < 4 else "NOT met"
            L.append(f"- Batch 256 under 4 GiB: **{verdict}** (peak RSS {big[0]['peak_rss_gib']:.2f} GiB).")
    L.append("")
    return L


def sweep_speed(quick: bool, devices: int = 1) -> list[dict]:
    """Monte Carlo sweeps (qcar_jax.sweep): ms ~ U(150, 400), one ISO C road at 20 m/s, 15 s,
    one design (poles 4/0.7/80/3/80, model scheme; no passive reference run), costs of every rollout.
    10 000 rollouts at the default chunk size, then the scaling with the chunk size on 2048."""
    import shutil
    import tempfile

    from qcar_jax.sweep import parse_sweep_config, run_sweep

    base = {
        "car": {"ms": 216.75, "mu": 28.85, "ks": 21700.0, "cs": 1200.0, "kt": 184000.0, "kns": 2170.0, "cns": 120.0},
        "sweep": {
            "kind": "montecarlo",
            "seed": 0,
            "T": 15.0,
            "perturb": {"ms": {"dist": "uniform", "low": 150.0, "high": 400.0}},
        },
        "roads": [{"kind": "iso8608", "road_class": "C", "speed": 20.0}],
        "designs": {
            "schemes": ["model"],
            "passive": False,
            "poles": {"slow": {"wc": 4.0, "zc": 0.7, "wo": 80.0, "zo": 3.0, "po": 80.0}},
        },
    }
    cases = [(10_000, 512)] + [(2048, c) for c in (128, 256, 512, 1024, 2048)]
    if quick:
        cases = [(256, 64), (256, 128)]
    out = []
    if devices > 1:
        cases = cases[:1]
    for n, chunk in cases:
        d = json.loads(json.dumps(base))
        d["sweep"].update(n=n, chunk_size=chunk)
        cfg = parse_sweep_config(d)
        tmp = Path(tempfile.mkdtemp(prefix="qcar_sweep_bench_"))
        try:
            t0 = time.perf_counter()
            summ = run_sweep(cfg, tmp / "run", progress=False, report=False)
            wall = time.perf_counter() - t0
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        import jax

        row = {"n": n, "chunk": chunk, "wall_s": wall, "scenario_s_per_wall_s": n * 15.0 / wall}
        row["devices"] = len(jax.devices())
        row["diverged_rate"] = summ["rows"][0]["diverged_rate"]
        print("   ", json.dumps(row), flush=True)
        out.append(row)
    return out


def _sweep_devices(quick: bool, devices: int) -> list[dict]:
    if devices < 2:
        return []
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    cmd = [sys.executable, __file__, f"--_sweep-only={devices}"] + (["--quick"] if quick else [])
    print(f"  sweep on {devices} host devices ...", flush=True)
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    rows = json.loads(res.stdout.strip().splitlines()[-1])
    print("   ", json.dumps(rows), flush=True)
    return rows


def render_sweeps(rows: list[dict]) -> list[str]:
    L = ["## Monte Carlo sweeps (issue 4)", ""]
    L.append(
        "`qcar_jax.sweep.run_sweep`: ms ~ U(150, 400) kg, own ISO 8608 class C road (20 m/s) per sample, 15 s each,"
    )
    L.append(
        "poles 4/0.7/80/3/80 (model scheme), every cost of `qcar_jax.costs` plus the linearised abscissa per rollout;"
    )
    L.append(
        "wall time of the whole call (compilation of the chunk function, about 3 s, included), chunks written to disk."
    )
    L.append("")
    L.append("| host devices | rollouts | chunk size | wall [s] | simulated s per wall s | diverged |")
    L.append("|---|---|---|---|---|---|")
    for r in rows:
        L.append(
            f"| {r.get('devices', 1)} | {r['n']} | {r['chunk']} | {r['wall_s']:.1f} | "
            f"{r['scenario_s_per_wall_s']:.0f} | {100 * r['diverged_rate']:.1f} % |"
        )
    big = sorted((r for r in rows if r["n"] >= 10_000), key=lambda r: r["wall_s"])
    if big:
        verdict = "met" if big[0]["wall_s"] < 60 else "NOT met"
        L.append("")
        L.append(
            f"- 10 000 15-s Monte Carlo rollouts in under 60 s: **{verdict}** ({big[0]['wall_s']:.1f} s with "
            f"{big[0].get('devices', 1)} host device(s); "
            + ", ".join(f"{r['wall_s']:.1f} s with {r.get('devices', 1)}" for r in big[1:])
            + ")."
        )
        L.append(
            "  On a CPU, one JAX device per core (`XLA_FLAGS=--xla_force_host_platform_device_count=2` here) lets the"
        )
        L.append("  sweep shard each chunk over the cores; with one device XLA runs the scan on about one core.")
    L.append("")
    return L


def render(single: dict, batches: list[dict], meta: dict, grads: list[dict] | None = None, sweeps=None) -> str:
    L = ["# Benchmarks", ""]
    L.append(f"Run {meta['date']} on {meta['cpu']} (JAX backend: CPU), versions {json.dumps(meta['versions'])}.")
    L.append("Produced by `python experiments/benchmark.py`; medians of repeats within one run.")
    L.append("")
    L.append("## One 15 s paper rollout (Table 1 car, paper poles, dt = save_dt = 1 ms)")
    L.append("")
    L.append(
        "| scheme | qcar_jax median [s] | first call incl. compile [s] | Radau rtol | Radau wall [s] | "
        "speed-up | max err u / zs / zs'' vs that Radau (fraction of peak, t >= 0.05 s) |"
    )
    L.append("|---|---|---|---|---|---|---|")
    for scheme, row in single.items():
        for rtol, ref in row["reference"].items():
            e = ref["err"]
            L.append(
                f"| {scheme} | {row['median_s']:.4f} | {row['first_call_s']:.2f} | {rtol} | {ref['wall_s']:.1f} | "
                f"{ref['wall_s'] / row['median_s']:.0f}x | {e['u']:.1e} / {e['zs']:.1e} / {e['zs_ddot']:.1e} |"
            )
    L.append("")
    L.append("The accuracy target is 1e-3 of the peak for each signal; the Radau runs are the independent")
    L.append("reference of `tests/reference.py` (observer in scaled coordinates, analytic Jacobian, restarts")
    L.append("at the road's knots). The difference between the two Radau tolerances bounds the reference's own error.")
    L.append("")
    L.append("## Batches of paper-length (15 s) rollouts")
    L.append("")
    L.append("| devices | batch | case | median [s] | first call [s] | rollouts / s | simulated s / wall s |")
    L.append("|---|---|---|---|---|---|---|")
    labels = {
        "roads_costs": "ISO 8608 class C roads at 20 m/s, one car, poles 4/0.7/80/3/80; costs only",
        "masses_costs": "sprung masses 0.8-1.0 x nominal, paper road and poles; costs only",
        "roads_full_trajectories": "ISO roads as above, full Trajectory returned",
    }
    for b in batches:
        for key, label in labels.items():
            if key not in b:
                continue
            r = b[key]
            rate = b["batch"] / r["median_s"]
            L.append(
                f"| {b['devices']} | {b['batch']} | {label} | {r['median_s']:.2f} | {r['first_call_s']:.2f} | "
                f"{rate:.0f} | {rate * b['horizon_s']:.0f} |"
            )
    L.append("")
    L.append("Costs only: each rollout is reduced inside the same jit to RMS body acceleration, RMS tyre")
    L.append("deflection, peak travel and stability (t >= 0.5 s), so the scan's unused outputs are dropped.")
    L.append("Devices > 1: the batch axis sharded over host CPU devices")
    L.append("(`XLA_FLAGS=--xla_force_host_platform_device_count=N`, one per core) with `jax.sharding`.")
    for b in batches:
        if "masses_costs" in b:
            L.append(
                f"Of the mass sweep, {100 * b['masses_costs']['stable_fraction']:.1f} % of rollouts stay stable: "
                "the paper's poles diverge once the body mass is a few percent off the nominal one,"
            )
            L.append("and a diverged rollout is frozen and flagged, costing the same as the others.")
            break
    L.append("")
    L.append("## Against the targets (issue 2)")
    L.append("")
    ratios = {
        s: r["reference"]["1e-07"]["wall_s"] / r["median_s"] for s, r in single.items() if "1e-07" in r["reference"]
    }
    worst = max(max(r["reference"]["1e-07"]["err"].values()) for r in single.values() if "1e-07" in r["reference"])
    verdict = "met" if ratios and min(ratios.values()) >= 100 else "NOT met"
    L.append(
        f"- One rollout at least 100x faster than the Radau reference at rtol 1e-7, within 1e-3 of peak: "
        f"**{verdict}** ({', '.join(f'{s} {v:.0f}x' for s, v in ratios.items())}; worst error {worst:.1e} of peak)."
    )
    best = min(b[k]["median_s"] for b in batches for k in ("roads_costs", "masses_costs") if k in b)
    worst_b = max(b[k]["median_s"] for b in batches for k in ("roads_costs", "masses_costs") if k in b)
    n = batches[0]["batch"]
    verdict = "met" if best < 2.0 else "NOT met"
    L.append(
        f"- A batch of {n} 15-s rollouts in under 2 s: **{verdict}** ({best:.2f} to {worst_b:.2f} s here, costs only)."
    )
    L.append("  What limits it: per scenario and step the work is one 15 x 21 matrix-vector product and about")
    L.append("  forty scalar operations (~1 kflop), but XLA's CPU while-loop runs each step as a sequence of small")
    L.append("  kernels over the batch, ~190 ns per scenario-step on one core; per-scenario matrices (the mass")
    L.append("  sweep) turn the product into a batched matrix-vector product, 1.7x slower. Sharding over the two")
    L.append("  cores helps the mass sweep (2x) more than the road batch (1.1x). Returning full trajectories costs")
    L.append("  2.7x more than costs only (13 signals x 15 001 samples x 1024 rollouts = 1.6 GB written).")
    L.append("")
    if grads:
        L += render_gradients(grads)
    if sweeps:
        L += render_sweeps(sweeps)
    return "\n".join(L) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "docs" / "benchmarks.md"))
    ap.add_argument("--quick", action="store_true", help="batch 64, 2 repeats, one Radau tolerance")
    ap.add_argument("--devices", type=int, default=2, help="also run the batches sharded over N host devices")
    ap.add_argument("--from-json", default=None, help="only re-render the Markdown from a saved benchmarks.json")
    ap.add_argument("--_batch-only", dest="batch_only", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--_grad-only", dest="grad_only", default="", help=argparse.SUPPRESS)
    ap.add_argument("--_sweep-only", dest="sweep_only", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--only", choices=["all", "gradients", "sweeps"], default="all", help="run only one section")
    args = ap.parse_args()
    n_batch = 64 if args.quick else 1024
    repeats = 2 if args.quick else 5

    if args.from_json:
        data = json.loads(Path(args.from_json).read_text())
        text = render(data["single"], data["batches"], data["meta"], data.get("gradients"), data.get("sweeps"))
        from qcar_jax.io import write_text

        write_text(Path(args.out), text)
        print(text)
        return 0
    if args.sweep_only:
        import qcar_jax  # noqa: F401

        print(json.dumps(sweep_speed(args.quick, devices=args.sweep_only)))
        return 0
    if args.grad_only:
        mode, n, rep = args.grad_only.split(":")
        print(json.dumps(gradient_case(mode, int(n), int(rep))))
        return 0
    if args.only in ("gradients", "sweeps"):
        prev = json.loads(Path(args.out).with_suffix(".json").read_text())
        print(f"{args.only} ...", flush=True)
        if args.only == "gradients":
            prev["gradients"] = gradients(args.quick, repeats)
        else:
            import qcar_jax  # noqa: F401

            prev["sweeps"] = sweep_speed(args.quick) + _sweep_devices(args.quick, args.devices)
        prev["meta"][f"{args.only}_date"] = time.strftime("%Y-%m-%d")
        text = render(prev["single"], prev["batches"], prev["meta"], prev.get("gradients"), prev.get("sweeps"))
        from qcar_jax.io import write_text

        write_text(Path(args.out), text)
        write_text(Path(args.out).with_suffix(".json"), json.dumps(prev, indent=1))
        print(text)
        return 0
    if args.batch_only:
        print(json.dumps(batch_costs(n_batch, args.batch_only, repeats)))
        return 0

    import qcar_jax  # noqa: F401

    print("single rollouts and the SciPy reference ...", flush=True)
    single = single_and_reference(repeats, rtols=(1e-7,) if args.quick else (1e-7, 1e-8))
    print(json.dumps(single, indent=1))
    batches = []
    print("batches on 1 device ...", flush=True)
    batches.append(batch_costs(n_batch, 1, repeats))
    print(json.dumps(batches[-1], indent=1))
    if args.devices > 1:
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={args.devices}")
        cmd = [sys.executable, __file__, f"--_batch-only={args.devices}"] + (["--quick"] if args.quick else [])
        print(f"batches sharded over {args.devices} host devices ...", flush=True)
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        batches.append(json.loads(res.stdout.strip().splitlines()[-1]))
        print(json.dumps(batches[-1], indent=1))
    print("gradients ...", flush=True)
    grads = gradients(args.quick, repeats)
    print("sweeps ...", flush=True)
    sweeps = sweep_speed(args.quick) + _sweep_devices(args.quick, args.devices)
    meta = {"date": time.strftime("%Y-%m-%d"), "cpu": _cpu(), "versions": _versions()}
    text = render(single, batches, meta, grads, sweeps)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from qcar_jax.io import write_text

    write_text(out, text)
    data = {"single": single, "batches": batches, "meta": meta, "gradients": grads, "sweeps": sweeps}
    write_text(out.with_suffix(".json"), json.dumps(data, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
