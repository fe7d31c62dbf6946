"""The plant and the loop assembly: plant + any controller realisation -> what the integrator takes.

State ``X = [zs, zs', zu, zu', x_c]`` with x_c the controller's state. Everything
the controller does is linear (apart from an optional static force nonlinearity,
the semi-active clip), and so is the plant apart from the cubic spring and the
quadratic damper, which both act along one direction:

    X' = A X + b_nl * nl(X) + b_road * zr(t)
    nl(X) = kns d^3 + cns d' |d'|,    d = zs - zu,  d' = zs' - zu'

with ``b_nl = [0, -1/ms, 0, 1/mu, 0...]`` and ``b_road = [0, 0, 0, kt/mu, 0...]``.
The integrator (:mod:`qcar_jax.integrators`) treats the stiff linear part
exactly and only the scalar ``nl`` and the road by polynomials in time.

:func:`assemble` closes the loop of the plant ``car`` with any
:class:`~qcar_jax.controllers.base.Realisation`; the chapter's families and
the baselines assemble their loops with their own (algebraically identical)
code, kept for bit-identical outputs (``tests/test_controllers.py`` checks
that :func:`assemble` agrees with each).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .model import QuarterCar

__all__ = [
    "N_PLANT",
    "SIGNALS",
    "SAMPLED_SIGNALS",
    "ClosedLoop",
    "plant_block",
    "assemble_loop",
    "assemble",
    "signal_matrix",
]

N_PLANT = 4
# The signals a controller may measure: rows of [zs, zs', zu, zu'], the road height zr and the
# suspension travel zs - zu (a deflection sensor).
SIGNALS = ("zs", "zs_dot", "zu", "zu_dot", "zr", "travel")
# A digital controller with an actuator model may also read a body accelerometer: zs'' depends on
# the applied force, a state of the actuator (in a continuous loop without one it is algebraic).
SAMPLED_SIGNALS = SIGNALS + ("zs_ddot",)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ClosedLoop:
    """Matrices of the closed loop (original, unscaled coordinates)."""

    A: jax.Array  # linear part, (N, N), N = 4 + controller order
    b_nl: jax.Array  # direction of the plant nonlinearity, (N,)
    b_road: jax.Array  # direction of the road input, (N,)
    F: jax.Array  # control law u = F @ X, (N,) (zero for the passive car)
    kns: jax.Array  # cubic stiffness of the plant [N/m^3]
    cns: jax.Array  # quadratic damping of the plant [N s^2/m^2]
    a_nom: jax.Array  # nominal a_i of eq. (5), (4,)
    b_nom: jax.Array  # nominal b = kt / mu [1/kg]
    c_y: jax.Array  # y = c_y @ X with the nominal masses, (N,)
    S: jax.Array  # (n_c, 4): linear part of the true controller state, x_c_true ~ S @ x_plant
    F_road: jax.Array  # u = F @ X + F_road * zr (a road feed-through; "lqr") [N/m]
    semi: jax.Array  # (2,) [c_sky, c_ground] of the clipped skyhook force ("skyhook_semi"; else 0) [N s/m]

    def error_coordinates(self) -> tuple[jax.Array, jax.Array]:
        """``(Tm, Ti)`` with ``Y = Tm @ X = [x; x_c - S x]`` and ``X = Ti @ Y``.

        In Y the controller part is (for an observer) the estimation error, which
        is small, and the loop matrix is nearly block-triangular: e^{hA} of the
        balanced chapter loop in X had a norm of 5.6e4 for h = 1e-3 (a transient
        "hump" that costs six digits in every matrix exponential), in Y about
        1.1. Exact similarity: nothing else changes.
        """
        N = self.A.shape[0]
        Tm = jnp.eye(N).at[N_PLANT:, :N_PLANT].set(-self.S)
        Ti = jnp.eye(N).at[N_PLANT:, :N_PLANT].set(self.S)
        return Tm, Ti


def plant_block(car: QuarterCar, N: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(A, b_nl, b_road)`` of size N holding the plant's linear part (rows/columns 0..3).

    x = [zs, zs', zu, zu']: x' = A x + b_nl nl + b_road zr; a controller force u between
    the masses enters along -b_nl. Every loop (continuous and digital) starts from this block.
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


def assemble_loop(car: QuarterCar, A, b_nl, b_road, F, a_nom, b_nom, c_y, S, F_road=None, semi=None) -> ClosedLoop:
    """The :class:`ClosedLoop` of plant ``car`` (its nonlinearity) and the given matrices; ``F_road``
    (road feed-through) and ``semi`` (clipped skyhook gains) default to none."""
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


def signal_matrix(measures: tuple[str, ...]) -> tuple[jax.Array, jax.Array]:
    """``(M, m_road)``: the measured vector y_m = M @ [zs, zs', zu, zu'] + m_road * zr."""
    table = {
        "zs": [1.0, 0.0, 0.0, 0.0, 0.0],
        "zs_dot": [0.0, 1.0, 0.0, 0.0, 0.0],
        "zu": [0.0, 0.0, 1.0, 0.0, 0.0],
        "zu_dot": [0.0, 0.0, 0.0, 1.0, 0.0],
        "zr": [0.0, 0.0, 0.0, 0.0, 1.0],
        "travel": [1.0, 0.0, -1.0, 0.0, 0.0],
    }
    rows = []
    for name in measures:
        if name == "zs_ddot":
            raise ValueError(
                "measures: 'zs_ddot' (a body accelerometer) is read only by a digital controller with an "
                "actuator model (simulate(..., digital=Digital(actuator_hz=...))): it depends on the applied force"
            )
        if name not in table:
            raise ValueError(f"measures: {name!r}; allowed: one of {', '.join(SAMPLED_SIGNALS)}")
        rows.append(table[name])
    full = jnp.array(rows) if rows else jnp.zeros((0, len(table) - 1))
    return full[:, :N_PLANT], full[:, N_PLANT]


def assemble(car: QuarterCar, nominal: QuarterCar, real, measures: tuple[str, ...], semi=None) -> ClosedLoop:
    """The loop of plant ``car`` and any controller realisation ``real`` (generic form).

    Controller: x_c' = A x_c + Bu u + By v, u = C x_c + D v, v = Cy y_m, with y_m the
    ``measures`` (:data:`SIGNALS`; "zr" is a road feed-through). The loop's control law is
    u = F X + F_road zr, F = [D Cy M, C], F_road = D Cy m_road.
    """
    M, m_road = signal_matrix(measures)
    n = real.A.shape[0]
    N = N_PLANT + n
    A, b_nl, b_road = plant_block(car, N)
    G = real.D @ real.Cy  # u = G y_m + C x_c
    F = jnp.concatenate([G @ M, real.C])
    F_road = G @ m_road
    bp = -b_nl[:N_PLANT]  # a force u enters the plant along -b_nl
    A = A.at[:N_PLANT, :].add(jnp.outer(bp, F))
    b_road = b_road.at[:N_PLANT].add(bp * F_road)
    if n:
        ByC = real.By @ real.Cy
        A = A.at[N_PLANT:, :N_PLANT].add(ByC @ M)
        A = A.at[N_PLANT:, N_PLANT:].add(real.A)
        A = A.at[N_PLANT:, :].add(jnp.outer(real.Bu, F))
        b_road = b_road.at[N_PLANT:].add(ByC @ m_road + real.Bu * F_road)
    a_nom, b_nom = nominal.flat_coefficients()
    c_y = jnp.zeros(N).at[0].set(nominal.ms).at[2].set(nominal.mu)
    return assemble_loop(car, A, b_nl, b_road, F, a_nom, b_nom, c_y, real.S, F_road, semi)
