"""qcar_jax against general-purpose stiff solvers at matched accuracy (the paper case).

The same closed loop (:func:`qcar_jax.closed_loop.closed_loop`, Table 1 car,
paper poles and road, from rest) is integrated by

- ``qcar_jax``: :func:`qcar_jax.simulate`, its default method (fixed 1 ms step),
  jitted, one rollout (and a vmapped batch for a throughput figure);
- SciPy ``solve_ivp`` with ``Radau`` and ``LSODA`` (analytic Jacobian);
- python-control ``input_output_response`` on the loop as a ``control.nlsys``,
  either with the road as its input, sampled on the 1 ms grid (python-control
  interpolates inputs linearly between the samples, so the loop sees a
  piecewise-linear road, a slightly different problem), or with ``updfcn``
  evaluating the exact road at t (the same problem as the others);
- diffrax ``Kvaerno5`` (implicit ESDIRK, order 5) with a PID step controller,
  jitted, one rollout and a vmapped batch.

All except qcar_jax integrate the loop in qcar_jax's own well-conditioned
coordinates (the raw loop has gains up to 2e22): Y = Tm X (observer part =
estimation error, :meth:`ClosedLoop.error_coordinates`), then Yb = Y / d with
d = 2^balance(Tm A Ti), exactly as :func:`qcar_jax.simulate._simulate` does:

    Yb' = A_bal Yb + (Tm b_nl / d) nl(Yb) + (Tm b_road / d) zr(t),
    nl = kns (zs - zu)^3 + cns v |v|,  v = zs' - zu',  zs = d0 Yb0, ...

and u = (F Ti) (d * Yb). The SciPy and python-control runs restart at the
road's knots (zr'' jumps there); diffrax steps onto them (``jump_ts``).

Tolerances. Every solver gets ``rtol`` and the per-coordinate absolute
tolerance ``atol_i = rtol * scale_i``, ``scale_i`` = max_t |Yb_i(t)| of a
pilot run (SciPy Radau, rtol 1e-4, uniform atol 1e-10; not timed), i.e. a
relative tolerance on each coordinate's own peak, the usual choice when the
magnitudes are known (the balanced coordinates still span 0.03 to 2e4).

Accuracy. The reference is SciPy Radau at ``REF_RTOL`` (1e-10) on the same
balanced system (over 15 s it is 5.9e-6 / 5.1e-5 (model) of peak u / zs from
the independent tests/reference.py, whose loop matrix is built in exact
arithmetic: the rounding of qcar_jax's float-built matrix, not integration
error). The error of a run is max over t >= 0.05 s of |u - u_ref| / max|u_ref|
and |zs - zs_ref| / max|zs_ref| on the 1 ms grid. :func:`match_tolerance`
walks a ladder of rtols from loose to tight and keeps the first (loosest)
whose two errors are both <= ``TARGET`` (0.1 %) and whose next tighter rung
meets it too; each method is then timed at that rtol (median of repeats; JAX
compile time apart). qcar_jax has no tolerance: its error at its default step
is reported as is.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import time
from collections.abc import Callable, Sequence
from functools import cache
from typing import Any

import numpy as np

__all__ = [
    "TARGET",
    "T_SKIP",
    "SAVE_DT",
    "LADDER",
    "REF_RTOL",
    "BalancedLoop",
    "Run",
    "balanced_loop",
    "paper_road_np",
    "state_scales",
    "reference",
    "errors",
    "run_qcar",
    "run_scipy",
    "run_control",
    "run_diffrax",
    "match_tolerance",
    "solver_comparison",
    "render_solver_table",
]

TARGET = 1e-3  # accuracy to match: fraction of the reference's peak u and peak zs
T_SKIP = 0.05  # errors are taken over t >= T_SKIP [s] (the observer's start-up transient excluded)
SAVE_DT = 1e-3  # output grid [s]
LADDER = (1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10)
QUICK_LADDER = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)
REF_RTOL = 1e-10  # the tight reference (SciPy Radau on the same balanced system)
PILOT_RTOL = 1e-4  # pilot run that fixes the per-coordinate scales of atol (peaks to ~1e-5)
PILOT_ATOL = 1e-10
BUDGET_S = 300.0  # a baseline whose single run takes longer stops climbing the ladder

# ----------------------------------------------------------------------------
# The paper road in NumPy (same formulas as qcar_jax.roads.PaperRoad)
# ----------------------------------------------------------------------------
_W1, _W2, _AMP = 2 * math.pi, 7.5 * math.pi, 0.002
# (start, end, t_ref, cubic coefficient, quadratic coefficient), pieces closed on the left
_PIECES = (
    (3.5, 5.0, 3.5, -0.0592, 0.1332),
    (5.0, 6.5, 6.5, 0.0592, 0.1332),
    (8.5, 10.0, 8.5, 0.0592, -0.1332),
    (10.0, 11.5, 11.5, -0.0592, -0.1332),
)
KNOTS = (3.5, 5.0, 6.5, 8.5, 10.0, 11.5)


def paper_road_np(t: Any, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``qcar_jax.roads.paper(scale).evaluate`` in NumPy: (zr, zr', zr'') at the array ``t``."""
    t = np.asarray(t, dtype=float)
    z = _AMP * (np.sin(_W1 * t) + np.sin(_W2 * t))
    zd = _AMP * (_W1 * np.cos(_W1 * t) + _W2 * np.cos(_W2 * t))
    zdd = -_AMP * (_W1**2 * np.sin(_W1 * t) + _W2**2 * np.sin(_W2 * t))
    for t0, t1, tr, c3, c2 in _PIECES:
        inside = (t >= t0) & (t < t1)
        s = t - tr
        z = z + np.where(inside, c3 * s**3 + c2 * s**2, 0.0)
        zd = zd + np.where(inside, 3 * c3 * s**2 + 2 * c2 * s, 0.0)
        zdd = zdd + np.where(inside, 6 * c3 * s + 2 * c2, 0.0)
    return scale * z, scale * zd, scale * zdd


def _paper_zr_scalar(t: float) -> float:
    """zr(t) of the paper road for a float t (math module: the fast path inside right-hand sides)."""
    z = _AMP * (math.sin(_W1 * t) + math.sin(_W2 * t))
    for t0, t1, tr, c3, c2 in _PIECES:
        if t0 <= t < t1:
            s = t - tr
            z += (c3 * s + c2) * s * s
            break
    return z


def _bounds(T: float, knots: Sequence[float] = KNOTS) -> list[float]:
    return [0.0] + [float(k) for k in knots if 0.0 < k < T] + [float(T)]


def _grid(T: float) -> np.ndarray:
    n = int(round(T / SAVE_DT))
    if abs(n * SAVE_DT - T) > 1e-9 * T:
        raise ValueError(f"T = {T:g} s must be a whole multiple of {SAVE_DT:g} s")
    return np.arange(n + 1) * SAVE_DT  # as qcar_jax.simulate's t


# ----------------------------------------------------------------------------
# The closed loop in balanced error coordinates, in NumPy
# ----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class BalancedLoop:
    """``Yb' = A Yb + b_nl nl(Yb) + b_road zr(t)``, qcar_jax's loop in its balanced error coordinates."""

    scheme: str
    A: np.ndarray  # (N, N) A_bal
    b_nl: np.ndarray  # (N,) Tm b_nl / d
    b_road: np.ndarray  # (N,) Tm b_road / d
    d: np.ndarray  # (N,) the power-of-two scaling: Y = d * Yb
    c_u: np.ndarray  # (N,) u = c_u @ Yb
    TiD: np.ndarray  # (N, N) X = TiD @ Yb
    kns: float
    cns: float

    @property
    def N(self) -> int:
        return self.A.shape[0]

    def functions(self, zr_fn: Callable[[float], float]):
        """``(rhs(t, y), jac(t, y))`` with the road ``zr_fn`` (plain floats in, NumPy out)."""
        N = self.N
        M = np.hstack([self.A, self.b_nl[:, None], self.b_road[:, None]])  # (N, N + 2)
        d0, d1, d2, d3 = (float(x) for x in self.d[:4])
        kns, cns = self.kns, self.cns
        A, g = self.A, self.b_nl[:, None]
        buf = np.empty(N + 2)

        def rhs(t, y):
            x0, x1, x2, x3 = y[:4].tolist()
            dd, v = d0 * x0 - d2 * x2, d1 * x1 - d3 * x3
            buf[:N] = y
            buf[N] = kns * dd * dd * dd + cns * v * abs(v)
            buf[N + 1] = zr_fn(t)
            return M @ buf

        def jac(t, y):
            x0, x1, x2, x3 = y[:4].tolist()
            dd, v = d0 * x0 - d2 * x2, d1 * x1 - d3 * x3
            k, c = 3.0 * kns * dd * dd, 2.0 * cns * abs(v)
            J = A.copy()
            J[:, :4] += g * np.array([k * d0, c * d1, -k * d2, -c * d3])
            return J

        return rhs, jac

    def outputs(self, Y: np.ndarray) -> dict[str, np.ndarray]:
        """zs, zs', zu, zu' and u from balanced states ``Y`` (N, n)."""
        d = self.d
        return {
            "zs": d[0] * Y[0],
            "zs_dot": d[1] * Y[1],
            "zu": d[2] * Y[2],
            "zu_dot": d[3] * Y[3],
            "u": self.c_u @ Y,
        }


@cache
def balanced_loop(scheme: str) -> BalancedLoop:
    """The paper case (Table 1 car = nominal, paper poles) of ``scheme``, as qcar_jax builds it."""
    import jax.numpy as jnp

    import qcar_jax
    from qcar_jax.closed_loop import closed_loop
    from qcar_jax.integrators import balance

    car, poles = qcar_jax.QuarterCar.paper(), qcar_jax.Poles.paper()
    cl = closed_loop(car, car, poles, scheme)
    Tm, Ti = cl.error_coordinates()
    A_y = Tm @ cl.A @ Ti
    d = jnp.exp2(balance(A_y))
    A_bal = A_y * d[None, :] / d[:, None]
    TiD = Ti * d[None, :]
    return BalancedLoop(
        scheme=scheme,
        A=np.asarray(A_bal),
        b_nl=np.asarray((Tm @ cl.b_nl) / d),
        b_road=np.asarray((Tm @ cl.b_road) / d),
        d=np.asarray(d),
        c_u=np.asarray(cl.F @ TiD),
        TiD=np.asarray(TiD),
        kns=float(cl.kns),
        cns=float(cl.cns),
    )


# ----------------------------------------------------------------------------
# Runs
# ----------------------------------------------------------------------------
@dataclasses.dataclass
class Run:
    """One method's rollout on the 1 ms grid t = 0..T, with its cost."""

    method: str
    t: np.ndarray
    zs: np.ndarray
    u: np.ndarray
    wall_s: list[float]  # wall time of each timed run [s]
    rtol: float | None = None
    compile_s: float | None = None  # JAX: trace + lower + compile [s] (ahead of time, not in wall_s)
    n_rhs: int | None = None  # right-hand-side evaluations (SciPy, python-control)
    n_jac: int | None = None
    n_lu: int | None = None
    steps: int | None = None  # diffrax: steps taken (accepted + rejected)
    rejected: int | None = None
    ok: bool = True
    note: str = ""

    @property
    def median_s(self) -> float:
        return float(np.median(self.wall_s))


def _timed(f: Callable[[], Any], repeats: int) -> tuple[Any, list[float]]:
    out, times = None, []
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t0)
    return out, times


@cache
def state_scales(scheme: str, T: float) -> np.ndarray:
    """max_t |Yb_i(t)| over a pilot run (SciPy Radau, rtol 1e-4, uniform atol 1e-10): the scales of atol."""
    loop = balanced_loop(scheme)
    Y, _ = _scipy_solve(loop, T, "Radau", PILOT_RTOL, np.full(loop.N, PILOT_ATOL))
    return np.maximum(np.max(np.abs(Y), axis=1), 1e-300)


def _scipy_solve(loop: BalancedLoop, T: float, method: str, rtol: float, atol: np.ndarray):
    """SciPy solve_ivp on the balanced loop, restarting at the road's knots; states (N, n) on the grid."""
    from scipy.integrate import solve_ivp

    grid = _grid(T)
    bounds = _bounds(T)
    Y = np.zeros(loop.N)
    out = np.empty((loop.N, grid.size))
    stats = dict(n_rhs=0, n_jac=0, n_lu=0)
    for i, (ta, tb) in enumerate(itertools.pairwise(bounds)):
        # Clamp t into the open segment: zr'' may jump at its ends, and the solver
        # evaluates the right-hand side at the segment end itself.
        lo, hi = float(np.nextafter(ta, np.inf)), float(np.nextafter(tb, -np.inf))
        rhs, jac = loop.functions(lambda t, lo=lo, hi=hi: _paper_zr_scalar(min(max(t, lo), hi)))
        last = i == len(bounds) - 2
        sel = (grid >= ta) & ((grid <= tb) if last else (grid < tb))
        te = grid[sel]
        if te.size == 0 or te[-1] != tb:
            te = np.append(te, tb)  # the state at tb starts the next segment
        te = np.clip(te, ta, tb)
        sol = solve_ivp(rhs, (ta, tb), Y, method=method, t_eval=te, rtol=rtol, atol=atol, jac=jac)
        if sol.status != 0:
            raise RuntimeError(f"solve_ivp {method} failed on [{ta}, {tb}] at rtol {rtol:g}: {sol.message}")
        k = int(sel.sum())
        out[:, sel] = sol.y[:, :k]
        Y = sol.y[:, -1]
        stats["n_rhs"] += int(sol.nfev)
        stats["n_jac"] += int(sol.njev)
        stats["n_lu"] += int(sol.nlu)
    return out, stats


def _atol(scheme: str, T: float, rtol: float, atol_scale: float | None) -> np.ndarray:
    return (rtol if atol_scale is None else atol_scale) * state_scales(scheme, T)


def run_scipy(
    method: str, rtol: float, *, scheme: str = "model", T: float = 15.0, repeats: int = 1, atol_scale=None
) -> Run:
    """SciPy ``solve_ivp`` (``"Radau"`` or ``"LSODA"``, analytic Jacobian) at ``rtol``.

    atol_i = ``atol_scale`` (default: ``rtol``) times the pilot's peak |Yb_i|.
    """
    if method not in ("Radau", "LSODA", "BDF"):
        raise ValueError(f"method = {method!r}; allowed: Radau, LSODA, BDF")
    loop = balanced_loop(scheme)
    atol = _atol(scheme, T, rtol, atol_scale)
    (Y, stats), times = _timed(lambda: _scipy_solve(loop, T, method, rtol, atol), repeats)
    o = loop.outputs(Y)
    return Run(method=f"scipy {method}", t=_grid(T), zs=o["zs"], u=o["u"], wall_s=times, rtol=rtol, **stats)


@cache
def reference(scheme: str, T: float, rtol: float = REF_RTOL) -> Run:
    """The tight reference: SciPy Radau at ``rtol`` on the balanced loop (cached per scheme, T, rtol)."""
    r = run_scipy("Radau", rtol, scheme=scheme, T=T)
    r.method = f"reference (scipy Radau, rtol {rtol:g})"
    return r


def run_control(
    rtol: float,
    method: str = "Radau",
    *,
    scheme: str = "model",
    T: float = 15.0,
    repeats: int = 1,
    atol_scale=None,
    road: str = "sampled",
    input_dt: float = SAVE_DT,
) -> Run:
    """python-control ``input_output_response`` of the loop as a ``control.nlsys``.

    ``road = "sampled"``: the road is the system's input, given as samples
    every ``input_dt`` (default the 1 ms output grid); python-control
    interpolates them linearly inside the right-hand side, so the loop sees a
    piecewise-linear road (zr'' a train of impulses, which the 12 000 rad/s
    observer passes on to u). ``road = "exact"``: no input, ``updfcn`` evaluates
    the paper road at t itself (the same right-hand side as the SciPy runs, plus
    python-control's wrapping). Either way the response is computed per segment
    between the road's knots (the state carried over) and the analytic
    Jacobian is passed through ``solve_ivp_kwargs``.
    """
    import control

    if road not in ("sampled", "exact"):
        raise ValueError(f"road = {road!r}; allowed: sampled, exact")
    loop = balanced_loop(scheme)
    atol = _atol(scheme, T, rtol, atol_scale)
    N = loop.N
    M = np.hstack([loop.A, loop.b_nl[:, None], loop.b_road[:, None]])
    d0, d1, d2, d3 = (float(x) for x in loop.d[:4])
    kns, cns = loop.kns, loop.cns
    buf = np.empty(N + 2)
    seg = [0.0, T]  # the current segment (exact road: t clamped into it)

    def updfcn(t, x, u, params):
        x0, x1, x2, x3 = x[:4].tolist()
        dd, v = d0 * x0 - d2 * x2, d1 * x1 - d3 * x3
        buf[:N] = x
        buf[N] = kns * dd * dd * dd + cns * v * abs(v)
        buf[N + 1] = u[0] if road == "sampled" else _paper_zr_scalar(min(max(t, seg[0]), seg[1]))
        return M @ buf

    c_out = np.zeros((2, N))
    c_out[0, 0] = d0
    c_out[1] = loop.c_u

    def outfcn(t, x, u, params):
        return c_out @ x

    nlsys = control.nlsys(
        updfcn,
        outfcn,
        inputs=["zr"] if road == "sampled" else 0,
        outputs=["zs", "u"],
        states=N,
        name=f"qcar_{scheme}",
    )
    _, jac = loop.functions(lambda t: 0.0)  # the road enters linearly: no part in the Jacobian
    grid = _grid(T)
    bounds = _bounds(T)
    ratio = int(round(SAVE_DT / input_dt))
    if ratio < 1 or abs(ratio * input_dt - SAVE_DT) > 1e-12:
        raise ValueError(f"input_dt = {input_dt:g} s must divide {SAVE_DT:g} s")
    idx = [int(round(b / SAVE_DT)) for b in bounds]
    if any(abs(i * SAVE_DT - b) > 1e-12 for i, b in zip(idx, bounds, strict=True)):
        raise ValueError("run_control: the road's knots must lie on the 1 ms grid")
    kw = dict(rtol=rtol, atol=atol, jac=jac)

    def solve():
        X = np.zeros(N)
        out = np.empty((2, grid.size))
        for (i0, i1), (ta, tb) in zip(itertools.pairwise(idx), itertools.pairwise(bounds), strict=True):
            seg[:] = [float(np.nextafter(ta, np.inf)), float(np.nextafter(tb, -np.inf))]
            ts = grid[i0 : i1 + 1]
            if road == "sampled":
                tin = (i0 * ratio + np.arange((i1 - i0) * ratio + 1)) * input_dt
                args = (tin, paper_road_np(tin)[0])
            else:
                args = (ts, 0.0)
            resp = control.input_output_response(
                nlsys,
                *args,
                X,
                evaluation_times=ts,
                solve_ivp_method=method,
                solve_ivp_kwargs=dict(kw),
                return_states=True,
            )
            out[:, i0 : i1 + 1] = resp.outputs
            X = resp.states[:, -1]
        return out

    out, times = _timed(solve, repeats)
    what = f"road input every {input_dt * 1e3:g} ms" if road == "sampled" else "exact road in updfcn"
    return Run(method=f"python-control {method} ({what})", t=grid, zs=out[0], u=out[1], wall_s=times, rtol=rtol)


# ----------------------------------------------------------------------------
# JAX: qcar_jax and diffrax
# ----------------------------------------------------------------------------
def _road_batch(batch: int):
    """``batch`` paper roads (scale 1 first, then 0.9..1.1) as one vmappable pytree."""
    import jax.numpy as jnp

    import qcar_jax

    scales = jnp.concatenate([jnp.ones(1), jnp.linspace(0.9, 1.1, max(batch - 1, 1))[: batch - 1]])
    return qcar_jax.roads.PaperRoad(scale=scales)


def _aot(fn, *args) -> tuple[Any, float]:
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def run_qcar(scheme: str = "model", T: float = 15.0, *, repeats: int = 3, batch: int = 1) -> Run:
    """:func:`qcar_jax.simulate` with its defaults, jitted (compiled ahead of time, timed apart).

    ``batch > 1``: vmapped over ``batch`` paper roads of scales 0.9 to 1.1 (the
    first the paper road itself, returned); ``wall_s`` is then per batch.
    """
    import jax

    import qcar_jax

    car, poles = qcar_jax.QuarterCar.paper(), qcar_jax.Poles.paper()

    def one(road):
        tr = qcar_jax.simulate(car, poles, road, scheme=scheme, T=T)
        return tr.zs, tr.u, tr.stable

    if batch == 1:
        fn, road = one, qcar_jax.roads.paper()
    else:
        fn, road = jax.vmap(one), _road_batch(batch)
    compiled, compile_s = _aot(fn, road)
    jax.block_until_ready(compiled(road))  # warm-up run (not timed)
    (zs, u, ok), times = _timed(lambda: jax.block_until_ready(compiled(road)), repeats)
    zs, u, ok = np.asarray(zs), np.asarray(u), np.asarray(ok)
    if batch > 1:
        zs, u, ok = zs[0], u[0], ok.all()
    return Run(
        method="qcar_jax" + (f" (vmap, batch {batch})" if batch > 1 else ""),
        t=_grid(T),
        zs=zs,
        u=u,
        wall_s=times,
        compile_s=compile_s,
        steps=len(_grid(T)) - 1,  # fixed steps of 1 ms
        ok=bool(ok),
    )


_DIFFRAX_CACHE: dict[tuple, tuple[Any, float]] = {}
_DIFFRAX_WARM: set[tuple] = set()


def _diffrax_fn(scheme: str, T: float, batch: int, max_steps: int):
    """Compiled ``(rtol, atol, road) -> (ys, steps, rejected, ok)``, cached with its compile time."""
    key = (scheme, float(T), batch, max_steps)
    if key in _DIFFRAX_CACHE:
        return _DIFFRAX_CACHE[key]
    import diffrax
    import jax
    import jax.numpy as jnp

    loop = balanced_loop(scheme)
    A, bn, br = jnp.asarray(loop.A), jnp.asarray(loop.b_nl), jnp.asarray(loop.b_road)
    d = jnp.asarray(loop.d)
    kns, cns = loop.kns, loop.cns
    grid = jnp.asarray(_grid(T))
    knots = [k for k in KNOTS if 0.0 < k < T]

    def vector_field(t, y, road):
        dd, v = d[0] * y[0] - d[2] * y[2], d[1] * y[1] - d[3] * y[3]
        return A @ y + bn * (kns * dd**3 + cns * v * jnp.abs(v)) + br * road.evaluate(t)[0]

    def solve(rtol, atol, road):
        pid = diffrax.PIDController(rtol=rtol, atol=atol, pcoeff=0.3, icoeff=0.3)
        ctrl = diffrax.ClipStepSizeController(pid, jump_ts=knots) if knots else pid
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(vector_field),
            diffrax.Kvaerno5(),
            t0=0.0,
            t1=float(T),
            dt0=None,
            y0=jnp.zeros(loop.N),
            args=road,
            saveat=diffrax.SaveAt(ts=grid),
            stepsize_controller=ctrl,
            max_steps=max_steps,
            throw=False,
        )
        ok = sol.result == diffrax.RESULTS.successful
        return sol.ys, sol.stats["num_steps"], sol.stats["num_rejected_steps"], ok

    road = _paper_road() if batch == 1 else _road_batch(batch)
    fn = solve if batch == 1 else jax.vmap(solve, in_axes=(None, None, 0))
    out = _aot(fn, 1e-6, jnp.ones(loop.N), road)
    _DIFFRAX_CACHE[key] = out
    return out


def _paper_road():
    import qcar_jax

    return qcar_jax.roads.paper()


def run_diffrax(
    rtol: float,
    *,
    scheme: str = "model",
    T: float = 15.0,
    batch: int = 1,
    repeats: int = 1,
    atol_scale=None,
    max_steps: int = 1 << 20,
) -> Run:
    """diffrax ``Kvaerno5`` + PID controller (pcoeff 0.3, icoeff 0.3), stepping onto the knots; jitted.

    ``rtol`` and ``atol`` are traced: one compilation serves every tolerance
    (``compile_s`` is the time of that one, reported on every run). ``batch > 1``:
    vmapped over paper roads of scales 0.9 to 1.1 (the first the paper road);
    ``wall_s`` is then per batch. Fails softly (``ok`` False) past ``max_steps``.
    """
    import jax
    import jax.numpy as jnp

    key = (scheme, float(T), batch, max_steps)
    compiled, compile_s = _diffrax_fn(scheme, T, batch, max_steps)
    atol = jnp.asarray(_atol(scheme, T, rtol, atol_scale))
    road = _paper_road() if batch == 1 else _road_batch(batch)
    if key not in _DIFFRAX_WARM:  # the executable's first call (not timed)
        jax.block_until_ready(compiled(jnp.float64(rtol), atol, road))
        _DIFFRAX_WARM.add(key)
    (ys, steps, rejected, ok), times = _timed(
        lambda: jax.block_until_ready(compiled(jnp.float64(rtol), atol, road)), repeats
    )
    ys, steps, rejected, ok = np.asarray(ys), np.asarray(steps), np.asarray(rejected), np.asarray(ok)
    if batch > 1:
        ys, steps, rejected, ok = ys[0], steps.max(), rejected.max(), ok.all()
    o = balanced_loop(scheme).outputs(ys.T)
    return Run(
        method="diffrax Kvaerno5" + (f" (vmap, batch {batch})" if batch > 1 else ""),
        t=_grid(T),
        zs=o["zs"],
        u=o["u"],
        wall_s=times,
        rtol=rtol,
        compile_s=compile_s,
        steps=int(steps),
        rejected=int(rejected),
        ok=bool(ok),
        note="" if ok else f"did not finish within max_steps = {max_steps}",
    )


# ----------------------------------------------------------------------------
# Accuracy matching
# ----------------------------------------------------------------------------
def errors(run: Run, ref: Run, t_skip: float = T_SKIP) -> tuple[float, float]:
    """(err_u, err_zs): max over t >= t_skip of |x - x_ref| / max|x_ref| (inf if the run has NaNs)."""
    late = ref.t >= t_skip - 1e-12
    out = []
    for name in ("u", "zs"):
        a, b = np.asarray(getattr(run, name))[late], np.asarray(getattr(ref, name))[late]
        if a.shape != b.shape or not np.all(np.isfinite(a)):
            out.append(math.inf)
            continue
        out.append(float(np.max(np.abs(a - b)) / np.max(np.abs(b))))
    return out[0], out[1]


def match_tolerance(
    runner: Callable[[float], Run],
    ref: Run,
    ladder: Sequence[float] = LADDER,
    target: float = TARGET,
    budget_s: float = BUDGET_S,
    plateau: bool = True,
    confirm: bool = True,
) -> dict[str, Any]:
    """The loosest rtol of ``ladder`` (walked loose to tight) at which ``runner(rtol)`` is within ``target``.

    Both errors of :func:`errors` must be <= ``target``; with ``confirm`` the
    next tighter rung must meet it too (a loose run can land inside the target
    by luck, e.g. when it smooths over what a converged run resolves; a pass
    on the tightest rung is taken unconfirmed). Returns dict: rtol (None if
    none met it), err_u, err_zs (at that rtol, or at the last one tried), met,
    run (the matching :class:`Run`, or the last), tried (list of (rtol, err_u,
    err_zs, wall_s), every run made), note. A failing or diverging run counts
    as not met; a run longer than ``budget_s`` stops the climb (tighter ones
    would take longer still), and so does (``plateau``) an error that a
    100 times tighter rtol did not even halve.
    """
    rungs = sorted(ladder, reverse=True)
    tried: list[tuple[float, float, float, float]] = []
    last: Run | None = None
    pending: dict[str, Any] | None = None  # a pass awaiting confirmation by the next rung
    notes: list[str] = []
    for i, rtol in enumerate(rungs):
        try:
            run = runner(rtol)
        except RuntimeError as e:  # solver failure: try tighter
            tried.append((rtol, math.inf, math.inf, math.nan))
            notes.append(f"rtol {rtol:g}: {e}")
            pending = None
            continue
        last = run
        eu, ez = errors(run, ref) if run.ok else (math.inf, math.inf)
        tried.append((rtol, eu, ez, run.median_s))
        passed = eu <= target and ez <= target
        if pending is not None:
            if passed:
                return pending | dict(tried=tried, note="; ".join(notes))
            notes.append(f"rtol {pending['rtol']:g} met it but {rtol:g} did not: taken as luck")
            pending = None
        elif passed:
            result = dict(rtol=rtol, err_u=eu, err_zs=ez, met=True, run=run)
            if not confirm:
                return result | dict(tried=tried, note="; ".join(notes))
            if i == len(rungs) - 1:
                notes.append("tightest rung, unconfirmed")
                return result | dict(tried=tried, note="; ".join(notes))
            pending = result
            continue
        if run.median_s > budget_s:
            notes.append(f"stopped: one run at rtol {rtol:g} took {run.median_s:.0f} s > {budget_s:.0f} s")
            break
        worst = [max(eu_, ez_) for _, eu_, ez_, _ in tried]
        older = [k for k, tr in enumerate(tried) if tr[0] >= 100 * rtol * (1 - 1e-9) and math.isfinite(worst[k])]
        if plateau and older and worst[-1] > 0.5 * worst[older[-1]]:
            j = older[-1]
            notes.append(
                f"error plateau: {worst[j]:.2g} -> {worst[-1]:.2g} while rtol went {tried[j][0]:g} -> {rtol:g}"
                " (not a tolerance issue)"
            )
            break
    else:
        notes.append(f"not met down to rtol {min(ladder):g}")
    eu, ez = (tried[-1][1], tried[-1][2]) if tried else (math.nan, math.nan)
    return dict(rtol=None, err_u=eu, err_zs=ez, met=False, run=last, tried=tried, note="; ".join(notes))


# ----------------------------------------------------------------------------
# The comparison
# ----------------------------------------------------------------------------
def _row(scheme: str, run: Run, err: tuple[float, float], T: float, rtol, note: str = "", **extra) -> dict:
    return dict(
        scheme=scheme,
        method=run.method,
        T=T,
        rtol=rtol,
        err_u=err[0],
        err_zs=err[1],
        met=bool(err[0] <= TARGET and err[1] <= TARGET),
        median_s=run.median_s,
        runs=len(run.wall_s),
        compile_s=run.compile_s,
        n_rhs=run.n_rhs,
        n_jac=run.n_jac,
        n_lu=run.n_lu,
        steps=run.steps,
        rejected=run.rejected,
        note=note or run.note,
        **extra,
    )


def _baselines(
    scheme: str, T: float, control_methods: Sequence[str], sampled_control: Sequence[str]
) -> list[tuple[str, Callable[..., Run]]]:
    """(name, runner(rtol, **kw)) of every baseline, in table order."""
    out: list[tuple[str, Callable[..., Run]]] = [
        ("scipy Radau", lambda r, **k: run_scipy("Radau", r, scheme=scheme, T=T, **k)),
        ("scipy LSODA", lambda r, **k: run_scipy("LSODA", r, scheme=scheme, T=T, **k)),
    ]
    for meth in control_methods:
        out.append(
            (
                f"python-control {meth} (exact road in updfcn)",
                lambda r, meth=meth, **k: run_control(r, meth, scheme=scheme, T=T, road="exact", **k),
            )
        )
    for meth in sampled_control:
        out.append(
            (
                f"python-control {meth} (road input every 1 ms)",
                lambda r, meth=meth, **k: run_control(r, meth, scheme=scheme, T=T, road="sampled", **k),
            )
        )
    out.append(("diffrax Kvaerno5", lambda r, **k: run_diffrax(r, scheme=scheme, T=T, **k)))
    return out


def solver_comparison(
    T: float = 15.0,
    schemes: Sequence[str] = ("model", "lumped"),
    repeats: int = 3,
    quick: bool = False,
    batch: int = 8,
    ladder: Sequence[float] | None = None,
    ref_rtol: float | None = None,
    control_methods: Sequence[str] = ("Radau", "LSODA"),
    sampled_control: Sequence[str] = ("LSODA",),
    log: Callable[[str], None] | None = None,
) -> list[dict]:
    """qcar_jax vs SciPy Radau / LSODA, python-control and diffrax Kvaerno5 at matched accuracy.

    Per scheme: the tight reference (SciPy Radau at ``ref_rtol``, default
    ``REF_RTOL``), qcar_jax (its error, median time, compile time), then each
    baseline at the loosest ``ladder`` rtol that meets ``TARGET`` on both u
    and zs, timed again there (median of ``repeats``). python-control runs
    with the exact road evaluated in ``updfcn`` (``control_methods``) and
    with the road as its input sampled every 1 ms (``sampled_control``;
    expected to plateau: python-control interpolates the samples linearly).
    ``speedup_vs_qcar`` = baseline median / qcar_jax median. Batch rows
    (``batch`` > 1, vmapped over paper roads of scale 0.9-1.1): per-rollout
    times, the ratio against qcar_jax's batched per-rollout time.
    ``quick``: T = 2 s, a 5-point ladder (decades), reference rtol 1e-8,
    repeats = 1, no batch rows, python-control with Radau and the exact road only.

    Progress goes to ``log`` (default: stderr). Returns JSON-able rows (dicts
    of str / float / int / bool / None / lists).
    """
    if quick:
        T, repeats, batch = min(T, 2.0), 1, 1
        ladder = ladder or QUICK_LADDER
        ref_rtol = ref_rtol or 1e-8
        control_methods, sampled_control = ("Radau",), ()
    ladder = tuple(ladder or LADDER)
    ref_rtol = ref_rtol or REF_RTOL
    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    rows: list[dict] = []
    for scheme in schemes:
        t0 = time.perf_counter()
        ref = reference(scheme, T, ref_rtol)
        say(f"[solvers] {scheme}: reference {ref.median_s:.1f} s ({ref.n_rhs} rhs), {time.perf_counter() - t0:.1f} s")
        qc = run_qcar(scheme, T, repeats=max(repeats, 5))
        base = qc.median_s
        extra = dict(ref_rtol=ref_rtol)
        rows.append(
            _row(scheme, qc, errors(qc, ref), T, None, "fixed step 1 ms (its default)", speedup_vs_qcar=1.0, **extra)
        )
        say(
            f"[solvers] {scheme}: qcar_jax {base * 1e3:.2f} ms, "
            f"errors {rows[-1]['err_u']:.1e} / {rows[-1]['err_zs']:.1e}"
        )
        baselines = _baselines(scheme, T, control_methods, sampled_control)
        matched_diffrax = None
        for name, runner in baselines:
            t1 = time.perf_counter()
            m = match_tolerance(runner, ref, ladder)
            tried = [[r, eu, ez, w] for r, eu, ez, w in m["tried"]]
            if m["met"]:
                run = runner(m["rtol"], repeats=repeats)
                rows.append(
                    _row(
                        scheme,
                        run,
                        errors(run, ref),
                        T,
                        m["rtol"],
                        speedup_vs_qcar=run.median_s / base,
                        ladder=tried,
                        **extra,
                    )
                )
                if name.startswith("diffrax"):
                    matched_diffrax = m["rtol"]
            else:
                run = m["run"] or qc
                rows.append(
                    _row(
                        scheme,
                        run,
                        (m["err_u"], m["err_zs"]),
                        T,
                        None,
                        m["note"],
                        speedup_vs_qcar=None,
                        ladder=tried,
                        last_rtol=tried[-1][0] if tried else None,
                        **extra,
                    )
                )
                rows[-1]["method"] = name
                rows[-1]["met"] = False
            r = rows[-1]
            say(
                f"[solvers] {scheme}: {name}: rtol {r['rtol']}, errors {r['err_u']:.1e} / {r['err_zs']:.1e}, "
                f"{r['median_s']:.3g} s ({time.perf_counter() - t1:.0f} s with the ladder) {r['note']}"
            )
        if batch > 1:
            qb = run_qcar(scheme, T, repeats=repeats, batch=batch)
            per = qb.median_s / batch
            rows.append(
                _row(
                    scheme,
                    qb,
                    errors(qb, ref),
                    T,
                    None,
                    batch=batch,
                    per_rollout_s=per,
                    speedup_vs_qcar=per / base,
                    **extra,
                )
            )
            say(f"[solvers] {scheme}: {qb.method}: {per * 1e3:.2f} ms per rollout")
            if matched_diffrax is not None:
                db = run_diffrax(matched_diffrax, scheme=scheme, T=T, batch=batch, repeats=repeats)
                rows.append(
                    _row(
                        scheme,
                        db,
                        errors(db, ref),
                        T,
                        matched_diffrax,
                        batch=batch,
                        per_rollout_s=db.median_s / batch,
                        speedup_vs_qcar=(db.median_s / batch) / per,
                        **extra,
                    )
                )
                say(f"[solvers] {scheme}: {db.method}: {db.median_s / batch:.3g} s per rollout")
    return rows


def _fmt(x, spec: str, none: str = "-") -> str:
    return none if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def render_solver_table(rows: list[dict]) -> list[str]:
    """Markdown lines: a heading, what was measured, one table row per scheme and method."""
    T = rows[0]["T"] if rows else 15.0
    ref_rtol = rows[0].get("ref_rtol", REF_RTOL) if rows else REF_RTOL
    L = [f"## Solvers at matched accuracy: one {T:g} s paper rollout", ""]
    L += [
        "Table 1 car, paper poles and road, from rest; every solver integrates the loop of `qcar_jax.closed_loop` in",
        f"qcar_jax's balanced error coordinates. Reference: SciPy Radau at rtol {ref_rtol:g} on that system. Errors:",
        f"max over t >= {T_SKIP:g} s of |x - x_ref| / max|x_ref| for x = u and zs on the 1 ms grid. Each baseline",
        f"runs at the loosest rtol of its ladder that puts both errors <= {TARGET:g} (atol_i = rtol x peak |Yb_i| of a",
        "pilot run) and is timed there. SciPy and python-control restart at the road's knots; diffrax steps onto",
        "them. `exact road`: python-control's updfcn evaluates the road at t; `road input`: the road is its input,",
        "sampled every 1 ms and interpolated linearly by python-control. Times: median wall time of one rollout",
        "(batch rows: per rollout, of a vmapped batch); JAX compile time apart. `time / qcar_jax`: the method's",
        "time over qcar_jax's single rollout (diffrax's batch row: over qcar_jax's batched per-rollout time).",
        "",
        "| scheme | method | rtol | err u | err zs | median [s] | compile [s] | rhs evals / steps | time / qcar_jax "
        "| note |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        per = r.get("per_rollout_s")
        t = per if per is not None else r["median_s"]
        if r.get("n_rhs") is not None:
            work = f"{r['n_rhs']}"
        elif r.get("steps") is not None:
            work = f"{r['steps']} steps"
        else:
            work = "-"
        sp = r.get("speedup_vs_qcar")
        if r["rtol"] is not None:
            rtol = f"{r['rtol']:g}"
        elif r["method"].startswith("qcar_jax"):
            rtol = "-"
        else:
            rtol = "none met"
        L.append(
            f"| {r['scheme']} | {r['method']} | {rtol} | {_fmt(r['err_u'], '.1e')} | {_fmt(r['err_zs'], '.1e')} | "
            f"{_fmt(t, '.3g')} | {_fmt(r.get('compile_s'), '.2f')} | {work} | "
            f"{(_fmt(sp, '.3g') + 'x') if sp is not None else '-'} | {r['note']} |"
        )
    return L
