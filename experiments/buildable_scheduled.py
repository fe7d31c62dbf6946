"""The load-scheduled design of issue 17: the S2 sampled-data LQG chosen by a load estimate.

    python experiments/buildable_scheduled.py [--config configs/buildable.toml] [--out runs/buildable]
        [--mc-n N] [--only select,heldout,stress,montecarlo,gap,load_error,roughness,report]

Why: trusting its accelerometer, the S2 LQG designed for one body mass is stable only for plants
between about 0.6 and 1.05 times that mass (qcar_jax.h2bound.sampled_controller, 1 kHz, 20 Hz
actuator): no single one covers 150-400 kg without a filter that trusts the sensors 10-30 times
less (docs/buildable_design.md: Wk 0.96-0.98 x passive). Issue 17 allows a load estimate if it is
modelled as a measurement with its own error and dynamics.

The load estimate: from the static suspension deflection (ms g = ks x_static, low-pass filtered
with a time constant of seconds); modelled as m_hat = ms (1 + e) with e ~ U(-err, err) (err = 5 %,
[schedule] error), constant over a rollout: the load changes at standstill and the slow filter
has settled before the drive. Not modelled: the schedule's switching while a load changes on the
move (the frozen-time loops are all stable, and the estimate moves in seconds, far slower than
the loop).

The design: a bank of sampled LQGs (h2bound.sampled_controller, sensors S2, trusting them by
``noise_scale``) designed at body masses m_j = grid_low * (1 + grid_step)^j; the controller in use
is the bank entry nearest to m_hat (1 + bias) on that geometric grid (bias > 0 leans to a heavier
design: the loop tolerates a plant lighter than its design mass far better than a heavier one).
Chosen over (r_force, noise_scale, q_tyre scale, bias): the sampled loop's spectral radius < 1 for
every ms on the 2.5-kg grid of 150-400 kg and every e on a grid of [-err, err], then the lowest
worst-case Wk ratio at the target masses with e = -err and +err on the design road (tyre ratio <=
tyre_max, peak travel <= travel_max). Then, as for every other design (same roads, same seeds,
same passive rollouts as experiments/buildable_design.py): held-out roads, the ISO D stress test
and the Monte Carlo (ms ~ U(150, 400) and e ~ U(-err, err) per sample). Last, where its comfort goes
(``gap``): from the sampled bound with the mass known, one departure at a time to the shipped rule,
mass by mass, on the exact linear sampled loop, then in rollouts; and what a better load estimate
buys (``load_error``: the choice and the held-out roads again for each error bound of
``whatif_errors``, without the delay), and what a filter scheduled on road roughness would buy
(``roughness``: the linear loop on each held-out road with the bank designed for that road). Cached per step in
``--out`` (schedule_*.json); the report section goes to docs/buildable_design.md's companion
``docs/buildable_scheduled.md``.
"""

from __future__ import annotations

import argparse
import math
import sys
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import buildable_design as bd  # noqa: E402

from qcar_jax import costs  # noqa: E402
from qcar_jax import h2bound as hb  # noqa: E402
from qcar_jax.digital import rollout_digital, sampled_spectral_radius  # noqa: E402
from qcar_jax.evaluate import _road  # noqa: E402
from qcar_jax.io import provenance, write_text  # noqa: E402
from qcar_jax.sampling import replace_unchecked  # noqa: E402

NOMINAL = bd.NOMINAL
STEPS = ("select", "heldout", "stress", "montecarlo", "gap", "load_error", "roughness", "report")


def sched_cfg(c: dict) -> dict:
    s = dict(
        sensors="S2",
        error=0.05,
        grid_low=120.0,
        grid_high=480.0,
        grid_step=0.02,
        r_force=[0.1, 1.0],
        noise_scale=[1.0, 3.0],
        force_noise=[0.0],  # [N^2/s] h2bound.sampled_controller's force_noise (0: none)
        q_tyre_scale=[1.0, 1.3, 1.6],
        bias_steps=[0, 2, 4, 6],
        q_travel=[None],  # None: the bound's travel weight for that r_force
        errors_checked=5,
        rough_road={"road_class": "D", "speed": 20.0, "T": 20.0},
        rough_masses=[180.0, 260.0],
        rough_saturated_max=0.05,
        delay_grid={},  # overrides of the candidate lists for the delayed loop
        whatif_errors=[],  # load-estimate error bounds of the what-if study (load_error_step)
        whatif_grid={},  # its overrides of the candidate lists
        more_grids=[],  # further grids (tables of overrides) whose candidates join the no-delay choice
    )
    given = c.get("schedule", {})
    unknown = sorted(set(given) - set(s))
    if unknown:
        raise SystemExit(f"schedule.{unknown[0]}: unknown key (allowed: {', '.join(sorted(s))})")
    s.update(given)
    if s["sensors"] not in c["sensors"]:
        raise SystemExit(f"schedule.sensors = {s['sensors']!r}: allowed one of {', '.join(c['sensors'])}")
    for k in ("error", "grid_step"):
        if not 0 < s[k] < 0.5:
            raise SystemExit(f"schedule.{k} = {s[k]!r}: allowed range (0, 0.5)")
    if not 0 < s["grid_low"] < s["grid_high"]:
        raise SystemExit("schedule.grid_low, grid_high: allowed 0 < grid_low < grid_high [kg]")
    errs = s["whatif_errors"]
    if not isinstance(errs, list) or not all(isinstance(e, (int, float)) and 0 <= e < 0.5 for e in errs):
        raise SystemExit(f"schedule.whatif_errors = {errs!r}: allowed a list of numbers in [0, 0.5)")
    lists = ("r_force", "noise_scale", "force_noise", "q_tyre_scale", "q_travel", "bias_steps")
    grids = [("delay_grid", s["delay_grid"]), ("whatif_grid", s["whatif_grid"])]
    if not isinstance(s["more_grids"], list):
        raise SystemExit(f"schedule.more_grids = {s['more_grids']!r}: allowed a list of tables of {', '.join(lists)}")
    grids += [(f"more_grids[{i}]", g) for i, g in enumerate(s["more_grids"])]
    for name, g in grids:
        bad = sorted(set(g) - set(lists)) if isinstance(g, dict) else [repr(g)]
        if bad:
            raise SystemExit(f"schedule.{name}: unknown key {bad[0]} (allowed: a table of {', '.join(lists)})")
    return s


def bank_masses(s: dict) -> np.ndarray:
    n = int(math.ceil(math.log(s["grid_high"] / s["grid_low"]) / math.log1p(s["grid_step"]))) + 1
    return s["grid_low"] * (1.0 + s["grid_step"]) ** np.arange(n)


def bank_index(s: dict, m_hat: np.ndarray, bias_steps: int) -> np.ndarray:
    """The bank entry in use for load estimates ``m_hat``: nearest on the geometric grid, ``bias_steps`` heavier."""
    j = np.rint(np.log(np.asarray(m_hat) / s["grid_low"]) / math.log1p(s["grid_step"])).astype(int) + int(bias_steps)
    n = len(bank_masses(s))
    if np.any(j < 0) or np.any(j >= n):
        raise ValueError(f"schedule: a load estimate outside the bank's grid ({s['grid_low']}-{s['grid_high']} kg)")
    return j


def rule_mass(s: dict, ch: dict, ms: float, e: float) -> float:
    """The design mass of the bank entry the rule ``ch`` uses for a body of ``ms`` kg whose load
    estimate is off by ``e`` (relative)."""
    return float(bank_masses(s)[bank_index(s, ms * (1 + e), ch["bias_steps"])])


def design_kwargs(
    c: dict, bounds: dict, s: dict, rf: float, ns: float, qs: float, qt, delay: bool, fn: float = 0.0
) -> dict:
    """The keyword arguments of h2bound.sampled_controller (all but the car) of a bank (JSON-able;
    ``force_noise`` only where ``fn`` > 0)."""
    b = bd._bound_row(bounds, s["sensors"], rf)
    B = c["bound"]
    return dict(
        sensors=[list(x) for x in bd.sensor_tuple(c, s["sensors"])],
        q_tyre=float(b["q_tyre"] * qs),
        r_force=float(rf),
        band=list(bd.band(B["speed"])),
        Ts=float(c["spec"]["Ts"]),
        delay=bool(delay),
        actuator_hz=float(c["spec"]["actuator_hz"]),
        w_road=float(hb.iso_road_intensity(B["road_class"], B["speed"])),
        q_travel=float(b["q_travel"] if qt is None else qt),
        quant_step=float(c["spec"]["quant_step"]),
        noise_scale=float(ns),
    ) | ({"force_noise": float(fn)} if fn else {})


def rule_kwargs(c: dict, bounds: dict, s: dict, ch: dict, delay: bool) -> dict:
    """:func:`design_kwargs` of the bank of schedule ``ch`` (a candidate's row)."""
    return design_kwargs(
        c,
        bounds,
        s,
        ch["r_force"],
        ch["noise_scale"],
        ch["q_tyre_scale"],
        ch.get("q_travel"),
        delay,
        ch.get("force_noise", 0.0),
    )


def bank_entry(kw: dict, ms: float):
    """Bank entry designed at body mass ``ms`` from :func:`design_kwargs`' arguments."""
    kw = dict(kw)
    sensors = tuple((str(n), float(r)) for n, r in kw.pop("sensors"))
    q_tyre, r_force = kw.pop("q_tyre"), kw.pop("r_force")
    kw["band"] = tuple(kw["band"])
    return hb.sampled_controller(NOMINAL.replace(ms=float(ms)), sensors, q_tyre, r_force, **kw).replace(label="")


def build_bank(c: dict, bounds: dict, s: dict, rf: float, ns: float, qs: float, qt, delay: bool, fn: float = 0.0):
    """The bank's controllers, stacked into one pytree (leading axis: the bank entry)."""
    kw = design_kwargs(c, bounds, s, rf, ns, qs, qt, delay, fn)
    ctrls = [bank_entry(kw, m) for m in bank_masses(s)]
    return jax.tree.map(lambda *a: jnp.stack(a), *ctrls)


@jax.jit
def _radii(bank, idx, dig, masses):
    def one(i, ms):
        ctrl = jax.tree.map(lambda a: a[i], bank)
        return sampled_spectral_radius(NOMINAL.replace(ms=ms), NOMINAL, ctrl, None, dig)

    return jax.vmap(one)(idx, masses)


@partial(jax.jit, static_argnames=("n_save", "k", "n_sub", "h", "t_start"))
def _costs(bank, idx, dig, masses, zr, keys, base, *, n_save, k, n_sub, h, t_start):
    """Cost-only digital rollouts, scenario i with bank entry idx[i], plant ``base`` at mass masses[i],
    road zr[i]."""

    def one(i, ms, z, key):
        ctrl = jax.tree.map(lambda a: a[i], bank)
        red = costs.CostReducer(save_dt=k * (n_sub * h), t_start=t_start)
        d = replace_unchecked(dig, key=key)
        car = base.replace(ms=ms)
        return rollout_digital(car, NOMINAL, ctrl, _road(z, 1e-3), d, n_save=n_save, k=k, n_sub=n_sub, h=h, reducer=red)

    return jax.vmap(one)(idx, masses, zr, keys)


def run_costs(c, s, bank, bias_steps, delay, masses, errors, zr, keys, t_start, base=None, umax=None):
    """Rollouts of the schedule ``bank`` (the entry each load estimate picks); ``base``: the plant's
    other parameters (default the Table 1 car), ``umax``: another force limit [N] (default the spec's)."""
    idx = bank_index(s, np.asarray(masses) * (1.0 + np.asarray(errors)), bias_steps)
    dig, steps = bd.rollout_setup(c, s["sensors"], "zoh", delay, zr)
    if umax is not None:
        dig = replace_unchecked(dig, umax=float(umax))
    r = _costs(
        bank,
        jnp.asarray(idx),
        dig,
        jnp.asarray(masses, dtype=float),
        jnp.asarray(zr),
        keys,
        NOMINAL if base is None else base,
        **steps,
        t_start=float(t_start),
    )
    return {k2: np.asarray(v) for k2, v in r.items()}


def stability(c, s, bank, bias_steps, delay) -> dict:
    ms = bd.mass_grid(c)
    es = np.linspace(-s["error"], s["error"], int(s["errors_checked"]))
    M, E = np.meshgrid(ms, es, indexing="ij")
    idx = bank_index(s, M.ravel() * (1 + E.ravel()), bias_steps)
    dig = bd.digital_for(c, None, "zoh", delay)
    r = np.asarray(_radii(bank, jnp.asarray(idx), dig, jnp.asarray(M.ravel()))).reshape(M.shape)
    return {"max_radius": float(r.max()), "worst_ms": float(M.ravel()[np.argmax(r)]), "radius_by_ms": r.max(1).tolist()}


def cand_key(rf, ns, qs, b, delay, qt=None, fn=0.0) -> str:
    return f"{delay}|{rf:g}|{ns:g}|{qs:g}|{b}" + ("" if qt is None else f"|qt{qt:g}") + (f"|fn{fn:g}" if fn else "")


def margins(ch: dict) -> str:
    """The filter's robustness margins of schedule ``ch``, as the report writes them."""
    fn = ch.get("force_noise", 0.0)
    return f"noise x{ch['noise_scale']:g}" + (f", force noise {fn:g} N^2/s" if fn else "")


def tag(ch: dict) -> str:
    """The cache key part of a chosen schedule (a different choice is evaluated afresh)."""
    qt = ch.get("q_travel")
    fn = ch.get("force_noise", 0.0)
    return (
        f"{ch['r_force']:g}|{ch['noise_scale']:g}|{ch['q_tyre_scale']:g}|{ch['bias_steps']}"
        + ("" if qt is None else f"|qt{qt:g}")
        + (f"|fn{fn:g}" if fn else "")
    )


def bank_of(banks, ch: dict, delay: bool):
    return banks(
        ch["r_force"], ch["noise_scale"], ch["q_tyre_scale"], ch.get("q_travel"), delay, ch.get("force_noise", 0.0)
    )


def _pm_cases(c, s, road: dict, seed_offset: int, masses) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every mass with e = -err, then with e = +err, on one seeded road: masses, errors, road samples."""
    key = jax.random.PRNGKey(c["spec"]["seed"] + seed_offset)
    zr1 = bd._iso_batch([key], road["road_class"], road["speed"], road["T"])
    m = np.array(masses, dtype=float)
    errors = np.concatenate([np.full(len(m), -s["error"]), np.full(len(m), s["error"])])
    return np.concatenate([m, m]), errors, np.repeat(zr1, 2 * len(m), axis=0)


def _design_road_cases(c, s, cache) -> tuple:
    """The design road's cases (every design mass with e = -err, then +err), their noise keys and
    the passive car's Wk and tyre RMS on them (the select step's of experiments/buildable_design.py)."""
    L = c["lqg"]
    pas = cache.get("select")["passive"]
    masses, errors, zr = _pm_cases(c, s, L["design_road"], 100, L["design_masses"])
    keys = jax.random.split(jax.random.PRNGKey(c["spec"]["seed"] + 101), len(L["design_masses"]))
    keys = jnp.concatenate([keys, keys])
    pw, pt = np.tile(np.asarray(pas["wk_rms_acc"]), 2), np.tile(np.asarray(pas["rms_tyre"]), 2)
    return masses, errors, zr, keys, pw, pt


def whatif_setting(s: dict, err: float) -> dict:
    """The schedule settings of the load-error what-if at error bound ``err``: its own grid only."""
    return s | {"error": float(err)} | s["whatif_grid"] | {"more_grids": []}


def _candidates(s: dict, delays=(False, True)) -> list[tuple]:
    """(r_force, noise_scale, q_tyre_scale, q_travel, bias_steps, force_noise, delay) over the grid of ``s`` and,
    without the delay, each of ``more_grids`` (the delayed loop's own candidates from ``delay_grid``);
    each candidate once."""
    grid_ = []
    for delay in delays:
        for g in [s | s["delay_grid"]] if delay else [s] + [s | g for g in s["more_grids"]]:
            grid_ += [
                (rf, ns, qs, qt, b, fn, delay)
                for rf in g["r_force"]
                for ns in g["noise_scale"]
                for qs in g["q_tyre_scale"]
                for qt in g["q_travel"]
                for b in g["bias_steps"]
                for fn in g["force_noise"]
            ]
    return list(dict.fromkeys(grid_))


def _evaluate(c, cache, s, banks, grid_, done: dict, save, prefix: str = "", desc: str = "schedule candidates"):
    """Each candidate of ``grid_`` not yet in ``done`` (under ``prefix`` + its key): stability over
    (ms, e), then costs on the design road at the target masses with e = -err and +err (the select
    step's road, seeds and passive rollouts) and on a rough design road; ``save()`` after each."""
    masses, errors, zr, keys, pw, pt = _design_road_cases(c, s, cache)
    # a rough design road (not held out): the peak travel and the time at the force limit
    r_masses, r_errors, zr_r = _pm_cases(c, s, s["rough_road"], 102, s["rough_masses"])
    r_keys = jax.random.split(jax.random.PRNGKey(c["spec"]["seed"] + 103), len(r_masses))
    for rf, ns, qs, qt, b, fn, delay in tqdm(grid_, desc=desc, disable=None):
        key = prefix + cand_key(rf, ns, qs, b, delay, qt, fn)
        if key in done and (done[key]["max_radius"] >= 1.0 or "rough_travel" in done[key]):
            continue
        bank = banks(rf, ns, qs, qt, delay, fn)
        row = {"r_force": rf, "noise_scale": ns, "q_tyre_scale": qs, "q_travel": qt, "bias_steps": b, "delay": delay}
        row |= {"force_noise": fn} if fn else {}
        row |= stability(c, s, bank, b, delay)
        row.pop("radius_by_ms")
        if row["max_radius"] < 1.0:
            r = run_costs(c, s, bank, b, delay, masses, errors, zr, keys, 1.0)
            row["stable"] = bool(np.all(r["stable"] > 0.5))
            row["wk"] = float(np.max(r["wk_rms_acc"] / pw))
            row["tyre"] = float(np.max(r["rms_tyre"] / pt))
            row["travel"] = float(np.max(r["peak_travel"]))
            row["saturated"] = float(np.max(r["saturated"]))
            rough = run_costs(c, s, bank, b, delay, r_masses, r_errors, zr_r, r_keys, 1.0)
            row["stable"] = row["stable"] and bool(np.all(rough["stable"] > 0.5))
            row["rough_travel"] = float(np.max(rough["peak_travel"]))
            row["rough_saturated"] = float(np.max(rough["saturated"]))
        done[key] = row
        save()
    return done


def select_step(c, cache, bounds, s, banks) -> dict:
    """Every candidate schedule (:func:`_evaluate`)."""
    done = cache.get("schedule_select")
    return _evaluate(c, cache, s, banks, _candidates(s), done, lambda: cache.put("schedule_select", done))


def chosen(c, s, select: dict, delay: bool = False) -> dict | None:
    """The eligible candidate (:func:`eligible`) with the lowest worst-case Wk on the design road."""
    ok = eligible(c, s, select, delay)
    return min(ok, key=lambda r: r["wk"]) if ok else None


def eligible(c, s, select: dict, delay: bool = False) -> list[dict]:
    """The candidates (of this delay setting) that meet every constraint (:func:`failures`)."""
    return [r for r in select.values() if r.get("delay", False) == delay and not failures(c, s, r)]


def failures(c, s, r: dict) -> list[str]:
    """The constraints candidate ``r`` misses: unstable (radius >= 1 or a rollout unbounded), no rough-road
    figures, the design road's tyre ratio, peak travel or time at the force limit, the rough design
    road's peak travel or time at the force limit. A rough road may put the command at the force limit
    for a while (rough_saturated_max of the time): a limit cycle is excluded by the spectral radius
    over every (ms, e), not by the saturation."""
    L = c["lqg"]
    if r["max_radius"] >= 1.0 or not r.get("stable"):
        return ["unstable"]
    if "rough_travel" not in r:
        return ["no rough-road figures"]
    checks = (
        ("tyre", r["tyre"] <= L["tyre_max"]),
        ("travel", r["travel"] <= L["travel_max"]),
        ("time at the force limit", r["saturated"] < bd.SAT_LIMIT),
        ("rough-road travel", r["rough_travel"] <= c["evaluation"]["peak_travel_max"]),
        ("rough-road time at the force limit", r["rough_saturated"] <= s["rough_saturated_max"]),
    )
    return [name for name, ok in checks if not ok]


def _heldout_cases(c) -> tuple[np.ndarray, np.ndarray, jax.Array, list[str]]:
    """The held-out roads and masses of experiments/buildable_design.py: masses, road samples, noise
    keys and labels ("class|speed|mass")."""
    ev = c["evaluation"]
    key0 = jax.random.PRNGKey(c["spec"]["seed"] + 3)
    cases = [(cl, sp, ms) for cl in ev["classes"] for sp in ev["speeds"] for ms in ev["masses"]]
    roads_z, i = {}, 0
    for cl in ev["classes"]:
        for sp in ev["speeds"]:
            roads_z[(cl, sp)] = bd._iso_batch([jax.random.fold_in(key0, i)], cl, sp, ev["T"])[0]
            i += 1
    masses = np.array([m for _, _, m in cases], dtype=float)
    zr = np.stack([roads_z[(cl, sp)] for cl, sp, _ in cases])
    keys = jax.random.split(jax.random.PRNGKey(c["spec"]["seed"] + 4), len(cases))
    return masses, zr, keys, [f"{cl}|{sp:g}|{ms:g}" for cl, sp, ms in cases]


def heldout_step(c, cache, s, chs, banks) -> dict:
    """The held-out roads and masses of experiments/buildable_design.py, each at e = -err and +err."""
    done = cache.get("schedule_heldout")
    masses, zr, keys, labels = _heldout_cases(c)
    for delay in (False, True):
        ch = chs[delay]
        for e in (-s["error"], s["error"]):
            key = f"{tag(ch)}|{delay}|{e:+g}"
            if key in done:
                continue
            bank = bank_of(banks, ch, delay)
            es = np.full(len(masses), e)
            r = run_costs(c, s, bank, ch["bias_steps"], delay, masses, es, zr, keys, c["evaluation"]["t_start"])
            done[key] = bd._pack(r, labels)
            cache.put("schedule_heldout", done)
    return done


def load_error_step(c, cache, s, banks) -> dict:
    """What a better load estimate buys (no delay): for each error bound in ``whatif_errors``, the
    choice of :func:`chosen` over ``whatif_grid`` (the same constraints, the stability check over
    that error's range), then the chosen schedule on the held-out roads at e = -err and +err."""
    done = cache.get("schedule_load_error")
    held_pas = cache.get("heldout")["passive"]
    masses, zr, keys, labels = _heldout_cases(c)
    for err in s["whatif_errors"]:
        s_e = whatif_setting(s, err)
        prefix = f"e{err:g}|"
        _evaluate(
            c,
            cache,
            s_e,
            banks,
            _candidates(s_e, (False,)),
            done,
            lambda: cache.put("schedule_load_error", done),
            prefix=prefix,
            desc=f"schedule candidates, load error {err:g}",
        )
        hk = f"{prefix}heldout"
        ch = chosen(c, s_e, {k: v for k, v in done.items() if k.startswith(prefix) and k != hk})
        if ch is None or (hk in done and done[hk]["tag"] == tag(ch)):
            continue
        bank, w = bank_of(banks, ch, False), []
        for e in (-float(err), float(err)):
            es = np.full(len(masses), e)
            r = run_costs(c, s_e, bank, ch["bias_steps"], False, masses, es, zr, keys, c["evaluation"]["t_start"])
            w.append(_worst({"passive": held_pas, "rows": bd._pack(r, labels)}, "rows", labels))
        done[hk] = {
            "tag": tag(ch),
            "chosen": ch,
            "worst": {k: max(x[k] for x in w) for k in ("wk", "tyre", "travel", "saturated")},
            "stable": all(x["stable"] for x in w),
            "worst_road": max(w, key=lambda x: x["wk"])["wk_road"],
        }
        cache.put("schedule_load_error", done)
    return done


def road_scheduled(c, s, bounds, ch: dict, err: float, ms: float, road: tuple[str, float]) -> dict:
    """At body mass ``ms`` on the road ``road`` (class, speed; its band and intensity), in the exact
    linear sampled loop (no delay): the rule ``ch`` as it is (its bank designed for the bound's road)
    and the same rule with its bank designed for that road (the road known exactly), q_tyre bisected
    to the rule's tyre ratio there; the worse of e = -err and +err for each ("shipped", "scheduled":
    {"wk", "tyre"}; inf where no stable q_tyre reaches that tyre ratio)."""
    cl, v = road
    rd = (bd.band(float(v)), hb.iso_road_intensity(cl, float(v)))
    kw = rule_kwargs(c, bounds, s, ch, False)
    own = kw | {"band": list(rd[0]), "w_road": float(rd[1])}
    car = NOMINAL.replace(ms=float(ms))
    pas = hb.passive_sensor_rms(car, rd[0], rd[1])
    shipped, sched = [], []
    for e in sorted({-float(err), float(err)}):
        dm = rule_mass(s, ch, ms, e)
        shipped.append(_linear_ratios(car, pas, kw, dm, rd))
        try:
            sched.append(_at_tyre(car, pas, own, dm, min(shipped[-1]["tyre"], 1.0), int(c["bound"]["iters"])))
        except ValueError:  # no stable q_tyre within x30 of the rule's reaches that tyre ratio
            sched.append({"wk": math.inf, "tyre": math.inf})
    worse = {k: max(rows, key=lambda r: r["wk"]) for k, rows in (("shipped", shipped), ("scheduled", sched))}
    return {k: {"wk": float(r["wk"]), "tyre": float(r["tyre"])} for k, r in worse.items()}


def roughness_step(c, cache, s, ch: dict, bounds, whatif: dict) -> dict:
    """What scheduling the filter on road roughness would buy (no delay): on every held-out road's
    class and speed and at every target mass, :func:`road_scheduled` for the shipped rule ``ch``
    (load error +-err) and for the load-error what-if's choice with the mass known (error 0, if it ran).
    An upper bound on what such a schedule could buy: the road is known exactly, and stability is
    checked at these masses and errors only."""
    done = cache.get("schedule_roughness")
    ev = c["evaluation"]
    rules = [(ch, float(s["error"]))]
    e0 = whatif.get("e0|heldout")
    if e0 is not None:
        rules.append((e0["chosen"], 0.0))
    cases = [
        (r, e, cl, float(v), float(m))
        for r, e in rules
        for cl in ev["classes"]
        for v in ev["speeds"]
        for m in ev["masses"]
    ]
    for r, e, cl, v, m in tqdm(cases, desc="filter scheduled on the road", disable=None):
        key = f"{tag(r)}|e{e:g}|{cl}|{v:g}|{m:g}"
        if key not in done:
            done[key] = road_scheduled(c, s, bounds, r, e, m, (cl, v))
            cache.put("schedule_roughness", done)
    return done


def stress_step(c, cache, s, chs, banks) -> dict:
    done = cache.get("schedule_stress")
    st = c["stress"]
    key0 = jax.random.PRNGKey(c["spec"]["seed"] + 1)
    zr = bd._iso_batch([jax.random.fold_in(key0, 0)], st["road_class"], st["speed"], st["T"])
    tm = np.array(st["masses"], dtype=float)
    masses = np.concatenate([tm, tm])
    errors = np.concatenate([np.full(len(tm), -s["error"]), np.full(len(tm), s["error"])])
    zrb = np.repeat(zr, len(masses), axis=0)
    keys = jax.random.split(jax.random.PRNGKey(c["spec"]["seed"] + 2), len(tm))
    keys = jnp.concatenate([keys, keys])
    for delay in (False, True):
        ch = chs[delay]
        key = f"{tag(ch)}|{delay}"
        if key in done:
            continue
        bank = bank_of(banks, ch, delay)
        stab = stability(c, s, bank, ch["bias_steps"], delay)
        r = run_costs(c, s, bank, ch["bias_steps"], delay, masses, errors, zrb, keys, 1.0)
        done[key] = {
            "max_radius": stab["max_radius"],
            "worst_ms": stab["worst_ms"],
            "rollouts": {
                f"{m:g}|{e:+g}": {"stable": bool(r["stable"][i] > 0.5), "saturated": float(r["saturated"][i])}
                for i, (m, e) in enumerate(zip(masses, errors, strict=True))
            },
        }
        cache.put("schedule_stress", done)
    return done


def montecarlo_step(c, cache, s, chs, banks, n: int) -> dict:
    """ms ~ U(150, 400) (the masses, roads and noise keys of experiments/buildable_design.py's Monte
    Carlo, sample for sample) and e ~ U(-err, err); the passive car's rollouts are that study's."""
    mc = c["montecarlo"]
    done = cache.get("schedule_montecarlo")
    lo, hi = c["spec"]["mass_range"]
    masses = np.random.default_rng(c["spec"]["seed"] + 5).uniform(lo, hi, n)
    errors = np.random.default_rng(c["spec"]["seed"] + 8).uniform(-s["error"], s["error"], n)
    key0 = jax.random.PRNGKey(c["spec"]["seed"] + 6)
    chunk = int(mc["chunk"])
    # the passive car: the study's chunks where it has them (the same samples), the rest computed here
    study = cache.get("montecarlo").get("passive|False", {"chunk": chunk, "chunks": {}})
    pas = done.get("passive", {"chunk": chunk, "chunks": {}})
    for i0 in tqdm(range(0, n, chunk), desc="passive Monte Carlo", disable=None):
        if str(i0) in pas["chunks"]:
            continue
        if study.get("chunk") == chunk and str(i0) in study["chunks"]:
            pas["chunks"][str(i0)] = study["chunks"][str(i0)]
        else:
            idx = np.arange(i0, min(i0 + chunk, n))
            zr = bd._iso_batch([jax.random.fold_in(key0, int(i)) for i in idx], mc["road_class"], mc["speed"], mc["T"])
            keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(c["spec"]["seed"] + 7), int(i)) for i in idx])
            r = bd.rollout_costs(c, None, None, "zoh", False, masses[idx], zr, keys, 1.0, passive=True)
            pas["chunks"][str(i0)] = {
                k2: np.asarray(v).tolist()
                for k2, v in r.items()
                if k2 in ("wk_rms_acc", "rms_tyre", "stable", "saturated", "peak_travel")
            }
        done["passive"] = pas
        cache.put("schedule_montecarlo", done)
    for delay in (False, True):
        ch = chs[delay]
        rec = done.get(f"{tag(ch)}|{delay}", {"chunk": chunk, "chunks": {}})
        bank = None
        todo = [i for i in range(0, n, chunk) if str(i) not in rec["chunks"]]
        for i0 in tqdm(todo, desc=f"scheduled Monte Carlo, delay={delay}", disable=None):
            bank = bank if bank is not None else bank_of(banks, ch, delay)
            idx = np.arange(i0, min(i0 + chunk, n))
            zr = bd._iso_batch([jax.random.fold_in(key0, int(i)) for i in idx], mc["road_class"], mc["speed"], mc["T"])
            keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(c["spec"]["seed"] + 7), int(i)) for i in idx])
            r = run_costs(c, s, bank, ch["bias_steps"], delay, masses[idx], errors[idx], zr, keys, 1.0)
            rec["chunks"][str(i0)] = {
                k2: np.asarray(v).tolist()
                for k2, v in r.items()
                if k2 in ("wk_rms_acc", "rms_tyre", "stable", "saturated", "peak_travel")
            }
            done[f"{tag(ch)}|{delay}"] = rec
            cache.put("schedule_montecarlo", done)
    return done


GAP_ROWS = (
    ("bound", "sampled bound: the mass known, the bound's travel weight, noise x1"),
    ("travel", "+ the bank's travel weight q_travel (rough-road travel)"),
    ("noise", "+ the filter's margins: trusting its sensors (noise_scale) or actuator (force_noise) less"),
    ("grid", "+ the bank's grid: the nearest entry's design mass"),
    ("bias", "+ bias_steps heavier"),
    ("error", "+ the load estimate's error (e = -err or +err, the worse): the shipped rule"),
)


def _linear_setting(kw: dict) -> tuple[tuple, dict]:
    """The sensors and the h2bound.sampled_loop_rms keywords of a bank's design_kwargs."""
    sensors = tuple((str(n), float(r)) for n, r in kw["sensors"])
    lin = dict(band=tuple(kw["band"]), actuator_hz=kw["actuator_hz"], w_road=kw["w_road"], quant_step=kw["quant_step"])
    return sensors, lin


def _linear_ratios(car, pas: dict, kw: dict, design_ms: float, road: tuple | None = None) -> dict:
    """Wk and tyre ratios (vs ``pas``, the passive car's RMS) of the bank entry ``kw`` (design_kwargs)
    designed at ``design_ms``, in the exact linear sampled loop of plant ``car``; inf if unstable.
    ``road``: (band, w_road) of the road the loop meets (default: the design's)."""
    sensors, lin = _linear_setting(kw)
    if road is not None:
        lin = lin | {"band": tuple(road[0]), "w_road": float(road[1])}
    try:
        r = hb.sampled_loop_rms(car, bank_entry(kw, design_ms), sensors, delay=kw["delay"], **lin)
    except ValueError:  # unstable
        return {"wk": math.inf, "tyre": math.inf}
    return {"wk": r["aw"] / pas["aw"], "tyre": r["tyre"] / pas["tyre"]}


def _at_tyre(car, pas: dict, kw: dict, design_ms: float, tyre: float, iters: int) -> dict:
    """:func:`_linear_ratios` with q_tyre bisected to the tyre ratio ``tyre``: on its log, within a
    factor of 30 of ``kw``'s (the ratio falls as q_tyre grows; an unstable loop counts as above it, and
    a design off the plant's mass can turn unstable at a heavy tyre weight: then a lighter upper end)."""
    lo = math.log(kw["q_tyre"] / 30.0)
    for f in (30.0, 10.0, 3.0, 1.5, 1.0):  # the upper end: the heaviest weight that meets it, stable
        hi = math.log(kw["q_tyre"] * f)
        best = _linear_ratios(car, pas, kw | {"q_tyre": math.exp(hi)}, design_ms) | {"q_tyre": math.exp(hi)}
        if best["tyre"] <= tyre:
            break
    else:
        raise ValueError(f"schedule gap: tyre ratio {tyre:g} not reached by q_tyre in x1..x30 the bank's")
    for _ in range(iters + 8):
        mid = 0.5 * (lo + hi)
        r = _linear_ratios(car, pas, kw | {"q_tyre": math.exp(mid)}, design_ms)
        if r["tyre"] <= tyre:
            hi, best = mid, r | {"q_tyre": math.exp(mid)}
        else:
            lo = mid
    return best | {"design_ms": float(design_ms)}


def gap_linear(c, s, bounds, ch: dict, delay: bool, ms: float) -> dict:
    """:func:`gap_step`'s linear rows at body mass ``ms`` for the chosen schedule ``ch``: each of
    :data:`GAP_ROWS` ({"wk", "tyre", "q_tyre", "design_ms"}), ``shipped`` (the rule with its own q_tyre,
    at the worse load error ``e``) and ``tyre_target`` (the shipped rule's tyre ratio, at most 1)."""
    kw = rule_kwargs(c, bounds, s, ch, delay)
    q_travel0 = bd._bound_row(bounds, s["sensors"], ch["r_force"])["q_travel"]
    car = NOMINAL.replace(ms=float(ms))
    pas = hb.passive_sensor_rms(car, tuple(kw["band"]), kw["w_road"])
    per_e = {}
    for e in (-s["error"], s["error"]):
        dm = rule_mass(s, ch, ms, e)
        per_e[f"{e:+g}"] = _linear_ratios(car, pas, kw, dm) | {"design_ms": dm}
    e_worst = max(per_e, key=lambda k: per_e[k]["wk"])
    shipped = per_e[e_worst] | {"e": e_worst, "q_tyre": kw["q_tyre"]}
    tyre = min(shipped["tyre"], 1.0)
    one = {k: v for k, v in kw.items() if k != "force_noise"} | {"noise_scale": 1.0, "q_travel": float(q_travel0)}
    designs = {
        "bound": (one, ms),
        "travel": (one | {"q_travel": kw["q_travel"]}, ms),
        "noise": (kw, ms),
        "grid": (kw, rule_mass(s, ch | {"bias_steps": 0}, ms, 0.0)),
        "bias": (kw, rule_mass(s, ch, ms, 0.0)),
        "error": (kw, shipped["design_ms"]),
    }
    iters = int(c["bound"]["iters"])
    row = {name: _at_tyre(car, pas, k, dm, tyre, iters) for name, (k, dm) in designs.items()}
    return row | {"shipped": shipped, "tyre_target": tyre}


def gap_step(c, cache, s, chs, bounds, banks) -> dict:
    """Where the scheduled design's comfort goes, mass by mass, on the exact linear sampled loop
    (h2bound.sampled_loop_rms: the bound's road, no saturation). From the sampled bound with the mass
    known, one departure at a time (:data:`GAP_ROWS`) to the shipped rule; in every row q_tyre is
    bisected to the tyre ratio of the shipped rule at that mass, so each step's Wk is its price at
    an equal tyre load (:func:`gap_linear`). Then the shipped rule in rollouts on the design road,
    the worse of e = -err and +err at each mass (``design road``)."""
    done = cache.get("schedule_gap")
    held = cache.get("schedule_heldout") | {"passive": cache.get("heldout")["passive"]}
    for delay in (False, True):
        ch = chs[delay]
        for ms in tqdm(c["evaluation"]["masses"], desc=f"gap to the bound, delay={delay}", disable=None):
            key = f"{tag(ch)}|{delay}|{float(ms):g}"
            if key not in done:
                done[key] = gap_linear(c, s, bounds, ch, delay, float(ms))
                cache.put("schedule_gap", done)
        # the same design in rollouts on the design road (nonlinear car, 3 kN, ADC, a noise sample)
        key = f"{tag(ch)}|{delay}|design road"
        if key not in done:
            masses, errors, zr, keys, pw, pt = _design_road_cases(c, s, cache)
            r = run_costs(c, s, bank_of(banks, ch, delay), ch["bias_steps"], delay, masses, errors, zr, keys, 1.0)
            wk, ty = r["wk_rms_acc"] / pw, r["rms_tyre"] / pt
            done[key] = {
                f"{m:g}": {"wk": float(wk[masses == m].max()), "tyre": float(ty[masses == m].max())}
                for m in np.unique(masses)
            }
            cache.put("schedule_gap", done)
        # the worst held-out road at each mass: the shipped rule's linear loop there, and the bound there
        for ms in c["evaluation"]["masses"]:
            key = f"{tag(ch)}|{delay}|{float(ms):g}|worst road"
            if key not in done or "fresh" not in done[key]:
                done[key] = gap_worst_road(c, s, bounds, ch, delay, float(ms), held, bank_of(banks, ch, delay))
                cache.put("schedule_gap", done)
    return done


FRESH_ROADS = 16  # fresh samples of the worst held-out road's class and speed (gap_worst_road)
UNLIMITED = 1e6  # [N]: a force limit no rollout here reaches


def _worst_road_rollouts(c, s, ch, delay, ms, zr, keys, bank, base=None) -> np.ndarray:
    """Wk ratios of the shipped rule vs the passive car (both the plant ``base``), the force
    unlimited, on each road of ``zr`` at mass ``ms``: the worse of e = -err and +err, per road."""
    n = len(zr)
    t0 = float(c["evaluation"]["t_start"])
    m = np.full(2 * n, ms)
    es = np.repeat([-s["error"], s["error"]], n)
    zz, kk = np.concatenate([zr, zr]), jnp.concatenate([keys, keys])
    r = run_costs(c, s, bank, ch["bias_steps"], delay, m, es, zz, kk, t0, base=base, umax=UNLIMITED)
    p = bd.rollout_costs(c, None, None, "zoh", False, m[:n], zr, keys, t0, passive=True, base=base)
    return np.maximum(*(r["wk_rms_acc"].reshape(2, n) / p["wk_rms_acc"]))


def gap_worst_road(c, s, bounds, ch: dict, delay: bool, ms: float, held: dict, bank) -> dict:
    """At body mass ``ms``: the held-out road where the shipped rule's rollouts have the worst Wk
    (over both load errors); its rollouts there again with the force unlimited, then with a linear
    car (kns = cns = 0; against the passive linear car), then the same on ``FRESH_ROADS`` fresh
    samples of that road's class and speed (median, max); the rule's exact linear sampled loop on
    that road (its band and intensity; the worse load error), and the sampled bound there (the mass
    known) at that loop's tyre ratio."""
    wk, tyre, road = _held_by_mass(held, f"{tag(ch)}|{delay}", ms, c["evaluation"], s["error"])
    cl, v = road.split("|")
    masses, zr, keys, labels = _heldout_cases(c)
    i = labels.index(f"{road}|{ms:g}")
    lin_car = NOMINAL.replace(kns=0.0, cns=0.0)
    one = (zr[i : i + 1], keys[i : i + 1])
    unlimited = float(_worst_road_rollouts(c, s, ch, delay, ms, *one, bank)[0])
    linear_car = float(_worst_road_rollouts(c, s, ch, delay, ms, *one, bank, base=lin_car)[0])
    key0 = jax.random.PRNGKey(c["spec"]["seed"] + 900)
    fk = [jax.random.fold_in(key0, j) for j in range(FRESH_ROADS)]
    fz = bd._iso_batch(fk, cl, float(v), c["evaluation"]["T"])
    nk = jax.random.split(jax.random.PRNGKey(c["spec"]["seed"] + 901), FRESH_ROADS)
    fresh = _worst_road_rollouts(c, s, ch, delay, ms, fz, nk, bank, base=lin_car)
    rd = (bd.band(float(v)), hb.iso_road_intensity(cl, float(v)))
    kw = rule_kwargs(c, bounds, s, ch, delay)
    car = NOMINAL.replace(ms=ms)
    pas = hb.passive_sensor_rms(car, rd[0], rd[1])
    per_e = [_linear_ratios(car, pas, kw, rule_mass(s, ch, ms, e), rd) for e in (-s["error"], s["error"])]
    lin = max(per_e, key=lambda r: r["wk"])
    sensors, _ = _linear_setting(kw)
    b = hb.sampled_bound(
        car,
        sensors,
        band=rd[0],
        w_road=rd[1],
        tyre_ratio=min(lin["tyre"], 1.0),
        r_force=ch["r_force"],
        Ts=kw["Ts"],
        delay=delay,
        actuator_hz=kw["actuator_hz"],
        quant_step=kw["quant_step"],
        iters=int(c["bound"]["iters"]),
    )
    return {
        "road": road,
        "rollouts": {"wk": wk, "tyre": tyre},
        "unlimited": unlimited,
        "linear_car": linear_car,
        "fresh": {"median": float(np.median(fresh)), "max": float(np.max(fresh)), "n": FRESH_ROADS},
        "linear": lin,
        "bound": {"wk": b["aw_ratio"], "tyre": b["tyre_ratio"]},
    }


def _worst(held: dict, key: str, labels: list[str]) -> dict:
    pas = held["passive"]
    rows = [held[key][lab] for lab in labels]
    wk = [r["wk_rms_acc"] / pas[lab]["wk_rms_acc"] for r, lab in zip(rows, labels, strict=True)]
    ty = [r["rms_tyre"] / pas[lab]["rms_tyre"] for r, lab in zip(rows, labels, strict=True)]
    return {
        "wk": max(wk),
        "wk_road": labels[int(np.argmax(wk))],  # where the worst Wk is (class|speed|mass)
        "tyre": max(ty),
        "travel": max(r["peak_travel"] for r in rows),
        "stable": all(r["stable"] for r in rows),
        "saturated": max(r["saturated"] for r in rows),
    }


def _held_by_mass(held: dict, key: str, ms: float, ev: dict, err: float) -> tuple[float, float, str]:
    """The worst held-out road at body mass ``ms`` (over the roads and both load errors): Wk ratio,
    tyre ratio there, and its road class and speed."""
    best = (-math.inf, math.nan, "")
    for cl in ev["classes"]:
        for sp in ev["speeds"]:
            lab = f"{cl}|{sp:g}|{ms:g}"
            pas = held["passive"][lab]
            for k in (f"{key}|{e:+g}" for e in (-err, err)):
                r = held[k][lab]
                w = r["wk_rms_acc"] / pas["wk_rms_acc"]
                if w > best[0]:
                    best = (w, r["rms_tyre"] / pas["rms_tyre"], f"{cl}|{sp:g}")
    return best


def _gap_section(c, chs, gap: dict) -> list[str]:
    """The report's tables of :func:`gap_step` (and :func:`gap_worst_road`)."""
    ev = c["evaluation"]
    masses = [float(m) for m in ev["masses"]]
    L = [
        "## Where the comfort goes: the gap to the bound, mass by mass",
        "",
        "From `gap_step`. Rows 1-6: the exact linear sampled loop (h2bound.sampled_loop_rms) on the bound's",
        f"road (ISO {c['bound']['road_class']} at {c['bound']['speed']:g} m/s through the generator's band, no"
        " saturation), one departure",
        "from the bound at a time; in each, q_tyre is bisected so the tyre ratio equals the shipped rule's at",
        "that mass (the tyre row), so a step's change in Wk is its price at an equal tyre load. Row 7: the",
        "shipped rule in rollouts on the design road (the nonlinear car, 3 kN, ADC, a noise sample). Rows",
        "8-13: the held-out road where its rollouts are worst at that mass (over both load errors); those",
        "rollouts without the force limit, then with a linear car as well, then on fresh samples of that",
        "road's class and speed; the rule's linear loop on that road (its band and intensity), and the",
        "sampled bound there (the mass and the road known) at that loop's tyre ratio.",
        "",
    ]
    for delay in (False, True):
        ch = chs[delay]
        t = tag(ch)
        rows = {m: gap.get(f"{t}|{delay}|{m:g}") for m in masses}
        if any(r is None for r in rows.values()):
            L += [f"(delay {delay}: the gap step has not run for this design)", ""]
            continue
        L += [
            f"**{'With' if delay else 'Without'} the one-sample delay** (r_force {ch['r_force']:g}, "
            f"{margins(ch)}, q_tyre x{ch['q_tyre_scale']:g}, q_travel {ch.get('q_travel')}, bias "
            f"{ch['bias_steps']} steps): Wk x passive",
            "",
            "| | " + " | ".join(f"{m:g} kg" for m in masses) + " |",
            "|---" * (len(masses) + 1) + "|",
        ]

        def row(label, cell, masses=masses):
            return f"| {label} | " + " | ".join(cell(m) for m in masses) + " |"

        L.append(row("tyre ratio of the shipped rule (linear)", lambda m, rows=rows: f"{rows[m]['tyre_target']:.3f}"))
        for i, (name, text) in enumerate(GAP_ROWS):
            L.append(row(f"{i + 1}. {text}", lambda m, rows=rows, name=name: f"{rows[m][name]['wk']:.3f}"))
        dr = gap.get(f"{t}|{delay}|design road", {})
        L.append(
            row(
                "7. rollouts, the design road (worse e)",
                lambda m, dr=dr: f"{dr[f'{m:g}']['wk']:.3f}" if f"{m:g}" in dr else "-",
            )
        )
        worst = {m: gap.get(f"{t}|{delay}|{m:g}|worst road") for m in masses}
        if all(w is not None for w in worst.values()):
            n_fresh = worst[masses[0]]["fresh"]["n"]
            cells = (
                (
                    "8. the worst held-out road at that mass (rollouts; class, speed)",
                    lambda w: f"{w['rollouts']['wk']:.3f} ({w['road'].replace('|', ', ')})",
                ),
                ("9. the same rollouts, the force unlimited", lambda w: f"{w['unlimited']:.3f}"),
                (
                    "10. + a linear car (kns = cns = 0), against the passive linear car",
                    lambda w: f"{w['linear_car']:.3f}",
                ),
                (
                    f"11. row 10 on {n_fresh} fresh samples of that class and speed: median (max)",
                    lambda w: f"{w['fresh']['median']:.3f} ({w['fresh']['max']:.3f})",
                ),
                (
                    "12. the shipped rule's linear loop on that road (stationary, worse e)",
                    lambda w: f"{w['linear']['wk']:.3f}",
                ),
                ("13. the sampled bound on that road, at row 12's tyre ratio", lambda w: f"{w['bound']['wk']:.3f}"),
            )
            for label, f in cells:
                L.append(row(label, lambda m, f=f, worst=worst: f(worst[m])))
        L.append("")
        steps = {name: np.mean([rows[m][name]["wk"] for m in masses]) for name, _ in GAP_ROWS}
        names = [n for n, _ in GAP_ROWS]
        diffs = {names[i]: steps[names[i]] - steps[names[i - 1]] for i in range(1, len(names))}
        L.append(
            "Mean over the masses, each step's price in Wk x passive: "
            + ", ".join(f"{k} {v:+.3f}" for k, v in diffs.items())
            + f"; rows 6 -> 7 (rollouts on the design road) "
            f"{np.mean([dr[f'{m:g}']['wk'] for m in masses]) - steps['error']:+.3f}."
        )
        if all(w is not None for w in worst.values()):

            def mean(f, worst=worst):
                return float(np.mean([f(worst[m]) for m in masses]))

            wb, wl, wr = (mean(lambda w, k=k: w[k]["wk"]) for k in ("bound", "linear", "rollouts"))
            wu, wc, wf = (
                mean(lambda w: w["unlimited"]),
                mean(lambda w: w["linear_car"]),
                mean(lambda w: w["fresh"]["median"]),
            )
            d = max(abs(worst[m]["linear"]["wk"] - rows[m]["shipped"]["wk"]) for m in masses)
            L.append(
                f"On the worst held-out road (means over the masses): rollouts {wr:.3f}; without the force limit "
                f"{wu:.3f} ({wu - wr:+.3f}); with a linear car too {wc:.3f} ({wc - wu:+.3f}); the median of fresh "
                f"samples of that road {wf:.3f} ({wf - wc:+.3f}: this one sample's draw, as for the other designs: "
                "[how much of the worst case is the road]"
                "(buildable_design.md#how-much-of-the-worst-case-is-the-road)); the stationary linear "
                f"loop {wl:.3f}; the bound there {wb:.3f}. The rule's linear ratios hardly depend on the road "
                f"(rows 6 and 12 differ by at most {d:.1e}: the sensor noise that passes its filter is a "
                "negligible part of its Wk), while the bound improves on a rougher road: a filter designed for "
                "that road trusts the same sensors more, their noise being smaller against the signal."
            )
        L.append("")
    return L


def _load_error_section(c, s, whatif: dict, shipped: dict | None) -> list[str]:
    """The report's table of :func:`load_error_step` (and the shipped schedule's row)."""
    g = s["whatif_grid"]
    L = [
        "## What a better load estimate buys (without the delay)",
        "",
        "From `load_error_step`: for each bound on the load estimate's error, the same choice as above (the",
        "stability check over that error's range, the same design-road constraints) over the grid "
        + ", ".join(f"{k} {v}" for k, v in g.items())
        + ", then the chosen schedule on the held-out roads at e = -err and +err. Error 0: the mass known",
        "exactly, the bank's 2 % grid still in use.",
        "",
        "| load error | candidates stable / eligible | chosen: margins, bias steps, q_tyre x | max radius "
        "| design road worst Wk / tyre | held-out worst Wk / tyre / peak travel [m] (worst road) | held-out: most "
        "time at 3 kN |",
        "|---|---|---|---|---|---|---|",
    ]
    for err in s["whatif_errors"]:
        prefix = f"e{err:g}|"
        hk = f"{prefix}heldout"
        cands = {k: v for k, v in whatif.items() if k.startswith(prefix) and k != hk}
        n_stable = sum(1 for r in cands.values() if r["max_radius"] < 1.0)
        s_e = whatif_setting(s, err)
        ch, n_ok = chosen(c, s_e, cands), len(eligible(c, s_e, cands))
        if ch is None or hk not in whatif:
            L.append(f"| +-{100 * err:g} % | {n_stable} / 0 | none eligible | | | | |")
            continue
        h = whatif[hk]
        w = h["worst"]
        L.append(
            f"| +-{100 * err:g} % | {n_stable} / {n_ok} | {margins(ch)}, {ch['bias_steps']}, "
            f"{ch['q_tyre_scale']:g} | {ch['max_radius']:.6f} | {ch['wk']:.3f} / {ch['tyre']:.3f} | "
            f"{w['wk']:.3f} / {w['tyre']:.3f} / {w['travel']:.3f} ({h['worst_road'].replace('|', ', ')} kg) | "
            f"{100 * w['saturated']:.1f} % |"
        )
    if shipped is not None:
        ch, hw = shipped["chosen"], shipped["heldout"]
        L.append(
            f"| +-{100 * s['error']:g} % (the shipped schedule, its own grid) | | {margins(ch)}, "
            f"{ch['bias_steps']}, {ch['q_tyre_scale']:g} | {ch['max_radius']:.6f} | {ch['wk']:.3f} / "
            f"{ch['tyre']:.3f} | {hw['wk']:.3f} / {hw['tyre']:.3f} / {hw['travel']:.3f} | "
            f"{100 * hw['saturated']:.1f} % |"
        )
    e0 = min(s["whatif_errors"])
    best = whatif.get(f"e{e0:g}|heldout")
    if best is not None:
        road = best["worst_road"].split("|")
        prefix = f"e{e0:g}|"
        cands = [v for k, v in whatif.items() if k.startswith(prefix) and k != f"{prefix}heldout"]
        s_e = whatif_setting(s, e0)
        better = [r for r in cands if "wk" in r and r["wk"] < best["chosen"]["wk"]]
        why: dict[str, int] = {}
        for r in better:
            for f in failures(c, s_e, r):
                why[f] = why.get(f, 0) + 1
        L += [
            "",
            f"With the smallest error here (+-{100 * e0:g} %) the held-out worst is still "
            f"{best['worst']['wk']:.3f} x passive, on ISO {road[0]} at {road[1]} m/s ({road[2]} kg); its design "
            f"road's is {best['chosen']['wk']:.3f}. {len(better)} candidates more comfortable on the design road "
            "were rejected"
            + (": " + ", ".join(f"{n} for {k}" for k, n in sorted(why.items(), key=lambda kv: -kv[1])) if why else "")
            + " (a candidate can miss several).",
        ]
    L.append("")
    return L


def _roughness_section(c, s, ch: dict, whatif: dict, rough: dict) -> list[str]:
    """The report's table of :func:`roughness_step`."""
    ev = c["evaluation"]
    masses = [float(m) for m in ev["masses"]]
    rules = [(ch, float(s["error"]), f"the shipped rule (load error +-{100 * s['error']:g} %)")]
    if "e0|heldout" in whatif:
        rules.append((whatif["e0|heldout"]["chosen"], 0.0, "the mass known (the load-error what-if's choice at +-0 %)"))
    L = [
        "## What scheduling the filter on road roughness would buy (without the delay)",
        "",
        "From `roughness_step`, in the exact linear sampled loop on each held-out road's class and speed (its",
        "band and intensity, no saturation): the rule as it is, its bank designed for the bound's road, then",
        "the same rule with its bank designed for that road, the road known exactly, q_tyre bisected to the",
        "rule's tyre ratio there; the worse load error of each. An upper bound on what a roughness schedule",
        "could buy: a real one needs a roughness estimate (a measurement with its own error and delay), and",
        "the stability of every bank over 150-400 kg is checked here only at these masses and errors",
        "(inf: no stable q_tyre within x30 of the rule's reaches that tyre ratio). Wk x passive, as it is ->",
        "scheduled:",
        "",
    ]
    summary = []
    for r, e, text in rules:
        rows = {
            (cl, float(v), m): rough.get(f"{tag(r)}|e{e:g}|{cl}|{float(v):g}|{m:g}")
            for cl in ev["classes"]
            for v in ev["speeds"]
            for m in masses
        }
        if any(x is None for x in rows.values()):
            L += [f"({text}: the roughness step has not run for it)", ""]
            continue
        L += [
            f"**{text[0].upper() + text[1:]}** ({margins(r)}, q_tyre x{r['q_tyre_scale']:g}, bias "
            f"{r['bias_steps']} steps)",
            "",
            "| road | " + " | ".join(f"{m:g} kg" for m in masses) + " | worst over the masses |",
            "|---" * (len(masses) + 2) + "|",
        ]
        worst, labels = {"shipped": [], "scheduled": []}, []
        for cl in ev["classes"]:
            for v in ev["speeds"]:
                cells = [rows[(cl, float(v), m)] for m in masses]
                w = {k: max(x[k]["wk"] for x in cells) for k in worst}
                for k in worst:
                    worst[k].append(w[k])
                labels.append(f"{cl} {float(v):g} m/s")
                L.append(
                    f"| ISO {cl}, {float(v):g} m/s | "
                    + " | ".join(f"{x['shipped']['wk']:.3f} -> {x['scheduled']['wk']:.3f}" for x in cells)
                    + f" | {w['shipped']:.3f} -> {w['scheduled']:.3f} |"
                )
        n_roads = len(worst["shipped"])
        unstable = [lab for lab, x in zip(labels, worst["scheduled"], strict=True) if not math.isfinite(x)]
        best = [min(a, b) for a, b in zip(worst["shipped"], worst["scheduled"], strict=True)]
        L += [
            "",
            f"Worst over the {n_roads} roads: {max(worst['shipped']):.3f} as it is. Scheduled: "
            + (f"on {len(unstable)} roads ({', '.join(unstable)}) no stable bank at some mass; " if unstable else "")
            + f"the better of the two designs on each road, the worst over the roads: {max(best):.3f} "
            f"({max(best) - max(worst['shipped']):+.3f}).",
            "",
        ]
        w = max(worst["shipped"])
        summary.append(
            (
                text,
                w,
                ", ".join(lab for lab, x in zip(labels, worst["shipped"], strict=True) if x > w - 5e-4),
                max(best),
            )
        )
    if summary:
        target = bd.TARGET_WK[s["sensors"]]
        L += [
            "Against the target (held-out Wk <= "
            + f"{target:g}), in the stationary linear loop, before any road sample's draw and without the "
            "nonlinear car: "
            + "; ".join(
                f"{text}: worst {w:.3f} ({lab}), with the better design per road {b:.3f}"
                + (" (misses it)" if b > target else " (meets it)")
                for text, w, lab, b in summary
            )
            + ".",
            "",
        ]
    return L


def _force_noise_section(c, s, select: dict, ch: dict) -> list[str]:
    """The report's lines on the candidates whose filter trusts its actuator model less (force_noise
    > 0, no delay): how many are stable and eligible, and the best of them against the choice."""
    rows = [r for r in select.values() if r.get("force_noise", 0.0) > 0 and not r.get("delay", False)]
    if not rows:
        return []
    ok = [r for r in rows if not failures(c, s, r)]
    stable = [r for r in rows if r["max_radius"] < 1.0]
    why: dict[str, int] = {}
    for r in stable:
        for f in failures(c, s, r):
            why[f] = why.get(f, 0) + 1
    L = [
        "## A filter trusting its actuator model less (force_noise)",
        "",
        "`h2bound.sampled_controller(..., force_noise=q)`: the filter assumes a white disturbance of "
        "intensity q [N^2/s] on the applied force's rate, so it estimates the force from the sensors and "
        "absorbs the force a body of another mass seems to feel. "
        f"{len(rows)} candidates (noise_scale {sorted({r['noise_scale'] for r in rows})}, force_noise "
        f"{sorted({r['force_noise'] for r in rows})} N^2/s, q_tyre x {sorted({r['q_tyre_scale'] for r in rows})}, "
        f"bias steps {sorted({r['bias_steps'] for r in rows})}): {len(stable)} stable for every (ms, e)"
        + (
            ", with the filter trusting its sensors (noise x1) and a lighter lean than the choice's"
            if stable
            and all(r["noise_scale"] == 1.0 for r in stable)
            and max(r["bias_steps"] for r in stable) < ch["bias_steps"]
            else ""
        )
        + f"; {len(ok)} eligible"
        + (": " + ", ".join(f"{n} miss {k}" for k, n in sorted(why.items(), key=lambda kv: -kv[1])) if why else "")
        + ".",
    ]
    if ok:
        b = min(ok, key=lambda r: r["wk"])
        L.append(
            f"The best of them: {margins(b)}, q_tyre x {b['q_tyre_scale']:g}, bias {b['bias_steps']} steps: design "
            f"road worst Wk {b['wk']:.3f}, tyre {b['tyre']:.3f}, against the choice's {ch['wk']:.3f} and "
            f"{ch['tyre']:.3f}" + (" (chosen)" if b is ch else "") + "."
        )
    tyre_ok = [r for r in stable if "tyre" in r]
    if tyre_ok:
        lo = min(tyre_ok, key=lambda r: r["wk"])
        L.append(
            f"The most comfortable stable one: Wk {lo['wk']:.3f} at tyre {lo['tyre']:.3f} x passive ({margins(lo)}, "
            f"q_tyre x {lo['q_tyre_scale']:g}, bias {lo['bias_steps']}; each the worst over the target masses and "
            "both load errors)."
        )
    L.append("")
    return L


def report(
    c, s, select, chs, held, stress, mc, n, out: Path, mc_passive: dict, gap=None, whatif=None, rough=None
) -> dict | None:
    ch = None if chs is None else chs[False]
    ev = c["evaluation"]
    L = [
        "# A load-scheduled design from a body accelerometer and a deflection sensor (S2)",
        "",
        "Written by `python experiments/buildable_scheduled.py` (the spec and the other designs:",
        "[buildable_design.md](buildable_design.md)). The S2 sampled-data LQG trusting its sensors is",
        "stable only for plants between about 0.6 and 1.05 times its design mass, so no single one covers",
        "150-400 kg; a load estimate picks one from a bank designed on a geometric grid of body masses.",
        "",
        f"**The load estimate** (a measurement with its own error): m_hat = ms (1 + e), e ~ U(-{s['error']:g}, "
        f"{s['error']:g}) per car and drive, from the static deflection through a slow filter that has",
        "settled before the drive (constant over a rollout). Not modelled: the schedule switching while the",
        "load changes on the move.",
        "",
        f"**The bank**: `h2bound.sampled_controller` (sensors {s['sensors']}, 1 kHz ZOH, 20 Hz actuator, the",
        f"10 um ADC step) at m_j = {s['grid_low']:g} x {1 + s['grid_step']:g}^j kg ({len(bank_masses(s))} designs,",
        f"{s['grid_low']:g}-{bank_masses(s)[-1]:.0f} kg); in use: the entry nearest to m_hat,",
        "`bias_steps` grid steps heavier.",
        "",
    ]
    n_c = len(select)
    n_stable = sum(1 for r in select.values() if r["max_radius"] < 1)
    L.append(
        f"**Choice** ({n_c} candidates over r_force {s['r_force']}, noise_scale {s['noise_scale']}, force_noise "
        f"{s['force_noise']} N^2/s, q_tyre scale "
        f"{s['q_tyre_scale']}, q_travel {s['q_travel']}, bias steps {s['bias_steps']}"
        + "".join(f"; and over {', '.join(f'{k} {v}' for k, v in g.items())}" for g in s["more_grids"])
        + " (earlier grids' candidates kept in the cache count too); "
        f"{n_stable} stable for every ms in 150-400 kg on the 2.5-kg grid and every e on {s['errors_checked']} "
        f"points of [-{s['error']:g}, {s['error']:g}]; eligible: tyre <= {c['lqg']['tyre_max']:g} x passive and peak "
        f"travel <= {c['lqg']['travel_max']:g} m on the design road, peak travel <= "
        f"{c['evaluation']['peak_travel_max']:g} m and at most {100 * s['rough_saturated_max']:g} % of the time "
        "at the force limit "
        f"on a rough design road (ISO {s['rough_road']['road_class']} at {s['rough_road']['speed']:g} m/s, "
        f"{', '.join(f'{m:g}' for m in s['rough_masses'])} kg, e = +-err); the lowest worst-case Wk wins):"
    )
    if ch is None:
        L += ["", "No candidate met the constraints: no schedule is reported.", ""]
        write_text(out, "\n".join(L) + "\n")
        return
    qt_text = "the bound's" if ch.get("q_travel") is None else f"{ch['q_travel']:g}"
    L.append(
        f"r_force = {ch['r_force']:g}, {margins(ch)}, q_tyre x {ch['q_tyre_scale']:g}, "
        f"q_travel = {qt_text}, "
        f"rough-road peak travel {ch['rough_travel']:.3f} m, "
        f"bias = {ch['bias_steps']} steps ({100 * ((1 + s['grid_step']) ** ch['bias_steps'] - 1):.0f} % heavier); "
        f"max spectral radius over (ms, e) {ch['max_radius']:.6f}; on the design road at the target masses "
        f"with e = +-{s['error']:g}: worst Wk {ch['wk']:.3f}, tyre {ch['tyre']:.3f} x passive, peak travel "
        f"{ch['travel']:.3f} m."
    )
    d = chs[True]
    if d is ch:
        L.append(
            "With the one-sample delay no candidate was eligible (the delayed loop's grid: "
            f"{s['delay_grid'] or 'the same'}); the same parameters are reported, as they are."
        )
    else:
        L.append(
            f"With the one-sample delay, its own choice (grid {s['delay_grid'] or 'the same'}): r_force = "
            f"{d['r_force']:g}, {margins(d)}, q_tyre x {d['q_tyre_scale']:g}, q_travel = "
            f"{d.get('q_travel')}, bias = {d['bias_steps']} steps; max radius {d['max_radius']:.6f}; design road worst "
            f"Wk {d['wk']:.3f}, tyre {d['tyre']:.3f}; rough-road peak travel {d['rough_travel']:.3f} m."
        )
    cases = [(cl, sp, ms) for cl in ev["classes"] for sp in ev["speeds"] for ms in ev["masses"]]
    labels = [f"{cl}|{sp:g}|{ms:g}" for cl, sp, ms in cases]
    L += [
        "",
        "## Results",
        "",
        "(a) stability: spectral radius of the sampled loop, worst over ms in 150-400 kg (2.5 kg) and e;",
        "60-s ISO D 30 m/s rollouts at 150 and 400 kg with e = +-err. (b) held-out roads (ISO B, C, D at",
        "10, 20, 30 m/s, the same roads and passive rollouts as the other designs) at "
        + ", ".join(f"{m:g}" for m in ev["masses"])
        + " kg, each with e = -err and +err: worst ratios. (c) Monte Carlo ms ~ U(150, 400), e ~ U(-err, err)",
        f"(n = {n}, ISO C 20 m/s, the other designs' masses, roads and noise sample for sample).",
        "",
        "| design | max radius | ISO D 60 s bounded / time at 3 kN "
        "| held-out worst Wk / tyre / peak travel [m] / time at 3 kN "
        "| MC diverged | MC Wk p50 / p95 | MC tyre p50 / p95 |",
        "|---|---|---|---|---|---|---|",
    ]
    results = {}
    for delay in (False, True):
        ch = chs[delay]
        st = stress[f"{tag(ch)}|{delay}"]
        ro = st["rollouts"].values()
        bounded = all(r["stable"] for r in ro)
        sat = max(r["saturated"] for r in ro)
        w = [_worst(held, f"{tag(ch)}|{delay}|{e:+g}", labels) for e in (-s["error"], s["error"])]
        hw = {k: max(x[k] for x in w) for k in ("wk", "tyre", "travel", "saturated")}
        rec = mc[f"{tag(ch)}|{delay}"]
        arr = bd._mc_arrays(rec, n)
        pas = bd._mc_arrays(mc_passive, n)
        ok = arr["stable"].astype(bool)
        rw = arr["wk_rms_acc"][ok] / pas["wk_rms_acc"][ok]
        rt = arr["rms_tyre"][ok] / pas["rms_tyre"][ok]
        name = "S2 scheduled" + (" (delay)" if delay else "")
        L.append(
            f"| {name} | {st['max_radius']:.6f} | {'yes' if bounded else 'NO'} / {100 * sat:.2f} % | "
            f"{hw['wk']:.3f} / {hw['tyre']:.3f} / {hw['travel']:.3f} / {100 * hw['saturated']:.1f} % | "
            f"{int((~ok).sum())} of {ok.size} | "
            f"{np.median(rw):.3f} / {np.percentile(rw, 95):.3f} | {np.median(rt):.3f} / {np.percentile(rt, 95):.3f} |"
        )
        results[name] = dict(max_radius=st["max_radius"], heldout=hw, mc_diverged=int((~ok).sum()), mc_n=int(ok.size))
        results[name] |= dict(
            mc_wk=[float(np.median(rw)), float(np.percentile(rw, 95))],
            mc_tyre=[float(np.median(rt)), float(np.percentile(rt, 95))],
        )
    L += [
        "",
        "Time at 3 kN: the worst rollout (ISO D at 30 m/s, rougher than any road the choice used). Every",
        "(ms, e) has a stable linearised loop (max radius < 1), so a saturated stretch there is the actuator's",
        "limit on that road, not a limit cycle; the no-delay design (r_force 0.1) is the one that asks for it.",
        "",
        "Targets (issue 17, S2): radius < 1 over 150-400 kg; held-out Wk <= 0.86, tyre <= 1.0, peak travel",
        "<= 0.12 m; 0 Monte Carlo divergences. The continuous-time bound of these sensors with the mass",
        "known (buildable_design.md): 0.823 (r_force 0.1), 0.857 (r_force 1).",
        "",
    ]
    if gap:
        L += _gap_section(c, chs, gap)
    if whatif and s["whatif_errors"]:
        L += _load_error_section(c, s, whatif, {"chosen": chs[False], "heldout": results["S2 scheduled"]["heldout"]})
    if rough:
        L += _roughness_section(c, s, chs[False], whatif or {}, rough)
    L += _force_noise_section(c, s, select, chs[False])
    L += [
        "Provenance: " + ", ".join(f"{k} {v}" for k, v in provenance(config=s)["versions"].items()),
    ]
    write_text(out, "\n".join(L) + "\n")
    return results


def write_schedule_json(c, s, bounds, chs, results, path: Path) -> None:
    """The shipped schedule (configs/buildable_scheduled.json): how to rebuild each bank entry
    (h2bound.sampled_controller's arguments), the rule that picks one, the digital settings, results."""
    from qcar_jax.io import write_json

    out = {}
    for delay in (False, True):
        ch = chs[delay]
        dig = bd.digital_json(c, s["sensors"], "zoh", delay)
        name = "S2_scheduled" + ("_delay" if delay else "")
        out[name] = {
            "bank": {
                "masses": "grid_low * (1 + grid_step) ** j, j = 0 .. n - 1 [kg]",
                "grid_low": s["grid_low"],
                "grid_step": s["grid_step"],
                "n": len(bank_masses(s)),
                "sampled_controller": rule_kwargs(c, bounds, s, ch, delay),
            },
            "rule": {
                "load_estimate": f"m_hat = ms (1 + e), |e| <= {s['error']:g}",
                "index": "round(log(m_hat / grid_low) / log(1 + grid_step)) + bias_steps",
                "bias_steps": ch["bias_steps"],
                "error": s["error"],
            },
            "digital": dig,
            "results": results.get("S2 scheduled" + (" (delay)" if delay else "")),
        }
    write_json(path, out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(bd.REPO / "configs" / "buildable.toml"))
    ap.add_argument("--out", default=str(bd.REPO / "runs" / "buildable"))
    ap.add_argument("--report", default=str(bd.REPO / "docs" / "buildable_scheduled.md"))
    ap.add_argument("--mc-n", type=int, default=None)
    ap.add_argument("--designs-json", default=str(bd.REPO / "configs" / "buildable_scheduled.json"))
    ap.add_argument("--only", default=",".join(STEPS))
    args = ap.parse_args(argv)
    steps = set(args.only.split(","))
    c = bd.load_config(Path(args.config))
    s = sched_cfg(c)
    cache = bd.Cache(Path(args.out))
    bounds = cache.get("bounds")
    if not bounds or not cache.get("select") or not cache.get("heldout") or not cache.get("montecarlo"):
        raise SystemExit("run experiments/buildable_design.py first (bounds, select, heldout, montecarlo)")
    memo: dict = {}

    def banks(rf, ns, qs, qt, delay, fn=0.0):
        k = (rf, ns, qs, qt, delay, fn)
        if k not in memo:
            memo.clear()  # one bank at a time in memory
            memo[k] = build_bank(c, bounds, s, rf, ns, qs, qt, delay, fn)
        return memo[k]

    select = select_step(c, cache, bounds, s, banks) if "select" in steps else cache.get("schedule_select")
    ch = chosen(c, s, select)
    if ch is None:
        print("no schedule met the constraints")
        report(c, s, select, None, None, None, None, 0, Path(args.report), {})
        return 1
    # the delayed loop: its own choice if one is eligible, else the same parameters (reported as they are)
    chs = {False: ch, True: chosen(c, s, select, True) or ch}
    print("chosen:", chs)
    held = heldout_step(c, cache, s, chs, banks) if "heldout" in steps else cache.get("schedule_heldout")
    held["passive"] = cache.get("heldout")["passive"]  # the other designs' passive rollouts (same roads)
    stress = stress_step(c, cache, s, chs, banks) if "stress" in steps else cache.get("schedule_stress")
    n = int(args.mc_n if args.mc_n is not None else 2000)
    mc = montecarlo_step(c, cache, s, chs, banks, n) if "montecarlo" in steps else cache.get("schedule_montecarlo")
    gap = gap_step(c, cache, s, chs, bounds, banks) if "gap" in steps else cache.get("schedule_gap")
    whatif = load_error_step(c, cache, s, banks) if "load_error" in steps else cache.get("schedule_load_error")
    rough = roughness_step(c, cache, s, ch, bounds, whatif) if "roughness" in steps else cache.get("schedule_roughness")
    if "report" in steps:
        res = report(c, s, select, chs, held, stress, mc, n, Path(args.report), mc["passive"], gap, whatif, rough)
        write_schedule_json(c, s, bounds, chs, res, Path(args.designs_json))
        print(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
