"""Settings of a digital controller (:class:`Digital`) and its sample grid (no rollout code here)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from .model import _concrete, as_leaves, check_numeric, check_range, pytree_dataclass
from .roads import _check_key

__all__ = ["METHODS", "Digital", "grid", "replace_unchecked"]

METHODS = ("zoh", "euler", "tustin")
# the noise of each sensor channel (zs, zu: the chapter's; travel, acc: a deflection sensor and an accelerometer)
NOISE_FIELDS = ("noise_rms_zs", "noise_rms_zu", "noise_rms_travel", "noise_rms_acc")


@pytree_dataclass
class Digital:
    """Settings of a digital controller and its sensors and actuator (a pytree).

    Leaves (differentiable where that makes sense; validated when concrete):

    Attributes:
      Ts: sample period [s], > 0. ``simulate`` needs it concrete (it sets the grid).
      noise_rms_zs, noise_rms_zu: RMS of white measurement noise on zs, zu [m], >= 0
        (independent Gaussian samples, one per controller sample; needs ``key``).
      noise_rms_travel: RMS noise of a suspension-deflection sensor (zs - zu) [m], >= 0.
      noise_rms_acc: RMS noise of a body accelerometer (zs'') [m/s^2], >= 0.
        (Each applies only to a controller that measures that signal.)
      quant_step: ADC quantisation step of the position channels zs, zu and travel [m], >= 0
        (0: off); measured = step * round(value / step).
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
    noise_rms_travel: Any = 0.0  # [m]
    noise_rms_acc: Any = 0.0  # [m/s^2]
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
        noise_raw = {name: _concrete(getattr(self, name)) for name in NOISE_FIELDS}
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
        check_range("Digital.noise_rms_travel", self.noise_rms_travel, low=0.0, low_inclusive=True, unit="m")
        check_range("Digital.noise_rms_acc", self.noise_rms_acc, low=0.0, low_inclusive=True, unit="m/s^2")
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
                    unit = "m/s^2" if name == "noise_rms_acc" else "m"
                    v = "traced" if c is None else f"{float(np.max(c)):g} {unit}"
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
        noise_rms_travel=0.0,
        noise_rms_acc=0.0,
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
