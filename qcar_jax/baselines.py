"""Baseline controllers: skyhook (ideal and semi-active), full-state LQR, LQG.

They run in the same harness as the chapter's schemes: pass the scheme name
to :func:`~qcar_jax.simulate` (and to the stability / evaluate functions) and
the parameter pytree below where the chapter's schemes take
:class:`~qcar_jax.Poles`:

============== ======================== =============================================
scheme         parameters               control law
============== ======================== =============================================
"skyhook"      :class:`Skyhook`          u = -c_sky zs' + c_ground zu' (ideal, active)
"skyhook_semi" :class:`Skyhook`          the same force where a damper can give it
                                         (u (zs' - zu') < 0), else 0 (clipped)
"lqr"          :class:`LQRWeights`       u = -K x, x = [zs - zu, zs', zu - zr, zu']
"lqg"          :class:`LQG`              u = -K x_hat, x_hat from a Kalman filter on
                                         the measured zs, zu
============== ======================== =============================================

Idealisations, stated once: skyhook and LQR read the true states (body and
wheel velocities; LQR also the tyre deflection zu - zr, i.e. the road height
under the wheel), like the chapter's schemes they have no sensor noise and no
actuator dynamics. The semi-active variant keeps the car's own damper cs and
adds the clipped force (use a car with cs = 0 to model a damper that
replaces it); its switching is resolved to the integration step (the force
is a discontinuous function of the state, the integrator's polynomials of
the force are not: expect first-order accuracy in dt around each switch).

Gains come from the NOMINAL car (what the controller assumes), linearised at
rest (kns, cns dropped); the plant is the true car, as for the chapter's
schemes. LQR / LQG gains are the stabilising Riccati solutions of
:mod:`qcar_jax.riccati`, differentiable with respect to the weights and the
noise intensities (and the nominal car), so the same gradient machinery can
tune them.

The LQR cost is dimensionless: with F0 = (ms + mu) g the static wheel load,

    J = int  q_acc    (zs'' / g)^2
           + q_tyre   (kt (zu - zr) / F0)^2          (the costs' tyre load ratio)
           + q_travel ((zs - zu) / TRAVEL_REF)^2
           + r_force  (u / FORCE_REF)^2  dt,

zs'' = (-ks (zs - zu) - cs (zs' - zu') + u) / ms depends on u, which gives
the cross term N and adds q_acc / (ms g)^2 to the force weight R.

The Kalman filter's model is the nominal linear car with the road height as
a fifth state driven by white noise (the road velocity zr'; for an ISO 8608
road with waviness 2 that is exactly the road's model, see
:meth:`KalmanNoise.iso8608`), an optional white force disturbance on the
body, and white noise on the two measured positions. It estimates
[zs, zs', zu, zu', zr]; the simulated measurements are noise-free (the
intensities only set the gain).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .model import QuarterCar, as_leaves, check_range, pytree_dataclass
from .riccati import care, hamiltonian_margin, kalman_care

__all__ = [
    "BASELINES",
    "Skyhook",
    "LQRWeights",
    "KalmanNoise",
    "LQG",
    "PARAMS",
    "lqr_problem",
    "lqr_gain",
    "kalman_problem",
    "kalman_gain",
    "check_baseline",
    "TRAVEL_REF",
    "FORCE_REF",
]

BASELINES = ("skyhook", "skyhook_semi", "lqr", "lqg")
GRAVITY = 9.80665  # [m/s^2], as qcar_jax.costs.GRAVITY
TRAVEL_REF = 0.1  # [m]: suspension travel is weighted in units of 10 cm
FORCE_REF = 1000.0  # [N]: actuator force is weighted in units of 1 kN
# Below this distance of the Hamiltonian's eigenvalues from the imaginary
# axis (relative to their size) a Riccati problem is reported as having no
# stabilising solution (an exactly unobservable undamped mode gives ~1e-14).
HAMILTONIAN_TOL = 1e-9


@pytree_dataclass
class Skyhook:
    """Skyhook (and optional groundhook) damping: desired force u = -c_sky zs' + c_ground zu'.

    The force acts between body and wheel (positive pushes the body up), so
    c_sky damps the body's absolute velocity and c_ground the wheel's.
    """

    c_sky: Any  # skyhook damping [N s/m], >= 0
    c_ground: Any = 0.0  # groundhook damping [N s/m], >= 0

    def __post_init__(self) -> None:
        as_leaves(self)
        check_range("Skyhook.c_sky", self.c_sky, low=0.0, low_inclusive=True, unit="N s/m")
        check_range("Skyhook.c_ground", self.c_ground, low=0.0, low_inclusive=True, unit="N s/m")

    def replace(self, **changes: Any) -> Skyhook:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)


@pytree_dataclass
class LQRWeights:
    """Weights of the dimensionless LQR cost (see the module docstring); all >= 0, not all 0."""

    q_acc: Any  # on (body acceleration / g)^2 [-]
    q_tyre: Any  # on (dynamic tyre load / static wheel load)^2 [-]
    q_travel: Any  # on (suspension travel / TRAVEL_REF)^2 [-]
    r_force: Any  # on (actuator force / FORCE_REF)^2 [-]

    def __post_init__(self) -> None:
        as_leaves(self)
        names = ("q_acc", "q_tyre", "q_travel", "r_force")
        for n in names:
            check_range(f"LQRWeights.{n}", getattr(self, n), low=0.0, low_inclusive=True)
        vals = [_scalar(getattr(self, n)) for n in names]
        if all(v is not None for v in vals):
            if all(v == 0 for v in vals):
                raise ValueError("LQRWeights: all weights are 0; at least one of q_acc, q_tyre, q_travel must be > 0")
            if vals[0] == 0 and vals[3] == 0:
                raise ValueError(
                    "LQRWeights.r_force = 0 with q_acc = 0: the force is not penalised (R = 0); "
                    "allowed: r_force > 0 or q_acc > 0"
                )
            if vals[0] == 0 and vals[1] == 0 and vals[2] == 0:
                raise ValueError("LQRWeights: q_acc = q_tyre = q_travel = 0; at least one state weight must be > 0")

    def replace(self, **changes: Any) -> LQRWeights:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def default(cls) -> LQRWeights:
        """A comfort-leaning set (the README table: about -17 % RMS zs'', +5 % RMS tyre load on ISO C at 20 m/s)."""
        return cls(q_acc=1.0, q_tyre=0.3, q_travel=0.3, r_force=0.01)


@pytree_dataclass
class KalmanNoise:
    """Noise intensities (two-sided spectral densities) of the Kalman filter's model."""

    w_road: Any  # road velocity zr' [m^2/s], > 0
    v_zs: Any  # measurement noise on zs [m^2 s], > 0
    v_zu: Any  # measurement noise on zu [m^2 s], > 0
    w_force: Any = 0.0  # force disturbance on the body [N^2 s], >= 0

    def __post_init__(self) -> None:
        as_leaves(self)
        check_range("KalmanNoise.w_road", self.w_road, low=0.0, unit="m^2/s")
        check_range("KalmanNoise.v_zs", self.v_zs, low=0.0, unit="m^2 s")
        check_range("KalmanNoise.v_zu", self.v_zu, low=0.0, unit="m^2 s")
        check_range("KalmanNoise.w_force", self.w_force, low=0.0, low_inclusive=True, unit="N^2 s")

    @classmethod
    def iso8608(
        cls,
        road_class: str = "C",
        speed: float = 20.0,
        position_rms: float = 1e-4,
        sample_dt: float = 1e-3,
        w_force: float = 0.0,
    ) -> KalmanNoise:
        """Road noise of an ISO 8608 class at ``speed`` [m/s], sensors of ``position_rms`` [m] at ``sample_dt`` [s].

        With waviness 2 the road velocity is white: one-sided PSD
        4 pi^2 Gd(n0) n0^2 v, so the two-sided intensity is
        w_road = 2 pi^2 Gd(n0) n0^2 v. A sampled sensor with white noise of
        standard deviation sigma every dt has intensity v = sigma^2 dt.
        """
        from .roads import ISO8608_CLASSES

        if not isinstance(road_class, str) or road_class.upper() not in ISO8608_CLASSES:
            raise ValueError(f"road_class = {road_class!r}; allowed: one of A, B, C, D, E, F, G, H")
        check_range("KalmanNoise.iso8608 speed", speed, low=0.0, unit="m/s")
        check_range("KalmanNoise.iso8608 position_rms", position_rms, low=0.0, unit="m")
        check_range("KalmanNoise.iso8608 sample_dt", sample_dt, low=0.0, unit="s")
        w = 2 * math.pi**2 * ISO8608_CLASSES[road_class.upper()] * 0.1**2 * float(speed)
        v = float(position_rms) ** 2 * float(sample_dt)
        if not 0.0 < v < math.inf or not 0.0 < w < math.inf:
            raise ValueError(
                f"KalmanNoise.iso8608 position_rms = {float(position_rms):g}, sample_dt = {float(sample_dt):g}, "
                f"speed = {float(speed):g}: the noise intensities (v = position_rms^2 sample_dt = {v:g}, "
                f"w_road = {w:g}) must be positive and finite"
            )
        return cls(w_road=w, v_zs=v, v_zu=v, w_force=w_force)

    def replace(self, **changes: Any) -> KalmanNoise:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)


@pytree_dataclass
class LQG:
    """LQR weights and Kalman filter noise of the "lqg" scheme."""

    weights: LQRWeights
    noise: KalmanNoise

    def __post_init__(self) -> None:
        if not isinstance(self.weights, LQRWeights):
            raise ValueError(f"LQG.weights must be a qcar_jax.LQRWeights, got {type(self.weights).__name__}")
        if not isinstance(self.noise, KalmanNoise):
            raise ValueError(f"LQG.noise must be a qcar_jax.KalmanNoise, got {type(self.noise).__name__}")

    def replace(self, **changes: Any) -> LQG:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)


# What each baseline scheme takes in the ``poles`` slot.
PARAMS = {"skyhook": Skyhook, "skyhook_semi": Skyhook, "lqr": LQRWeights, "lqg": LQG}


def _scalar(x: Any) -> float | None:
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        a = np.asarray(x, dtype=float)
    except Exception:  # noqa: BLE001
        return None
    return float(a) if a.ndim == 0 else None


# ---------------------------------------------------------------------------
# LQR


def _plant_relative(car: QuarterCar) -> tuple[jax.Array, jax.Array]:
    """Linear quarter car in x = [zs - zu, zs', zu - zr, zu'] with input u: (A (4, 4), B (4, 1)).

    The road velocity zr' enters x3' = x4 - zr'.
    """
    ms, mu, ks, cs, kt = (jnp.asarray(v) for v in (car.ms, car.mu, car.ks, car.cs, car.kt))
    z = jnp.zeros_like(ms)
    o = jnp.ones_like(ms)
    A = jnp.stack(
        [
            jnp.stack([z, o, z, -o]),
            jnp.stack([-ks / ms, -cs / ms, z, cs / ms]),
            jnp.stack([z, z, z, o]),
            jnp.stack([ks / mu, cs / mu, -kt / mu, -cs / mu]),
        ]
    )
    B = jnp.stack([z, 1 / ms, z, -1 / mu])[:, None]
    return A, B


def lqr_problem(nominal: QuarterCar, weights: LQRWeights) -> tuple[jax.Array, ...]:
    """``(A, B, Q, R, N)`` of the quarter-car LQR in x = [zs - zu, zs', zu - zr, zu'] (m, m/s).

    Cost J = int x'Q x + 2 x'N u + u'R u dt (see the module docstring);
    the matrices are linear in the weights.
    """
    A, B = _plant_relative(nominal)
    ms, mu, kt = (jnp.asarray(v) for v in (nominal.ms, nominal.mu, nominal.kt))
    F0 = (ms + mu) * GRAVITY
    c_acc = A[1] / GRAVITY  # zs'' / g = c_acc . x + d_acc u
    d_acc = 1.0 / (ms * GRAVITY)
    c_tyre = jnp.zeros(4).at[2].set(kt / F0)
    c_travel = jnp.zeros(4).at[0].set(1.0 / TRAVEL_REF)
    q_acc, q_tyre, q_travel, r_force = (
        jnp.asarray(weights.q_acc),
        jnp.asarray(weights.q_tyre),
        jnp.asarray(weights.q_travel),
        jnp.asarray(weights.r_force),
    )
    Q = q_acc * jnp.outer(c_acc, c_acc) + q_tyre * jnp.outer(c_tyre, c_tyre) + q_travel * jnp.outer(c_travel, c_travel)
    N = (q_acc * d_acc * c_acc)[:, None]
    R = jnp.reshape(q_acc * d_acc**2 + r_force / FORCE_REF**2, (1, 1))
    return A, B, Q, R, N


@jax.jit
def lqr_gain(nominal: QuarterCar, weights: LQRWeights) -> jax.Array:
    """LQR gain K (4,) [N/m, N s/m, N/m, N s/m]: u = -K @ [zs - zu, zs', zu - zr, zu']."""
    A, B, Q, R, N = lqr_problem(nominal, weights)
    X = care(A, B, Q, R, N)
    return jnp.linalg.solve(R, B.T @ X + N.T)[0]


# ---------------------------------------------------------------------------
# Kalman filter

# Measured: zs and zu (the chapter forms y = ms zs + mu zu from them).
_C_MEAS = np.array([[1.0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0]])


def kalman_problem(nominal: QuarterCar, noise: KalmanNoise) -> tuple[jax.Array, ...]:
    """``(A, B, C, W, V)`` of the filter: state [zs, zs', zu, zu', zr], input u, outputs zs, zu.

    x' = A x + B u + G w,  y = C x + v, with ``W`` = G diag(w_road, w_force) G'
    (already mapped into the state) and ``V`` = diag(v_zs, v_zu).
    """
    ms, mu, ks, cs, kt = (jnp.asarray(v) for v in (nominal.ms, nominal.mu, nominal.ks, nominal.cs, nominal.kt))
    z = jnp.zeros_like(ms)
    o = jnp.ones_like(ms)
    A = jnp.stack(
        [
            jnp.stack([z, o, z, z, z]),
            jnp.stack([-ks / ms, -cs / ms, ks / ms, cs / ms, z]),
            jnp.stack([z, z, z, o, z]),
            jnp.stack([ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu, kt / mu]),
            jnp.stack([z, z, z, z, z]),
        ]
    )
    B = jnp.stack([z, 1 / ms, z, -1 / mu, z])
    G = jnp.zeros((5, 2)).at[4, 0].set(1.0).at[1, 1].set(1.0 / ms)
    Wn = jnp.diag(jnp.stack([jnp.asarray(noise.w_road), jnp.asarray(noise.w_force)]))
    W = G @ Wn @ G.T
    V = jnp.diag(jnp.stack([jnp.asarray(noise.v_zs), jnp.asarray(noise.v_zu)]))
    return A, B, jnp.asarray(_C_MEAS), W, V


@jax.jit
def kalman_gain(nominal: QuarterCar, noise: KalmanNoise) -> jax.Array:
    """Steady-state Kalman gain L (5, 2): x_hat' = A x_hat + B u + L (y - C x_hat)."""
    A, _, C, W, V = kalman_problem(nominal, noise)
    # Scale the intensities together (P scales with them, L does not) so the
    # Riccati equation is solved with V of order one.
    s = jax.lax.stop_gradient(jnp.sqrt(V[0, 0] * V[1, 1]))
    P = kalman_care(A, C, W / s, V / s)
    return P @ C.T @ jnp.linalg.inv(V / s)


# ---------------------------------------------------------------------------
# Eager checks (concrete values only)


# Jitted once: op-by-op evaluation of these small builders costs seconds of dispatch.
_lqr_problem_jit = jax.jit(lqr_problem)
_kalman_problem_jit = jax.jit(kalman_problem)


def _margin(*mats: Any) -> float:
    """:func:`~qcar_jax.riccati.hamiltonian_margin`, NaN if the matrices overflow or R is singular."""
    mats = [np.asarray(m, dtype=float) for m in mats]
    if not all(np.all(np.isfinite(m)) for m in mats):
        return math.nan
    try:
        with np.errstate(all="ignore"):
            return hamiltonian_margin(*mats)
    except np.linalg.LinAlgError:
        return math.nan


def _overflow(margin: float) -> str:
    return "" if margin == margin else " (its matrices overflow or are singular: values too large or too far apart)"


def _concrete_scalars(*trees: Any) -> bool:
    leaves = [x for t in trees for x in jax.tree.leaves(t)]
    return all(_scalar(x) is not None for x in leaves)


def check_baseline(scheme: str, params: Any, nominal: QuarterCar, name: str = "poles") -> None:
    """Raise ``ValueError`` unless ``params`` fits ``scheme`` and its Riccati problems are solvable.

    The solvability checks run only on concrete scalar parameters (not
    inside ``jit`` / ``grad``, not for batches).
    """
    cls = PARAMS[scheme]
    if not isinstance(params, cls):
        raise ValueError(f"{name} for scheme {scheme!r} must be a qcar_jax.{cls.__name__}, got {type(params).__name__}")
    if scheme in ("lqr", "lqg"):
        w = params if scheme == "lqr" else params.weights
        if _concrete_scalars(w, nominal):
            margin = _margin(*_lqr_problem_jit(nominal, w))
            if not margin > HAMILTONIAN_TOL:
                zero = [f"LQRWeights.{k}" for k in ("q_acc", "q_tyre", "q_travel") if float(getattr(w, k)) == 0]
                vals = {k: float(getattr(w, k)) for k in ("q_acc", "q_tyre", "q_travel", "r_force")}
                pos = [v for v in vals.values() if v > 0]
                spread = (
                    "; the weights are "
                    + ", ".join(f"LQRWeights.{k} = {v:g}" for k, v in vals.items())
                    + ": more than 1e8 apart, the problem is too ill-conditioned to solve"
                    if pos and max(pos) > 1e8 * min(pos)
                    else ""
                )
                raise ValueError(
                    "LQRWeights: the LQR problem has no stabilising solution for this nominal car "
                    f"(Hamiltonian eigenvalues on the imaginary axis, margin {margin:.2g}): a lightly damped "
                    "mode is not stabilisable or not seen by the cost"
                    + _overflow(margin)
                    + (f"; make {' or '.join(zero)} > 0" if zero else "")
                    + spread
                )
    if scheme == "lqg" and _concrete_scalars(params.noise, nominal):
        A, _, C, W, V = (np.asarray(x) for x in _kalman_problem_jit(nominal, params.noise))
        with np.errstate(all="ignore"):
            s = float(np.sqrt(V[0, 0] * V[1, 1]))
            margin = _margin(A.T, C.T, W / s, V / s)
        if not margin > HAMILTONIAN_TOL:
            raise ValueError(
                "KalmanNoise: the Kalman filter has no stabilising solution for this nominal car "
                f"(margin {margin:.2g}): a mode on the imaginary axis is not excited by the process noise; "
                "increase KalmanNoise.w_road or KalmanNoise.w_force, or bring the sensor noise "
                f"KalmanNoise.v_zs = {float(params.noise.v_zs):g} / v_zu = {float(params.noise.v_zu):g} "
                "nearer to it" + _overflow(margin)
            )
