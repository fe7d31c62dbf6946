"""The closed loop as a linear system plus one scalar nonlinearity.

State ``X = [zs, zs', zu, zu', z_1..z_n]`` with z the observer state
``[eta1..eta4, xi1..xi_r]`` (n = 2 m + 1). Everything the controller and the
observer do is linear, and so is the plant apart from the cubic spring and
the quadratic damper, which both act along one direction:

    X' = A X + b_nl * nl(X) + b_road * zr(t)
    nl(X) = kns d^3 + cns d' |d'|,    d = zs - zu,  d' = zs' - zu'

with ``b_nl = [0, -1/ms, 0, 1/mu, 0...]`` and ``b_road = [0, 0, 0, kt/mu, 0...]``.
The integrator (see :mod:`qcar_jax.integrators`) treats the stiff linear part
exactly and only the scalar ``nl`` and the road by polynomials in time.

The plant uses ``car``; the controller and observer use ``nominal``,
including the measured flat output y = ms_nom zs + mu_nom zu.

The baseline controllers of :mod:`qcar_jax.baselines` ("skyhook",
"skyhook_semi", "lqr", "lqg") are assembled in the same form, with their
parameter pytree in place of the poles: LQR also feeds the road back
(u = F X + F_road zr, through the tyre deflection), folded into ``b_road``;
the semi-active skyhook's clipped force acts along the suspension like the
plant nonlinearity and is added to it by the integrator (``semi``); LQG's
controller state is the Kalman filter's estimate [zs, zs', zu, zu', zr].
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from .baselines import BASELINES, kalman_gain, kalman_problem, lqr_gain
from .extended import Extended, extended_loop
from .gains import controller_alpha, design_coefficients, n_disturbance_states, observer_gains
from .model import Poles, QuarterCar

__all__ = ["SCHEMES", "CHAPTER_SCHEMES", "ClosedLoop", "closed_loop", "check_scheme"]

CHAPTER_SCHEMES = ("model", "lumped", "passive")
SCHEMES = CHAPTER_SCHEMES + BASELINES
N_PLANT = 4


def check_scheme(scheme: Any) -> str:
    """Return ``scheme`` if it is known, else raise ``ValueError``."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme = {scheme!r}; allowed: one of {', '.join(SCHEMES)}")
    return scheme


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ClosedLoop:
    """Matrices of the closed loop (original, unscaled coordinates)."""

    A: jax.Array  # linear part, (N, N), N = 4 + 2 m + 1
    b_nl: jax.Array  # direction of the plant nonlinearity, (N,)
    b_road: jax.Array  # direction of the road input, (N,)
    F: jax.Array  # control law u = F @ X, (N,) (zero for the passive car)
    kns: jax.Array  # cubic stiffness of the plant [N/m^3]
    cns: jax.Array  # quadratic damping of the plant [N s^2/m^2]
    a_nom: jax.Array  # nominal a_i of eq. (5), (4,)
    b_nom: jax.Array  # nominal b = kt / mu [1/kg]
    c_y: jax.Array  # y = c_y @ X with the nominal masses, (N,)
    S: jax.Array  # (n_obs, 4): linear part of the true observer state, z_true ~ S @ x_plant
    F_road: jax.Array  # u = F @ X + F_road * zr (non-zero for "lqr" only) [N/m]
    semi: jax.Array  # (2,) [c_sky, c_ground] of the clipped skyhook force ("skyhook_semi"; else 0) [N s/m]

    def error_coordinates(self) -> tuple[jax.Array, jax.Array]:
        """``(Tm, Ti)`` with ``Y = Tm @ X = [x; z - S x]`` and ``X = Ti @ Y``.

        In Y the observer part is the estimation error (for the plant's linear
        part and without the road), which is small, and the loop matrix is
        nearly block-triangular: e^{hA} of the balanced loop in X had a norm
        of 5.6e4 for h = 1e-3 (a transient "hump" that costs six digits in
        every matrix exponential), in Y about 1.1. Exact similarity: nothing
        else changes.
        """
        N = self.A.shape[0]
        Tm = jnp.eye(N).at[N_PLANT:, :N_PLANT].set(-self.S)
        Ti = jnp.eye(N).at[N_PLANT:, :N_PLANT].set(self.S)
        return Tm, Ti


def plant_block(car: QuarterCar, N: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(A, b_nl, b_road)`` of size N holding the plant's linear part (rows/columns 0..3).

    x = [zs, zs', zu, zu']: x' = A x + b_nl nl + b_road zr; a controller force u between
    the masses enters along -b_nl. The chapter's loop, the baselines' loops and the
    digital loop's plant all start from this block.
    """
    ms, mu, ks, cs, kt = car.ms, car.mu, car.ks, car.cs, car.kt
    A = jnp.zeros((N, N))
    A = A.at[0, 1].set(1.0)
    A = A.at[1, 0].set(-ks / ms).at[1, 2].set(ks / ms)
    A = A.at[1, 1].set(-cs / ms).at[1, 3].set(cs / ms)
    A = A.at[2, 3].set(1.0)
    A = A.at[3, 0].set(ks / mu).at[3, 2].set(-(ks + kt) / mu)
    A = A.at[3, 1].set(cs / mu).at[3, 3].set(-cs / mu)
    b_nl = jnp.zeros(N).at[1].set(-1.0 / ms).at[3].set(1.0 / mu)
    b_road = jnp.zeros(N).at[3].set(kt / mu)
    return A, b_nl, b_road


def true_observer_state(nominal: QuarterCar, scheme: str, m: int = 4) -> jax.Array:
    """S (n_obs, 4): the linear part of the true observer state, z_true ~ S @ x_plant.

    eta = (y, y', -kt zu, -kt zu') with the nominal model (road left out); xi has no
    part linear in x, except the lumped term eps1 = -a . eta of the "lumped" scheme.
    """
    r = n_disturbance_states(m)
    kt_n = nominal.kt
    S_eta = jnp.zeros((4, N_PLANT))
    S_eta = S_eta.at[0, 0].set(nominal.ms).at[0, 2].set(nominal.mu)
    S_eta = S_eta.at[1, 1].set(nominal.ms).at[1, 3].set(nominal.mu)
    S_eta = S_eta.at[2, 2].set(-kt_n).at[3, 3].set(-kt_n)
    S_xi = jnp.zeros((r, N_PLANT))
    if scheme == "lumped":
        a_nom, _ = nominal.flat_coefficients()
        S_xi = S_xi.at[0].set(-a_nom @ S_eta)
    return jnp.concatenate([S_eta, S_xi])


def closed_loop(car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4) -> ClosedLoop:
    """Assemble the closed loop of ``scheme`` for plant ``car`` and model ``nominal``.

    ``poles`` is a :class:`~qcar_jax.Poles` (or an
    :class:`~qcar_jax.extended.Extended`) for the chapter's schemes and the
    baseline's parameters (:data:`qcar_jax.baselines.PARAMS`) otherwise.
    """
    check_scheme(scheme)
    if scheme in BASELINES:
        return _baseline_loop(car, nominal, poles, scheme)
    if isinstance(poles, Extended):
        return extended_loop(car, nominal, poles, scheme, m)
    r = n_disturbance_states(m)
    n_obs = 4 + r
    N = N_PLANT + n_obs
    ms, mu = car.ms, car.mu

    a_nom, b_nom = nominal.flat_coefficients()
    alpha = controller_alpha(poles.wc, poles.zc)
    c = design_coefficients(poles.wo, poles.zo, poles.po, m)
    model_based = scheme in ("model", "passive")
    K = observer_gains(c, a_nom if model_based else None)

    # Control law on the observer state: u = F_obs @ z.
    if scheme == "passive":
        F_obs = jnp.zeros(n_obs)
    else:
        eta_part = (a_nom - alpha) if scheme == "model" else -alpha
        F_obs = jnp.concatenate([eta_part, jnp.array([-1.0]), jnp.zeros(r - 1)]) / b_nom
    F = jnp.concatenate([jnp.zeros(N_PLANT), F_obs])

    A, b_nl, b_road = plant_block(car, N)
    A = A.at[1, :].add(F / ms)
    A = A.at[3, :].add(-F / mu)

    A, c_y = add_observer(A, F, K, a_nom, b_nom, nominal, n_obs, model_based)

    # True observer state, linear part (nominal model, road left out):
    # eta = (y, y', -kt zu, -kt zu'); xi has no part linear in x; the lumped
    # term eps1 = -a . eta has one.
    S = true_observer_state(nominal, scheme, m)
    return assemble_loop(car, A, b_nl, b_road, F, a_nom, b_nom, c_y, S)


def add_observer(A, F, K, a_nom, b_nom, nominal: QuarterCar, n_obs: int, model_based: bool):
    """Add the GPI observer z' = A_o z + b_nom u e_eta4 + K (y - eta1) (rows N_PLANT..N_PLANT + n_obs)
    to the loop matrix ``A`` under the control law u = F @ X; returns ``(A, c_y)``, y = c_y @ X."""
    N = A.shape[0]
    o = N_PLANT
    idx = jnp.arange(n_obs - 1)
    A = A.at[o + idx, o + idx + 1].add(1.0)  # chain eta1 -> ... -> eta4 -> xi1 -> ... -> xi_r
    if model_based:
        A = A.at[o + 3, o : o + 4].add(-a_nom)
    A = A.at[o + 3, :].add(b_nom * F)
    c_y = jnp.zeros(N).at[0].set(nominal.ms).at[2].set(nominal.mu)
    A = A + jnp.outer(jnp.zeros(N).at[o : o + n_obs].set(K), c_y)
    A = A.at[o : o + n_obs, o].add(-K)
    return A, c_y


def assemble_loop(car: QuarterCar, A, b_nl, b_road, F, a_nom, b_nom, c_y, S, F_road=None, semi=None) -> ClosedLoop:
    """The :class:`ClosedLoop` of plant ``car`` (its nonlinearity) and the given matrices; ``F_road``
    (road feedback of "lqr") and ``semi`` (clipped skyhook gains) default to none."""
    return ClosedLoop(
        A=A,
        b_nl=b_nl,
        b_road=b_road,
        F=F,
        kns=jnp.asarray(car.kns),
        cns=jnp.asarray(car.cns),
        a_nom=a_nom,
        b_nom=b_nom,
        c_y=c_y,
        S=S,
        F_road=jnp.zeros(()) if F_road is None else F_road,
        semi=jnp.zeros(2) if semi is None else semi,
    )


def _baseline_loop(car: QuarterCar, nominal: QuarterCar, params: Any, scheme: str) -> ClosedLoop:
    """The loop of a baseline controller (see :mod:`qcar_jax.baselines`)."""
    n_est = 5 if scheme == "lqg" else 0
    N = N_PLANT + n_est
    ms, mu, kt = car.ms, car.mu, car.kt

    F = jnp.zeros(N)
    F_road = jnp.zeros(())
    semi = jnp.zeros(2)
    if scheme == "skyhook":
        F = F.at[1].set(-params.c_sky).at[3].set(params.c_ground)
    elif scheme == "skyhook_semi":
        semi = jnp.stack([jnp.asarray(params.c_sky), jnp.asarray(params.c_ground)])
    elif scheme == "lqr":
        K = lqr_gain(nominal, params)
        # x = [zs - zu, zs', zu - zr, zu']: u = -K x
        F = F.at[:N_PLANT].set(-jnp.stack([K[0], K[1], K[2] - K[0], K[3]]))
        F_road = K[2]
    else:  # lqg: u = -K x_hat with x_hat = [zs, zs', zu, zu', zr]
        K = lqr_gain(nominal, params.weights)
        F = F.at[N_PLANT:].set(-jnp.stack([K[0], K[1], K[2] - K[0], K[3], -K[2]]))

    A, b_nl, b_road = plant_block(car, N)
    A = A.at[1, :].add(F / ms)
    A = A.at[3, :].add(-F / mu)
    if scheme == "lqg":
        # x_hat' = A_f x_hat + B_f u + L (C x - C_f x_hat), y = (zs, zu) of the plant.
        A_f, B_f, C_f, _, _ = kalman_problem(nominal, params.noise)
        L = kalman_gain(nominal, params.noise)
        o = N_PLANT
        A = A.at[o:, o:].add(A_f - L @ C_f)
        A = A.at[o:, :].add(jnp.outer(B_f, F))
        A = A.at[o:, 0].add(L[:, 0]).at[o:, 2].add(L[:, 1])
    S = jnp.eye(n_est, N_PLANT)  # x_hat - [x; 0] is the estimation error

    b_road = jnp.zeros(N).at[1].set(F_road / ms).at[3].set((kt - F_road) / mu)  # u feeds zr forward
    a_nom, b_nom = nominal.flat_coefficients()
    c_y = jnp.zeros(N).at[0].set(nominal.ms).at[2].set(nominal.mu)
    return assemble_loop(car, A, b_nl, b_road, F, a_nom, b_nom, c_y, S, F_road, semi)
