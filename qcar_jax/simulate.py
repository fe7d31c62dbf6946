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
from .closed_loop import N_PLANT, ClosedLoop, check_scheme, closed_loop
from .gains import n_disturbance_states
from .integrators import ROAD_NODES, balance, etd_weights, step_matrix
from .model import Poles, QuarterCar, check_range
from .roads import on_grid

__all__ = ["Trajectory", "simulate", "BOUNDS"]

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

    @property
    def stable(self) -> jax.Array:
        """True if the whole rollout stayed finite and in bounds."""
        return self.ok[..., -1]


def _steps(T: float, save_dt: float, dt: float | None) -> tuple[int, int, float]:
    check_range("T", T, low=0.0, unit="s")
    check_range("save_dt", save_dt, low=0.0, high=float(T), unit="s")
    n_save = int(round(T / save_dt))
    if abs(n_save * save_dt - T) > 1e-9 * T:
        raise ValueError(f"T = {T:g} s must be a whole multiple of save_dt = {save_dt:g} s")
    if dt is None:
        dt = save_dt
    check_range("dt", dt, low=0.0, high=float(save_dt), unit="s")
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
) -> Trajectory:
    """Roll out the closed loop from rest.

    Args:
      car: the plant.
      poles: controller and observer poles.
      road: any road of :mod:`qcar_jax.roads` (``evaluate``, ``duration``).
      scheme: ``"model"`` (controller (7), observer (14)), ``"lumped"``
        (controller (20), observer (23)) or ``"passive"`` (u = 0; the
        model-based observer still runs, open loop, for its estimates).
      T: horizon [s], a whole multiple of ``save_dt``.
      nominal: the car the controller and observer assume (default ``car``),
        including the ms and mu that form y = ms zs + mu zu.
      save_dt: output spacing [s].
      dt: integration step [s], dividing ``save_dt`` (default ``save_dt``).
      m: design polynomial (s + po)(s^2 + 2 zo wo s + wo^2)^m; m = 4 gives the
        chapter's 9-state observer (Taylor degree 2 m - 4).

    Returns:
      :class:`Trajectory` on t = 0, save_dt, ..., T.
    """
    require_x64()
    check_scheme(scheme)
    n_disturbance_states(m)
    if not isinstance(car, QuarterCar):
        raise ValueError(f"car must be a qcar_jax.QuarterCar, got {type(car).__name__}")
    if not isinstance(poles, Poles):
        raise ValueError(f"poles must be a qcar_jax.Poles, got {type(poles).__name__}")
    nominal = car if nominal is None else nominal
    if not isinstance(nominal, QuarterCar):
        raise ValueError(f"nominal must be a qcar_jax.QuarterCar, got {type(nominal).__name__}")
    if not hasattr(road, "evaluate"):
        raise ValueError(f"road must be a qcar_jax.roads road, got {type(road).__name__}")
    n_save, n_sub, h = _steps(T, save_dt, dt)
    duration = getattr(road, "duration", math.inf)
    if duration < T * (1 - 1e-12):
        raise ValueError(f"road: defined up to t = {duration:g} s, shorter than the horizon T = {T:g} s")
    return _simulate(car, nominal, poles, road, scheme=scheme, n_save=n_save, n_sub=n_sub, h=h, m=m)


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

    sm = step_matrix(w, d)

    def nl(dd, dv):
        # Clipped far outside BOUNDS so a diverging rollout cannot overflow (and
        # poison gradients) before it is frozen.
        dd = jnp.clip(dd, -10.0, 10.0)
        dv = jnp.clip(dv, -1e3, 1e3)
        return cl.kns * dd**3 + cl.cns * dv * jnp.abs(dv)

    def step(carry, zr4):
        Xb, hist, ok = carry
        o = sm.G @ jnp.concatenate([Xb, zr4, hist])
        Xc = o[:N] + sm.g_new * nl(o[N], o[N + 1])
        zs, zs_d, zu, zu_d = d[0] * Xc[0], d[1] * Xc[1], d[2] * Xc[2], d[3] * Xc[3]
        good = (
            ok
            & jnp.isfinite(jnp.sum(Xc))
            & (jnp.abs(zs - zu) <= BOUNDS["suspension travel |zs - zu| [m]"])
            & (jnp.abs(zu - zr4[-1]) <= BOUNDS["tyre deflection |zu - zr| [m]"])
            & (jnp.abs(zs) <= BOUNDS["body displacement |zs| [m]"])
            & (jnp.maximum(jnp.abs(zs_d), jnp.abs(zu_d)) <= BOUNDS["velocities |zs'|, |zu'| [m/s]"])
        )
        new_hist = jnp.concatenate([hist[1:], nl(zs - zu, zs_d - zu_d)[None]])
        return (jnp.where(good, Xc, Xb), jnp.where(good, new_hist, hist), good), None

    # Outputs are formed inside the scan, one sample at a time: JAX's scan DCE
    # then drops every signal the caller does not use (a cost needs a few),
    # and no (n, N) state history is materialised.
    TiD = Ti * d[None, :]  # X = TiD @ Xb
    zr_save = on_grid(road, n_sub * h, n_save + 1)
    zr_save = jnp.stack([v[:, 0] for v in zr_save], axis=1)  # (n_save + 1, 3)

    def outputs(Xb, zr3, ok):
        X = TiD @ Xb
        out = _outputs(cl, scheme, X[None], zr3[0:1], zr3[1:2], zr3[2:3])
        return {k: v[0] for k, v in out.items()} | {"ok": ok}

    X0 = jnp.zeros(N)
    carry0 = (X0, jnp.zeros(len(ROAD_NODES)), jnp.array(True))
    if n_sub == 1:

        def save_step(carry, xs):
            zr4, zr3 = xs
            carry, _ = step(carry, zr4)
            return carry, outputs(carry[0], zr3, carry[2])

        _, outs = jax.lax.scan(save_step, carry0, (zr_nodes[:, 0], zr_save[1:]))
    else:

        def save_step(carry, xs):
            zr_sub, zr3 = xs
            carry, _ = jax.lax.scan(step, carry, zr_sub)
            return carry, outputs(carry[0], zr3, carry[2])

        _, outs = jax.lax.scan(save_step, carry0, (zr_nodes, zr_save[1:]))
    first = outputs(X0, zr_save[0], jnp.array(True))
    outs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, outs)
    t = jnp.arange(n_save + 1) * (n_sub * h)
    return Trajectory(t=t, zr=zr_save[:, 0], zr_dot=zr_save[:, 1], **outs)


def _outputs(cl: ClosedLoop, scheme: str, X, zr, zr_d, zr_dd) -> dict[str, jax.Array]:
    """Signals from the saved states ``X`` (n, N) and the road (n,).

    Time derivatives of the state along the trajectory, from X' = G(X, t):
    X1 = X', X2 = X'' and the velocity rows of X''' (for y''''), with the
    nonlinearity's derivatives written out (nl = kns d^3 + cns v |v|).
    """
    A_T = cl.A.T
    d0 = X[:, 0] - X[:, 2]
    v0 = X[:, 1] - X[:, 3]
    nl0 = cl.kns * d0**3 + cl.cns * v0 * jnp.abs(v0)
    X1 = X @ A_T + nl0[:, None] * cl.b_nl[None, :] + zr[:, None] * cl.b_road[None, :]
    d1 = X1[:, 0] - X1[:, 2]
    v1 = X1[:, 1] - X1[:, 3]
    nl1 = 3 * cl.kns * d0**2 * d1 + 2 * cl.cns * jnp.abs(v0) * v1
    X2 = X1 @ A_T + nl1[:, None] * cl.b_nl[None, :] + zr_d[:, None] * cl.b_road[None, :]
    d2 = X2[:, 0] - X2[:, 2]
    v2 = X2[:, 1] - X2[:, 3]
    nl2 = 6 * cl.kns * d0 * d1**2 + 3 * cl.kns * d0**2 * d2 + 2 * cl.cns * (jnp.sign(v0) * v1**2 + jnp.abs(v0) * v2)
    vel = jnp.array([1, 3])
    X3v = X2 @ A_T[:, vel] + nl2[:, None] * cl.b_nl[vel][None, :] + zr_dd[:, None] * cl.b_road[vel][None, :]
    ms_n, mu_n = cl.c_y[0], cl.c_y[2]
    y = jnp.stack(
        [
            ms_n * X[:, 0] + mu_n * X[:, 2],
            ms_n * X[:, 1] + mu_n * X[:, 3],
            ms_n * X1[:, 1] + mu_n * X1[:, 3],
            ms_n * X2[:, 1] + mu_n * X2[:, 3],
        ],
        axis=1,
    )
    y4 = ms_n * X3v[:, 0] + mu_n * X3v[:, 1]
    u = X @ cl.F
    # The observer's own input: "passive" feeds it u = 0 (which F already is).
    if scheme == "lumped":
        disturbance = y4 - cl.b_nom * u
    else:
        disturbance = y4 + y @ cl.a_nom - cl.b_nom * u
    o = N_PLANT
    return dict(
        zs=X[:, 0],
        zs_dot=X[:, 1],
        zu=X[:, 2],
        zu_dot=X[:, 3],
        u=u,
        zs_ddot=X1[:, 1],
        zu_ddot=X1[:, 3],
        disturbance=disturbance,
        disturbance_hat=X[:, o + 4],
        flat=y,
        flat_hat=X[:, o : o + 4],
    )
