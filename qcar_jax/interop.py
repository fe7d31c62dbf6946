"""The loop linearised at rest as a python-control ``StateSpace`` (optional dependency).

:func:`to_control` hands any controller family's loop to python-control (bode, margins,
``forced_response``, ``c2d`` ...). Input: the road height zr [m]. Outputs:

====== =========================================== =======
name   signal                                      unit
====== =========================================== =======
acc    body acceleration zs''                      m/s^2
tyre   dynamic tyre load kt (zr - zu)              N
travel suspension travel zs - zu                   m
u      actuator force applied                      N
====== =========================================== =======

(divide ``tyre`` by (ms + mu) g for the costs' tyre-load ratio). At rest the plant's
nonlinearity kns d^3 + cns d'|d'| has zero slope, so the linearisation is the loop
matrix of :func:`qcar_jax.closed_loop` itself; a semi-active skyhook's clipped force is
left out, as in :mod:`qcar_jax.stability`.

Coordinates: balanced observer-error coordinates (an exact similarity of
``ClosedLoop.A``; in plain coordinates the chapter's observer gains reach 2e22 and
python-control's poles and frequency responses would lose their digits). The state
matrix is :func:`qcar_jax.stability.error_loop_matrix` balanced by powers of two (as
:func:`qcar_jax.stability.loop_matrix`, so the poles are ``closed_loop_eigenvalues``): for
the chapter's schemes with ``Poles`` it is assembled without cancelling the observer gains.
Measured against the exact-rational loop of ``tests/reference.py``: frequency responses
within 3e-8 relative (the cancelling assembly: 1e-3 at 0.5 Hz, paper poles), simple
eigenvalues within 1e-9 (the cancelling assembly: 4e-4 to 6e-3).

With ``digital=Digital(...)`` the result is the sampled-data loop as a discrete-time
system with ``dt = Ts``: state at the sample instants t_k (plant, actuator force with a
lag, controller, the delayed command with ``delay``), road held over each sample
(zero-order hold: python-control's convention for a discrete input), outputs at t_k
after the sample's command is applied. Its state matrix is I + Ts Delta with Delta the
delta form of :func:`qcar_jax.digital.sampled_loop_delta` (assembled here with the road
and output maps added, in the same coordinates; ``tests/test_interop.py`` checks the
poles against it). Saturation, quantisation, noise and bias are not part of a linear
model and are left out.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from .closed_loop import closed_loop
from .controllers import AbstractController, from_scheme
from .digital import discrete_controller, error_coordinates, sampled_loop_blocks
from .inputs import check_scheme
from .integrators import balance, phi_weights
from .loop import N_PLANT, plant_block, signal_matrix
from .model import QuarterCar
from .sampling import Digital
from .stability import error_loop_matrix

__all__ = ["OUTPUTS", "to_control", "continuous_matrices", "sampled_matrices"]

OUTPUTS = ("acc", "tyre", "travel", "u")


def _check(car: Any, nominal: Any) -> QuarterCar:
    if not isinstance(car, QuarterCar):
        raise ValueError(f"car: expected a qcar_jax.QuarterCar, got {type(car).__name__}")
    nominal = car if nominal is None else nominal
    if not isinstance(nominal, QuarterCar):
        raise ValueError(f"nominal: expected a qcar_jax.QuarterCar or None, got {type(nominal).__name__}")
    return nominal


def continuous_matrices(
    car: QuarterCar, params: Any, *, scheme: str | None = None, nominal: QuarterCar | None = None, m: int = 4
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, C, D)`` of the continuous loop linearised at rest (see the module docstring).

    ``A`` is :func:`qcar_jax.stability.error_loop_matrix` balanced by powers of two.
    """
    nominal = _check(car, nominal)
    if not isinstance(params, AbstractController):
        check_scheme(scheme)
    cl = closed_loop(car, nominal, params, scheme, m)
    Tm, Ti = cl.error_coordinates()
    A_y = error_loop_matrix(car, nominal, params, scheme, m)
    d = jnp.exp2(balance(A_y))
    A = A_y * d[None, :] / d[:, None]
    B = (Tm @ cl.b_road) / d
    N = cl.A.shape[0]
    kt = jnp.asarray(car.kt)
    e = jnp.eye(N)
    # Outputs in the original coordinates X: zs'' = A[1] X + b_road[1] zr (the nonlinearity's
    # slope is zero at rest), kt (zr - zu), zs - zu, u = F X + F_road zr.
    Cx = jnp.stack([cl.A[1], -kt * e[2], e[0] - e[2], cl.F])
    D = jnp.stack([cl.b_road[1], kt, jnp.zeros(()), cl.F_road])
    C = (Cx @ Ti) * d[None, :]
    return tuple(np.asarray(x, dtype=float) for x in (A, B[:, None], C, D[:, None]))


def _controller(params: Any, scheme: str | None, m: int) -> AbstractController:
    if isinstance(params, AbstractController):
        return params
    check_scheme(scheme)
    return from_scheme(scheme, params, m)


def sampled_matrices(
    car: QuarterCar,
    params: Any,
    digital: Digital,
    *,
    scheme: str | None = None,
    nominal: QuarterCar | None = None,
    m: int = 4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(Phi, Gamma, C, D)`` of the sampled-data loop, x_{k+1} = Phi x_k + Gamma zr_k (road held).

    The same state, coordinates and timing as :func:`qcar_jax.digital.sampled_loop_delta`
    (Phi = I + Ts Delta); the road's column and the output rows are added to it.
    """
    nominal = _check(car, nominal)
    if not isinstance(digital, Digital):
        raise ValueError(f"digital: expected a qcar_jax.Digital or None, got {type(digital).__name__}")
    ctrl = _controller(params, scheme, m)
    Ts = digital.Ts
    real = ctrl.realisation(nominal)
    dob = discrete_controller(real, Ts, digital.method)
    lag = digital.has_lag
    # Plant [zs, zs', zu, zu'] (+ the applied force f with a lag), input c (the held command).
    A4, _, b4 = plant_block(car, N_PLANT)
    bf = jnp.array([0.0, 1.0 / car.ms, 0.0, -1.0 / car.mu])  # an applied force between the masses
    if lag:
        wa = 2 * jnp.pi * digital.actuator_hz
        Ap = jnp.zeros((5, 5)).at[:4, :4].set(A4).at[:4, 4].set(bf).at[4, 4].set(-wa)
        Bp = jnp.zeros(5).at[4].set(wa)
        br = jnp.zeros(5).at[:4].set(b4)
    else:
        Ap, Bp, br = A4, bf, b4
    npl = Ap.shape[0]
    # One period with c and zr held: x_{k+1} = x_k + Ts phi_1(Ts Ap) (Ap x_k + Bp c_k + br zr_k).
    dpl = jnp.exp2(balance(Ap))
    Apb = Ap * dpl[None, :] / dpl[:, None]
    _, P = phi_weights(Ts * Apb, Ts * jnp.eye(npl), order=1)
    phi = P[0] / Ts
    dPx = (Apb @ phi) * dpl[:, None] / dpl[None, :]
    dPc = (phi @ (Bp / dpl)) * dpl
    dPr = (phi @ (br / dpl)) * dpl
    # The controller's inputs v = Cx x + Cr zr (a road feed-through where it measures "zr").
    M, m_road = signal_matrix(ctrl.measures)
    Cx = dob.Cy @ jnp.zeros((M.shape[0], npl)).at[:, :N_PLANT].set(M)
    Cr = dob.Cy @ m_road
    D, G, c_row, c_road = sampled_loop_blocks(dob, dPx, dPc, dPr, Cx, Cr, Ts, digital.delay)
    N = D.shape[0]
    # Outputs at t_k, after the command: zs'' = Ap[1] x + Bp[1] c (f = c without a lag).
    e = jnp.eye(N)
    kt = jnp.asarray(car.kt)
    f_row, f_road = (e[4], jnp.zeros(())) if lag else (c_row, c_road)
    acc = jnp.zeros(N).at[:npl].set(Ap[1]) + (0.0 if lag else Bp[1]) * c_row
    Cm = jnp.stack([acc, -kt * e[2], e[0] - e[2], f_row])
    Dm = jnp.stack([(0.0 if lag else Bp[1]) * c_road, kt, jnp.zeros(()), f_road])
    # Error coordinates (w - S x, S in the controller's balanced units) and balancing, as
    # sampled_loop_delta does.
    Delta, s, T, Ti = error_coordinates(D, real.S / dob.d[:, None], npl)
    Phi = jnp.eye(N) + Ts * Delta
    Gamma = Ts * (T @ G) / s
    C = (Cm @ Ti) * s[None, :]
    return tuple(np.asarray(x, dtype=float) for x in (Phi, Gamma[:, None], C, Dm[:, None]))


def to_control(
    car: QuarterCar,
    params: Any,
    *,
    scheme: str | None = None,
    nominal: QuarterCar | None = None,
    digital: Digital | None = None,
    m: int = 4,
):
    """The loop of plant ``car`` linearised at rest as a ``control.StateSpace``.

    ``params``: the parameters of ``scheme`` (``Poles``, ``Extended``, ``LQRWeights``,
    ``Skyhook``, ``LQG``), as for :func:`qcar_jax.simulate`, or a controller object
    (:mod:`qcar_jax.controllers`; ``scheme`` then unused). ``nominal`` (default ``car``)
    is what the controller assumes. ``digital``: a :class:`~qcar_jax.Digital` gives the
    sampled-data loop as a discrete-time system with ``dt = digital.Ts``.

    Input ``zr`` (road height [m]); outputs :data:`OUTPUTS`: ``acc`` (zs'' [m/s^2]),
    ``tyre`` (kt (zr - zu) [N]), ``travel`` (zs - zu [m]), ``u`` (force applied [N]).
    Needs python-control (``pip install "qcar_jax[interop]"``).
    """
    try:
        import control
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError('to_control needs python-control: pip install "qcar_jax[interop]"') from err
    if digital is None:
        A, B, C, D = continuous_matrices(car, params, scheme=scheme, nominal=nominal, m=m)
        dt = 0
    else:
        A, B, C, D = sampled_matrices(car, params, digital, scheme=scheme, nominal=nominal, m=m)
        dt = float(digital.Ts)
    return control.ss(A, B, C, D, dt, inputs=["zr"], outputs=list(OUTPUTS))
