"""A digital (sampled-data) implementation of the controller and observer.

The continuous schemes of :mod:`qcar_jax.simulate` assume the observer and
the control law run in continuous time. A real controller samples the
sensors every ``Ts`` seconds, runs a discrete-time observer, and holds its
command between samples. :class:`Digital` describes such a controller and
its parts; ``simulate(..., digital=Digital(...))`` rolls it out
(:func:`simulate_digital` is the jitted rollout), and
:func:`sampled_spectral_radius` / :func:`sampled_abscissa` /
:func:`lowest_stable_rate` say which poles survive the sampled loop.

Timing at sample k (t_k = k Ts), one controller cycle:

1. measure zs, zu (+ bias, + white noise, then ADC quantisation) and form
   y_k = ms_nom zs_m + mu_nom zu_m;
2. the observer's output z_hat_k = C w_k + Du c_k + Dy y_k (C = I, D = 0
   for "zoh" and "euler": the estimate is the predicted state, driven by the
   measurements up to t_{k-1}; "tustin" has a direct feedthrough of y_k);
3. command u_k = F z_hat_k, saturated to |u| <= umax; without delay it is
   applied at once (for "tustin" the algebraic loop u = F(C w + Du u + Dy y)
   is solved in closed form before saturating); with ``delay`` it is applied
   at t_{k+1} and the command applied now is the previous one;
4. the observer is fed the command actually applied, c_k:
   w_{k+1} = Ad w_k + Bu c_k + By y_k;
5. the plant (and the first-order actuator f' = 2 pi f_a (c - f), or f = c
   without one) is integrated accurately to t_{k+1} with c_k held.

Observer discretisations of z' = Acl z + bu u + K y (Acl = A_o - K e1^T):
``"zoh"``: exact for inputs held over the sample, Ad = e^{Ts Acl},
[Bu By] = Ts phi_1(Ts Acl) [bu K] (one matrix exponential of the balanced
observer, the project's :func:`~qcar_jax.integrators.expm`);
``"euler"``: forward Euler, Ad = I + Ts Acl, [Bu By] = Ts [bu K];
``"tustin"``: the bilinear (trapezoidal) map, realised with a feedthrough:
M = I - Ts/2 Acl, Ad = (I + Ts/2 Acl) M^-1, [Bu By] = Ts M^-1 [bu K],
C = M^-1, [Du Dy] = Ts/2 M^-1 [bu K].

Everything is computed in power-of-two balanced observer coordinates (the
gains reach 2e22; the balancing is exact, so only rounding changes).
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .controllers import AbstractController, from_scheme
from .controllers.base import Realisation
from .inputs import check_inputs as _check_inputs
from .inputs import check_scheme
from .integrators import ROAD_NODES, balance, etd_weights, phi_weights, step_matrix
from .loop import N_PLANT, SAMPLED_SIGNALS, plant_block, signal_matrix
from .model import Poles, QuarterCar, check_range
from .roads import stream_block
from .rollout import _PLANT_SIGNALS, PlantState, Reducer, Trajectory, _packed, drive, plant_nl, plant_substep
from .sampling import METHODS, Digital, _unchecked_digital, grid, replace_unchecked

_REEXPORTS = (grid, replace_unchecked)

__all__ = [
    "METHODS",
    "Digital",
    "DiscreteObserver",
    "observer_matrices",
    "discrete_observer",
    "discrete_controller",
    "DiscreteController",
    "rollout_digital",
    "simulate_digital",
    "simulate_samples",
    "Samples",
    "sampled_loop_delta",
    "sampled_spectral_radius",
    "sampled_abscissa",
    "continuous_abscissa",
    "log_radius",
    "lowest_stable_rate",
    "stable_rates",
    "sampled_abscissa_over_mass",
]

_PLANT_DIGITAL = 6  # zs, zs', zu, zu', f (force applied), c (command held)


# ---------------------------------------------------------------------------
# The observer and the control law, as matrices


class ObserverMatrices(NamedTuple):
    """The continuous observer z' = Acl z + bu u + K y and the control law u = F z (original coordinates)."""

    Acl: jax.Array  # (n, n): A_o - K e1^T
    bu: jax.Array  # (n,): b_nom e_eta4 (the model's input direction)
    K: jax.Array  # (n,): output injection
    F: jax.Array  # (n,): control law on the observer state
    c_y: jax.Array  # (2,): y = c_y @ (zs, zu) with the nominal masses [kg]


def _controller(poles: Any, scheme: str | None, m: int) -> AbstractController:
    if isinstance(poles, AbstractController):
        return poles
    check_scheme(scheme)
    return from_scheme(scheme, poles, m)


def observer_matrices(nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4) -> ObserverMatrices:
    """The observer and control law of a chapter ``scheme`` (its family's realisation)."""
    real = _controller(poles, scheme, m).realisation(nominal)
    return ObserverMatrices(Acl=real.A, bu=real.Bu, K=real.By[:, 0], F=real.C, c_y=real.Cy[0])


class DiscreteObserver(NamedTuple):
    """The discrete observer and control law in balanced coordinates (z = d * z_b).

    w_{k+1} = Ad w_k + Bu c_k + By y_k,  z_hat_k = C w_k + Du c_k + Dy y_k,
    u_k = F z_hat_k (F acts on balanced z_b, so F = F_orig * d). ``delta``
    holds the same map in delta form, (Ad - I) / Ts, Bu / Ts, By / Ts, for
    the stability analysis (no cancellation at high sample rates).
    """

    Ad: jax.Array  # (n, n)
    Bu: jax.Array  # (n,)
    By: jax.Array  # (n,)
    C: jax.Array  # (n, n)
    Du: jax.Array  # (n,)
    Dy: jax.Array  # (n,)
    F: jax.Array  # (n,)
    d: jax.Array  # (n,): balancing, z = d * z_b
    dAd: jax.Array  # (n, n): (Ad - I) / Ts
    dBu: jax.Array  # (n,): Bu / Ts
    dBy: jax.Array  # (n,): By / Ts


class DiscreteController(NamedTuple):
    """Any realisation discretised, in balanced coordinates (x_c = d * w_b).

    w_{k+1} = Ad w_k + Bu c_k + By v_k,  x_hat_k = C w_k + Du c_k + Dy v_k,
    u_k = F x_hat_k + Dd v_k (F acts on balanced states, F = C_real * d), v_k = Cy y_m,k.
    ``dAd, dBu, dBy`` hold the delta form (Ad - I) / Ts, Bu / Ts, By / Ts.
    """

    Ad: jax.Array  # (n, n)
    Bu: jax.Array  # (n,)
    By: jax.Array  # (n, p)
    C: jax.Array  # (n, n)
    Du: jax.Array  # (n,)
    Dy: jax.Array  # (n, p)
    F: jax.Array  # (n,)
    Dd: jax.Array  # (p,)
    Cy: jax.Array  # (p, n_meas)
    d: jax.Array  # (n,)
    dAd: jax.Array  # (n, n)
    dBu: jax.Array  # (n,)
    dBy: jax.Array  # (n, p)


def discrete_controller(real: Realisation, Ts: Any, method: str) -> DiscreteController:
    """Discretise the realisation x' = A x + Bu u + By v with sample period ``Ts`` [s].

    ``"zoh"`` (exact for held inputs), ``"euler"`` (forward Euler) or ``"tustin"``
    (bilinear, with a feedthrough), see the module docstring.
    """
    if method not in METHODS:
        raise ValueError(f"Digital.method = {method!r}; allowed: one of {', '.join(METHODS)}")
    n = real.A.shape[0]
    p = real.By.shape[1]
    if n == 0:  # a static law
        z = jnp.zeros((0, 0))
        e, ep = jnp.zeros(0), jnp.zeros((0, p))
        return DiscreteController(z, e, ep, z, e, ep, e, real.D, real.Cy, e, z, e, ep)
    d = jnp.exp2(balance(real.A))
    A = real.A * d[None, :] / d[:, None]
    B = jnp.concatenate([(real.Bu / d)[:, None], real.By / d[:, None]], axis=1)  # (n, 1 + p)
    eye = jnp.eye(n)
    if method == "zoh":
        # phi_1(Ts A) from the augmented exponential, its input columns the identity and B:
        # delta form A phi_1 (no E - I cancellation) and Bd = Ts phi_1 B.
        E, P = phi_weights(Ts * A, Ts * jnp.concatenate([eye, B], axis=1), order=1)
        phi1 = P[0][:, :n] / Ts
        dAd = A @ phi1
        dB = P[0][:, n:] / Ts
        Ad = E
        C, D = eye, jnp.zeros((n, 1 + p))
    elif method == "euler":
        dAd, dB = A, B
        Ad = eye + Ts * A
        C, D = eye, jnp.zeros((n, 1 + p))
    else:  # tustin
        Minv = jnp.linalg.inv(eye - 0.5 * Ts * A)
        dAd = A @ Minv
        dB = Minv @ B
        Ad = eye + Ts * dAd
        C, D = Minv, 0.5 * Ts * dB
    return DiscreteController(
        Ad=Ad,
        Bu=Ts * dB[:, 0],
        By=Ts * dB[:, 1:],
        C=C,
        Du=D[:, 0],
        Dy=D[:, 1:],
        F=real.C * d,
        Dd=real.D,
        Cy=real.Cy,
        d=d,
        dAd=dAd,
        dBu=dB[:, 0],
        dBy=dB[:, 1:],
    )


def sampled_controller_of(ctrl: AbstractController, nominal: QuarterCar, Ts: Any, method: str):
    """``(DiscreteController, S)`` of any family: its own discrete form if it has one (a
    discrete-time design, e.g. :class:`~qcar_jax.controllers.DiscreteStateSpace`), else its
    continuous realisation discretised by ``method``."""
    own = getattr(ctrl, "discrete", None)
    if own is not None:
        dob = own(Ts)
        return dob, ctrl.S
    real = ctrl.realisation(nominal)
    return discrete_controller(real, Ts, method), real.S


def discrete_observer(obs: ObserverMatrices, Ts: Any, method: str) -> DiscreteObserver:
    """Discretise the observer of :func:`observer_matrices` with sample period ``Ts`` [s]."""
    real = Realisation(A=obs.Acl, Bu=obs.bu, By=obs.K[:, None], C=obs.F, D=jnp.zeros(1), Cy=obs.c_y[None, :], S=None)
    dc = discrete_controller(real, Ts, method)
    return DiscreteObserver(
        Ad=dc.Ad,
        Bu=dc.Bu,
        By=dc.By[:, 0],
        C=dc.C,
        Du=dc.Du,
        Dy=dc.Dy[:, 0],
        F=dc.F,
        d=dc.d,
        dAd=dc.dAd,
        dBu=dc.dBu,
        dBy=dc.dBy[:, 0],
    )


def _plant_matrices(car: QuarterCar, wa: Any) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The plant with its actuator: P = [zs, zs', zu, zu', f, c], P' = A P + b_nl nl + b_road zr.

    f is the force applied, c the held command (c' = 0); f' = wa (c - f)
    (``wa`` = 0 without an actuator lag: the rollout then sets f = c at each sample).
    """
    A, b_nl, b_road = plant_block(car, _PLANT_DIGITAL)
    A = A.at[1, 4].set(1.0 / car.ms).at[3, 4].set(-1.0 / car.mu)  # the applied force f
    A = A.at[4, 4].set(-wa).at[4, 5].set(wa)
    return A, b_nl, b_road


# ---------------------------------------------------------------------------
# The rollout


def simulate_digital(car, nominal, poles, road, digital: Digital, *, scheme, n_save, k, n_sub, h, m):
    """The jitted digital rollout of ``(scheme, poles)`` (use ``simulate(..., digital=...)``, which validates)."""
    ctrl = _controller(poles, scheme, m)
    return rollout_digital(car, nominal, ctrl, road, digital, n_save=n_save, k=k, n_sub=n_sub, h=h)


class Samples(NamedTuple):
    """What the controller saw and did at every sample t_k = k Ts, k = 0..T/Ts (shape (n,))."""

    t: jax.Array  # sample times [s]
    zs_meas: jax.Array  # measured zs (bias, noise, quantisation) [m]
    zu_meas: jax.Array  # measured zu [m]
    y: jax.Array  # measured flat output ms_nom zs_meas + mu_nom zu_meas [kg m]
    command: jax.Array  # u computed at t_k, before saturation [N]
    applied: jax.Array  # command held from t_k on (saturated; with delay the one computed at t_{k-1}) [N]


def simulate_samples(
    car: QuarterCar,
    poles: Any,
    road: Any,
    digital: Digital,
    *,
    scheme: str | None = None,
    T: float,
    nominal: QuarterCar | None = None,
    save_dt: float = 1e-3,
    dt: float | None = None,
    m: int = 4,
) -> tuple[Any, Samples]:
    """``simulate(..., digital=digital)`` and the controller's per-sample signals (:class:`Samples`)."""
    if digital is None:
        raise ValueError("digital: simulate_samples needs a Digital")
    ctrl, nominal, (n_save, k, n_sub, h) = _check_inputs(car, poles, road, scheme, T, nominal, save_dt, dt, m, digital)
    return rollout_digital(car, nominal, ctrl, road, digital, n_save=n_save, k=k, n_sub=n_sub, h=h, diagnostics=True)


def _simulate_digital(
    car,
    nominal,
    poles,
    road,
    digital,
    *,
    scheme,
    n_save,
    k,
    n_sub,
    h,
    m,
    diagnostics=False,
    reducer=None,
    checkpoint=True,
):
    """Old entry point of the batch code (``(scheme, poles)``; unchecked)."""
    ctrl = _controller(poles, scheme, m)
    return rollout_digital(
        car,
        nominal,
        ctrl,
        road,
        digital,
        n_save=n_save,
        k=k,
        n_sub=n_sub,
        h=h,
        diagnostics=diagnostics,
        reducer=reducer,
        checkpoint=checkpoint,
    )


class DigitalState(NamedTuple):
    """The digital rollout's carry: the plant (+ actuator) state, the controller state, the next command."""

    plant: PlantState  # balanced [zs, zs', zu, zu', f, c], history, ok
    w: jax.Array  # balanced controller state
    c_next: jax.Array  # the command applied at the next sample (with delay)


def _channels(measures: tuple[str, ...], digital: Digital, nz: jax.Array):
    """Per measured channel: bias, noise and whether it is quantised (the position channels).

    ``nz``: one standard draw scaled to each sensor's RMS, ordered as :data:`NOISE_FIELDS`
    (zs, zu, travel, acc)."""
    zero = jnp.zeros(())
    bias = jnp.stack([digital.bias_zs if s == "zs" else digital.bias_zu if s == "zu" else zero for s in measures])
    col = {"zs": 0, "zu": 1, "travel": 2, "zs_ddot": 3}
    noise = jnp.stack([nz[col[s]] if s in col else zero for s in measures])
    quant = np.array([s in ("zs", "zu", "travel") for s in measures])
    return bias, noise, quant


def _check_measures(measures: tuple[str, ...], lag: bool) -> None:
    for name in measures:
        if name not in SAMPLED_SIGNALS:
            raise ValueError(f"measures: {name!r}; allowed: one of {', '.join(SAMPLED_SIGNALS)}")
    if "zs_ddot" in measures and not lag:
        raise ValueError(
            "Digital.actuator_hz: a controller that measures 'zs_ddot' (a body accelerometer) needs the "
            "actuator model (actuator_hz > 0): the acceleration reads the applied force, a state of it"
        )


def measurement_rows(car: QuarterCar, measures: tuple[str, ...], npl: int) -> jax.Array:
    """``(p, npl)``: the measured signals linearised at rest in the digital plant's first ``npl``
    states [zs, zs', zu, zu', (f)]; the accelerometer row is zs'' = (f - ks d - cs d') / ms.
    (The road height, measured only by idealised families, is not a state: it does not enter.)"""
    rows = []
    for name in measures:
        if name == "zs_ddot":
            A6, _, _ = _plant_matrices(car, 0.0)
            rows.append(A6[1, :npl])
        else:
            M, _ = signal_matrix((name,))
            rows.append(jnp.zeros(npl).at[:N_PLANT].set(M[0]))
    return jnp.stack(rows) if rows else jnp.zeros((0, npl))


@partial(jax.jit, static_argnames=("n_save", "k", "n_sub", "h", "diagnostics", "reducer", "checkpoint", "unroll"))
def rollout_digital(
    car,
    nominal,
    ctrl,
    road,
    digital,
    *,
    n_save,
    k,
    n_sub,
    h,
    diagnostics=False,
    reducer: Reducer | None = None,
    checkpoint: bool = True,
    unroll: int = 1,
):
    """The digital loop of plant ``car`` and ANY controller family ``ctrl`` (its realisation discretised).

    Returns a :class:`Trajectory` (and with ``diagnostics`` the :class:`Samples`), or with
    ``reducer`` (static, see :func:`qcar_jax.rollout.drive`) what it makes of the saved
    samples inside the scan, the same loop body. ``checkpoint`` (static): chunked
    ``jax.checkpoint`` of the scan for reverse mode; ``unroll`` (static): ``lax.scan``
    unrolling of the loop over save intervals (the same values).

    What it reads: the family's ``measures`` sampled every Ts. Noise, bias and the ADC
    step act on the position sensors zs and zu; velocities and the road height (the
    idealised families' signals: skyhook, LQR) are sampled exactly. A semi-active
    family's clip (``ctrl.force``) acts on the sampled signals.
    """
    Ts = n_sub * h
    n_samples = n_save * k
    dob, real_S = sampled_controller_of(ctrl, nominal, Ts, digital.method)
    n = dob.Ad.shape[0]
    measures = ctrl.measures
    a_nom, b_nom = nominal.flat_coefficients()

    lag = digital.has_lag
    wa = 2 * jnp.pi * digital.actuator_hz if lag else 0.0
    A_p, bn_p, br_p = _plant_matrices(car, wa)
    dp = jnp.exp2(balance(A_p))
    A_pb = A_p * dp[None, :] / dp[:, None]
    w = etd_weights(A_pb, bn_p / dp, br_p / dp, h)
    sm = step_matrix(w, dp)

    # The road is read inside the scan: the nodes of plant substep i, and at save point j, formed
    # for a chunk of save intervals at a time (rollout._scan's xs_fn), not one read per step.
    nodes = stream_block(road, h, ROAD_NODES, n_save * k * n_sub)
    save_pt = stream_block(road, k * Ts, (0.0,), n_save + 1)

    def zr_save(j0, length):  # (length, 3): height, slope, curvature at save points j0 ..
        return jnp.concatenate(save_pt(j0, length), axis=-1)

    def road_x(j0, length):  # save intervals j0 ..: the nodes of their k * n_sub substeps, save points j0 + 1 ..
        rows = nodes(j0 * (k * n_sub), length * k * n_sub)[0]
        return rows.reshape(length, k * n_sub, len(ROAD_NODES)), zr_save(j0 + 1, length)

    # Measurement noise per sample (the samples at t = 0 .. T): zs, zu from the key (the stream
    # of earlier versions), the deflection sensor and the accelerometer from fold_in(key, 1).
    _check_measures(measures, lag)
    if digital.key is None:
        noise = jnp.zeros((1, 4))  # the same zeros at every sample
    else:
        rms = jnp.stack([digital.noise_rms_zs, digital.noise_rms_zu])
        noise = jax.random.normal(digital.key, (n_samples + 1, 2)) * rms[None, :]
        if any(s in measures for s in ("travel", "zs_ddot")):
            rms2 = jnp.stack([digital.noise_rms_travel, digital.noise_rms_acc])
            noise2 = jax.random.normal(jax.random.fold_in(digital.key, 1), (n_samples + 1, 2)) * rms2[None, :]
        else:
            noise2 = jnp.zeros((n_samples + 1, 2))
        noise = jnp.concatenate([noise, noise2], axis=1)  # sample s's draws are noise[s] (read in the scan)
    q = digital.quant_step
    umax = digital.umax
    c_y = jnp.stack([nominal.ms, nominal.mu])
    i_zs = measures.index("zs") if "zs" in measures else None
    i_zu = measures.index("zu") if "zu" in measures else None
    feedthrough = digital.method == "tustin"
    # Without delay, the tustin algebraic loop u = F (C w + Du u + Dy v) + Dd v solved for u.
    loop_gain = 1.0 / (1.0 - dob.F @ dob.Du) if feedthrough else 1.0

    def nl(dd, dv, *vel):
        return plant_nl(car.kns, car.cns, dd, dv)

    def measure(P, zr, nz):
        source = {"zs": P[0], "zs_dot": P[1], "zu": P[2], "zu_dot": P[3], "zr": zr, "travel": P[0] - P[2]}
        if "zs_ddot" in measures:  # the accelerometer: zs'' with the applied force f and the nonlinearity
            source["zs_ddot"] = A_p[1] @ P + bn_p[1] * plant_nl(car.kns, car.cns, P[0] - P[2], P[1] - P[3])
        bias, noise_k, quant = _channels(measures, digital, nz)
        raw = jnp.stack([source[s] for s in measures]) + bias + noise_k
        qs = jnp.where(q > 0, q, 1.0)
        rounded = jnp.where(q > 0, qs * jnp.round(raw / qs), raw)
        meas = rounded if quant.all() else jnp.where(quant, rounded, raw)
        zs_m = meas[i_zs] if i_zs is not None else P[0]
        zu_m = meas[i_zu] if i_zu is not None else P[2]
        pos = jnp.stack([zs_m, zu_m])
        return dob.Cy @ meas, meas, c_y @ pos, pos

    def sample(carry, nz, zr):
        """The controller cycle at a sample instant: measure, command, controller update."""
        Pb, hist, ok = carry.plant
        wb, c_prev = carry.w, carry.c_next
        P = dp * Pb
        v, meas, y, pos = measure(P, zr, nz)
        if digital.delay:
            c = c_prev
            z_hat = dob.C @ wb + dob.Du * c + dob.Dy @ v
            u = ctrl.force(dob.F @ z_hat + dob.Dd @ v, meas)
            c_next = jnp.clip(u, -umax, umax)
        else:
            u = ctrl.force(loop_gain * (dob.F @ (dob.C @ wb + dob.Dy @ v) + dob.Dd @ v), meas)
            c = jnp.clip(u, -umax, umax)
            z_hat = dob.C @ wb + dob.Du * c + dob.Dy @ v
            c_next = c
        wb_new = dob.Ad @ wb + dob.Bu * c + dob.By @ v
        P_new = P.at[5].set(c)
        if not lag:
            P_new = P_new.at[4].set(c)
        good = ok & jnp.isfinite(jnp.sum(wb_new)) & jnp.isfinite(c)
        new = DigitalState(PlantState(P_new / dp, hist, good), wb_new, c_next)
        carry = jax.tree.map(lambda a, b: jnp.where(good, a, b), new, carry)
        diag = jnp.stack([pos[0], pos[1], y, u, c]) if diagnostics else None
        # the command computed at the limit (a held, frozen sample of a diverged loop counts as 0)
        sat = (good & (jnp.abs(u) >= umax)).astype(jnp.float64)
        return carry, (z_hat, diag, sat)

    def substep(carry, zr4):
        return carry._replace(plant=plant_substep(sm, dp, nl, 2, carry.plant, zr4)), None

    def period(carry, x):
        """Integrate the plant over sample period s (to sample s + 1; ``rows``: its substeps' road
        nodes), then run the controller cycle at its end."""
        s, rows = x
        if n_sub == 1:
            carry, _ = substep(carry, rows[0])
        else:
            carry, _ = jax.lax.scan(substep, carry, rows)
        nz = noise[jnp.minimum(s + 1, noise.shape[0] - 1)]
        return sample(carry, nz, rows[-1][-1])

    signals = _digital_outputs(car, nominal, ctrl, A_p, bn_p, br_p, dp, a_nom, b_nom)

    def outputs(raw):
        out = signals(raw["X"], raw["z_hat"] * dob.d, raw["zr3"]) | {"ok": raw["ok"], "saturated": raw["sat"]}
        if "samples" in raw:
            out["samples"] = raw["samples"]
        return out if reducer is not None else _packed(out)

    def kept(carry, z_hat, zr3, sat):
        return dict(X=carry.plant.X, ok=carry.plant.ok, z_hat=z_hat, zr3=zr3, sat=sat)

    def advance(carry, x):
        carry, j = carry  # j: save intervals done
        rows, zr3 = x
        if k == 1:
            carry, (z_hat, diag, sat) = period(carry, (j, rows))
            diag = None if diag is None else diag[None]
        else:
            periods = (j * k + jnp.arange(k, dtype=jnp.int32), rows.reshape((k, n_sub) + rows.shape[1:]))
            carry, (z_hats, diag, sats) = jax.lax.scan(period, carry, periods)
            z_hat, sat = z_hats[-1], jnp.mean(sats)
        raw = kept(carry, z_hat, zr3, sat)
        if diagnostics:
            raw["samples"] = diag
        return (carry, j + 1), raw

    Np = _PLANT_DIGITAL
    carry0 = DigitalState(
        PlantState(jnp.zeros(Np), jnp.zeros(len(ROAD_NODES)), jnp.array(True)), jnp.zeros(n), jnp.array(0.0)
    )
    zr3_0 = zr_save(0, 1)[0]
    carry0, (z_hat0, diag0, sat0) = sample(carry0, noise[0], zr3_0[0])
    first = outputs(kept(carry0, z_hat0, zr3_0, sat0))
    if diagnostics:
        if reducer is not None:
            raise ValueError("rollout_digital: diagnostics need the stored samples (no reducer)")
        first["samples"] = jnp.zeros((k, 5))  # a placeholder, dropped below
    carry0 = (carry0, jnp.array(0, dtype=jnp.int32))
    kw = dict(outputs=outputs, car=car, reducer=reducer, checkpoint=checkpoint, unroll=unroll, xs_fn=road_x)
    outs = drive(advance, carry0, None, n_save, first, **kw)
    if reducer is not None:
        return outs
    samples = outs.pop("samples", None)
    if samples is not None:
        samples = samples[1:]
    plant, est, truth = outs["plant"], outs["estimates"], outs["truth"]
    extra = {"x_hat": outs["x_hat"]} if "x_hat" in outs else {}
    traj = Trajectory(
        t=jnp.arange(n_save + 1) * (k * Ts),
        **{name: plant[:, i] for i, name in enumerate(_PLANT_SIGNALS)},
        disturbance=truth[:, 4],
        disturbance_hat=est[:, 4],
        flat=truth[:, :4],
        flat_hat=est[:, :4],
        ok=outs["ok"],
        save_dt=k * Ts,
        saturated=outs["saturated"],
        **extra,
    )
    if not diagnostics:
        return traj
    sm_all = jnp.concatenate([diag0[None], samples.reshape(n_samples, 5)])
    return traj, Samples(jnp.arange(n_samples + 1) * Ts, *(sm_all[:, i] for i in range(5)))


def _digital_outputs(car, nominal, ctrl, A, bn, br, dp, a_nom, b_nom):
    """Signals at a saved instant (right limits: after that sample's command update).

    ``u`` is the force applied, f. The flat output's derivatives come from
    P' = A P + b_nl nl + b_road zr differentiated along the trajectory (as in
    the continuous simulator), and the true disturbance from y'''' like the
    observer's model: y'''' + a . y - b f (model) or y'''' - b f (lumped).
    Estimates: the observer's eta1..eta4, xi1 (chapter families), else zeros;
    a Kalman family's x_hat.
    """
    ms_n, mu_n = nominal.ms, nominal.mu
    observer = ctrl.estimates == "observer"
    kalman = ctrl.estimates == "kalman"

    def outputs(Pb, z_hat, zr3):
        zr, zr_d, zr_dd = zr3[0], zr3[1], zr3[2]
        P = dp * Pb
        zs, zs_d, zu, zu_d, f = P[0], P[1], P[2], P[3], P[4]
        d0, v0 = zs - zu, zs_d - zu_d
        nl0 = car.kns * d0**3 + car.cns * v0 * jnp.abs(v0)
        P1 = A @ P + bn * nl0 + br * zr
        d1, v1 = P1[0] - P1[2], P1[1] - P1[3]
        nl1 = 3 * car.kns * d0**2 * d1 + 2 * car.cns * jnp.abs(v0) * v1
        P2 = A @ P1 + bn * nl1 + br * zr_d
        d2, v2 = P2[0] - P2[2], P2[1] - P2[3]
        nl2 = 6 * car.kns * d0 * d1**2 + 3 * car.kns * d0**2 * d2
        nl2 = nl2 + 2 * car.cns * (jnp.sign(v0) * v1**2 + jnp.abs(v0) * v2)
        P3 = A @ P2 + bn * nl2 + br * zr_dd
        y = jnp.stack([ms_n * zs + mu_n * zu, ms_n * zs_d + mu_n * zu_d, ms_n * P1[1] + mu_n * P1[3]])
        y = jnp.concatenate([y, (ms_n * P2[1] + mu_n * P2[3])[None]])
        y4 = ms_n * P3[1] + mu_n * P3[3]
        disturbance = y4 - b_nom * f if ctrl.lumped else y4 + a_nom @ y - b_nom * f
        out = dict(
            plant=dict(zip(_PLANT_SIGNALS, (zs, zs_d, zu, zu_d, zr, zr_d, f, P1[1], P1[3]), strict=True)),
            estimates=z_hat[:5] if observer else jnp.zeros(5),
            truth=jnp.concatenate([y, disturbance[None]]),
        )
        if kalman:
            out["x_hat"] = z_hat[:5]
        return out

    return outputs


# ---------------------------------------------------------------------------
# Stability of the sampled-data loop, linearised at rest


def _phi1(A: jax.Array, h: Any) -> jax.Array:
    """phi_1(h A) = sum_k (h A)^k / (k + 1)! (balanced A)."""
    n = A.shape[0]
    _, P = phi_weights(h * A, h * jnp.eye(n), order=1)
    return P[0] / h


def sampled_loop_delta(
    car: QuarterCar, nominal: QuarterCar, poles: Any, scheme: str | None, digital: Digital, m: int = 4
) -> jax.Array:
    """Delta form of the loop's one-period map: Phi = I + Ts * Delta (balanced error coordinates).

    Any controller family (``poles`` a controller object, or today's ``(poles, scheme)``).
    State [plant x (4, + the actuator force f with a lag), controller w (n), (+ the
    delayed command with ``delay``)]; linearised at rest (the spring and damper
    nonlinearities have zero slope there; saturation, quantisation and a semi-active
    clip are left out, noise and bias do not enter). The eigenvalues mu of Delta give
    those of the monodromy matrix as 1 + Ts mu without the cancellation of forming
    I + Ts Delta.
    """
    ctrl = _controller(poles, scheme, m)
    Ts = digital.Ts
    dob, real_S = sampled_controller_of(ctrl, nominal, Ts, digital.method)
    lag = digital.has_lag
    wa = 2 * jnp.pi * digital.actuator_hz if lag else 0.0
    A6, _, _ = _plant_matrices(car, wa)
    if lag:  # states zs, zs', zu, zu', f; input c
        Ap, Bp = A6[:5, :5], A6[:5, 5]
    else:  # states zs, zs', zu, zu'; input f = c
        Ap, Bp = A6[:4, :4], A6[:4, 4]
    npl = Ap.shape[0]
    # Plant: x_{k+1} = x_k + Ts (Ap phi1 x_k + phi1 Bp c_k), in balanced coordinates.
    dpl = jnp.exp2(balance(Ap))
    Apb = Ap * dpl[None, :] / dpl[:, None]
    phi = _phi1(Apb, Ts)
    dPx = (Apb @ phi) * dpl[:, None] / dpl[None, :]
    dPc = (phi @ (Bp / dpl)) * dpl
    # Controller in its balanced coordinates; v = Cx @ x.
    _check_measures(ctrl.measures, lag)
    Cx = dob.Cy @ measurement_rows(car, ctrl.measures, npl)
    z = jnp.zeros(npl)
    D, _, _, _ = sampled_loop_blocks(dob, dPx, dPc, z, Cx, jnp.zeros(Cx.shape[0]), Ts, digital.delay)
    Delta, _, _, _ = error_coordinates(D, real_S / dob.d[:, None], npl)
    return Delta


def sampled_loop_blocks(dob, dPx, dPc, dPr, Cx, Cr, Ts, delay: bool):
    """The delta form D of the loop's one-period map (x_{k+1} = x_k + Ts (D x_k + G zr_k)) in the
    plant's and the controller's balanced coordinates, its road column G and the command row.

    ``dPx``, ``dPc``, ``dPr``: the plant's delta map of its state, the held command and the held road;
    ``Cx``, ``Cr``: the controller's inputs v = Cx x + Cr zr. Returns ``(D, G, c_row, c_road)``,
    the command applied at t_k being c_row @ state + c_road zr_k (with ``delay`` an extra state).
    Shared by :func:`sampled_loop_delta` and :func:`qcar_jax.interop.sampled_matrices`."""
    npl, n = dPx.shape[0], dob.dAd.shape[0]
    F_C = dob.F @ dob.C
    Fv = dob.F @ dob.Dy + dob.Dd  # command = F_C w + F Du c + Fv v
    if delay:
        # Extra state: the command applied next sample. c_k = state; c_next = F z_hat + Dd v.
        N = npl + n + 1
        ic = npl + n
        D = jnp.zeros((N, N))
        D = D.at[:npl, :npl].set(dPx).at[:npl, ic].set(dPc)
        D = D.at[npl:ic, :npl].set(dob.dBy @ Cx)
        D = D.at[npl:ic, npl:ic].set(dob.dAd).at[npl:ic, ic].set(dob.dBu)
        D = D.at[ic].set(jnp.concatenate([Fv @ Cx, F_C, (dob.F @ dob.Du)[None] - 1.0]) / Ts)
        G = jnp.zeros(N).at[:npl].set(dPr).at[npl:ic].set(dob.dBy @ Cr).at[ic].set(Fv @ Cr / Ts)
        return D, G, jnp.zeros(N).at[ic].set(1.0), jnp.zeros(())  # the command applied: the state
    g = 1.0 / (1.0 - dob.F @ dob.Du)
    kx, kw, kr = g * Fv @ Cx, g * F_C, g * Fv @ Cr  # c_k = kx x + kw w + kr zr
    N = npl + n
    D = jnp.zeros((N, N))
    D = D.at[:npl, :npl].set(dPx + jnp.outer(dPc, kx)).at[:npl, npl:].set(jnp.outer(dPc, kw))
    D = D.at[npl:, :npl].set(dob.dBy @ Cx + jnp.outer(dob.dBu, kx))
    D = D.at[npl:, npl:].set(dob.dAd + jnp.outer(dob.dBu, kw))
    G = jnp.zeros(N).at[:npl].set(dPr + dPc * kr).at[npl:].set(dob.dBy @ Cr + dob.dBu * kr)
    return D, G, jnp.concatenate([kx, kw]), kr


def error_coordinates(D, S, npl: int):
    """``(Delta, s, T, Ti)``: D in error coordinates (controller state w - S x, S the true controller
    state in its balanced units), balanced by the power-of-two diagonal s: Delta = (T D Ti) s / s'."""
    N, n = D.shape[0], S.shape[0]
    T = jnp.eye(N).at[npl : npl + n, :N_PLANT].set(-S)
    Ti = jnp.eye(N).at[npl : npl + n, :N_PLANT].set(S)
    Dy = T @ D @ Ti
    s = jnp.exp2(balance(Dy))
    return Dy * s[None, :] / s[:, None], s, T, Ti


@jax.custom_jvp
def log_radius(Delta: jax.Array, Ts: jax.Array) -> jax.Array:
    """log of the spectral radius of I + Ts Delta, from the eigenvalues mu of Delta.

    |1 + Ts mu|^2 = 1 + Ts (2 Re mu + Ts |mu|^2): log1p of the second term, so
    modes with |Ts mu| << 1 keep their digits. Custom derivative at a simple
    eigenvalue (replaced by 0 where not finite, as for the spectral abscissa).
    """
    mu = jnp.linalg.eigvals(Delta)
    return jnp.max(_half_log1p(mu, Ts))


def _half_log1p(mu, Ts):
    x = Ts * (2 * mu.real + Ts * (mu.real**2 + mu.imag**2))
    return 0.5 * jnp.log1p(jnp.maximum(x, -1.0 + 1e-300))


@log_radius.defjvp
def _log_radius_jvp(primals, tangents):
    (D, Ts), (dD, dTs) = primals, tangents
    mu, V = jnp.linalg.eig(D)
    vals = _half_log1p(mu, Ts)
    k = jnp.argmax(vals)
    v = V[:, k]
    u = jnp.linalg.solve(V.T, jax.nn.one_hot(k, D.shape[0], dtype=V.dtype))
    G = jnp.outer(u, v) / (u @ v)  # d mu = sum G * dD (complex)
    m_k = mu[k]
    lam = 1.0 + Ts * m_k
    # d log|lam| = Re(conj(lam) d lam) / |lam|^2, d lam = Ts d mu + mu d Ts.
    # Coefficients from primals only (the tangent map stays linear and transposable).
    c = jnp.conj(lam) / jnp.maximum(jnp.abs(lam) ** 2, 1e-300)
    g_D = jnp.real(c * Ts * G)
    g_T = jnp.real(c * m_k)
    ok = jnp.all(jnp.isfinite(g_D)) & jnp.isfinite(g_T)
    g_D, g_T = jnp.where(ok, g_D, 0.0), jnp.where(ok, g_T, 0.0)
    return vals[k], jnp.sum(g_D * dD) + g_T * dTs


def sampled_abscissa(
    car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, digital: Digital, m: int = 4
) -> jax.Array:
    """log(spectral radius) / Ts [1/s]: the sampled loop's slowest decay rate, < 0 means stable.

    Comparable with (and, as Ts -> 0 without delay and lag, converging to) the
    continuous loop's spectral abscissa, so the same stability penalty applies.
    Differentiable in the poles, the car and ``digital.Ts``.
    """
    D = sampled_loop_delta(car, nominal, poles, scheme, digital, m)
    Ts = jnp.asarray(digital.Ts, dtype=jnp.float64)
    return log_radius(D, Ts) / Ts


def sampled_spectral_radius(
    car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, digital: Digital, m: int = 4
) -> jax.Array:
    """Spectral radius of the linearised sampled-data loop's one-period map (< 1: stable)."""
    D = sampled_loop_delta(car, nominal, poles, scheme, digital, m)
    return jnp.exp(log_radius(D, jnp.asarray(digital.Ts, dtype=jnp.float64)))


def continuous_abscissa(
    car: QuarterCar, nominal: QuarterCar, poles: Any, scheme: str | None, actuator_hz: Any = None, m: int = 4
) -> jax.Array:
    """Spectral abscissa [1/s] of the continuous loop, with an optional first-order actuator (any family).

    Without the actuator this is :func:`qcar_jax.stability.closed_loop_abscissa`. With one,
    the controller's own model input is the command c (what it computes), the plant gets f.
    """
    from .stability import closed_loop_abscissa, spectral_abscissa

    ctrl = _controller(poles, scheme, m)
    if actuator_hz is None:
        return closed_loop_abscissa(car, nominal, ctrl, ctrl.scheme, m)
    real = ctrl.realisation(nominal)
    n = real.A.shape[0]
    A6, _, _ = _plant_matrices(car, 2 * jnp.pi * actuator_hz)
    Ap, Bp = A6[:5, :5], A6[:5, 5]
    _check_measures(ctrl.measures, True)
    Cx = real.Cy @ measurement_rows(car, ctrl.measures, 5)
    Dx = real.D @ Cx  # c = C x_c + Dx x
    N = 5 + n
    A = jnp.zeros((N, N))
    A = A.at[:5, :5].set(Ap + jnp.outer(Bp, Dx)).at[:5, 5:].set(jnp.outer(Bp, real.C))
    A = A.at[5:, :5].set(real.By @ Cx + jnp.outer(real.Bu, Dx)).at[5:, 5:].set(real.A + jnp.outer(real.Bu, real.C))
    S = real.S
    T = jnp.eye(N).at[5:, :N_PLANT].set(-S)
    Ti = jnp.eye(N).at[5:, :N_PLANT].set(S)
    Ay = T @ A @ Ti
    e = jnp.exp2(balance(Ay))
    return spectral_abscissa(Ay * e[None, :] / e[:, None])


@partial(jax.jit, static_argnames=("method", "delay", "lag"))
def _abscissa_over_rates(car, nominal, ctrl, Ts, act, *, method, delay, lag):
    def one(ts):
        dig = _unchecked_digital(ts, method, delay, act if lag else None)
        return sampled_abscissa(car, nominal, ctrl, None, dig)

    return jax.vmap(one)(Ts)


def stable_rates(
    car: QuarterCar,
    nominal: QuarterCar,
    poles: Poles,
    scheme: str,
    digital: Digital,
    rates_hz: Any,
    m: int = 4,
) -> np.ndarray:
    """:func:`sampled_abscissa` [1/s] at each sample rate in ``rates_hz`` (other settings from ``digital``)."""
    rates = np.asarray(rates_hz, dtype=float)
    check_range("rates_hz", rates, low=0.0, unit="Hz")
    act, static = _linear_settings(digital)
    out = _abscissa_over_rates(car, nominal, _controller(poles, scheme, m), jnp.asarray(1.0 / rates), act, **static)
    return np.asarray(out)


def _linear_settings(digital: Digital) -> tuple[jax.Array, dict]:
    """What of ``digital`` enters the linearised sampled loop besides Ts: the actuator rate (an
    argument; 1 where there is no actuator) and the static method, delay and lag."""
    act = jnp.asarray(digital.actuator_hz if digital.has_lag else 1.0, dtype=jnp.float64)
    return act, dict(method=digital.method, delay=digital.delay, lag=digital.has_lag)


@partial(jax.jit, static_argnames=("method", "delay", "lag"))
def _abscissa_over_mass(plant, nominal, ctrl, ms, Ts, act, *, method, delay, lag):
    from .stability import _with_ms

    dig = _unchecked_digital(Ts, method, delay, act if lag else None)
    return jax.vmap(lambda x: sampled_abscissa(_with_ms(plant, x), nominal, ctrl, None, dig))(ms)


def sampled_abscissa_over_mass(
    plant: QuarterCar, nominal: QuarterCar, poles: Any, scheme: str | None, digital: Digital, ms: Any, m: int = 4
) -> np.ndarray:
    """:func:`sampled_abscissa` [1/s] for each sprung mass in ``ms`` [kg] (the plant's other fields
    from ``plant``; the controller designed on ``nominal``): < 0 where the linearised sampled loop
    is stable (spectral radius ``exp(Ts * value) < 1``).

    Only the settings that enter the linearised loop are taken from ``digital`` (Ts, method,
    delay, actuator); one program is compiled per controller structure and grid size, then each
    mass costs one eigenvalue problem. A loop over masses calling :func:`sampled_spectral_radius`
    outside ``jax.jit`` instead runs op by op (measured on the chapter's design: 12.5 s for the
    first call, 0.7 s for each further one). Any controller family (``poles`` a controller
    object with ``scheme=None``, or the chapter's ``(poles, scheme)``).
    """
    grid = np.asarray(ms, dtype=float)
    if grid.ndim != 1 or grid.size == 0:
        raise ValueError(f"ms: allowed a non-empty 1-D grid of sprung masses [kg], got shape {grid.shape}")
    check_range("ms", grid, low=0.0, unit="kg")
    act, static = _linear_settings(digital)
    Ts = jnp.asarray(digital.Ts, dtype=jnp.float64)
    out = _abscissa_over_mass(plant, nominal, _controller(poles, scheme, m), jnp.asarray(grid), Ts, act, **static)
    return np.asarray(out)


def lowest_stable_rate(
    car: QuarterCar,
    nominal: QuarterCar,
    poles: Poles,
    scheme: str,
    digital: Digital,
    *,
    rate_range: tuple[float, float] = (10.0, 1e9),
    n: int = 241,
    refine: int = 4,
    rtol: float = 1e-6,
    m: int = 4,
) -> float:
    """The lowest sample rate [Hz] from which the linearised sampled loop stays stable up to ``rate_range[1]``.

    Scans ``n`` rates log-spaced over ``rate_range``, takes the highest rate
    at which :func:`sampled_abscissa` is >= 0 (nan if the top rate is
    unstable; ``rate_range[0]`` if every rate is stable), and rescans (up to
    ``refine`` times, until the bracket is within ``rtol``) between it and the
    next grid rate; returns the stable end of the bracket. Settings other than
    Ts (method, delay, actuator) come from ``digital``.
    """
    lo, hi = rate_range
    check_range("rate_range[0]", lo, low=0.0, unit="Hz")
    check_range("rate_range[1]", hi, low=float(lo), unit="Hz")
    rates = np.geomspace(lo, hi, n)
    sig = stable_rates(car, nominal, poles, scheme, digital, rates, m)
    stable = np.isfinite(sig) & (sig < 0)
    if not stable[-1]:
        return math.nan
    if stable.all():
        return float(lo)
    for _ in range(refine):
        i = int(np.nonzero(~stable)[0][-1])
        if rates[i + 1] / rates[i] - 1 < rtol:
            break
        # a finer grid of the same size (no recompilation) between the last unstable rate and the next
        rates = np.geomspace(rates[i], rates[i + 1], n)
        sig = stable_rates(car, nominal, poles, scheme, digital, rates, m)
        stable = np.isfinite(sig) & (sig < 0)
        stable[0] = False
    return float(rates[i + 1])
