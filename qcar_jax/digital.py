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

import dataclasses
import math
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .closed_loop import N_PLANT, check_scheme, plant_block, true_observer_state
from .gains import controller_alpha, design_coefficients, n_disturbance_states, observer_gains
from .integrators import ROAD_NODES, balance, etd_weights, phi_weights, step_matrix
from .model import Poles, QuarterCar, _concrete, as_leaves, check_numeric, check_range, pytree_dataclass
from .roads import _check_key, on_grid

__all__ = [
    "METHODS",
    "Digital",
    "DiscreteObserver",
    "observer_matrices",
    "discrete_observer",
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
]

METHODS = ("zoh", "euler", "tustin")
_PLANT_DIGITAL = 6  # zs, zs', zu, zu', f (force applied), c (command held)


@pytree_dataclass
class Digital:
    """Settings of a digital controller and its sensors and actuator (a pytree).

    Leaves (differentiable where that makes sense; validated when concrete):

    Attributes:
      Ts: sample period [s], > 0. ``simulate`` needs it concrete (it sets the grid).
      noise_rms_zs, noise_rms_zu: RMS of white measurement noise on zs, zu [m], >= 0
        (independent Gaussian samples, one per controller sample; needs ``key``).
      quant_step: ADC quantisation step of zs and zu [m], >= 0 (0: off);
        measured = step * round(value / step).
      umax: actuator force limit [N], > 0 (inf: off); the command is clipped.
      actuator_hz: bandwidth of a first-order actuator [Hz], > 0 (``None`` or inf: off,
        the force equals the held command).
      bias_zs, bias_zu: constant sensor biases [m] (finite).
      key: ``jax.random.PRNGKey`` for the noise (required if any noise RMS > 0).

    Static:
      method: observer discretisation, ``"zoh"`` | ``"euler"`` | ``"tustin"``.
      delay: one-sample computation delay (the command computed at t_k is applied at t_{k+1}).
    """

    Ts: Any  # sample period [s]
    method: str = dataclasses.field(default="zoh", metadata=dict(static=True))
    delay: bool = dataclasses.field(default=False, metadata=dict(static=True))
    noise_rms_zs: Any = 0.0  # [m]
    noise_rms_zu: Any = 0.0  # [m]
    quant_step: Any = 0.0  # [m], 0: off
    umax: Any = math.inf  # [N], inf: off
    actuator_hz: Any = None  # [Hz], None: off
    bias_zs: Any = 0.0  # [m]
    bias_zu: Any = 0.0  # [m]
    key: Any = None  # PRNG key for the noise

    def __post_init__(self) -> None:
        if not isinstance(self.method, str) or self.method not in METHODS:
            raise ValueError(f"Digital.method = {self.method!r}; allowed: one of {', '.join(METHODS)}")
        if not isinstance(self.delay, (bool, np.bool_)):
            raise ValueError(f"Digital.delay = {self.delay!r}; allowed: True or False")
        object.__setattr__(self, "delay", bool(self.delay))
        a = _concrete(self.actuator_hz) if self.actuator_hz is not None else None
        if a is not None and a.ndim == 0 and a == np.inf:
            object.__setattr__(self, "actuator_hz", None)
        key = self.key
        noise_raw = {name: _concrete(getattr(self, name)) for name in ("noise_rms_zs", "noise_rms_zu")}
        Ts = self.Ts
        as_leaves(self)
        object.__setattr__(self, "key", key)
        if isinstance(Ts, (int, float, np.number)) and not isinstance(Ts, bool):
            # kept a Python float: simulate needs it concrete (it sets the grid), also
            # when the Digital is built inside traced code
            object.__setattr__(self, "Ts", float(Ts))
        check_range("Digital.Ts", self.Ts, low=0.0, unit="s")
        check_range("Digital.noise_rms_zs", self.noise_rms_zs, low=0.0, low_inclusive=True, unit="m")
        check_range("Digital.noise_rms_zu", self.noise_rms_zu, low=0.0, low_inclusive=True, unit="m")
        check_range("Digital.quant_step", self.quant_step, low=0.0, low_inclusive=True, unit="m")
        u = check_numeric("Digital.umax", self.umax)
        if u is not None and (u.size == 0 or np.any(np.isnan(u)) or np.any(u <= 0)):
            bad = "empty" if u.size == 0 else f"= {float(u.ravel()[np.argmax(~(u.ravel() > 0))]):g} is out of range"
            raise ValueError(f"Digital.umax {bad}; allowed range is (0, inf] N")
        if self.actuator_hz is not None:
            check_range("Digital.actuator_hz", self.actuator_hz, low=0.0, unit="Hz")
        check_range("Digital.bias_zs", self.bias_zs, unit="m")
        check_range("Digital.bias_zu", self.bias_zu, unit="m")
        if self.key is not None:
            _check_key("Digital.key", self.key)
        if self.key is None:
            # (a traced noise level needs a key too: it may be positive)
            for name, c in noise_raw.items():
                if c is None or np.any(c > 0):
                    v = "traced" if c is None else f"{float(np.max(c)):g} m"
                    raise ValueError(
                        f"Digital.key: measurement noise (Digital.{name} = {v}) needs a seed: "
                        "pass key=jax.random.PRNGKey(seed)"
                    )

    @classmethod
    def at_rate(cls, rate_hz: float, **kwargs: Any) -> Digital:
        """The same settings from a sample rate [Hz] (> 0) instead of a period."""
        check_range("controller_rate", rate_hz, low=0.0, unit="Hz")
        with np.errstate(over="ignore", divide="ignore"):
            Ts = 1.0 / rate_hz
        if not np.all(np.isfinite(Ts)):
            raise ValueError(
                f"controller_rate = {rate_hz:g} Hz: its period 1 / rate overflows; allowed range is (0, inf] Hz"
            )
        return cls(Ts=Ts, **kwargs)

    def replace(self, **changes: Any) -> Digital:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)

    @property
    def has_lag(self) -> bool:
        return self.actuator_hz is not None


# ---------------------------------------------------------------------------
# The observer and the control law, as matrices


class ObserverMatrices(NamedTuple):
    """The continuous observer z' = Acl z + bu u + K y and the control law u = F z (original coordinates)."""

    Acl: jax.Array  # (n, n): A_o - K e1^T
    bu: jax.Array  # (n,): b_nom e_eta4 (the model's input direction)
    K: jax.Array  # (n,): output injection
    F: jax.Array  # (n,): control law on the observer state
    c_y: jax.Array  # (2,): y = c_y @ (zs, zu) with the nominal masses [kg]


def observer_matrices(nominal: QuarterCar, poles: Poles, scheme: str, m: int = 4) -> ObserverMatrices:
    """The observer and control law of ``scheme`` (the blocks of :func:`~qcar_jax.closed_loop`)."""
    check_scheme(scheme)
    r = n_disturbance_states(m)
    n = 4 + r
    a_nom, b_nom = nominal.flat_coefficients()
    alpha = controller_alpha(poles.wc, poles.zc)
    c = design_coefficients(poles.wo, poles.zo, poles.po, m)
    model_based = scheme in ("model", "passive")
    K = observer_gains(c, a_nom if model_based else None)
    A_o = jnp.zeros((n, n)).at[jnp.arange(n - 1), jnp.arange(1, n)].set(1.0)
    if model_based:
        A_o = A_o.at[3, :4].add(-a_nom)
    Acl = A_o.at[:, 0].add(-K)
    if scheme == "passive":
        F = jnp.zeros(n)
    else:
        eta_part = (a_nom - alpha) if scheme == "model" else -alpha
        F = jnp.concatenate([eta_part, jnp.array([-1.0]), jnp.zeros(r - 1)]) / b_nom
    bu = jnp.zeros(n).at[3].set(b_nom)
    return ObserverMatrices(Acl=Acl, bu=bu, K=K, F=F, c_y=jnp.stack([nominal.ms, nominal.mu]))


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


def discrete_observer(obs: ObserverMatrices, Ts: Any, method: str) -> DiscreteObserver:
    """Discretise the observer of :func:`observer_matrices` with sample period ``Ts`` [s]."""
    if method not in METHODS:
        raise ValueError(f"Digital.method = {method!r}; allowed: one of {', '.join(METHODS)}")
    n = obs.Acl.shape[0]
    d = jnp.exp2(balance(obs.Acl))
    A = obs.Acl * d[None, :] / d[:, None]
    B = jnp.stack([obs.bu / d, obs.K / d], axis=1)  # (n, 2)
    eye = jnp.eye(n)
    if method == "zoh":
        # phi_1(Ts A) from the augmented exponential, its input columns the identity and B:
        # delta form A phi_1 (no E - I cancellation) and Bd = Ts phi_1 B.
        E, P = phi_weights(Ts * A, Ts * jnp.concatenate([eye, B], axis=1), order=1)
        phi1 = P[0][:, :n] / Ts
        dAd = A @ phi1
        dB = P[0][:, n:] / Ts
        Ad = E
        C, D = eye, jnp.zeros((n, 2))
    elif method == "euler":
        dAd, dB = A, B
        Ad = eye + Ts * A
        C, D = eye, jnp.zeros((n, 2))
    else:  # tustin
        Minv = jnp.linalg.inv(eye - 0.5 * Ts * A)
        dAd = A @ Minv
        dB = Minv @ B
        Ad = eye + Ts * dAd
        C, D = Minv, 0.5 * Ts * dB
    return DiscreteObserver(
        Ad=Ad,
        Bu=Ts * dB[:, 0],
        By=Ts * dB[:, 1],
        C=C,
        Du=D[:, 0],
        Dy=D[:, 1],
        F=obs.F * d,
        d=d,
        dAd=dAd,
        dBu=dB[:, 0],
        dBy=dB[:, 1],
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


def grid(T: float, save_dt: float, Ts: float, dt: float | None) -> tuple[int, int, int, float]:
    """(n_save, samples per save, substeps per sample, substep) of a digital rollout; errors name the field."""
    check_range("Digital.Ts", Ts, low=0.0, unit="s")
    if not (T / save_dt) * (save_dt / Ts) <= 2**31 - 1:
        raise ValueError(f"Digital.Ts = {Ts:g} s: T / Ts = {T / Ts:.3g} samples; allowed at most 2**31 - 1")
    k = int(round(save_dt / Ts))
    if k < 1 or abs(k * Ts - save_dt) > 1e-9 * save_dt:
        raise ValueError(
            f"Digital.Ts = {Ts:g} s must divide save_dt = {save_dt:g} s (a whole number of samples per saved point)"
        )
    n_save = int(round(T / save_dt))
    if dt is None:
        n_sub = max(1, int(math.ceil(Ts / 1e-3 - 1e-9)))  # plant substeps of at most 1 ms
    else:
        check_range("dt", dt, low=0.0, high=float(Ts), unit="s")
        if not n_save * k * (Ts / dt) <= 2**31 - 1:
            raise ValueError(f"dt = {dt:g} s: T / dt = {n_save * k * (Ts / dt):.3g} steps; allowed at most 2**31 - 1")
        n_sub = int(round(Ts / dt))
        if abs(n_sub * dt - Ts) > 1e-9 * Ts:
            raise ValueError(f"dt = {dt:g} s must divide Digital.Ts = {Ts:g} s")
    return n_save, k, n_sub, Ts / n_sub


def simulate_digital(car, nominal, poles, road, digital: Digital, *, scheme, n_save, k, n_sub, h, m):
    """The jitted digital rollout (use ``simulate(..., digital=...)``, which validates the arguments)."""
    return _simulate_digital(
        car, nominal, poles, road, digital, scheme=scheme, n_save=n_save, k=k, n_sub=n_sub, h=h, m=m
    )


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
    poles: Poles,
    road: Any,
    digital: Digital,
    *,
    scheme: str,
    T: float,
    nominal: QuarterCar | None = None,
    save_dt: float = 1e-3,
    dt: float | None = None,
    m: int = 4,
) -> tuple[Any, Samples]:
    """``simulate(..., digital=digital)`` and the controller's per-sample signals (:class:`Samples`)."""
    from .simulate import _check_inputs

    if digital is None:
        raise ValueError("digital: simulate_samples needs a Digital")
    nominal, (n_save, k, n_sub, h) = _check_inputs(car, poles, road, scheme, T, nominal, save_dt, dt, m, digital)
    return _simulate_digital(
        car, nominal, poles, road, digital, scheme=scheme, n_save=n_save, k=k, n_sub=n_sub, h=h, m=m, diagnostics=True
    )


@partial(jax.jit, static_argnames=("scheme", "n_save", "k", "n_sub", "h", "m", "diagnostics"))
def _simulate_digital(car, nominal, poles, road, digital, *, scheme, n_save, k, n_sub, h, m, diagnostics=False):
    from .simulate import BOUNDS, Trajectory, _checkpointed_scan

    Ts = n_sub * h
    n_samples = n_save * k
    obs = observer_matrices(nominal, poles, scheme, m)
    dob = discrete_observer(obs, Ts, digital.method)
    n = obs.Acl.shape[0]
    a_nom, b_nom = nominal.flat_coefficients()

    lag = digital.has_lag
    wa = 2 * jnp.pi * digital.actuator_hz if lag else 0.0
    A_p, bn_p, br_p = _plant_matrices(car, wa)
    dp = jnp.exp2(balance(A_p))
    A_pb = A_p * dp[None, :] / dp[:, None]
    w = etd_weights(A_pb, bn_p / dp, br_p / dp, h)
    sm = step_matrix(w, dp)
    Np = _PLANT_DIGITAL

    # Road nodes of every substep, grouped (save point, sample, substep).
    zr_nodes = on_grid(road, h, n_samples * n_sub, ROAD_NODES)[0].reshape(n_save, k, n_sub, len(ROAD_NODES))
    zr_save = on_grid(road, k * Ts, n_save + 1)
    zr_save = jnp.stack([v[:, 0] for v in zr_save], axis=1)  # (n_save + 1, 3)

    # Measurement noise, one pair per sample (the samples at t = 0 .. T).
    if digital.key is None:
        noise = jnp.zeros((n_samples + 1, 2))
    else:
        rms = jnp.stack([digital.noise_rms_zs, digital.noise_rms_zu])
        noise = jax.random.normal(digital.key, (n_samples + 1, 2)) * rms[None, :]
    noise = noise.reshape(-1, 2)
    noise0, noise_rest = noise[0], noise[1:].reshape(n_save, k, 2)
    bias = jnp.stack([digital.bias_zs, digital.bias_zu])
    q = digital.quant_step
    umax = digital.umax
    c_y = obs.c_y
    feedthrough = digital.method == "tustin"
    # Without delay, the tustin algebraic loop u = F (C w + Du u + Dy y) solved for u.
    loop_gain = 1.0 / (1.0 - dob.F @ dob.Du) if feedthrough else 1.0

    def nl(dd, dv):
        dd = jnp.clip(dd, -10.0, 10.0)
        dv = jnp.clip(dv, -1e3, 1e3)
        return car.kns * dd**3 + car.cns * dv * jnp.abs(dv)

    def measure(x, nz):
        raw = jnp.stack([x[0], x[2]]) + bias + nz
        qs = jnp.where(q > 0, q, 1.0)
        meas = jnp.where(q > 0, qs * jnp.round(raw / qs), raw)
        return c_y @ meas, meas

    def sample(carry, nz):
        """The controller cycle at a sample instant: measure, command, observer update."""
        Pb, hist, wb, c_prev, ok = carry
        P = dp * Pb
        y, meas = measure(P, nz)
        if digital.delay:
            c = c_prev
            z_hat = dob.C @ wb + dob.Du * c + dob.Dy * y
            u = dob.F @ z_hat
            c_next = jnp.clip(u, -umax, umax)
        else:
            u = loop_gain * (dob.F @ (dob.C @ wb + dob.Dy * y))
            c = jnp.clip(u, -umax, umax)
            z_hat = dob.C @ wb + dob.Du * c + dob.Dy * y
            c_next = c
        wb_new = dob.Ad @ wb + dob.Bu * c + dob.By * y
        P_new = P.at[5].set(c)
        if not lag:
            P_new = P_new.at[4].set(c)
        good = ok & jnp.isfinite(jnp.sum(wb_new)) & jnp.isfinite(c)
        new = (P_new / dp, hist, wb_new, c_next, good)
        carry = jax.tree.map(lambda a, b: jnp.where(good, a, b), new, carry)
        diag = jnp.stack([meas[0], meas[1], y, u, c]) if diagnostics else None
        return carry, (z_hat, diag)

    def substep(carry, zr4):
        Pb, hist, wb, c_prev, ok = carry
        o = sm.G @ jnp.concatenate([Pb, zr4, hist])
        Pc = o[:Np] + sm.g_new * nl(o[Np], o[Np + 1])
        zs, zs_d, zu, zu_d = dp[0] * Pc[0], dp[1] * Pc[1], dp[2] * Pc[2], dp[3] * Pc[3]
        good = (
            ok
            & jnp.isfinite(jnp.sum(Pc))
            & (jnp.abs(zs - zu) <= BOUNDS["suspension travel |zs - zu| [m]"])
            & (jnp.abs(zu - zr4[-1]) <= BOUNDS["tyre deflection |zu - zr| [m]"])
            & (jnp.abs(zs) <= BOUNDS["body displacement |zs| [m]"])
            & (jnp.maximum(jnp.abs(zs_d), jnp.abs(zu_d)) <= BOUNDS["velocities |zs'|, |zu'| [m/s]"])
        )
        new_hist = jnp.concatenate([hist[1:], nl(zs - zu, zs_d - zu_d)[None]])
        return (jnp.where(good, Pc, Pb), jnp.where(good, new_hist, hist), wb, c_prev, good), None

    def period(carry, xs):
        """Integrate the plant over one sample period, then run the controller cycle at its end."""
        zr_sub, nz = xs
        if n_sub == 1:
            carry, _ = substep(carry, zr_sub[0])
        else:
            carry, _ = jax.lax.scan(substep, carry, zr_sub)
        return sample(carry, nz)

    signals = _digital_outputs(car, nominal, scheme, A_p, bn_p, br_p, dp, a_nom, b_nom)

    def outputs(carry, z_hat, zr3):
        return signals(carry[0], z_hat * dob.d, zr3) | {"ok": carry[4]}

    def save_step(carry, xs):
        zr_k, nz_k, zr3 = xs
        if k == 1:
            carry, (z_hat, diag) = period(carry, (zr_k[0], nz_k[0]))
            diag = None if diag is None else diag[None]
        else:
            carry, (z_hats, diag) = jax.lax.scan(period, carry, (zr_k, nz_k))
            z_hat = z_hats[-1]
        out = outputs(carry, z_hat, zr3)
        if diagnostics:
            out["samples"] = diag
        return carry, out

    carry0 = (jnp.zeros(Np), jnp.zeros(len(ROAD_NODES)), jnp.zeros(n), jnp.array(0.0), jnp.array(True))
    carry0, (z_hat0, diag0) = sample(carry0, noise0)
    first = outputs(carry0, z_hat0, zr_save[0])
    outs = _checkpointed_scan(save_step, carry0, (zr_nodes, noise_rest, zr_save[1:]), n_save)
    samples = outs.pop("samples", None)
    outs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, outs)
    plant, est, truth = outs["plant"], outs["estimates"], outs["truth"]
    names = ("zs", "zs_dot", "zu", "zu_dot", "zr", "zr_dot", "u", "zs_ddot", "zu_ddot")
    traj = Trajectory(
        t=jnp.arange(n_save + 1) * (k * Ts),
        **{name: plant[:, i] for i, name in enumerate(names)},
        disturbance=truth[:, 4],
        disturbance_hat=est[:, 4],
        flat=truth[:, :4],
        flat_hat=est[:, :4],
        ok=outs["ok"],
        save_dt=k * Ts,
    )
    if not diagnostics:
        return traj
    sm_all = jnp.concatenate([diag0[None], samples.reshape(n_samples, 5)])
    return traj, Samples(jnp.arange(n_samples + 1) * Ts, *(sm_all[:, i] for i in range(5)))


def _digital_outputs(car, nominal, scheme, A, bn, br, dp, a_nom, b_nom):
    """Signals at a saved instant (right limits: after that sample's command update).

    ``u`` is the force applied, f. The flat output's derivatives come from
    P' = A P + b_nl nl + b_road zr differentiated along the trajectory (as in
    the continuous simulator), and the true disturbance from y'''' like the
    observer's model: y'''' + a . y - b f (model) or y'''' - b f (lumped).
    """
    ms_n, mu_n = nominal.ms, nominal.mu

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
        disturbance = y4 - b_nom * f if scheme == "lumped" else y4 + a_nom @ y - b_nom * f
        return dict(
            plant=jnp.stack([zs, zs_d, zu, zu_d, zr, zr_d, f, P1[1], P1[3]]),
            estimates=z_hat[:5],
            truth=jnp.concatenate([y, disturbance[None]]),
        )

    return outputs


# ---------------------------------------------------------------------------
# Stability of the sampled-data loop, linearised at rest


def _phi1(A: jax.Array, h: Any) -> jax.Array:
    """phi_1(h A) = sum_k (h A)^k / (k + 1)! (balanced A)."""
    n = A.shape[0]
    _, P = phi_weights(h * A, h * jnp.eye(n), order=1)
    return P[0] / h


def sampled_loop_delta(
    car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, digital: Digital, m: int = 4
) -> jax.Array:
    """Delta form of the loop's one-period map: Phi = I + Ts * Delta (balanced error coordinates).

    State [plant x (4, + the actuator force f with a lag), observer w (n), (+ the
    delayed command with ``delay``)]; linearised at rest (the spring and damper
    nonlinearities have zero slope there; saturation and quantisation are inactive,
    noise and bias do not enter). The eigenvalues mu of Delta give those of the
    monodromy matrix as 1 + Ts mu without the cancellation of forming I + Ts Delta.
    """
    check_scheme(scheme)
    Ts = digital.Ts
    obs = observer_matrices(nominal, poles, scheme, m)
    dob = discrete_observer(obs, Ts, digital.method)
    n = obs.Acl.shape[0]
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
    # Observer in its balanced coordinates; y = cy_x @ x.
    cy_x = jnp.zeros(npl).at[0].set(obs.c_y[0]).at[2].set(obs.c_y[1])
    F_C = dob.F @ dob.C
    if digital.delay:
        # Extra state: the command applied next sample. c_k = state; c_next = F z_hat.
        N = npl + n + 1
        ic = npl + n
        D = jnp.zeros((N, N))
        D = D.at[:npl, :npl].set(dPx).at[:npl, ic].set(dPc)
        D = D.at[npl:ic, :npl].set(jnp.outer(dob.dBy, cy_x))
        D = D.at[npl:ic, npl:ic].set(dob.dAd).at[npl:ic, ic].set(dob.dBu)
        row_x = (dob.F @ dob.Dy) * cy_x
        row = jnp.concatenate([row_x, F_C, (dob.F @ dob.Du)[None] - 1.0]) / Ts
        D = D.at[ic].set(row)
    else:
        g = 1.0 / (1.0 - dob.F @ dob.Du)
        kx = g * (dob.F @ dob.Dy) * cy_x  # c_k = kx @ x + kw @ w
        kw = g * F_C
        N = npl + n
        D = jnp.zeros((N, N))
        D = D.at[:npl, :npl].set(dPx + jnp.outer(dPc, kx)).at[:npl, npl:].set(jnp.outer(dPc, kw))
        D = D.at[npl:, :npl].set(jnp.outer(dob.dBy, cy_x) + jnp.outer(dob.dBu, kx))
        D = D.at[npl:, npl:].set(dob.dAd + jnp.outer(dob.dBu, kw))
    # Error coordinates (w - S x, S the true observer state in balanced units), then balance.
    S = true_observer_state(nominal, scheme, m) / dob.d[:, None]
    T = jnp.eye(N).at[npl : npl + n, :N_PLANT].set(-S)
    Ti = jnp.eye(N).at[npl : npl + n, :N_PLANT].set(S)
    Dy = T @ D @ Ti
    e = jnp.exp2(balance(Dy))
    return Dy * e[None, :] / e[:, None]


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
    car: QuarterCar, nominal: QuarterCar, poles: Poles, scheme: str, actuator_hz: Any = None, m: int = 4
) -> jax.Array:
    """Spectral abscissa [1/s] of the continuous loop, with an optional first-order actuator.

    Without the actuator this is :func:`qcar_jax.stability.closed_loop_abscissa`.
    """
    from .stability import closed_loop_abscissa, spectral_abscissa

    if actuator_hz is None:
        return closed_loop_abscissa(car, nominal, poles, scheme, m)
    obs = observer_matrices(nominal, poles, scheme, m)
    n = obs.Acl.shape[0]
    A6, _, _ = _plant_matrices(car, 2 * jnp.pi * actuator_hz)
    Ap, Bp = A6[:5, :5], A6[:5, 5]
    cy_x = jnp.zeros(5).at[0].set(obs.c_y[0]).at[2].set(obs.c_y[1])
    N = 5 + n
    A = jnp.zeros((N, N))
    A = A.at[:5, :5].set(Ap).at[:5, 5:].set(jnp.outer(Bp, obs.F))
    A = A.at[5:, :5].set(jnp.outer(obs.K, cy_x)).at[5:, 5:].set(obs.Acl + jnp.outer(obs.bu, obs.F))
    S = true_observer_state(nominal, scheme, m)
    T = jnp.eye(N).at[5:, :N_PLANT].set(-S)
    Ti = jnp.eye(N).at[5:, :N_PLANT].set(S)
    Ay = T @ A @ Ti
    e = jnp.exp2(balance(Ay))
    return spectral_abscissa(Ay * e[None, :] / e[:, None])


@partial(jax.jit, static_argnames=("scheme", "method", "delay", "lag", "m"))
def _abscissa_over_rates(car, nominal, poles, Ts, act, *, scheme, method, delay, lag, m):
    def one(ts):
        dig = _unchecked_digital(ts, method, delay, act if lag else None)
        return sampled_abscissa(car, nominal, poles, scheme, dig, m)

    return jax.vmap(one)(Ts)


def replace_unchecked(digital: Digital, **changes: Any) -> Digital:
    """A copy with some fields changed, without validation (inside traced code)."""
    obj = object.__new__(Digital)
    for f in dataclasses.fields(Digital):
        object.__setattr__(obj, f.name, changes.get(f.name, getattr(digital, f.name)))
    return obj


def _unchecked_digital(Ts, method, delay, actuator_hz) -> Digital:
    """A Digital built inside traced code (skips the eager validation)."""
    obj = object.__new__(Digital)
    vals = dict(
        Ts=Ts,
        method=method,
        delay=delay,
        noise_rms_zs=0.0,
        noise_rms_zu=0.0,
        quant_step=0.0,
        umax=math.inf,
        actuator_hz=actuator_hz,
        bias_zs=0.0,
        bias_zu=0.0,
        key=None,
    )
    for k, v in vals.items():
        object.__setattr__(obj, k, v)
    return obj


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
    act = jnp.asarray(digital.actuator_hz if digital.has_lag else 1.0, dtype=jnp.float64)
    out = _abscissa_over_rates(
        car,
        nominal,
        poles,
        jnp.asarray(1.0 / rates),
        act,
        scheme=scheme,
        method=digital.method,
        delay=digital.delay,
        lag=digital.has_lag,
        m=m,
    )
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
