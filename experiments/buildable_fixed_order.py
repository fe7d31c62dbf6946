"""FixedOrder under the buildable spec: an LQG reduced, then tuned by gradient -> runs/buildable/fixed_order.json.

    python experiments/buildable_fixed_order.py [--config configs/buildable.toml] [--out runs/buildable]
        [--only reduce,tune] [--steps N]

Issue 17 asks for every family under one spec (1 kHz, 20 Hz actuator, 3 kN, the 10 um ADC step,
noisy sensors, one controller for 150-400 kg). ``qcar_jax.controllers.FixedOrder`` is the
structured-H2 analogue: a fixed-order LTI block whose poles are stable for every parameter value.
This study

1. **reduce**: takes the sampled-data LQG that buildable_design.py chose for the sensor set
   ([fixed_order] sensors; with and without the computation delay), maps it to continuous time by
   the exact inverse of the bilinear map and cuts it by balanced truncation to each order of
   ``orders`` (``FixedOrder.from_discrete``), and scores each under the spec (``"tustin"``: the
   same transfer function as the LQG at full order): the sampled loop's radius over the mass
   grid and the costs on the design road at the design masses;
2. **tune**: from each order of ``tune_orders``, L-BFGS on the FixedOrder's parameters through the digital,
   noisy, saturated rollouts (``qcar_jax.costs.rollout_costs``, reverse mode): the soft maximum over
   the design masses of the Wk ratio to the passive car on the design road, plus penalties for a
   tyre ratio over ``tyre_max``, a travel peak over ``travel_max`` on a rough design road (ISO D at
   10 m/s by default: where the LQG, which has no travel weight, lets the body float), and a
   sampled loop that is not stable at any mass of a coarse grid; the best point whose loop is
   stable on the full 2.5-kg grid is kept. The tuning rollouts leave out the 10-um ADC step (its
   rounding makes the loss piecewise constant, and the line search stalled on it: measured, L-BFGS
   stopped after 5 iterations); start and result are scored under the whole spec. Only design
   roads (their own seeds) are used; buildable_design.py then scores the result on the held-out
   roads, the stress roads and the Monte Carlo like every other design;
3. **warm start** (``warm_delay_steps`` > 0): the delay loop tuned again, from the tuned no-delay
   design of the same sensor set, with the stability penalty starting at a margin
   (``warm_delay_margin`` [1/s] on the sampled abscissa log(radius) / Ts).

A sensor set whose sampled LQG is open-loop unstable (S2's: FixedOrder's poles are stable for
every parameter value, so it cannot hold it) starts from a hand-made FixedOrder instead
(``[fixed_order.starts.<set>]``, the keys of a tuning config's ``[fixed_order]`` table; S2: an
accelerometer skyhook, a leaky integrator of zs'' into the force, plus a pair with zero gains).
Both steps are cached in ``<out>/fixed_order_<set>.json`` (tuning checkpoints every iteration:
rerun to resume).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import buildable_design as bd  # noqa: E402

from qcar_jax import costs  # noqa: E402
from qcar_jax.controllers import FixedOrder  # noqa: E402
from qcar_jax.digital import sampled_abscissa  # noqa: E402
from qcar_jax.evaluate import _road  # noqa: E402
from qcar_jax.params import design_from_json, design_to_json  # noqa: E402
from qcar_jax.sampling import replace_unchecked  # noqa: E402
from qcar_jax.tune import parse_fixed_order  # noqa: E402

STEPS = ("reduce", "tune")
DEFAULTS = dict(
    method="tustin",
    orders=[4, 6, 8, 10],
    tune_orders=[6, 8, "full"],
    lqg_starts=["chosen"],  # the LQGs the tuning starts from (keys of LQG_STARTS; the lowest loss is kept)
    steps=25,
    tau=0.01,
    tyre_max=0.99,
    travel_max=0.10,
    rough_roads=[{"road_class": "D", "speed": 10.0, "T": 20.0}],
    rough_masses=[180.0, 320.0],
    stability_masses_step=25.0,
    w_tyre=1e4,
    w_travel=10.0,
    w_stability=1e4,
    stability_margin=1e-3,  # [1/s] the penalty starts where the sampled abscissa passes -margin
    warm_delay_steps=0,  # > 0: also tune the delay loop from the tuned no-delay design (a warm start)
    warm_delay_margin=1e-3,  # [1/s] its stability margin
    warm_delay_tyre_max=None,  # its tyre limit on the design road (None: tyre_max); or {set: limit}
    warm_delay_travel_max=None,  # [m] its travel limit on the design roads (None: travel_max); or {set: limit}
)


def sensor_sets(c: dict) -> list[str]:
    sets = list(c.get("fixed_order", {}).get("sensor_sets", ["S1"]))
    for sname in sets:
        if sname not in c["sensors"]:
            raise SystemExit(f"fixed_order.sensor_sets: {sname!r}; allowed: {', '.join(c['sensors'])}")
    return sets


def settings(c: dict, sname: str = "S1") -> dict:
    """The [fixed_order] settings for one sensor set (``start``: its hand-made start table, or None
    to start from its sampled LQG reduced)."""
    table = dict(c.get("fixed_order", {}))
    starts = table.pop("starts", {})
    table.pop("sensor_sets", None)
    s = dict(DEFAULTS) | table
    unknown = set(s) - set(DEFAULTS)
    if unknown:
        raise SystemExit(f"fixed_order.{sorted(unknown)[0]}: unknown key; allowed: {', '.join(DEFAULTS)}")
    if s["method"] not in ("zoh", "tustin"):
        raise SystemExit(f"fixed_order.method = {s['method']!r}; allowed zoh or tustin")
    s["sensors"] = sname
    if not isinstance(s["lqg_starts"], list) or not s["lqg_starts"]:
        raise SystemExit(f"fixed_order.lqg_starts = {s['lqg_starts']!r}: a non-empty list of {', '.join(LQG_STARTS)}")
    for k in s["lqg_starts"]:
        if k not in LQG_STARTS:
            raise SystemExit(f"fixed_order.lqg_starts: {k!r}; allowed: {', '.join(map(repr, LQG_STARTS))}")
    for k in ("warm_delay_tyre_max", "warm_delay_travel_max"):
        if isinstance(s[k], dict):  # per sensor set (a set not named: the other runs' limit)
            if set(s[k]) - set(c["sensors"]):
                raise SystemExit(
                    f"fixed_order.{k}: {sorted(set(s[k]) - set(c['sensors']))[0]!r}; allowed: {', '.join(c['sensors'])}"
                )
            s[k] = s[k].get(sname)
    s["start"] = starts.get(sname)
    if s["start"] is not None:
        try:
            s["start_fo"] = parse_fixed_order(dict(s["start"]))
        except ValueError as e:
            raise SystemExit(f"fixed_order.starts.{sname}: {e}") from None
    return s


# ---------------------------------------------------------------------------------------- scenarios


def design_scenarios(c: dict, s: dict) -> dict:
    """The design road at the design masses (the LQG's choice) and the rough design roads at the rough
    masses: roads, masses, noise keys and the passive car's costs on them."""
    L = c["lqg"]
    dr = L["design_road"]
    seed = c["spec"]["seed"]
    m_design = np.array(L["design_masses"], dtype=float)
    z1 = bd._iso_batch([jax.random.PRNGKey(seed + 100)], dr["road_class"], dr["speed"], dr["T"])
    rough = bd.rough_scenarios(c, s["rough_roads"], s["rough_masses"])
    out = {}
    for name, zr, m, keys in (
        (
            "design",
            np.repeat(z1, len(m_design), 0),
            m_design,
            jax.random.split(jax.random.PRNGKey(seed + 101), len(m_design)),
        ),
        ("rough", rough["zr"], rough["masses"], rough["keys"]),
    ):
        pas = bd.rollout_costs(c, None, None, "zoh", False, m, zr, keys, 1.0, passive=True)
        out[name] = dict(masses=m, zr=zr, keys=keys, passive=pas)
    return out


def setting_digest(s: dict) -> str:
    """A digest of what the tuning objective depends on besides the start (a changed setting is tuned afresh)."""
    keys = ("rough_roads", "rough_masses", "tyre_max", "travel_max", "tau", "w_tyre", "w_travel", "w_stability")
    d = {k: s[k] for k in keys}
    if s.get("stability_margin", DEFAULTS["stability_margin"]) != DEFAULTS["stability_margin"]:
        d["stability_margin"] = s["stability_margin"]  # (a key of its own only where it is not the default)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


def _costs_fn(c: dict, s: dict, delay: bool, T: float, quantise: bool = True):
    dig = bd.digital_for(c, s["sensors"], s["method"], delay)
    if not quantise:  # the ADC's rounding makes the loss piecewise constant at the 10-um scale
        dig = replace_unchecked(dig, quant_step=0.0)
    limits = costs.CostLimits(t_start=1.0, rattle_space=float(s["travel_max"]), force_limit=float(c["spec"]["umax"]))

    def one(fo, ms, z, key):
        car = bd.NOMINAL.replace(ms=ms)
        d = replace_unchecked(dig, key=key)
        return costs.rollout_costs(
            car, fo, _road(z, 1e-3), T=T, nominal=bd.NOMINAL, t_start=1.0, digital=d, limits=limits
        )

    return jax.vmap(one, in_axes=(None, 0, 0, 0))


def make_loss(
    c: dict,
    s: dict,
    delay: bool,
    sc: dict,
    names,
    scale,
    template: FixedOrder,
    quantise: bool = True,
    margin: float | None = None,
):
    """``(controller(theta), jitted value_and_grad, jitted loss)``, loss(theta) -> (J, aux); without
    ``quantise`` the rollouts leave out the ADC step (a smooth loss for the line search). The
    stability penalty applies where the sampled abscissa (log radius / Ts) at a mass of the coarse
    grid passes -``margin`` [1/s] (default: the setting's ``stability_margin``)."""
    margin = float(s["stability_margin"] if margin is None else margin)
    T_d = (sc["design"]["zr"].shape[1] - 1) * 1e-3
    T_r = (sc["rough"]["zr"].shape[1] - 1) * 1e-3
    f_design, f_rough = _costs_fn(c, s, delay, T_d, quantise), _costs_fn(c, s, delay, T_r, quantise)
    pd = sc["design"]["passive"]
    lo, hi = c["spec"]["mass_range"]
    m_stab = jnp.asarray(np.arange(lo, hi + 1e-9, float(s["stability_masses_step"])))
    dig0 = bd.digital_for(c, None, s["method"], delay)
    tau = float(s["tau"])
    arrays = {k: {f: jnp.asarray(sc[k][f]) for f in ("masses", "zr", "keys")} for k in sc}

    def controller(theta):
        return template.with_flat(dict(zip(names, theta * scale, strict=True)))

    def loss(theta):
        fo = controller(theta)
        a, b = arrays["design"], arrays["rough"]
        cd = f_design(fo, a["masses"], a["zr"], a["keys"])
        cr = f_rough(fo, b["masses"], b["zr"], b["keys"])
        wk = cd["wk_rms_acc"] / jnp.asarray(pd["wk_rms_acc"])
        tyre = cd["rms_tyre"] / jnp.asarray(pd["rms_tyre"])
        soft_max = tau * jax.nn.logsumexp(wk / tau) - tau * jnp.log(wk.shape[0])
        pen_tyre = s["w_tyre"] * jnp.sum(jnp.maximum(tyre - s["tyre_max"], 0.0) ** 2)
        pen_travel = s["w_travel"] * (jnp.sum(cd["penalties"]["rattle"]) + jnp.sum(cr["penalties"]["rattle"]))
        alpha = jax.vmap(lambda ms: sampled_abscissa(bd.NOMINAL.replace(ms=ms), bd.NOMINAL, fo, None, dig0))(m_stab)
        pen_stab = s["w_stability"] * jnp.sum(jnp.maximum(alpha + margin, 0.0) ** 2)
        diverged = jnp.sum(1.0 - cd["stable"]) + jnp.sum(1.0 - cr["stable"])
        J = soft_max + pen_tyre + pen_travel + pen_stab + 10.0 * diverged
        aux = dict(
            wk=wk,
            tyre=tyre,
            travel=jnp.concatenate([cd["peak_travel"], cr["peak_travel"]]),
            saturated=jnp.concatenate([cd["saturated"], cr["saturated"]]),
            alpha_max=jnp.max(alpha),
            pen_tyre=pen_tyre,
            pen_travel=pen_travel,
            pen_stab=pen_stab,
            diverged=diverged,
        )
        return J, aux

    return controller, jax.jit(jax.value_and_grad(loss, has_aux=True)), jax.jit(loss)


def _row(J, aux) -> dict:
    return {
        "loss": float(J),
        "worst_wk": float(jnp.max(aux["wk"])),
        "worst_tyre": float(jnp.max(aux["tyre"])),
        "peak_travel": float(jnp.max(aux["travel"])),
        "saturated": float(jnp.max(aux["saturated"])),
        "alpha_max": float(aux["alpha_max"]),
        "diverged": float(aux["diverged"]),
        "wk": np.asarray(aux["wk"]).tolist(),
        "tyre": np.asarray(aux["tyre"]).tolist(),
        "travel": np.asarray(aux["travel"]).tolist(),
    }


# ---------------------------------------------------------------------------------------- steps


def cache_name(s: dict) -> str:
    return f"fixed_order_{s['sensors']}"


class HandStart:
    """Stands in for the LQG where a sensor set starts from its ``starts`` table (its label, part of
    the cache key, names the start's parameters: a changed start is tuned afresh)."""

    def __init__(self, fo: FixedOrder):
        digest = hashlib.sha256(json.dumps(design_to_json("fixed_order", fo), sort_keys=True).encode()).hexdigest()
        self.fo = fo
        self.label = f"hand start {digest[:10]}"


# "chosen": experiments/buildable_design.py's choice (rough design roads included); "design road": the LQG
# the design road alone chooses (the lowest Wk within its tyre and travel limits)
LQG_STARTS = ("chosen", "design road")


def start_lqg(c: dict, s: dict, delay: bool, cache: bd.Cache, which: str = "chosen"):
    """The sampled LQG a tuning run starts from (``which``: a key of LQG_STARTS)."""
    bounds, select = cache.get("bounds"), cache.get("select")
    ch = bd.chosen_lqg(c, select, s["sensors"], delay, rough=which == "chosen")
    if ch is None:
        raise SystemExit(
            f"no sampled LQG chosen for {s['sensors']} (delay={delay}): run experiments/buildable_design.py first"
        )
    return bd.lqg_candidate(
        c, bounds, s["sensors"], ch["r_force"], ch["noise_scale"], ch["q_tyre_scale"], delay, ch.get("q_travel")
    )


def reduce_step(c: dict, s: dict, cache: bd.Cache, sc: dict) -> dict:
    done = cache.get(cache_name(s))
    red = done.setdefault("reduce", {})
    for delay in (False, True):
        lqg = start_lqg(c, s, delay, cache)
        orders = [None if k == "full" else int(k) for k in s["orders"]] + [None]
        for k in tqdm(orders, desc=f"reduced orders (delay={delay})", disable=None):
            key = f"{delay}|{k if k is not None else 'full'}|{lqg.label}"
            if key in red:
                continue
            try:
                fo = FixedOrder.from_discrete(lqg, order=k)
            except ValueError as e:
                red[key] = {"delay": delay, "order": k, "error": str(e)}
                cache.put(cache_name(s), done)
                continue
            n = fo.n_real + 2 * fo.n_pair
            r = bd.radii(c, fo, s["method"], delay)
            row = {"delay": delay, "order": k, "n": n, "max_radius": float(r.max())}
            if r.max() < 1.0:
                names = fo.flat_names()
                theta = np.asarray([fo.flat_values()[nm] for nm in names])
                _, _, value = make_loss(c, s, delay, sc, names, np.ones_like(theta), fo)
                J, aux = value(jnp.asarray(theta))
                row |= _row(J, aux)
            row["design"] = design_to_json("fixed_order", fo)
            red[key] = row
            cache.put(cache_name(s), done)
    return done


def _scales(fo: FixedOrder) -> np.ndarray:
    """Each parameter's step scale: 1 for log-rates and logits; for a gain its own size (floored at
    1e-2 of the largest gain), so Adam's steps are relative."""
    v = fo.flat_values()
    gains = [abs(x) for k, x in v.items() if k.startswith(("B", "D"))]
    floor = 1e-2 * max(gains) if gains and max(gains) > 0 else 1.0
    return np.asarray([max(abs(x), floor) if k.startswith(("B", "D")) else 1.0 for k, x in v.items()])


def tune_step(c: dict, s: dict, cache: bd.Cache, sc: dict, steps: int) -> dict:
    """L-BFGS (optax, zoom line search) from each order in ``tune_orders``, with and without the delay.

    The objective is deterministic (fixed roads and noise sequences), smooth where the loop is
    stable, and badly conditioned in the FixedOrder's raw gains (an LQG's large zu feed-through
    nearly cancels its modes' residues): a quasi-Newton method with a line search handles that,
    Adam with a fixed step does not (measured: every 0.5 % step raised the loss 600-fold). After
    each iteration the sampled loop's radius on the full 2.5-kg grid is checked; the best point
    stable there is kept. Resuming restarts L-BFGS's memory from the last point.
    """
    done = cache.get(cache_name(s))
    tuned = done.setdefault("tune", {})

    def _put(key, rec):
        tuned[key] = rec
        cache.put(cache_name(s), done)

    for delay in (False, True):
        hand = s.get("start_fo")
        if hand is not None:
            starts = [(HandStart(hand), "hand")]
        else:
            starts = {}
            for which in s["lqg_starts"]:  # (two kinds may pick the same LQG: tuned once)
                lqg = start_lqg(c, s, delay, cache, which)
                starts.setdefault(lqg.label, (lqg, which))
            starts = list(starts.values())
        orders = ["hand"] if hand is not None else [None if k == "full" else int(k) for k in s["tune_orders"]]
        for (lqg, which), order in ((st, o) for st in starts for o in orders):
            key = f"{delay}|{order if order is not None else 'full'}|{lqg.label}"
            if setting_digest(s) != setting_digest(DEFAULTS):  # (the first runs used the defaults: their keys stay)
                key += f"|{setting_digest(s)}"
            rec = tuned.get(key)
            if rec is None:
                try:
                    fo0 = hand if hand is not None else FixedOrder.from_discrete(lqg, order=order)
                except ValueError as e:
                    tuned[key] = {"delay": delay, "order": order or "full", "error": str(e)}
                    cache.put(cache_name(s), done)
                    continue
                n = fo0.n_real + 2 * fo0.n_pair
                rec = {"delay": delay, "order": n, "hand": hand is not None, "start_kind": which, "history": []}
                rec |= {"rough_roads": s["rough_roads"], "tyre_max": s["tyre_max"], "travel_max": s["travel_max"]}
                rec["start"] = design_to_json("fixed_order", fo0)
            if "error" in rec or len(rec["history"]) > steps or rec.get("converged"):
                continue
            run_lbfgs(c, s, sc, rec, delay, steps, f"order {order}", save=lambda rec=rec, key=key: _put(key, rec))
    if int(s["warm_delay_steps"]) > 0:
        warm_delay(c, s, sc, tuned, _put)
    return done


def run_lbfgs(c: dict, s: dict, sc: dict, rec: dict, delay: bool, steps: int, label: str, save, margin=None) -> None:
    """Run (or resume) the L-BFGS of one record up to ``steps`` iterations, checkpointing every
    iteration with ``save()``; then score its start and best point under the whole spec."""
    _, fo0 = design_from_json(rec["start"])
    names = fo0.flat_names()
    scale = jnp.asarray(_scales(fo0))
    controller, vg, value = make_loss(c, s, delay, sc, names, scale, fo0, quantise=False, margin=margin)
    value_spec = make_loss(c, s, delay, sc, names, scale, fo0, margin=margin)[2]

    def fn(th, value=value):
        return value(th)[0]

    opt = optax.lbfgs()
    vag = optax.value_and_grad_from_state(fn)

    @jax.jit
    def iterate(theta, state, opt=opt, vag=vag, fn=fn):
        v, g = vag(theta, state=state)
        u, state = opt.update(g, state, theta, value=v, grad=g, value_fn=fn)
        return optax.apply_updates(theta, u), state

    if "theta" in rec:
        theta = jnp.asarray(rec["theta"])
    else:
        theta = jnp.asarray([fo0.flat_values()[nm] for nm in names]) / scale
    state = opt.init(theta)
    if not rec["history"]:
        J, aux = value(theta)
        r0 = float(bd.radii(c, controller(theta), s["method"], delay).max())
        rec["history"].append(_row(J, aux) | {"step": 0, "max_radius": r0})
        rec["best"] = {"theta": np.asarray(theta).tolist(), **rec["history"][0]}
        rec["start_theta"] = np.asarray(theta).tolist()
    t0 = time.time()
    todo = range(len(rec["history"]), steps + 1)
    for i in tqdm(todo, desc=f"L-BFGS {label} delay={delay}", disable=None):
        theta_new, state = iterate(theta, state)
        J, aux = value(theta_new)
        if not bool(jnp.isfinite(J)):
            rec["stopped"] = f"non-finite loss at iteration {i}"
            break
        r = float(bd.radii(c, controller(theta_new), s["method"], delay).max())
        row = _row(J, aux) | {"step": i, "max_radius": r}
        rec["history"].append(row)
        moved = float(jnp.max(jnp.abs(theta_new - theta)))
        theta = theta_new
        best = rec["best"]
        if r < 1.0 and (best["max_radius"] >= 1.0 or row["loss"] < best["loss"]):
            rec["best"] = {"theta": np.asarray(theta).tolist(), **row}
        rec["theta"] = np.asarray(theta).tolist()
        fo_best = controller(jnp.asarray(rec["best"]["theta"])).replace()
        rec["design"] = design_to_json("fixed_order", fo_best)
        rec["converged"] = moved < 1e-9
        save()
        if rec["converged"]:
            break
    J, aux = value_spec(jnp.asarray(rec["best"]["theta"]))  # the tuned point under the whole spec
    rec["best_spec"] = _row(J, aux) | {"max_radius": rec["best"]["max_radius"]}
    J, aux = value_spec(jnp.asarray(rec["start_theta"]))
    rec["start_spec"] = _row(J, aux) | {"max_radius": rec["history"][0]["max_radius"]}
    save()
    b = rec["best_spec"]
    print(
        f"{label}, delay={delay}: best loss {b['loss']:.4f}, worst Wk {b['worst_wk']:.3f}, tyre "
        f"{b['worst_tyre']:.3f}, travel {b['peak_travel']:.3f} m, radius {b['max_radius']:.8f} "
        f"({time.time() - t0:.0f} s)",
        flush=True,
    )


def warm_limits(s: dict) -> tuple[float, float]:
    """The warm start's tyre and travel limits (``warm_delay_tyre_max`` / ``warm_delay_travel_max``,
    by default the other runs' ``tyre_max`` / ``travel_max``)."""
    t, x = s.get("warm_delay_tyre_max"), s.get("warm_delay_travel_max")
    return float(s["tyre_max"] if t is None else t), float(s["travel_max"] if x is None else x)


def warm_delay(c: dict, s: dict, sc: dict, tuned: dict, put) -> None:
    """The delay loop tuned from the tuned no-delay design (the best stable one under today's rough
    roads): the delay-aware LQG starts far from it, and from there L-BFGS stalled (0.923 on the design
    roads against the no-delay design's 0.907). ``warm_delay_steps`` iterations with the stability
    margin ``warm_delay_margin`` [1/s] (the shipped designs keep radius 0.99993 or lower: abscissa
    below -0.07 1/s; without a margin the warm start ran to 0.999999), and its own tyre and travel
    limits (``warm_limits``; a record stores them, and a changed limit is tuned afresh)."""
    src = [
        (k, r)
        for k, r in tuned.items()
        if r.get("delay") is False
        and "best_spec" in r
        and r["best_spec"]["max_radius"] < 1.0
        and r.get("rough_roads") == s["rough_roads"]
    ]
    if not src:
        print("warm start of the delay loop: no tuned no-delay design yet (skipped)", flush=True)
        return
    src_key, src_rec = min(src, key=lambda kr: kr[1]["best_spec"]["loss"])
    margin = float(s["warm_delay_margin"])
    tyre_max, travel_max = warm_limits(s)
    key = f"True|warm|{src_key}|margin {margin:g}"
    if (tyre_max, travel_max) != (float(s["tyre_max"]), float(s["travel_max"])):
        key += f"|tyre {tyre_max:g}|travel {travel_max:g}"  # (the earlier records' keys stay)
    rec = tuned.get(key)
    if rec is None:
        _, fo0 = design_from_json(src_rec["design"])
        n = fo0.n_real + 2 * fo0.n_pair
        rec = {"delay": True, "order": n, "hand": False, "warm_from": src_key, "margin": margin, "history": []}
        rec |= {"rough_roads": s["rough_roads"], "tyre_max": tyre_max, "travel_max": travel_max}
        rec["start"] = src_rec["design"]
    if "error" in rec or len(rec["history"]) > int(s["warm_delay_steps"]) or rec.get("converged"):
        return
    s_warm = s | {"tyre_max": tyre_max, "travel_max": travel_max}
    run_lbfgs(c, s_warm, sc, rec, True, int(s["warm_delay_steps"]), "warm start", lambda: put(key, rec), margin=margin)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(bd.REPO / "configs" / "buildable.toml"))
    ap.add_argument("--out", default=str(bd.REPO / "runs" / "buildable"), help="cache directory (resumable)")
    ap.add_argument("--only", default=",".join(STEPS), help=f"steps to run ({','.join(STEPS)})")
    ap.add_argument("--steps", type=int, default=None, help="tuning steps (default: the config's)")
    ap.add_argument(
        "--sensor-sets",
        default=None,
        help="comma-separated sensor sets to run (default: fixed_order.sensor_sets); each has its own cache file, "
        "so two processes may run different sets at once",
    )
    args = ap.parse_args(argv)
    c = bd.load_config(Path(args.config))
    for st in args.only.split(","):
        if st not in STEPS:
            raise SystemExit(f"--only {st}: unknown step; allowed: {', '.join(STEPS)}")
    sets = sensor_sets(c)
    if args.sensor_sets is not None:
        for sname in args.sensor_sets.split(","):
            if sname not in sets:
                raise SystemExit(f"--sensor-sets {sname}: not in fixed_order.sensor_sets; allowed: {', '.join(sets)}")
        sets = args.sensor_sets.split(",")
    cache = bd.Cache(Path(args.out))
    for sname in sets:
        s = settings(c, sname)
        sc = design_scenarios(c, s)
        if "reduce" in args.only and s["start"] is None:
            reduce_step(c, s, cache, sc)
        if "tune" in args.only:
            tune_step(c, s, cache, sc, int(args.steps if args.steps is not None else s["steps"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
