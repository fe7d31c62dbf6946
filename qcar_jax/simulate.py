"""The closed-loop rollout: one jit-compiled ``lax.scan``, the public entry point.

``simulate`` validates its (concrete) arguments eagerly, then calls one
jitted function. Batching is the caller's ``jax.vmap``; gradients are the
caller's ``jax.grad``; a diverging rollout is frozen at its last good state
and flagged (``Trajectory.ok``), so it stays cheap and finite in a batch.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from ._x64 import require_x64
from .baselines import BASELINES, check_baseline
from .closed_loop import N_PLANT, ClosedLoop, check_scheme, closed_loop
from .extended import Extended, check_extended
from .gains import n_disturbance_states
from .integrators import ROAD_NODES, balance, etd_weights, step_matrix
from .model import Poles, QuarterCar, check_range
from .roads import on_grid

__all__ = ["Trajectory", "simulate", "BOUNDS"]

# Most integration steps of one rollout (sample indices are int32).
MAX_STEPS = 2**31 - 1

# A rollout is flagged (ok = False) and frozen once a state leaves these bounds.
BOUNDS = {
    "suspension travel |zs - zu| [m]": 1.0,
    "tyre deflection |zu - zr| [m]": 1.0,
    "body displacement |zs| [m]": 10.0,
    "velocities |zs'|, |zu'| [m/s]": 100.0,
}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A rollout on the save grid t = 0, save_dt, ..., T (shape (n,) unless noted).

    After a failure (``ok`` False from some sample on) the state is frozen at
    the last good sample: values stay finite, use ``ok`` to mask them.

    Baselines (:mod:`qcar_jax.baselines`) have no disturbance observer:
    ``disturbance_hat`` and ``flat_hat`` are zeros for them, while
    ``disturbance`` and ``flat`` are the plant's true xi and y..y''' (y =
    ms_nom zs + mu_nom zu), as for the passive car. ``u`` is the whole
    actuator force, the semi-active clipped force included. Only "lqg" fills
    ``x_hat``.
    """

    t: jax.Array  # time [s]
    zs: jax.Array  # body displacement [m]
    zs_dot: jax.Array  # body velocity [m/s]
    zu: jax.Array  # wheel displacement [m]
    zu_dot: jax.Array  # wheel velocity [m/s]
    zr: jax.Array  # road height [m]
    zr_dot: jax.Array  # road vertical velocity [m/s]
    u: jax.Array  # actuator force [N] (0 for the passive car)
    zs_ddot: jax.Array  # body acceleration [m/s^2]
    zu_ddot: jax.Array  # wheel acceleration [m/s^2]
    disturbance: jax.Array  # true xi ("model", "passive") or lumped term ("lumped") [m kg/s^4]
    disturbance_hat: jax.Array  # its estimate, the observer's xi1
    flat: jax.Array  # (n, 4): y, y', y'', y''' of the measured flat output y = ms_nom zs + mu_nom zu
    flat_hat: jax.Array  # (n, 4): the observer's eta1..eta4
    ok: jax.Array  # bool: True while every state is finite and inside BOUNDS
    save_dt: float = dataclasses.field(metadata=dict(static=True))  # spacing of t [s] (static)
    # (n, 5): the "lqg" Kalman filter's estimate of [zs, zs', zu, zu', zr]; None for every other scheme
    x_hat: jax.Array | None = None

    @property
    def stable(self) -> jax.Array:
        """True if the whole rollout stayed finite and in bounds."""
        return self.ok[..., -1]


def _steps(T: float, save_dt: float, dt: float | None) -> tuple[int, int, float]:
    check_range("T", T, low=0.0, unit="s")
    check_range("save_dt", save_dt, low=0.0, high=float(T), unit="s")
    if not T / save_dt <= MAX_STEPS:
        raise ValueError(f"save_dt = {save_dt:g} s: T / save_dt = {T / save_dt:.3g} points; allowed at most 2**31 - 1")
    n_save = int(round(T / save_dt))
    if abs(n_save * save_dt - T) > 1e-9 * T:
        raise ValueError(f"T = {T:g} s must be a whole multiple of save_dt = {save_dt:g} s")
    if dt is None:
        dt = save_dt
    check_range("dt", dt, low=0.0, high=float(save_dt), unit="s")
    if not n_save * (save_dt / dt) <= MAX_STEPS:
        raise ValueError(f"dt = {dt:g} s: T / dt = {n_save * (save_dt / dt):.3g} steps; allowed at most 2**31 - 1")
    n_sub = int(round(save_dt / dt))
    if abs(n_sub * dt - save_dt) > 1e-9 * save_dt:
        raise ValueError(f"dt = {dt:g} s must divide save_dt = {save_dt:g} s")
    return n_save, n_sub, save_dt / n_sub


def simulate(
    car: QuarterCar,
    poles: Poles,
    road: Any,
    *,
    scheme: str,
    T: float,
    nominal: QuarterCar | None = None,
    save_dt: float = 1e-3,
    dt: float | None = None,
    m: int = 4,
    digital: Any = None,
) -> Trajectory:
    """Roll out the closed loop from rest.

    Args:
      car: the plant.
      poles: controller and observer poles (:class:`~qcar_jax.Poles`) for the
        chapter's schemes; for a baseline scheme its parameters instead:
        :class:`~qcar_jax.baselines.Skyhook` ("skyhook", "skyhook_semi"),
        :class:`~qcar_jax.baselines.LQRWeights` ("lqr"),
        :class:`~qcar_jax.baselines.LQG` ("lqg").
      road: any road of :mod:`qcar_jax.roads` (``evaluate``, ``duration``).
      scheme: ``"model"`` (controller (7), observer (14)), ``"lumped"``
        (controller (20), observer (23)), ``"passive"`` (u = 0; the
        model-based observer still runs, open loop, for its estimates), or a
        baseline: ``"skyhook"``, ``"skyhook_semi"``, ``"lqr"``, ``"lqg"``
        (see :mod:`qcar_jax.baselines`).
      T: horizon [s], a whole multiple of ``save_dt``.
      nominal: the car the controller and observer assume (default ``car``),
        including the ms and mu that form y = ms zs + mu zu.
      save_dt: output spacing [s].
      dt: integration step [s], dividing ``save_dt`` (default ``save_dt``).
      m: design polynomial (s + po)(s^2 + 2 zo wo s + wo^2)^m; m = 4 gives the
        chapter's 9-state observer (Taylor degree 2 m - 4).
      digital: ``None`` (the continuous controller) or a
        :class:`~qcar_jax.digital.Digital`: the observer and control law run at
        sample period ``digital.Ts`` (which must divide ``save_dt``), with its
        sensors and actuator; ``dt`` is then the plant's substep (dividing Ts;
        default: Ts split into steps of at most 1 ms). Signals at a saved time
        are right limits (after that sample's command), ``u`` the force applied.

    Returns:
      :class:`Trajectory` on t = 0, save_dt, ..., T.
    """
    nominal, steps = _check_inputs(car, poles, road, scheme, T, nominal, save_dt, dt, m, digital)
    if digital is not None:
        from .digital import simulate_digital

        n_save, k, n_sub, h = steps
        return simulate_digital(
            car, nominal, poles, road, digital, scheme=scheme, n_save=n_save, k=k, n_sub=n_sub, h=h, m=m
        )
    n_save, n_sub, h = steps
    return _simulate(car, nominal, poles, road, scheme=scheme, n_save=n_save, n_sub=n_sub, h=h, m=m)


def _check_inputs(car, poles, road, scheme, T, nominal, save_dt, dt, m, digital):
    """Eager validation of :func:`simulate`'s arguments: ``(nominal, grid)``.

    ``grid`` is ``(n_save, n_sub, h)``, or with ``digital`` ``(n_save, samples
    per save, substeps per sample, substep)``.
    """
    require_x64()
    check_scheme(scheme)
    n_disturbance_states(m)
    if not isinstance(car, QuarterCar):
        raise ValueError(f"car must be a qcar_jax.QuarterCar, got {type(car).__name__}")
    nominal = car if nominal is None else nominal
    if not isinstance(nominal, QuarterCar):
        raise ValueError(f"nominal must be a qcar_jax.QuarterCar, got {type(nominal).__name__}")
    check_params(scheme, poles, nominal, m)
    if not hasattr(road, "evaluate"):
        raise ValueError(f"road must be a qcar_jax.roads road, got {type(road).__name__}")
    if digital is None:
        steps = _steps(T, save_dt, dt)
    else:
        from .digital import Digital, grid

        if not isinstance(digital, Digital):
            raise ValueError(f"digital must be a qcar_jax.digital.Digital or None, got {type(digital).__name__}")
        if isinstance(poles, Extended):
            raise ValueError(
                "digital: the extended structure (qcar_jax.extended.Extended) runs continuous only; use qcar_jax.Poles"
            )
        if scheme in BASELINES:
            raise ValueError(f"digital: scheme = {scheme!r}; allowed with a digital controller: model, lumped, passive")
        if isinstance(digital.Ts, jax.core.Tracer):
            raise ValueError("Digital.Ts: must be concrete in simulate (it sets the sample grid)")
        _steps(T, save_dt, None)
        steps = grid(T, save_dt, float(digital.Ts), dt)
    duration = getattr(road, "duration", math.inf)
    if duration < T * (1 - 1e-12):
        raise ValueError(f"road: defined up to t = {duration:g} s, shorter than the horizon T = {T:g} s")
    return nominal, steps


def check_params(scheme: str, poles: Any, nominal: QuarterCar, m: int = 4) -> None:
    """``ValueError`` unless ``poles`` is what ``scheme`` takes (and, for LQR / LQG, solvable)."""
    if scheme in BASELINES:
        if isinstance(poles, Poles):
            raise ValueError(
                f"scheme = {scheme!r}; allowed: one of model, lumped, passive with qcar_jax.Poles "
                f"(the baseline {scheme!r} takes its own parameters, see qcar_jax.baselines.PARAMS)"
            )
        check_baseline(scheme, poles, nominal)
    elif isinstance(poles, Extended):
        check_extended(poles, scheme, m)
    elif not isinstance(poles, Poles):
        raise ValueError(
            f"poles must be a qcar_jax.Poles or qcar_jax.extended.Extended for scheme {scheme!r}, "
            f"got {type(poles).__name__} (baseline schemes: {', '.join(BASELINES)})"
        )


@partial(jax.jit, static_argnames=("scheme", "n_save", "n_sub", "h", "m"))
def _simulate(car, nominal, poles, road, *, scheme, n_save, n_sub, h, m) -> Trajectory:
    cl = closed_loop(car, nominal, poles, scheme, m)
    N = cl.A.shape[0]
    # Coordinates: Y = Tm X (observer part = estimation error), then Y = d * Yb
    # with d a power-of-two balancing of the loop matrix in Y.
    Tm, Ti = cl.error_coordinates()
    A_y = Tm @ cl.A @ Ti
    d = jnp.exp2(balance(A_y))
    A_bal = A_y * d[None, :] / d[:, None]
    w = etd_weights(A_bal, (Tm @ cl.b_nl) / d, (Tm @ cl.b_road) / d, h)

    n_steps = n_save * n_sub
    zr_nodes = on_grid(road, h, n_steps, ROAD_NODES)[0].reshape(n_save, n_sub, len(ROAD_NODES))

    semi = scheme == "skyhook_semi"
    sm = step_matrix(w, d, velocities=semi)

    def nl(dd, dv, *vel):
        # Clipped far outside BOUNDS so a diverging rollout cannot overflow (and
        # poison gradients) before it is frozen.
        dd = jnp.clip(dd, -10.0, 10.0)
        dv = jnp.clip(dv, -1e3, 1e3)
        spring = cl.kns * dd**3 + cl.cns * dv * jnp.abs(dv)
        if not semi:
            return spring
        # The clipped skyhook force is a force u between the masses: along -b_nl.
        vs, vu = jnp.clip(vel[0], -1e3, 1e3), jnp.clip(vel[1], -1e3, 1e3)
        return spring - semi_active_force(cl.semi, vs, vu)

    n_pred = 4 if semi else 2  # predictor rows: d, d' (and zs', zu')

    def step(carry, zr4):
        Xb, hist, ok = carry
        o = sm.G @ jnp.concatenate([Xb, zr4, hist])
        Xc = o[:N] + sm.g_new * nl(*(o[N + k] for k in range(n_pred)))
        zs, zs_d, zu, zu_d = d[0] * Xc[0], d[1] * Xc[1], d[2] * Xc[2], d[3] * Xc[3]
        good = (
            ok
            & jnp.isfinite(jnp.sum(Xc))
            & (jnp.abs(zs - zu) <= BOUNDS["suspension travel |zs - zu| [m]"])
            & (jnp.abs(zu - zr4[-1]) <= BOUNDS["tyre deflection |zu - zr| [m]"])
            & (jnp.abs(zs) <= BOUNDS["body displacement |zs| [m]"])
            & (jnp.maximum(jnp.abs(zs_d), jnp.abs(zu_d)) <= BOUNDS["velocities |zs'|, |zu'| [m/s]"])
        )
        new_hist = jnp.concatenate([hist[1:], nl(zs - zu, zs_d - zu_d, zs_d, zu_d)[None]])
        return (jnp.where(good, Xc, Xb), jnp.where(good, new_hist, hist), good), None

    # Outputs are formed inside the scan, one sample at a time: JAX's scan DCE
    # then drops every signal the caller does not use (a cost needs a few),
    # and no (n, N) state history is materialised.
    TiD = Ti * d[None, :]  # X = TiD @ Xb
    zr_save = on_grid(road, n_sub * h, n_save + 1)
    zr_save = jnp.stack([v[:, 0] for v in zr_save], axis=1)  # (n_save + 1, 3)

    signals = _output_fn(cl, scheme, TiD)

    def outputs(Xb, zr3, ok):
        return signals(Xb, zr3) | {"ok": ok}

    X0 = jnp.zeros(N)
    carry0 = (X0, jnp.zeros(len(ROAD_NODES)), jnp.array(True))

    def save_step(carry, xs):
        zr_sub, zr3 = xs
        if n_sub == 1:
            carry, _ = step(carry, zr_sub[0])
        else:
            carry, _ = jax.lax.scan(step, carry, zr_sub)
        return carry, outputs(carry[0], zr3, carry[2])

    outs = _checkpointed_scan(save_step, carry0, (zr_nodes, zr_save[1:]), n_save)
    first = outputs(X0, zr_save[0], jnp.array(True))
    outs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, outs)
    t = jnp.arange(n_save + 1) * (n_sub * h)
    plant, est, truth = outs["plant"], outs["estimates"], outs["truth"]
    extra = {"x_hat": outs["x_hat"]} if "x_hat" in outs else {}
    return Trajectory(
        t=t,
        **{name: plant[:, k] for k, name in enumerate(_PLANT_SIGNALS)},
        disturbance=truth[:, 4],
        disturbance_hat=est[:, 4],
        flat=truth[:, :4],
        flat_hat=est[:, :4],
        ok=outs["ok"],
        save_dt=n_sub * h,
        **extra,
    )


def semi_active_force(c: jax.Array, vs: jax.Array, vu: jax.Array) -> jax.Array:
    """The clipped skyhook force [N]: u_d = -c_sky zs' + c_ground zu' where a damper can give
    it (u_d (zs' - zu') < 0: the force opposes the suspension's motion), else exactly 0.

    ``c`` = [c_sky, c_ground] [N s/m]; ``vs``, ``vu`` = zs', zu' [m/s]. With
    c_ground = 0 the force is -c_sky zs' where zs' (zs' - zu') > 0, else 0.
    """
    ud = -c[0] * vs + c[1] * vu
    return jnp.where(ud * (vs - vu) < 0, ud, 0.0)


def _chunk_size(n: int) -> int:
    """The divisor of ``n`` closest to sqrt(n) (1 if n is prime)."""
    divisors = [c for c in range(1, int(math.isqrt(n)) + 1) if n % c == 0]
    root = math.sqrt(n)
    best = min(divisors + [n // c for c in divisors], key=lambda c: abs(c - root))
    return best


# Reverse-mode memory control (read at trace time; experiments/benchmark.py turns
# it off to measure what checkpointing saves).
CHECKPOINT = True


def _checkpointed_scan(f, carry, xs, n: int):
    """``lax.scan(f, carry, xs)`` (outputs only) as a scan over chunks of ~sqrt(n) steps.

    Each chunk is ``jax.checkpoint``-ed: reverse mode stores the carry at the
    chunk boundaries and the residuals of one chunk at a time (recomputed in
    the backward pass), so memory grows like sqrt(n) instead of n, at the
    cost of one extra forward pass. Forward-only use is unaffected.
    """
    c = _chunk_size(n)
    if not CHECKPOINT or c == 1 or c == n:
        return jax.lax.scan(f, carry, xs)[1]

    @jax.checkpoint
    def chunk(carry, xs_chunk):
        return jax.lax.scan(f, carry, xs_chunk)

    xs_c = jax.tree.map(lambda a: a.reshape((n // c, c) + a.shape[1:]), xs)
    _, outs = jax.lax.scan(chunk, carry, xs_c)
    return jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), outs)


_PLANT_SIGNALS = ("zs", "zs_dot", "zu", "zu_dot", "zr", "zr_dot", "u", "zs_ddot", "zu_ddot")


def _output_fn(cl: ClosedLoop, scheme: str, TiD: jax.Array):
    """Signals at one saved state, from its balanced coordinates ``Xb`` and the road.

    Every signal is a linear functional of ``Xb`` plus known scalars, so the
    functionals are folded into small matrices once per rollout and each
    group of signals is its own product: JAX's scan DCE drops the groups the
    caller does not use (a cost typically needs only zs'', zu - zr, zs - zu).
    Time derivatives along the trajectory come from X' = G(X, t):
    X1 = A X + b_nl nl + b_road zr, X2 = A X1 + b_nl nl' + b_road zr',
    X3 = A X2 + b_nl nl'' + b_road zr'' (velocity rows, for y''''), with the
    derivatives of nl = kns d^3 + cns v |v| written out.
    """
    A, bn, br = cl.A, cl.b_nl, cl.b_road
    vel = jnp.array([1, 3])
    A1 = A @ TiD  # X1 = A1 Xb + bn nl0 + br zr
    A2 = A @ A1  # X2 = A2 Xb + (A bn) nl0 + (A br) zr + bn nl1 + br zr'
    rows2 = jnp.array([0, 1, 2, 3])
    H = jnp.concatenate([A2[rows2], (A[vel] @ A2)])  # X2[0..3], X3[1], X3[3]
    Abn, Abr = A @ bn, A @ br
    h_nl0 = jnp.concatenate([Abn[rows2], A[vel] @ Abn])
    h_zr = jnp.concatenate([Abr[rows2], A[vel] @ Abr])
    h_nl1 = jnp.concatenate([bn[rows2], A[vel] @ bn])
    h_zrd = jnp.concatenate([br[rows2], A[vel] @ br])
    h_nl2 = jnp.concatenate([jnp.zeros(4), bn[vel]])
    h_zrdd = jnp.concatenate([jnp.zeros(4), br[vel]])
    G_acc = jnp.concatenate([A1[vel], (cl.F @ TiD)[None]])  # zs'', zu'' (linear part), u
    o = N_PLANT
    baseline = scheme in BASELINES
    semi = scheme == "skyhook_semi"
    if not baseline:
        G_obs = TiD[o : o + 5, :]  # eta1..eta4, xi1
    elif scheme == "lqg":
        G_est = TiD[o : o + 5, :]  # the Kalman filter's [zs, zs', zu, zu', zr]
    ms_n, mu_n = cl.c_y[0], cl.c_y[2]
    dd = jnp.diagonal(TiD)[:N_PLANT]

    def outputs(Xb, zr3):
        zr, zr_d, zr_dd = zr3[0], zr3[1], zr3[2]
        zs, zs_d, zu, zu_d = (dd[i] * Xb[i] for i in range(N_PLANT))
        d0, v0 = zs - zu, zs_d - zu_d
        nl0 = cl.kns * d0**3 + cl.cns * v0 * jnp.abs(v0)
        au = G_acc @ Xb
        u = au[2]
        if baseline:
            u = u + cl.F_road * zr
        if semi:
            # The clipped force is part of the nonlinearity along b_nl (and of u); the
            # derivatives below hold between switches (-c_sky zs'' + c_ground zu'', ...).
            u_semi = semi_active_force(cl.semi, zs_d, zu_d)
            on = (u_semi != 0).astype(u_semi.dtype)
            nl0 = nl0 - u_semi
            u = u + u_semi
        acc = au[:2] + bn[vel] * nl0 + br[vel] * zr
        z = jnp.zeros(5) if baseline else G_obs @ Xb
        # y''' and y'''' (flat, disturbance)
        d1, v1 = zs_d - zu_d, acc[0] - acc[1]
        nl1 = 3 * cl.kns * d0**2 * d1 + 2 * cl.cns * jnp.abs(v0) * v1
        if semi:
            nl1 = nl1 - on * (-cl.semi[0] * acc[0] + cl.semi[1] * acc[1])
        part = H @ Xb + h_nl0 * nl0 + h_zr * zr + h_nl1 * nl1 + h_zrd * zr_d
        d2, v2 = part[0] - part[2], part[1] - part[3]
        nl2 = 6 * cl.kns * d0 * d1**2 + 3 * cl.kns * d0**2 * d2 + 2 * cl.cns * (jnp.sign(v0) * v1**2 + jnp.abs(v0) * v2)
        if semi:
            nl2 = nl2 - on * (-cl.semi[0] * part[1] + cl.semi[1] * part[3])
        X23 = part + h_nl2 * nl2 + h_zrdd * zr_dd
        y = jnp.stack(
            [
                ms_n * zs + mu_n * zu,
                ms_n * zs_d + mu_n * zu_d,
                ms_n * acc[0] + mu_n * acc[1],
                ms_n * X23[1] + mu_n * X23[3],
            ]
        )
        y4 = ms_n * X23[4] + mu_n * X23[5]
        # The observer's own input: "passive" feeds it u = 0 (which F already is).
        # Baselines: the chapter's xi of the plant, as for "passive".
        if scheme == "lumped":
            disturbance = y4 - cl.b_nom * u
        else:
            disturbance = y4 + cl.a_nom @ y - cl.b_nom * u
        # Three packed groups (one store each per step); DCE keeps only the groups used.
        out = dict(
            plant=jnp.stack([zs, zs_d, zu, zu_d, zr, zr_d, u, acc[0], acc[1]]),
            estimates=z,
            truth=jnp.concatenate([y, disturbance[None]]),
        )
        if scheme == "lqg":
            out["x_hat"] = G_est @ Xb
        return out

    return outputs
