"""Gradient-based against derivative-free tuning of the same objective.

One comparison problem, derived from ``configs/tune.toml`` by overrides
(:func:`comparison_overrides`): a FIXED training batch (``Tuner.batch(0)``),
the config's validation set (``Tuner.validation_batch``), the config's start
poles and bounds. Every method minimises the same function, the mean
objective of the training batch as a function of the unconstrained
``theta`` of :class:`~qcar_jax.tune.Params` (so every evaluated pole set lies
inside the bounds), evaluated by the project's own jitted rollout
(``Tuner.value`` / ``Tuner.value_and_grad``):

- ``gradient``: the step of :func:`qcar_jax.tune.run_tune` (the config's optax
  optimiser, Adam with a cosine schedule and clipping; the trial evaluation
  of each update and its rejection if non-finite or less stable; step
  halving), on the fixed batch instead of a fresh batch per step;
- ``nelder_mead``: ``scipy.optimize.minimize(method="Nelder-Mead")``;
- ``cma_es``: ``cma.CMAEvolutionStrategy`` (ask / tell, candidates evaluated
  one by one);
- ``random_search``: poles uniform in the log box of the bounds.

Accounting: one scenario simulated once is one rollout; a value call on the
batch of ``B`` scenarios is ``B`` rollouts, a value-and-gradient call is ``B``
rollouts and one gradient evaluation, and its measured cost relative to a
value call is reported (``grad_cost_ratio``), with ``value_equiv_rollouts``
= value rollouts + ratio x gradient rollouts. Every method first evaluates
the start poles. Wall time is that of the method's own evaluations and
bookkeeping after compilation (everything is compiled before any clock
starts); validation is measurement and neither counts against the budget
nor in the wall time. The incumbent of every method is the pole set with
the lowest training objective evaluated so far; its validation objective is
recorded at checkpoints spaced 5 % apart in rollouts (log-uniform, so
"rollouts to reach a target" is resolved to 5 %).

``python -m qcar_jax.bench.dfo [--quick] [--seed S] [--out DIR] [--png PATH]``
writes ``dfo.json``, ``dfo.md`` and the figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..io import atomic_file, write_json, write_text
from ..tune import POLE_NAMES, Params, TuneConfig, Tuner, load_tune_config
from .paths import config_path

__all__ = [
    "METHODS",
    "Problem",
    "comparison_overrides",
    "make_problem",
    "run_gradient",
    "run_nelder_mead",
    "run_cma_es",
    "run_random_search",
    "dfo_comparison",
    "render_dfo_table",
    "plot_dfo",
]

CONFIG = None  # configs/tune.toml of this clone (qcar_jax.bench.harness.config_path)
METHODS = ("gradient", "nelder_mead", "cma_es", "random_search")
LABELS = {
    "gradient": "gradient (optax Adam, as tune)",
    "nelder_mead": "Nelder-Mead (SciPy)",
    "cma_es": "CMA-ES (cma)",
    "random_search": "random search",
}
# Budgets: gradient steps; derivative-free methods in rollouts.
BUDGETS = {
    False: {"gradient_steps": 80, "nelder_mead": 9600, "cma_es": 9600, "random_search": 9600},
    True: {"gradient_steps": 4, "nelder_mead": 60, "cma_es": 60, "random_search": 30},
}
NM_STEP = 0.5  # initial simplex: theta0 + NM_STEP e_i (scipy's default, 5 % of theta0, is ~0.01 here)
CMA_SIGMA0 = 0.5  # initial step size in theta (the box spans theta ~ [-4, 4] at 2 % / 98 % of it)
CHECKPOINT_GROWTH = 1.05
NOISE_STEP, NOISE_SAMPLES = 1e-12, 6  # probe of the objective's rounding noise (see Problem.perturbed)
BAD_VALUE = 1e10  # what a derivative-free method sees for a non-finite objective (never seen here)


def comparison_overrides(quick: bool = False, seed: int = 0) -> dict[str, Any]:
    """Dotted overrides of ``configs/tune.toml`` defining the comparison problem.

    Full: 7 s horizon (covers the paper road's bump, 3.5-6.5 s), a training batch of
    12 scenarios, 16 validation scenarios. Quick: 2 s, 3 and 3 scenarios, two roads.
    ``seed`` shifts the training (``tuning.seed``) and validation draws; 0 gives
    the config's own seeds.
    """
    b = BUDGETS[quick]
    over: dict[str, Any] = {
        "tuning.steps": b["gradient_steps"],
        "tuning.seed": seed,
        "validation.seed": 12345 + seed,
    }
    if quick:
        over.update(
            {
                "tuning.T": 2.0,
                "tuning.batch_size": 3,
                "validation.size": 3,
                "objective.t_start": 0.2,
                "scenarios.roads": [
                    {"kind": "iso8608", "classes": ["C"], "speeds": [20.0]},
                    {"kind": "bump", "heights": [0.03, -0.03], "lengths": [0.2]},
                ],
            }
        )
    else:
        over.update({"tuning.T": 7.0, "tuning.batch_size": 12, "validation.size": 16})
    return over


@dataclasses.dataclass
class Problem:
    """The shared objective: config, jitted tuner, fixed training batch, validation set."""

    cfg: TuneConfig
    tuner: Tuner
    batch: Any
    passive: dict
    val_batch: Any
    val_passive: dict
    theta0: np.ndarray  # (5,) start, every pole (frozen ones keep theirs)
    free: np.ndarray  # indices of the free poles
    budgets: dict[str, int]
    compile_s: float = 0.0
    value_s: float = math.nan  # measured median seconds per value call on the training batch
    grad_s: float = math.nan  # ... per value-and-gradient call
    _poles_jit: Any = dataclasses.field(default=None, repr=False)

    @property
    def batch_size(self) -> int:
        return len(self.batch)

    @property
    def params(self) -> Params:
        return self.tuner.params

    def full_theta(self, x: np.ndarray) -> np.ndarray:
        th = self.theta0.copy()
        th[self.free] = x
        return th

    def poles(self, theta: np.ndarray) -> np.ndarray:
        """Poles (5,) of ``theta`` by the project's :meth:`Params.poles`, jitted as inside the
        objective (eagerly, or in NumPy, the map can differ by an ulp, and one ulp of ``wo``
        moves the objective by ~1e-6 relative: see :meth:`noise`)."""
        if self._poles_jit is None:
            self._poles_jit = jax.jit(self.params.poles)
        p = self._poles_jit(jnp.asarray(theta, dtype=float))
        return np.array([float(getattr(p, k)) for k in POLE_NAMES])

    def train_value(self, theta: np.ndarray) -> tuple[float, dict]:
        loss, out = self.tuner.value(jnp.asarray(theta), self.batch, self.passive)
        return float(loss), out

    def val_value(self, theta: np.ndarray) -> float:
        loss, _ = self.tuner.value(jnp.asarray(theta), self.val_batch, self.val_passive)
        return float(loss)

    def perturbed(
        self, theta: np.ndarray, seed: int = 0, n: int = NOISE_SAMPLES, size: float = NOISE_STEP
    ) -> dict[str, Any]:
        """The objective at ``theta`` and at ``n`` points ``size`` away in random directions of the free theta.

        A smooth objective would change by ~|grad J| size (~1e-12); this one carries rounding noise
        (``noise``: max relative change of the training objective), and near repeated closed-loop roots
        the computed spectral abscissa, hence the stability penalty, jumps (``val_perturbed``: the
        validation objective at the perturbed points, what a pole set is worth without its lucky digits).
        """
        rng = np.random.default_rng(seed)
        j0 = self.train_value(theta)[0]
        train, val = [], []
        for _ in range(n):
            u = rng.normal(size=len(self.free))
            th = np.array(theta, dtype=float)
            th[self.free] += size * u / np.linalg.norm(u)
            train.append(self.train_value(th)[0])
            val.append(self.val_value(th))
        return {
            "noise": float(np.max(np.abs(np.array(train) - j0)) / abs(j0)),
            "train_perturbed": train,
            "val_perturbed": val,
        }


_PROBLEMS: dict[tuple, Problem] = {}


def make_problem(quick: bool = False, seed: int = 0, config: str | Path | None = CONFIG) -> Problem:
    """Build (once per ``(quick, seed, config)``: cached) and compile the comparison problem."""
    key = (bool(quick), int(seed), str(config))
    if key in _PROBLEMS:
        return _PROBLEMS[key]
    if config is None:
        config = config_path("tune.toml")
    cfg = load_tune_config(config, comparison_overrides(quick, seed))
    t0 = time.perf_counter()
    tuner = Tuner(cfg)
    batch, passive = tuner.batch(0)
    val_batch, val_passive = tuner.validation_batch()
    theta0 = np.asarray(tuner.params.theta0(), dtype=float)
    free = np.flatnonzero(np.asarray(tuner.params.free))
    prob = Problem(cfg, tuner, batch, passive, val_batch, val_passive, theta0, free, dict(BUDGETS[quick]))
    # Compile everything the methods call before any clock starts.
    th = jnp.asarray(theta0)
    jax.block_until_ready(tuner.value(th, batch, passive))
    jax.block_until_ready(tuner.value_and_grad(th, batch, passive))
    jax.block_until_ready(tuner.value(th, val_batch, val_passive))
    state = tuner.opt.init(th)
    jax.block_until_ready(tuner._update(th, th, state, 1.0))
    prob.compile_s = time.perf_counter() - t0
    prob.value_s, prob.grad_s = _time_calls(prob, 3 if quick else 5)
    _PROBLEMS[key] = prob
    return prob


def _time_calls(prob: Problem, n: int) -> tuple[float, float]:
    th = jnp.asarray(prob.theta0)
    tv, tg = [], []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(prob.tuner.value(th, prob.batch, prob.passive))
        tv.append(time.perf_counter() - t)
        t = time.perf_counter()
        jax.block_until_ready(prob.tuner.value_and_grad(th, prob.batch, prob.passive))
        tg.append(time.perf_counter() - t)
    return float(np.median(tv)), float(np.median(tg))


# ---------------------------------------------------------------------------
# Accounting


class _Recorder:
    """Counts evaluations / rollouts, keeps the incumbent, validates it at checkpoints."""

    def __init__(self, prob: Problem, method: str, budget_rollouts: int | None):
        self.prob, self.method, self.budget = prob, method, budget_rollouts
        self.B = prob.batch_size
        self.n_value = self.n_grad = 0
        self.thetas: list[np.ndarray] = []
        self.losses: list[float] = []
        self.best_train, self.best_theta, self.best_id = math.inf, None, -1
        self._val_id, self._val = -2, math.nan
        self.val_best = math.inf
        self.n_val_calls = 0
        self.t_value = self.t_grad = 0.0
        self.trace: dict[str, list] = {
            k: [] for k in ("evals", "rollouts", "grad_evals", "wall_s", "train", "val", "val_best")
        }
        self._next_ck = 0.0
        self._t_val = 0.0
        self._t0 = time.perf_counter()

    # counts
    @property
    def rollouts(self) -> int:
        return (self.n_value + self.n_grad) * self.B

    @property
    def evals(self) -> int:
        return self.n_value + self.n_grad

    def can_eval(self) -> bool:
        return self.budget is None or self.rollouts + self.B <= self.budget

    def wall(self) -> float:
        return time.perf_counter() - self._t0 - self._t_val

    # evaluations
    def _seen(self, theta: np.ndarray, loss: float) -> None:
        self.thetas.append(np.array(theta, dtype=float))
        self.losses.append(loss)
        if math.isfinite(loss) and loss < self.best_train:
            self.best_train, self.best_theta, self.best_id = loss, np.array(theta, dtype=float), len(self.losses) - 1
        if self.rollouts >= self._next_ck:
            self.checkpoint()
            self._next_ck = self.rollouts * CHECKPOINT_GROWTH

    def value(self, theta: np.ndarray) -> tuple[float, dict]:
        t = time.perf_counter()
        loss, out = self.prob.train_value(theta)
        self.t_value += time.perf_counter() - t
        self.n_value += 1
        self._seen(theta, loss)
        return loss, out

    def value_and_grad(self, theta: jax.Array) -> tuple[float, dict, jax.Array]:
        p = self.prob
        t = time.perf_counter()
        loss, out, g = p.tuner.value_and_grad(theta, p.batch, p.passive)
        loss = float(loss)
        g = jax.block_until_ready(g)
        self.t_grad += time.perf_counter() - t
        self.n_grad += 1
        self._seen(np.asarray(theta), loss)
        return loss, out, g

    def checkpoint(self) -> None:
        wall = self.wall()
        t = time.perf_counter()
        if self.best_id != self._val_id and self.best_theta is not None:
            self._val, self._val_id = self.prob.val_value(self.best_theta), self.best_id
            self.n_val_calls += 1
            self.val_best = min(self.val_best, self._val)
        self._t_val += time.perf_counter() - t
        tr = self.trace
        if tr["rollouts"] and tr["rollouts"][-1] == self.rollouts:  # final checkpoint right after one
            return
        tr["evals"].append(self.evals)
        tr["rollouts"].append(self.rollouts)
        tr["grad_evals"].append(self.n_grad)
        tr["wall_s"].append(wall)
        tr["train"].append(self.best_train)
        tr["val"].append(self._val)
        tr["val_best"].append(self.val_best)

    def result(self, **extra: Any) -> dict[str, Any]:
        self.checkpoint()
        wall = self.trace["wall_s"][-1]
        p = self.prob
        poles = np.array([p.poles(th) for th in self.thetas]) if self.thetas else np.zeros((0, len(POLE_NAMES)))
        return {
            "method": self.method,
            "budget_rollouts": self.budget,
            "batch_size": self.B,
            "evals": self.evals,
            "value_evals": self.n_value,
            "grad_evals": self.n_grad,
            "rollouts": self.rollouts,
            "value_rollouts": self.n_value * self.B,
            "grad_rollouts": self.n_grad * self.B,
            "validation_calls": self.n_val_calls,
            "wall_s": wall,
            "time_in_value_s": self.t_value,
            "time_in_grad_s": self.t_grad,
            "final_train": self.best_train,
            "final_val": self.trace["val"][-1],
            "best_poles": dict(zip(POLE_NAMES, p.poles(self.best_theta).tolist(), strict=True)),
            "best_theta": self.best_theta,
            "trace": self.trace,
            "evaluated_poles": poles,
            "evaluated_train": np.asarray(self.losses),
            **extra,
        }


def _finite(v: float) -> float:
    return v if math.isfinite(v) else BAD_VALUE


# ---------------------------------------------------------------------------
# Methods


def run_gradient(prob: Problem) -> dict[str, Any]:
    """``run_tune``'s step (:meth:`~qcar_jax.tune.Tuner.guarded_step`) on the fixed batch.

    Each step is one value-and-gradient call and (unless the gradient is non-finite)
    one trial value call on the batch, both counted.
    """
    tuner = prob.tuner
    steps = prob.cfg.steps  # the optimiser's schedule is built for it
    rec = _Recorder(prob, "gradient", None)
    theta = jnp.asarray(prob.theta0)
    opt_state = tuner.opt.init(theta)
    scale = 1.0
    rejected = {"non-finite": 0, "unstable": 0}
    for _ in range(steps):
        loss, out, g = rec.value_and_grad(theta)
        theta, opt_state, scale, reason, _ = tuner.guarded_step(
            theta, opt_state, scale, loss, out, g, lambda th: rec.value(np.asarray(th))
        )
        if reason:
            rejected[reason] += 1
    return rec.result(steps=steps, rejected=rejected)


def run_nelder_mead(prob: Problem, budget_rollouts: int | None = None) -> dict[str, Any]:
    """SciPy Nelder-Mead on the free ``theta``, ``maxfev`` = budget / batch size."""
    from scipy.optimize import minimize

    budget = prob.budgets["nelder_mead"] if budget_rollouts is None else budget_rollouts
    rec = _Recorder(prob, "nelder_mead", budget)
    maxfev = budget // prob.batch_size
    x0 = prob.theta0[prob.free]
    simplex = np.vstack([x0, x0 + NM_STEP * np.eye(len(x0))])

    def f(x: np.ndarray) -> float:
        return _finite(rec.value(prob.full_theta(x))[0])

    res = minimize(
        f,
        x0,
        method="Nelder-Mead",
        options={"maxfev": maxfev, "maxiter": 10**9, "initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-6},
    )
    return rec.result(nfev=int(res.nfev), nit=int(res.nit), message=str(res.message), maxfev=maxfev)


def run_cma_es(prob: Problem, budget_rollouts: int | None = None, seed: int = 0) -> dict[str, Any]:
    """CMA-ES (``cma``, default population) on the free ``theta``; cma's seed is ``seed + 1``
    (cma takes 0 for "from the clock")."""
    import cma

    budget = prob.budgets["cma_es"] if budget_rollouts is None else budget_rollouts
    rec = _Recorder(prob, "cma_es", budget)
    x0 = prob.theta0[prob.free]
    rec.value(prob.theta0)  # the start, like the other methods (cma never evaluates its mean)
    es = cma.CMAEvolutionStrategy(
        x0,
        CMA_SIGMA0,
        {"seed": seed + 1, "verbose": -9, "verb_log": 0, "verb_disp": 0, "maxfevals": budget // prob.batch_size},
    )
    generations = 0
    stop: dict = {}
    while rec.can_eval():
        xs = es.ask()
        if rec.rollouts + len(xs) * prob.batch_size > budget:
            stop = {"budget": True}
            break
        es.tell(xs, [_finite(rec.value(prob.full_theta(np.asarray(x)))[0]) for x in xs])
        generations += 1
        stop = dict(es.stop())
        if stop:
            break
    return rec.result(generations=generations, popsize=int(es.popsize), stop={k: str(v) for k, v in stop.items()})


def run_random_search(prob: Problem, budget_rollouts: int | None = None, seed: int = 0) -> dict[str, Any]:
    """The start, then poles drawn uniformly in the log box of the bounds (``numpy`` seeded)."""
    budget = prob.budgets["random_search"] if budget_rollouts is None else budget_rollouts
    p = prob.params
    for i in prob.free:
        if not math.isfinite(p.lo[i]):
            raise ValueError(f"random search needs bounds on every free pole: {POLE_NAMES[i]} has none")
    rng = np.random.default_rng(seed)
    rec = _Recorder(prob, "random_search", budget)
    rec.value(prob.theta0)
    while rec.can_eval():
        s = rng.uniform(1e-9, 1 - 1e-9, size=len(prob.free))  # fraction of each log interval
        rec.value(prob.full_theta(np.log(s / (1 - s))))
    return rec.result()


# ---------------------------------------------------------------------------
# The comparison


def _first_reach(trace: dict[str, list], key: str, target: float) -> tuple[int | None, float | None]:
    for r, w, v in zip(trace["rollouts"], trace["wall_s"], trace[key], strict=True):
        if v <= target:
            return r, w
    return None, None


def dfo_comparison(quick: bool = False, seed: int = 0, config: str | Path | None = CONFIG) -> dict[str, Any]:
    """Run the four methods on the same problem; traces and a summary per method.

    Targets (``result["targets"]``): the validation objective of the gradient
    method's final incumbent, and 10 % above it (``"val"``); the same for the
    training objective, which is what every method minimises and, unlike the
    validation objective of the incumbent, never goes up (``"train"``). For each
    method and target: the rollouts and wall seconds at the first checkpoint
    where its incumbent is at or below the target, or ``None`` (not reached
    within its budget).
    """
    prob = make_problem(quick, seed, config)
    runs = {
        "gradient": run_gradient(prob),
        "nelder_mead": run_nelder_mead(prob),
        "cma_es": run_cma_es(prob, seed=seed),
        "random_search": run_random_search(prob, seed=seed),
    }
    # measured cost of a gradient evaluation relative to a value call, over the whole gradient run
    g = runs["gradient"]
    n_trial = g["value_evals"]
    ratio_run = (g["time_in_grad_s"] / g["grad_evals"]) / (g["time_in_value_s"] / n_trial) if n_trial else math.nan
    ratio = prob.grad_s / prob.value_s
    v_start = prob.val_value(prob.theta0)
    pert = {"start": prob.perturbed(prob.theta0, seed)}
    for m in METHODS:
        pert[m] = prob.perturbed(runs[m]["best_theta"], seed)
    noise = {k: v["noise"] for k, v in pert.items()}
    targets = {
        key: {"gradient final": g[f"final_{key}"], "within 10 %": g[f"final_{key}"] * 1.1} for key in ("val", "train")
    }
    summary = []
    for m in METHODS:
        r = runs[m]
        row = {
            "method": m,
            "label": LABELS[m],
            "budget_rollouts": r["budget_rollouts"],
            "rollouts": r["rollouts"],
            "evals": r["evals"],
            "grad_evals": r["grad_evals"],
            "value_equiv_rollouts": r["value_rollouts"] + ratio * r["grad_rollouts"],
            "wall_s": r["wall_s"],
            "final_train": r["final_train"],
            "final_val": r["final_val"],
            "noise": noise[m],
            "final_val_perturbed_median": float(np.median(pert[m]["val_perturbed"])),
            "final_val_perturbed_max": float(np.max(pert[m]["val_perturbed"])),
            "final_train_perturbed_median": float(np.median(pert[m]["train_perturbed"])),
            "final_train_perturbed_max": float(np.max(pert[m]["train_perturbed"])),
            "stopped": _stopped(r),
            "reach": {key: {} for key in targets},
        }
        for key, ts in targets.items():
            for name, t in ts.items():
                ro, w = _first_reach(r["trace"], key, t)
                row["reach"][key][name] = {"rollouts": ro, "wall_s": w}
        summary.append(row)
    cfg = prob.cfg
    return {
        "quick": quick,
        "seed": seed,
        "problem": {
            "config": str(config),
            "overrides": comparison_overrides(quick, seed),
            "T": cfg.T,
            "dt": cfg.dt,
            "batch_size": prob.batch_size,
            "train_labels": list(prob.batch.labels),
            "validation_size": len(prob.val_batch),
            "validation_labels": list(prob.val_batch.labels),
            "start_poles": dict(zip(POLE_NAMES, prob.poles(prob.theta0).tolist(), strict=True)),
            "bounds": {k: [lo, hi] for k, lo, hi in cfg.bounds},
            "free": [POLE_NAMES[i] for i in prob.free],
            "optimizer": dataclasses.asdict(cfg.optimizer),
            "gradient_steps": cfg.steps,
            "budgets": prob.budgets,
            "nm_initial_step": NM_STEP,
            "cma_sigma0": CMA_SIGMA0,
        },
        "compile_s": prob.compile_s,
        "value_call_s": prob.value_s,
        "grad_call_s": prob.grad_s,
        "grad_cost_ratio": ratio,
        "grad_cost_ratio_in_run": ratio_run,
        "start_val": v_start,
        "noise": noise,
        "perturbed": pert,
        "targets": targets,
        "runs": runs,
        "summary": summary,
    }


def _stopped(r: dict[str, Any]) -> str:
    m = r["method"]
    if m == "gradient":
        return f"{r['steps']} steps ({sum(r['rejected'].values())} rejected)"
    if m == "nelder_mead":
        return "budget (maxfev)" if r["nfev"] >= r["maxfev"] else f"converged (xatol / fatol), {r['nfev']} evals"
    if m == "cma_es":
        return "budget" if "budget" in r["stop"] else "cma: " + ", ".join(r["stop"])
    return "budget"


def _fmt_reach(x: dict, budget: int | None) -> tuple[str, str]:
    if x["rollouts"] is None:
        return (f"not reached ({budget} rollouts)" if budget else "not reached"), "-"
    return f"{x['rollouts']}", f"{x['wall_s']:.1f}"


def render_dfo_table(result: dict[str, Any]) -> list[str]:
    """Markdown lines: the problem, a table on the validation targets, one on the training targets."""
    p = result["problem"]
    t = result["targets"]
    names = list(t["val"])
    lines = [
        f"Problem: `configs/tune.toml` with T = {p['T']:g} s, a fixed training batch of {p['batch_size']} scenarios, "
        f"{p['validation_size']} validation scenarios; start = the config's poles (validation objective "
        f"{result['start_val']:.4g}); theta of the bounded log-sigmoid map for every method.",
        f"Value call on the batch: {result['value_call_s'] * 1e3:.1f} ms; value + gradient: "
        f"{result['grad_call_s'] * 1e3:.1f} ms = {result['grad_cost_ratio']:.2f} x a value call "
        f"({result['grad_cost_ratio_in_run']:.2f} x over the gradient run); compilation {result['compile_s']:.1f} s "
        "(excluded).",
        f"Noise of J: max relative change of the training objective at the final incumbent under {NOISE_SAMPLES} "
        f"random theta perturbations of {NOISE_STEP:g} (a smooth objective: ~1e-12; at the start: "
        f"{result['noise']['start']:.1e}); the objectives at those perturbed points are shown as median / max.",
        "The incumbent of every method is its evaluated pole set with the lowest training objective. "
        "Rollouts / wall time to a target: at the first checkpoint (checkpoints 5 % apart in rollouts) "
        "where the incumbent is at or below it.",
    ]
    for key, what in (("val", "validation"), ("train", "training")):
        lines += [
            "",
            f"Targets on the {what} objective: " + "; ".join(f"{k} = {v:.4g}" for k, v in t[key].items()) + ".",
            "",
            "| method | rollouts used (gradient evals) | value-equiv. rollouts | wall [s] | stopped | "
            + " | ".join(f"rollouts to {n} | wall to {n} [s]" for n in names)
            + f" | final {what} | same, poles perturbed by 1e-12: median / max | noise of J |",
            "|---|---|---|---|---|" + "---|---|" * len(names) + "---|---|---|",
        ]
        for row in result["summary"]:
            cells = [
                row["label"],
                f"{row['rollouts']}" + (f" ({row['grad_evals']})" if row["grad_evals"] else ""),
                f"{row['value_equiv_rollouts']:.0f}",
                f"{row['wall_s']:.1f}",
                row["stopped"],
            ]
            for n in names:
                cells += list(_fmt_reach(row["reach"][key][n], row["budget_rollouts"]))
            cells.append(f"{row[f'final_{key}']:.4g}")
            cells.append(f"{row[f'final_{key}_perturbed_median']:.4g} / {row[f'final_{key}_perturbed_max']:.4g}")
            cells.append(f"{row['noise']:.1e}")
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot_dfo(result: dict[str, Any], path: str | Path) -> Path:
    """Validation (top) and training (bottom) objective of the incumbent vs rollouts (log x) and vs wall
    time, every method; PNG, written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.4), sharex="col")
    ls = ("--", ":")
    for i, (key, what) in enumerate((("val", "validation"), ("train", "training"))):
        for m in METHODS:
            tr = result["runs"][m]["trace"]
            for ax, x in zip(axes[i], (tr["rollouts"], tr["wall_s"]), strict=True):
                ax.plot(x, tr[key], drawstyle="steps-post", marker=".", ms=3, label=LABELS[m])
        for ax in axes[i]:
            for (name, v), style in zip(result["targets"][key].items(), ls, strict=False):
                ax.axhline(v, color="grey", ls=style, lw=1, label=f"target: {name}")
            ax.set_yscale("log")
            ax.set_ylabel(f"{what} objective of the incumbent")
            ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].set_xscale("log")
    axes[1, 0].set_xlabel("rollouts (scenario simulations, value and gradient calls)")
    axes[1, 1].set_xlabel("wall time [s] (compilation and validation excluded)")
    axes[0, 0].legend(fontsize=8)
    p = result["problem"]
    fig.suptitle(
        f"Gradient vs derivative-free tuning: T = {p['T']:g} s, {p['batch_size']} training / "
        f"{p['validation_size']} validation scenarios, seed {result['seed']}",
        fontsize=10,
    )
    fig.tight_layout()
    try:
        with atomic_file(path, "wb") as f:
            fig.savefig(f, dpi=110, format="png")
    finally:
        plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m qcar_jax.bench.dfo", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny problem and budgets (under a minute)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="directory for dfo.json and dfo.md")
    ap.add_argument("--png", type=Path, default=None, help="figure path (default: OUT/dfo_comparison.png)")
    a = ap.parse_args(argv)
    res = dfo_comparison(quick=a.quick, seed=a.seed)
    lines = render_dfo_table(res)
    print("\n".join(lines))
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        write_json(a.out / "dfo.json", res)
        write_text(a.out / "dfo.md", "\n".join(lines) + "\n")
    png = a.png or (a.out / "dfo_comparison.png" if a.out is not None else None)
    if png is not None:
        print(f"figure: {plot_dfo(res, png)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
