"""What any controller can reach: the H2 (LQG-optimal) comfort / road-holding bound.

On the linearised quarter car (kns = cns = 0) driven by a road whose vertical
velocity is white noise - exactly the ISO 8608 model with waviness 2, without
its band limits - the stationary mean squares of every signal follow from one
Lyapunov equation, and the controller minimising

    E[aw^2] + q_tyre E[(F_dyn / F0)^2] + q_travel E[((zs - zu) / 0.1 m)^2] + r_force E[(u / 1 kN)^2]

(aw: the ISO 2631-1 Wk-weighted body acceleration, F_dyn / F0: dynamic tyre
load over the static wheel load) is the full-state LQR of the plant augmented
with the Wk filter's eight states. For a linear plant with Gaussian input no
causal controller, linear or not, with any measurements, has a lower value of
this cost (the LQG separation theorem; full state is the most information a
controller can have). Sweeping q_tyre and r_force traces the lower envelope
of (Wk-weighted comfort, tyre load, RMS force) that bounds every design here:
the chapter's, its extensions and the baselines.

Ratios to the passive car do not depend on the road's intensity; RMS values
do (``w_road``, two-sided, default ISO 8608 class C at 20 m/s:
2 pi^2 Gd(n0) n0^2 v, as :meth:`qcar_jax.KalmanNoise.iso8608`).

``band = (f_lo, f_hi)`` [Hz] band-limits the road velocity like the ISO
generator of :func:`qcar_jax.roads.iso8608` (spatial band n_min..n_max times
the speed; 0.22-56.6 Hz at 20 m/s): white noise through a 2nd-order
Butterworth high-pass at f_lo and an 8th-order Butterworth low-pass at f_hi,
whose states join the augmented plant (the bound's controller knows them: full
information). This matters: above the wheel-hop frequency the tyre deflection
follows the road whatever the force, so a white road velocity carries tyre
load that no controller removes, and a design tuned on band-limited roads can
sit below the white-road bound.
"""

from __future__ import annotations

import math
from typing import Any

import jax.numpy as jnp
import numpy as np

from .baselines import FORCE_REF, GRAVITY, TRAVEL_REF
from .costs import _wk_state_space, cascade_sections
from .model import QuarterCar, check_range
from .riccati import care, lyapunov

__all__ = [
    "augmented_plant",
    "stationary_rms",
    "optimal_gain",
    "front",
    "at_tyre_ratio",
    "road_band_filter",
    "iso_road_intensity",
]


def iso_road_intensity(road_class: str = "C", speed: float = 20.0) -> float:
    """Two-sided intensity of the road velocity [m^2/s] of an ISO 8608 class at ``speed`` (waviness 2)."""
    from .baselines import KalmanNoise

    return float(KalmanNoise.iso8608(road_class, speed).w_road)


def road_band_filter(f_lo: float, f_hi: float, order: int = 8):
    """(A, B, C, D) of the road-velocity shaping filter: Butterworth high-pass (2nd order) at ``f_lo``
    times Butterworth low-pass (``order``, even) at ``f_hi`` [Hz]; unit gain in the band."""
    check_range("band f_lo", f_lo, low=0.0, unit="Hz")
    check_range("band f_hi", f_hi, low=float(f_lo), unit="Hz")
    if order % 2 or order < 2:
        raise ValueError(f"band order = {order!r}; allowed: an even integer >= 2")
    wl, wh = 2 * math.pi * f_lo, 2 * math.pi * f_hi
    sections = [((1.0, 0.0, 0.0), (1.0, math.sqrt(2.0) * wl, wl**2))]
    for k in range(1, order // 2 + 1):
        zeta = math.sin(math.pi * (2 * k - 1) / (2 * order))
        sections.append(((0.0, 0.0, wh**2), (1.0, 2 * zeta * wh, wh**2)))
    return cascade_sections(sections)


def augmented_plant(car: QuarterCar, band: tuple[float, float] | None = None) -> dict[str, np.ndarray]:
    """The linear car in x = [zs - zu, zs', zu - zr, zu', Wk states (8), road filter states] with input u
    and white noise w: the road velocity v = w (``band`` None) or the band filter's output.

    Returns ``A, B, E`` (x' = A x + B u + E w) and output rows ``(c, d)`` with
    y = c . x + d u for ``aw`` (Wk-weighted zs''), ``acc`` (zs''), ``tyre``
    (kt (zu - zr) / F0), ``travel`` (zs - zu [m]) and ``u`` [N].
    """
    ms, mu, ks, cs, kt = (float(getattr(car, k)) for k in ("ms", "mu", "ks", "cs", "kt"))
    A4 = np.array(
        [[0, 1, 0, -1], [-ks / ms, -cs / ms, 0, cs / ms], [0, 0, 0, 1], [ks / mu, cs / mu, -kt / mu, -cs / mu]], float
    )
    B4 = np.array([0, 1 / ms, 0, -1 / mu])
    Aw, Bw, Cw, Dw = _wk_state_space()
    nw = Aw.shape[0]
    n = 4 + nw
    c_acc, d_acc = np.r_[A4[1], np.zeros(nw)], 1 / ms
    A = np.zeros((n, n))
    A[:4, :4] = A4
    A[4:, :] = np.outer(Bw, c_acc)
    A[4:, 4:] += Aw
    B = np.r_[B4, Bw * d_acc]
    E = np.zeros(n)
    E[2] = -1.0
    if band is not None:  # v = C_r xi + D_r w, xi' = A_r xi + B_r w
        Ar, Br, Cr, Dr = road_band_filter(*band)
        nr = Ar.shape[0]
        A = np.block([[A, np.outer(E, Cr)], [np.zeros((nr, n)), Ar]])
        B = np.r_[B, np.zeros(nr)]
        E = np.r_[E * Dr, Br]
        c_acc = np.r_[c_acc, np.zeros(nr)]
        n += nr
    F0 = (ms + mu) * GRAVITY
    pad = np.zeros(n - 4 - nw)
    rows = {
        "aw": (np.r_[Dw * A4[1], Cw, pad], Dw * d_acc),
        "acc": (c_acc, d_acc),
        "tyre": (np.eye(n)[2] * kt / F0, 0.0),
        "travel": (np.eye(n)[0], 0.0),
        "u": (np.zeros(n), 1.0),
    }
    return {"A": A, "B": B, "E": E, "rows": rows}


def stationary_rms(
    car: QuarterCar, K: Any = None, w_road: float | None = None, band: tuple[float, float] | None = None
) -> dict[str, float]:
    """RMS of every output of :func:`augmented_plant` under u = -K x (``K`` None: the passive car;
    a K shorter than the state is padded with zeros: a controller that ignores the rest)."""
    p = augmented_plant(car, band)
    n = p["A"].shape[0]
    K = np.zeros(n) if K is None else np.r_[np.asarray(K, float), np.zeros(n - np.size(K))]
    w = iso_road_intensity() if w_road is None else float(w_road)
    Acl = p["A"] - np.outer(p["B"], K)
    if np.max(np.linalg.eigvals(Acl).real) >= 0:
        raise ValueError("stationary_rms: the closed loop u = -K x is not stable")
    # covariance: Acl P + P Acl' + w E E' = 0 (lyapunov solves A'X + X A + M = 0: pass Acl')
    P = np.asarray(lyapunov(jnp.asarray(Acl.T), jnp.asarray(w * np.outer(p["E"], p["E"]))))
    out = {}
    for name, (c, d) in p["rows"].items():
        cc = c - d * K
        out[name] = float(np.sqrt(max(cc @ P @ cc, 0.0)))
    return out


def optimal_gain(
    car: QuarterCar, q_tyre: float, r_force: float, q_travel: float = 0.0, band: tuple[float, float] | None = None
) -> np.ndarray:
    """The H2-optimal full-state gain K for the cost in the module docstring."""
    check_range("q_tyre", q_tyre, low=0.0)
    check_range("r_force", r_force, low=0.0)
    check_range("q_travel", q_travel, low=0.0, low_inclusive=True)
    p = augmented_plant(car, band)
    (ca, da), (ct, _), (cr, _) = p["rows"]["aw"], p["rows"]["tyre"], p["rows"]["travel"]
    cr = cr / TRAVEL_REF
    Q = np.outer(ca, ca) + q_tyre * np.outer(ct, ct) + q_travel * np.outer(cr, cr)
    N = (ca * da)[:, None]
    R = np.array([[da**2 + r_force / FORCE_REF**2]])
    B = p["B"][:, None]
    X = np.asarray(care(*(jnp.asarray(x) for x in (p["A"], B, Q, R, N))))
    return np.linalg.solve(R, B.T @ X + N.T)[0]


def front(
    car: QuarterCar,
    q_tyre: Any = None,
    r_force: Any = (1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3),
    q_travel: float = 0.0,
    w_road: float | None = None,
    band: tuple[float, float] | None = None,
) -> list[dict[str, float]]:
    """Every (q_tyre, r_force) point: RMS values and ratios to the passive car (``*_ratio``).

    ``q_tyre`` defaults to 25 values from 1 to 300, log spaced."""
    q_tyre = np.geomspace(1.0, 300.0, 25) if q_tyre is None else q_tyre
    passive = stationary_rms(car, None, w_road, band)
    return [_point(car, float(qt), float(rf), q_travel, w_road, band, passive) for rf in r_force for qt in q_tyre]


def _point(car, q_tyre, r_force, q_travel, w_road, band, passive) -> dict[str, float]:
    """The optimal design at one weight set: its RMS values and ratios to ``passive``."""
    s = stationary_rms(car, optimal_gain(car, q_tyre, r_force, q_travel, band), w_road, band)
    row = {"q_tyre": q_tyre, "r_force": float(r_force), **s}
    for k in ("aw", "acc", "tyre", "travel"):
        row[f"{k}_ratio"] = s[k] / passive[k]
    return row


def at_tyre_ratio(
    car: QuarterCar,
    r_force: float,
    tyre_ratio: float = 1.0,
    q_travel: float = 0.0,
    w_road: float | None = None,
    iters: int = 40,
    band: tuple[float, float] | None = None,
) -> dict[str, float]:
    """The front's point at ``r_force`` whose tyre-load ratio is ``tyre_ratio`` (bisection on log q_tyre)."""
    passive = stationary_rms(car, None, w_road, band)

    def point(qt: float) -> dict[str, float]:
        return _point(car, qt, r_force, q_travel, w_road, band, passive)

    lo, hi = math.log(1e-3), math.log(1e5)  # tyre ratio decreases with q_tyre
    best = point(math.exp(hi))  # the point at hi always meets the ratio
    if best["tyre_ratio"] > tyre_ratio:
        raise ValueError(f"at_tyre_ratio: tyre_ratio = {tyre_ratio:g} is below what any q_tyre reaches")
    first = point(math.exp(lo))
    if first["tyre_ratio"] <= tyre_ratio:
        return first
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        p = point(math.exp(mid))
        if p["tyre_ratio"] > tyre_ratio:
            lo = mid
        else:
            hi, best = mid, p
    return best
