"""Ride-comfort, road-holding, travel and actuator costs of a rollout.

Every cost is a pure, differentiable function of a :class:`~qcar_jax.Trajectory`
(and, for the tyre load, of the plant :class:`~qcar_jax.QuarterCar`). Samples
count only while the rollout is good (``traj.ok``) and from ``t_start`` on
(the observer's initial peaking can be excluded). Averages are sample means
on the uniform save grid.

Conventions:

- tyre load ratio ``r = kt (zr - zu) / ((ms + mu) g)``: the dynamic tyre
  force over the static wheel load, compression positive, so the tyre lifts
  off where ``r < -1`` (the issue's ``kt (zu - zr) / ...`` has the opposite
  sign; RMS and peak of ``|r|`` do not depend on it);
- ISO 2631-1 Wk weighting: band limits (0.4 Hz, 100 Hz, Q = 1/sqrt 2),
  acceleration-velocity transition (12.5 Hz, Q = 0.63) and upward step
  (2.37 Hz / 3.35 Hz, Q = 0.91), as one 8-state linear filter discretised
  exactly at the save spacing for an input linear between samples
  (first-order hold), run from rest at t = 0;
- VDV = (sum a_w^4 dt)^(1/4) of the Wk-weighted acceleration [m/s^1.75].
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .integrators import balance
from .model import QuarterCar, check_range
from .simulate import Trajectory, check_checkpoint, check_unroll

__all__ = [
    "GRAVITY",
    "COST_NAMES",
    "CostLimits",
    "window",
    "wk_response",
    "wk_filter",
    "wk_filter_matrices",
    "tyre_load_ratio",
    "rms_acceleration",
    "wk_rms_acceleration",
    "vdv",
    "rms_tyre_load",
    "peak_tyre_load",
    "lift_off_fraction",
    "rms_travel",
    "peak_travel",
    "rms_force",
    "peak_force",
    "rms_power",
    "all_costs",
    "limit_penalties",
    "soft_peak",
    "CostReducer",
    "rollout_costs",
]

GRAVITY = 9.80665  # [m/s^2]

# name -> unit, description (the order of every table and history column)
COST_NAMES = {
    "rms_acc": ("m/s^2", "RMS body acceleration zs''"),
    "wk_rms_acc": ("m/s^2", "RMS ISO 2631-1 Wk-weighted body acceleration"),
    "vdv": ("m/s^1.75", "vibration dose value of the Wk-weighted acceleration"),
    "rms_tyre": ("-", "RMS dynamic tyre load ratio kt (zr - zu) / ((ms + mu) g)"),
    "peak_tyre": ("-", "peak |dynamic tyre load ratio|"),
    "lift_off": ("-", "fraction of time the tyre would lift off (ratio < -1)"),
    "rms_travel": ("m", "RMS suspension travel zs - zu"),
    "peak_travel": ("m", "peak |zs - zu|"),
    "rms_force": ("N", "RMS actuator force u"),
    "peak_force": ("N", "peak |u|"),
    "rms_power": ("W", "RMS actuator power u (zs' - zu')"),
}


@dataclasses.dataclass(frozen=True)
class CostLimits:
    """Limits the costs are judged against, and the start-up window.

    Attributes:
      t_start: samples before this time are excluded from every cost [s].
      rattle_space: allowed |zs - zu| [m].
      force_limit: allowed |u| [N].
    """

    t_start: float = 0.0
    rattle_space: float = 0.08
    force_limit: float = 3000.0

    def __post_init__(self) -> None:
        check_range("t_start", self.t_start, low=0.0, low_inclusive=True, unit="s")
        check_range("rattle_space", self.rattle_space, low=0.0, unit="m")
        check_range("force_limit", self.force_limit, low=0.0, unit="N")


def window(traj: Trajectory, t_start: float = 0.0) -> jax.Array:
    """Sample weights (1.0 or 0.0): good samples at t >= t_start."""
    return (traj.ok & (traj.t >= t_start - 1e-12)).astype(jnp.float64)


def _mean(x: jax.Array, w: jax.Array) -> jax.Array:
    return jnp.sum(w * x, axis=-1) / jnp.maximum(jnp.sum(w, axis=-1), 1.0)


def _sqrt(x: jax.Array) -> jax.Array:
    """sqrt with a finite (zero) derivative at 0 (RMS of an identically zero force)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _rms(x: jax.Array, w: jax.Array) -> jax.Array:
    return _sqrt(_mean(x**2, w))


def _peak(x: jax.Array, w: jax.Array) -> jax.Array:
    return jnp.max(jnp.where(w > 0, jnp.abs(x), 0.0), axis=-1)


# ---------------------------------------------------------------------------
# ISO 2631-1 Wk weighting


def _wk_sections() -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(numerator, denominator) of the four second-order sections, descending powers of s."""
    w = {k: 2 * math.pi * f for k, f in dict(f1=0.4, f2=100.0, f3=12.5, f4=12.5, f5=2.37, f6=3.35).items()}
    q1 = q2 = 1 / math.sqrt(2)
    q4, q5, q6 = 0.63, 0.91, 0.91
    high = ((1.0, 0.0, 0.0), (1.0, w["f1"] / q1, w["f1"] ** 2))
    low = ((0.0, 0.0, w["f2"] ** 2), (1.0, w["f2"] / q2, w["f2"] ** 2))
    # (1 + s / w3) / (1 + s / (Q4 w4) + s^2 / w4^2)
    trans = ((0.0, w["f4"] ** 2 / w["f3"], w["f4"] ** 2), (1.0, w["f4"] / q4, w["f4"] ** 2))
    # (1 + s / (Q5 w5) + s^2 / w5^2) / (1 + s / (Q6 w6) + s^2 / w6^2) * (w5 / w6)^2
    step = ((1.0, w["f5"] / q5, w["f5"] ** 2), (1.0, w["f6"] / q6, w["f6"] ** 2))
    return [high, low, trans, step]


def wk_response(f: np.ndarray) -> np.ndarray:
    """Complex frequency response of the continuous Wk filter at ``f`` [Hz]."""
    s = 2j * np.pi * np.asarray(f, dtype=float)
    h = np.ones_like(s)
    for num, den in _wk_sections():
        h = h * np.polyval(num, s) / np.polyval(den, s)
    return h


def cascade_sections(sections) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """State space (A, B, C, D) of second-order sections ``(num, den)`` (descending powers, monic
    den) in series, each in controllable form: x' = [[0,1],[-a0,-a1]] x + [0,1] v,
    y = (b0 - b2 a0, b1 - b2 a1) x + b2 v."""
    A = np.zeros((0, 0))
    B = np.zeros((0, 1))
    C = np.zeros((1, 0))
    D = 1.0
    for num, den in sections:
        b2, b1, b0 = num
        _, a1, a0 = den
        As = np.array([[0.0, 1.0], [-a0, -a1]])
        Bs = np.array([[0.0], [1.0]])
        Cs = np.array([[b0 - b2 * a0, b1 - b2 * a1]])
        n = A.shape[0]
        A_new = np.zeros((n + 2, n + 2))
        A_new[:n, :n] = A
        A_new[n:, :n] = Bs @ C
        A_new[n:, n:] = As
        B = np.vstack([B, Bs * D])
        C = np.hstack([b2 * C, Cs])
        D = b2 * D
        A = A_new
    return A, B[:, 0], C[0], float(D)


def _wk_state_space() -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Series connection of the Wk sections (controllable form each): A (8x8), B, C, D."""
    return cascade_sections(_wk_sections())


def _expm(M: np.ndarray) -> np.ndarray:
    """exp(M) by scaling and squaring of a degree-20 Taylor series (small, well-scaled M)."""
    s = max(0, int(np.ceil(np.log2(max(np.linalg.norm(M, 1), 1e-300)))) + 1)
    X = M / 2.0**s
    E = np.eye(M.shape[0])
    term = np.eye(M.shape[0])
    for k in range(1, 21):
        term = term @ X / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


@functools.lru_cache(maxsize=16)
def wk_filter_matrices(dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Exact first-order-hold discretisation of Wk at spacing ``dt``.

    Returns (Phi, g0, g1, C, D): x[k+1] = Phi x[k] + g0 a[k] + g1 (a[k+1] - a[k]),
    a_w[k] = C x[k] + D a[k]. The filter states are scaled by powers of two to
    comparable size before the matrix exponential.
    """
    A, B, C, D = _wk_state_space()
    n = A.shape[0]
    with jax.ensure_compile_time_eval():  # constants, also when first called inside jit
        sc = np.exp2(np.asarray(balance(jnp.asarray(A))))  # x = sc * xs, powers of two: exact
    As, Bs, Cs = A * sc[None, :] / sc[:, None], B / sc, C * sc
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = As * dt
    M[:n, n] = Bs * dt
    M[n, n + 1] = 1.0
    E = _expm(M)
    Phi, g0, g1 = E[:n, :n], E[:n, n], E[:n, n + 1]
    return Phi, g0, g1, Cs, D


def wk_filter(a: jax.Array, dt: float) -> jax.Array:
    """Wk-weighted acceleration of ``a`` (last axis = time, spacing ``dt``), filter at rest at t = 0."""
    Phi, g0, g1, C, D = (jnp.asarray(x) for x in wk_filter_matrices(float(dt)))
    a = jnp.asarray(a, dtype=jnp.float64)
    batch = a.shape[:-1]
    a2 = a.reshape((-1, a.shape[-1]))
    da = jnp.diff(a2, axis=-1)

    def step(x, inp):
        ak, dak = inp
        y = x @ C + D * ak
        x = x @ Phi.T + ak[:, None] * g0[None, :] + dak[:, None] * g1[None, :]
        return x, y

    x0 = jnp.zeros((a2.shape[0], Phi.shape[0]))
    xT, ys = jax.lax.scan(step, x0, (a2[:, :-1].T, da.T))
    y_last = xT @ C + D * a2[:, -1]
    out = jnp.concatenate([ys.T, y_last[:, None]], axis=-1)
    return out.reshape(batch + (a.shape[-1],))


# ---------------------------------------------------------------------------
# The costs


def tyre_load_ratio(traj: Trajectory, car: QuarterCar) -> jax.Array:
    """Dynamic tyre load over static wheel load, compression positive (< -1: lift-off)."""
    static = (jnp.asarray(car.ms) + jnp.asarray(car.mu)) * GRAVITY
    kt = jnp.asarray(car.kt)
    return (kt[..., None] * (traj.zr - traj.zu)) / static[..., None]


def rms_acceleration(traj: Trajectory, t_start: float = 0.0) -> jax.Array:
    return _rms(traj.zs_ddot, window(traj, t_start))


def wk_rms_acceleration(traj: Trajectory, t_start: float = 0.0) -> jax.Array:
    aw = wk_filter(traj.zs_ddot, traj.save_dt)
    return _rms(aw, window(traj, t_start))


def vdv(traj: Trajectory, t_start: float = 0.0) -> jax.Array:
    dt = traj.save_dt
    aw = wk_filter(traj.zs_ddot, dt)
    w = window(traj, t_start)
    s = jnp.sum(w * aw**4, axis=-1) * dt
    pos = s > 0
    return jnp.where(pos, jnp.where(pos, s, 1.0) ** 0.25, 0.0)


def rms_tyre_load(traj: Trajectory, car: QuarterCar, t_start: float = 0.0) -> jax.Array:
    return _rms(tyre_load_ratio(traj, car), window(traj, t_start))


def peak_tyre_load(traj: Trajectory, car: QuarterCar, t_start: float = 0.0) -> jax.Array:
    return _peak(tyre_load_ratio(traj, car), window(traj, t_start))


def lift_off_fraction(traj: Trajectory, car: QuarterCar, t_start: float = 0.0) -> jax.Array:
    """Fraction of the counted samples at which the tyre load ratio is below -1 (no gradient)."""
    return _mean((tyre_load_ratio(traj, car) < -1.0).astype(jnp.float64), window(traj, t_start))


def rms_travel(traj: Trajectory, t_start: float = 0.0) -> jax.Array:
    return _rms(traj.zs - traj.zu, window(traj, t_start))


def peak_travel(traj: Trajectory, t_start: float = 0.0) -> jax.Array:
    return _peak(traj.zs - traj.zu, window(traj, t_start))


def rms_force(traj: Trajectory, t_start: float = 0.0) -> jax.Array:
    return _rms(traj.u, window(traj, t_start))


def peak_force(traj: Trajectory, t_start: float = 0.0) -> jax.Array:
    return _peak(traj.u, window(traj, t_start))


def rms_power(traj: Trajectory, t_start: float = 0.0) -> jax.Array:
    return _rms(traj.u * (traj.zs_dot - traj.zu_dot), window(traj, t_start))


def all_costs(traj: Trajectory, car: QuarterCar, t_start: float = 0.0) -> dict[str, jax.Array]:
    """Every cost of :data:`COST_NAMES`, plus ``stable`` (1.0 / 0.0: the whole rollout good) and
    ``saturated`` (the fraction of the counted time the digital controller's command sat at its
    force limit, ``Trajectory.saturated``; 0 in continuous time). A loop that is unstable but
    held bounded by the saturation is ``stable`` with ``saturated`` near 1: judge it with the
    linearised loop's stability too (:func:`qcar_jax.evaluate.limit_cycle_figures`)."""
    dt = traj.save_dt
    w = window(traj, t_start)
    aw = wk_filter(traj.zs_ddot, dt)
    r = tyre_load_ratio(traj, car)
    travel = traj.zs - traj.zu
    s4 = jnp.sum(w * aw**4, axis=-1) * dt
    pos = s4 > 0
    out = {
        "rms_acc": _rms(traj.zs_ddot, w),
        "wk_rms_acc": _rms(aw, w),
        "vdv": jnp.where(pos, jnp.where(pos, s4, 1.0) ** 0.25, 0.0),
        "rms_tyre": _rms(r, w),
        "peak_tyre": _peak(r, w),
        "lift_off": _mean((r < -1.0).astype(jnp.float64), w),
        "rms_travel": _rms(travel, w),
        "peak_travel": _peak(travel, w),
        "rms_force": _rms(traj.u, w),
        "peak_force": _peak(traj.u, w),
        "rms_power": _rms(traj.u * (traj.zs_dot - traj.zu_dot), w),
        "saturated": _mean(traj.saturated, w) if traj.saturated is not None else jnp.zeros_like(w[..., 0]),
        "stable": traj.ok[..., -1].astype(jnp.float64),
    }
    return out


def soft_peak(x: jax.Array, w: jax.Array, tau: float = 0.01) -> jax.Array:
    """Smooth upper bound of max(x) over the counted samples: tau log sum exp(x / tau).

    Exceeds the true peak by at most tau log(k), k the number of samples
    within a few tau of it (for a smooth peak a handful: ~0.01-0.03 for
    tau = 0.01 on a signal normalised by its limit), and is C-infinity.
    """
    z = jnp.where(w > 0, x / tau, -jnp.inf)
    zmax = jax.lax.stop_gradient(jnp.max(z, axis=-1, keepdims=True))
    zmax = jnp.where(jnp.isfinite(zmax), zmax, 0.0)
    return tau * (jnp.log(jnp.sum(jnp.where(w > 0, jnp.exp(z - zmax), 0.0), axis=-1)) + zmax[..., 0])


def limit_penalties(traj: Trajectory, car: QuarterCar, limits: CostLimits) -> dict[str, jax.Array]:
    """Smooth (C^1) penalties for exceeding the limits: x^2 / (1 + x), x = max(0, soft_peak - 1).

    ``force``: |u| / force_limit; ``rattle``: |zs - zu| / rattle_space;
    ``lift_off``: -ratio (the tyre load ratio below -1). Zero inside the
    limits (a few per cent inside them, see :func:`soft_peak`); a peak 10 %
    over its limit costs about 0.01 times the penalty weight, quadratic near
    the limit and linear far past it (so one extreme scenario cannot swamp
    a batch).
    """
    w = window(traj, limits.t_start)
    r = tyre_load_ratio(traj, car)

    def pen(x):
        e = jnp.maximum(soft_peak(x, w) - 1.0, 0.0)
        return e**2 / (1.0 + e)

    return {
        "force": pen(jnp.abs(traj.u) / limits.force_limit),
        "rattle": pen(jnp.abs(traj.zs - traj.zu) / limits.rattle_space),
        "lift_off": pen(-r),
    }


# ---------------------------------------------------------------------------
# Costs reduced inside the rollout's scan (nothing stored per sample)

_SOFT_TAU = 0.01  # soft_peak's default tau, the one limit_penalties uses


def _lse_init() -> tuple[jax.Array, jax.Array]:
    """A streaming log-sum-exp: (running max m (no gradient; -inf while empty), sum of exp(z - m))."""
    return jnp.array(-jnp.inf), jnp.array(0.0)


def _lse_update(state, z, on, zmax=None):
    """Add the samples ``z`` (a scalar, or a chunk's) where ``on``: the same value (and, m carrying no
    gradient, the same derivative) as :func:`soft_peak`'s ``log sum exp(z - zmax) + zmax`` over the
    samples added. ``zmax``: their maximum where ``on`` (-inf if none is), if the caller has it."""
    m, s = state
    if zmax is None:
        zmax = jnp.max(jnp.where(on, z, -jnp.inf))
    m_new = jax.lax.stop_gradient(jnp.maximum(m, zmax))
    M = jnp.where(jnp.isfinite(m), m, 0.0)
    M_new = jnp.where(jnp.isfinite(m_new), m_new, 0.0)
    scale = jnp.where(jnp.isfinite(m), jnp.exp(M - M_new), 1.0)  # <= 1; 1 while empty (s = 0)
    terms = jnp.where(on, jnp.exp(jnp.where(on, z, M_new) - M_new), 0.0)
    return m_new, s * scale + jnp.sum(terms)


def _lse_value(state) -> jax.Array:
    m, s = state
    return jnp.log(s) + jnp.where(jnp.isfinite(m), m, 0.0)


def _wk_block(c: int, most: int = 64) -> int:
    """The Wk filter's block length for a chunk of ``c`` samples: the largest divisor of ``c`` up
    to ``most`` (``c`` itself if that is below 8: one block, its products c^2 per chunk)."""
    b = max(d for d in range(1, min(c, most) + 1) if c % d == 0)
    return b if b >= 8 or c <= most else c


@functools.lru_cache(maxsize=16)
def _wk_chunk_matrices(dt: float, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The Wk filter (:func:`wk_filter_matrices`) over a block of ``b`` samples as products.

    With the state x_0 after the sample before the block, its acceleration a_0 and the block's
    a_1..a_b (``a_ext`` = [a_0, ..., a_b]): the block's outputs a_w[i] = Mx[i - 1] @ x_0 +
    L[i - 1] @ a_ext (i = 1..b) and the state after it x_b = Pb @ x_0 + K @ a_ext, from
    x_i = Phi x_(i-1) + (g0 - g1) a_(i-1) + g1 a_i and a_w[i] = C x_i + D a_i (the FOH step).
    """
    Phi, g0, g1, C, D = wk_filter_matrices(dt)
    n = Phi.shape[0]
    powers = [np.eye(n)]
    for _ in range(b):
        powers.append(Phi @ powers[-1])
    e0, e1 = g0 - g1, g1
    Mx = np.stack([C @ powers[i] for i in range(1, b + 1)])
    h0 = np.array([C @ powers[m] @ e0 for m in range(b)])
    h1 = np.array([C @ powers[m] @ e1 for m in range(b)])
    L = np.zeros((b, b + 1))
    K = np.zeros((n, b + 1))
    for i in range(1, b + 1):
        for k in range(1, i + 1):
            L[i - 1, k - 1] += h0[i - k]
            L[i - 1, k] += h1[i - k]
        L[i - 1, i] += D
    for k in range(1, b + 1):
        K[:, k - 1] += powers[b - k] @ e0
        K[:, k] += powers[b - k] @ e1
    return powers[b], Mx, L, K


def _penalty(soft: jax.Array) -> jax.Array:
    e = jnp.maximum(soft - 1.0, 0.0)
    return e**2 / (1.0 + e)


@dataclasses.dataclass(frozen=True)
class CostReducer:
    """The reducer (:class:`qcar_jax.rollout.Reducer`) of :func:`rollout_costs`.

    Its state: the sample index, the Wk filter's 8 states and the previous
    acceleration (the FOH step of :func:`wk_filter_matrices`, as :func:`wk_filter`),
    per window (``t_start``; and the penalties' ``limits.t_start`` if it differs) the
    count of counted samples, running sums of squares (and a_w^4, lift-offs), running
    peaks, and streaming log-sum-exps for :func:`soft_peak`. Static settings only
    (hashable): the car's values arrive as the (traced) ``car`` argument.
    """

    save_dt: float
    t_start: float = 0.0
    limits: CostLimits | None = None

    def _signals(self, car, out):
        p = out["plant"]  # the signals by name: scalars for one sample, (c,) for a chunk
        zs, zs_d, zu, zu_d, zr, u, acc = (p[k] for k in ("zs", "zs_dot", "zu", "zu_dot", "zr", "u", "zs_ddot"))
        static = (jnp.asarray(car.ms) + jnp.asarray(car.mu)) * GRAVITY
        r = (jnp.asarray(car.kt) * (zr - zu)) / static
        sat = out.get("saturated", jnp.zeros_like(acc))
        return dict(acc=acc, r=r, travel=zs - zu, u=u, power=u * (zs_d - zu_d), sat=sat, ok=out["ok"])

    def _windows(self) -> tuple[float, ...]:
        if self.limits is None or self.limits.t_start == self.t_start:
            return (self.t_start,)
        return (self.t_start, self.limits.t_start)

    def _fold(self, car, state, out, aw, js):
        """Add the samples ``js`` (one index, or a chunk's indices with ``out`` and ``aw`` along them)."""
        x = self._signals(car, out)
        t = js.astype(jnp.float64) * self.save_dt
        ws = [(x["ok"] & (t >= ts - 1e-12)).astype(jnp.float64) for ts in self._windows()]
        w = ws[0]
        s = dict(state["sums"])
        n_w = jnp.sum(w)
        s["n"] = s["n"] + n_w
        for name, v in (
            ("acc", x["acc"] ** 2),
            ("aw", aw**2),
            ("aw4", aw**4),
            ("r", x["r"] ** 2),
            ("lift", (x["r"] < -1.0).astype(jnp.float64)),
            ("travel", x["travel"] ** 2),
            ("u", x["u"] ** 2),
            ("power", x["power"] ** 2),
            ("sat", x["sat"]),
        ):
            s[name] = s[name] + jnp.sum(w * v)
        peak = {k: jnp.max(jnp.where(w > 0, jnp.abs(x[k]), 0.0)) for k in ("r", "travel", "u")}  # these samples'
        pk = {k: jnp.maximum(state["peaks"][k], peak[k]) for k in peak}
        new = dict(state, sums=s, peaks=pk, ok=jnp.reshape(x["ok"], (-1,))[-1])
        if self.limits is not None:
            lim = self.limits
            on = ws[-1] > 0
            zs = {
                "force": jnp.abs(x["u"]) / lim.force_limit,
                "rattle": jnp.abs(x["travel"]) / lim.rattle_space,
                "lift_off": -x["r"],
            }
            zmax = dict.fromkeys(zs)
            if len(self._windows()) == 1:
                # The penalties count the costs' samples: the soft peaks' shifts are the peaks' maxima
                # (one pass fewer over the samples each). Dividing by positive constants is monotone, so
                # max(|u|) / c / tau is max(|u| / c / tau) bit for bit.
                none_on = jnp.where(n_w > 0, 0.0, -jnp.inf)
                zmax["force"] = peak["u"] / lim.force_limit / _SOFT_TAU + none_on
                zmax["rattle"] = peak["travel"] / lim.rattle_space / _SOFT_TAU + none_on
            new["soft"] = {k: _lse_update(state["soft"][k], zs[k] / _SOFT_TAU, on, zmax[k]) for k in zs}
        return new

    def init(self, car, out0):
        _, _, C, D = (jnp.asarray(v) for v in wk_filter_matrices(float(self.save_dt))[1:])
        a0 = out0["plant"]["zs_ddot"]
        zero = jnp.array(0.0)
        state = dict(
            j=jnp.array(0, dtype=jnp.int32),
            x=jnp.zeros(C.shape[0]),
            a=a0,
            sums={k: zero for k in ("n", "acc", "aw", "aw4", "r", "lift", "travel", "u", "power", "sat")},
            peaks={k: zero for k in ("r", "travel", "u")},
            ok=out0["ok"],
        )
        if self.limits is not None:
            state["soft"] = {k: _lse_init() for k in ("force", "rattle", "lift_off")}
        aw0 = jnp.zeros(C.shape[0]) @ C + D * a0
        return self._fold(car, state, out0, aw0, state["j"])

    def update(self, car, state, out):
        Phi, g0, g1, C, D = (jnp.asarray(v) for v in wk_filter_matrices(float(self.save_dt)))
        a = out["plant"]["zs_ddot"]
        a_prev = state["a"]
        x = state["x"] @ Phi.T + a_prev * g0 + (a - a_prev) * g1
        aw = x @ C + D * a
        j = state["j"] + 1
        return self._fold(car, dict(state, j=j, x=x, a=a), out, aw, j)

    def update_chunk(self, car, state, outs):
        """:meth:`update` for ``c`` consecutive samples at once, vectorised over the chunk: the Wk
        filter as block products (:func:`_wk_chunk_matrices`, blocks of <= 64 samples), the sums,
        peaks and soft peaks as reductions over the chunk (the same values up to rounding)."""
        a = outs["plant"]["zs_ddot"]
        c = a.shape[0]
        b = _wk_block(c)
        Pb, Mx, L, K = (jnp.asarray(v) for v in _wk_chunk_matrices(float(self.save_dt), b))

        def block(carry, a_blk):
            xw, a_prev = carry
            a_ext = jnp.concatenate([a_prev[None], a_blk])
            return (Pb @ xw + K @ a_ext, a_blk[-1]), Mx @ xw + L @ a_ext

        (xw, _), aw = jax.lax.scan(block, (state["x"], state["a"]), a.reshape(c // b, b))
        aw = aw.reshape(c)
        js = state["j"] + 1 + jnp.arange(c)
        return self._fold(car, dict(state, j=state["j"] + c, x=xw, a=a[-1]), outs, aw, js)

    def finish(self, car, state):
        s, pk = state["sums"], state["peaks"]
        n = jnp.maximum(s["n"], 1.0)

        def rms(k):
            return _sqrt(s[k] / n)

        s4 = s["aw4"] * self.save_dt
        pos = s4 > 0
        out = {
            "rms_acc": rms("acc"),
            "wk_rms_acc": rms("aw"),
            "vdv": jnp.where(pos, jnp.where(pos, s4, 1.0) ** 0.25, 0.0),
            "rms_tyre": rms("r"),
            "peak_tyre": pk["r"],
            "lift_off": s["lift"] / n,
            "rms_travel": rms("travel"),
            "peak_travel": pk["travel"],
            "rms_force": rms("u"),
            "peak_force": pk["u"],
            "rms_power": rms("power"),
            "saturated": s["sat"] / n,
            "stable": state["ok"].astype(jnp.float64),
        }
        if self.limits is not None:
            out["penalties"] = {k: _penalty(_SOFT_TAU * _lse_value(v)) for k, v in state["soft"].items()}
        return out


def rollout_costs(
    car: QuarterCar,
    params: Any,
    road: Any,
    *,
    scheme: str | None = None,
    T: float,
    nominal: QuarterCar | None = None,
    t_start: float = 0.0,
    save_dt: float = 1e-3,
    dt: float | None = None,
    m: int = 4,
    digital: Any = None,
    limits: CostLimits | None = None,
    checkpoint: bool = True,
    unroll: int = 1,
) -> dict[str, jax.Array]:
    """:func:`all_costs` of ``simulate(car, params, road, ...)``, reduced inside the rollout's scan.

    Same arguments and validation as :func:`qcar_jax.simulate` (``params`` a controller
    object, or a scheme's parameters with ``scheme``), plus ``t_start`` (as in
    :func:`all_costs`). Nothing is stored per sample: the Wk filter runs as extra
    states of the scan at the save spacing (the same FOH step as :func:`wk_filter`), the
    sums, peaks and counts are running accumulators, masked by ``ok`` and
    ``t >= t_start`` as :func:`window` does. With ``limits`` the result also holds
    ``"penalties"``, what :func:`limit_penalties` returns (its soft peaks as streaming
    log-sum-exps; the penalties' window starts at ``limits.t_start``).
    ``checkpoint`` (static): chunked checkpointing of the scan for reverse mode; ``unroll``
    (static): ``lax.scan`` unrolling, as in :func:`qcar_jax.simulate`.
    """
    from .inputs import check_inputs

    check_range("t_start", t_start, low=0.0, low_inclusive=True, unit="s")
    if limits is not None and not isinstance(limits, CostLimits):
        raise ValueError(f"limits must be a qcar_jax.costs.CostLimits or None, got {type(limits).__name__}")
    ctrl, nominal, steps = check_inputs(car, params, road, scheme, T, nominal, save_dt, dt, m, digital)
    check_checkpoint(checkpoint)
    kw = dict(checkpoint=bool(checkpoint), unroll=check_unroll(unroll))
    if digital is not None:
        from .digital import rollout_digital

        n_save, k, n_sub, h = steps
        red = CostReducer(save_dt=k * (n_sub * h), t_start=float(t_start), limits=limits)
        kw |= dict(n_save=n_save, k=k, n_sub=n_sub, h=h, reducer=red)
        return rollout_digital(car, nominal, ctrl, road, digital, **kw)
    n_save, n_sub, h = steps
    red = CostReducer(save_dt=n_sub * h, t_start=float(t_start), limits=limits)
    return _rollout_costs(car, nominal, ctrl, road, n_save=n_save, n_sub=n_sub, h=h, reducer=red, **kw)


@functools.partial(jax.jit, static_argnames=("n_save", "n_sub", "h", "reducer", "checkpoint", "unroll"))
def _rollout_costs(car, nominal, ctrl, road, *, n_save, n_sub, h, reducer, checkpoint=True, unroll=1):
    from .rollout import rollout

    kw = dict(reducer=reducer, checkpoint=checkpoint, unroll=unroll)
    return rollout(car, nominal, ctrl, road, n_save=n_save, n_sub=n_sub, h=h, **kw)
