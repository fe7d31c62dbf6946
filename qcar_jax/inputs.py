"""Eager validation of a rollout's arguments (shared by ``simulate`` and ``digital.simulate_samples``)."""

from __future__ import annotations

import math
from typing import Any

import jax

from ._x64 import require_x64
from .controllers import SCHEMES, AbstractController, check_params, from_scheme
from .gains import n_disturbance_states
from .model import QuarterCar, check_range
from .sampling import Digital, grid

__all__ = ["check_inputs"]


def check_scheme(scheme: Any) -> str:
    """Return ``scheme`` if it is known, else raise ``ValueError``."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme = {scheme!r}; allowed: one of {', '.join(SCHEMES)}")
    return scheme


# Most integration steps of one rollout (sample indices are int32).
MAX_STEPS = 2**31 - 1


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


def check_inputs(car, poles, road, scheme, T, nominal, save_dt, dt, m, digital):
    """Eager validation of :func:`simulate`'s arguments: ``(controller, nominal, grid)``.

    ``grid`` is ``(n_save, n_sub, h)``, or with ``digital`` ``(n_save, samples
    per save, substeps per sample, substep)``.
    """
    require_x64()
    if T is None:
        raise ValueError("T: the horizon [s] is required")
    if not isinstance(car, QuarterCar):
        raise ValueError(f"car must be a qcar_jax.QuarterCar, got {type(car).__name__}")
    nominal = car if nominal is None else nominal
    if not isinstance(nominal, QuarterCar):
        raise ValueError(f"nominal must be a qcar_jax.QuarterCar, got {type(nominal).__name__}")
    if isinstance(poles, AbstractController):
        if scheme is not None and scheme != poles.scheme:
            raise ValueError(f"scheme = {scheme!r}, but the controller {type(poles).__name__} is {poles.scheme!r}")
        ctrl = poles
        ctrl.check(nominal)
    else:
        if scheme is None:
            raise ValueError("scheme: required with a parameter pytree (or pass a qcar_jax.controllers object)")
        check_scheme(scheme)
        n_disturbance_states(m)
        check_params(scheme, poles, nominal, m)
        ctrl = from_scheme(scheme, poles, m)
    if not hasattr(road, "evaluate"):
        raise ValueError(f"road must be a qcar_jax.roads road, got {type(road).__name__}")
    if digital is None:
        steps = _steps(T, save_dt, dt)
    else:
        if not isinstance(digital, Digital):
            raise ValueError(f"digital must be a qcar_jax.digital.Digital or None, got {type(digital).__name__}")
        if isinstance(digital.Ts, jax.core.Tracer):
            raise ValueError("Digital.Ts: must be concrete in simulate (it sets the sample grid)")
        _steps(T, save_dt, None)
        steps = grid(T, save_dt, float(digital.Ts), dt)
    duration = getattr(road, "duration", math.inf)
    if duration < T * (1 - 1e-12):
        raise ValueError(f"road: defined up to t = {duration:g} s, shorter than the horizon T = {T:g} s")
    return ctrl, nominal, steps
