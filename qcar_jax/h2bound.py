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
    "SENSOR_SETS",
    "road_height_filter",
    "sensor_plant",
    "sensor_design",
    "passive_sensor_rms",
    "sensor_bound",
    "sensor_controller",
    "sampled_controller",
    "sampled_loop_rms",
    "sampled_bound",
    "SENSOR_MEASURES",
]


def iso_road_intensity(road_class: str = "C", speed: float = 20.0) -> float:
    """Two-sided intensity of the road velocity [m^2/s] of an ISO 8608 class at ``speed`` (waviness 2)."""
    from .baselines import KalmanNoise

    return float(KalmanNoise.iso8608(road_class, speed).w_road)


def _road_sections(f_lo: float, f_hi: float, order: int, hp_num: tuple[float, float, float]):
    """The road filter's second-order sections: a 2nd-order Butterworth section at ``f_lo`` with
    numerator ``hp_num`` (s^2: high-pass of the velocity; s: its integral, the height), then a
    Butterworth low-pass of ``order`` (even) at ``f_hi`` [Hz]."""
    check_range("band f_lo", f_lo, low=0.0, unit="Hz")
    check_range("band f_hi", f_hi, low=float(f_lo), unit="Hz")
    if order % 2 or order < 2:
        raise ValueError(f"band order = {order!r}; allowed: an even integer >= 2")
    wl, wh = 2 * math.pi * f_lo, 2 * math.pi * f_hi
    sections = [(hp_num, (1.0, math.sqrt(2.0) * wl, wl**2))]
    for k in range(1, order // 2 + 1):
        zeta = math.sin(math.pi * (2 * k - 1) / (2 * order))
        sections.append(((0.0, 0.0, wh**2), (1.0, 2 * zeta * wh, wh**2)))
    return cascade_sections(sections)


def road_band_filter(f_lo: float, f_hi: float, order: int = 8):
    """(A, B, C, D) of the road-velocity shaping filter: Butterworth high-pass (2nd order) at ``f_lo``
    times Butterworth low-pass (``order``, even) at ``f_hi`` [Hz]; unit gain in the band."""
    return _road_sections(f_lo, f_hi, order, (1.0, 0.0, 0.0))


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

    return _bisect_q_tyre(point, tyre_ratio, iters, "at_tyre_ratio")


def _bisect_q_tyre(point: Any, tyre_ratio: float, iters: int, who: str) -> dict[str, float]:
    """The ``point(q_tyre)`` (q_tyre in 1e-3..1e5, bisection on its log) whose ``tyre_ratio`` meets
    ``tyre_ratio`` with the least weight on the tyre (the ratio falls as q_tyre grows)."""
    lo, hi = math.log(1e-3), math.log(1e5)
    best = point(math.exp(hi))  # the point at hi always meets the ratio
    if best["tyre_ratio"] > tyre_ratio:
        raise ValueError(f"{who}: tyre_ratio = {tyre_ratio:g} is below what any q_tyre reaches")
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


# ---------------------------------------------------------------------------
# What a controller with given sensors can reach (LQG: Kalman filter + LQR)

# Sensor sets of the buildable-design study: (signal, RMS noise) per channel; units m, m/s^2.
#   S1: the chapter's, body and wheel positions; S2: a body accelerometer and a
#   suspension-deflection sensor (what built active suspensions use).
SENSOR_SETS: dict[str, tuple[tuple[str, float], ...]] = {
    "S1": (("zs", 1e-4), ("zu", 1e-4)),
    "S2": (("acc", 0.02), ("travel", 1e-4)),
}
SENSOR_SIGNALS = ("zs", "zu", "acc", "travel")


def road_height_filter(f_lo: float, f_hi: float, order: int = 8):
    """(A, B, C, D) of the road *height* shaping filter whose derivative is :func:`road_band_filter`'s
    output: zr = s^-1 HP2(s) LP(s) w = s / (s^2 + sqrt(2) w_lo s + w_lo^2) LP(s) w (D = 0; the
    road velocity is C A x, since C B = 0)."""
    return _road_sections(f_lo, f_hi, order, (0.0, 1.0, 0.0))


def sensor_plant(
    car: QuarterCar, band: tuple[float, float], actuator_hz: float | None = 20.0
) -> dict[str, np.ndarray | dict]:
    """The linear car with the Wk filter, a band-limited road *height* filter and a first-order actuator.

    State x = [zs - zu, zs', zu - zr, zu', Wk (8), road height filter (nr), F (applied force, if
    ``actuator_hz``)], input the commanded force u [N], white noise w (road velocity before the
    band filter). Returns ``A, B, E`` and output rows ``(c, d)`` for ``aw``, ``acc``, ``tyre``,
    ``travel``, ``u`` (the applied force) and the measurable signals ``zs``, ``zu`` [m].
    """
    base = augmented_plant(car, None)
    A0, B0, E0 = base["A"], base["B"], base["E"]
    n0 = A0.shape[0]
    Ar, Br, Cr, Dr = road_height_filter(*band)
    if abs(float(Dr)) > 0 or abs(float(np.ravel(Cr @ Br)[0])) > 1e-12 * np.linalg.norm(Cr) * np.linalg.norm(Br):
        raise AssertionError("road height filter: needs relative degree >= 2")
    Cr, Br = np.ravel(Cr), np.ravel(Br)
    nr = Ar.shape[0]
    Cv = Cr @ Ar  # road velocity = Cv . xi
    A = np.block([[A0, np.outer(E0, Cv)], [np.zeros((nr, n0)), Ar]])
    B = np.r_[B0, np.zeros(nr)]
    E = np.r_[np.zeros(n0), Br]
    pad = np.zeros(nr)
    rows = {k: (np.r_[c, pad], d) for k, (c, d) in base["rows"].items()}
    n = n0 + nr
    e = np.eye(n)
    rows["zr"] = (np.r_[np.zeros(n0), Cr], 0.0)
    rows["zu"] = (e[2] + rows["zr"][0], 0.0)  # zu = (zu - zr) + zr
    rows["zs"] = (e[0] + rows["zu"][0], 0.0)  # zs = (zs - zu) + zu
    if actuator_hz is not None:  # F' = wa (u - F): the plant is driven by F, the controller commands u
        check_range("actuator_hz", actuator_hz, low=0.0, unit="Hz")
        wa = 2 * math.pi * float(actuator_hz)
        A = np.block([[A, B[:, None]], [np.zeros((1, n)), np.array([[-wa]])]])
        B = np.r_[np.zeros(n), wa]
        E = np.r_[E, 0.0]
        rows = {k: (np.r_[c, d], 0.0) for k, (c, d) in rows.items()}
        rows["u"] = (np.eye(n + 1)[n], 0.0)
    return {"A": A, "B": B, "E": E, "rows": rows}


def _sensors(sensors: Any) -> tuple[tuple[str, float], ...] | None:
    if sensors is None:
        return None
    if isinstance(sensors, str):
        if sensors not in SENSOR_SETS:
            raise ValueError(f"sensors = {sensors!r}; allowed: None (full information), {', '.join(SENSOR_SETS)}")
        return SENSOR_SETS[sensors]
    out = []
    for item in sensors:
        if not (isinstance(item, tuple | list) and len(item) == 2):
            raise ValueError(f"sensors: each entry must be (signal, rms noise), got {item!r}")
        name, rms = item
        if name not in SENSOR_SIGNALS:
            raise ValueError(f"sensors: signal {name!r}; allowed: {', '.join(SENSOR_SIGNALS)}")
        check_range(f"sensors {name} noise rms", rms, low=0.0)
        out.append((name, float(rms)))
    if not out:
        raise ValueError("sensors: need at least one (signal, rms noise) channel")
    return tuple(out)


def _sylvester(F: np.ndarray, G: np.ndarray, M: np.ndarray) -> np.ndarray:
    """X with F X + X G' + M = 0 (dense Kronecker solve; n <= 30 here)."""
    n, m = M.shape
    L = np.kron(F, np.eye(m)) + np.kron(np.eye(n), G)  # row-major vec(F X + X G')
    return np.linalg.solve(L, -M.reshape(n * m)).reshape(n, m)


def _lyap(F: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The covariance X with F X + X F' + M = 0."""
    X = _sylvester(F, F, M)
    return 0.5 * (X + X.T)


def _scaled(p: dict, w_road: float) -> tuple[np.ndarray, np.ndarray]:
    """A diagonal state scaling S (x = S x~): each state's stationary RMS in the passive car."""
    A, E = p["A"], p["E"]
    P = _lyap(A, w_road * np.outer(E, E))
    s = np.sqrt(np.maximum(np.diag(P), 0.0))
    s = np.where(s > 0, s, 1.0)
    return s, P


def _design_model(car: QuarterCar, band, actuator_hz, w_road):
    """``(plant, w_road, s, A, B, E, rows)``: :func:`sensor_plant` in the scaled state x = s x~
    (each state's passive RMS), shared by the continuous and the sampled designs."""
    p = sensor_plant(car, band, actuator_hz)
    w = iso_road_intensity() if w_road is None else float(w_road)
    check_range("w_road", w, low=0.0)
    s, _ = _scaled(p, w)
    Si = 1.0 / s
    A = (Si[:, None] * p["A"]) * s[None, :]  # S^-1 A S
    rows = {k: (c * s, d) for k, (c, d) in p["rows"].items()}
    return p, w, s, A, Si * p["B"], Si * p["E"], rows


def sensor_design(
    car: QuarterCar,
    sensors: Any,
    q_tyre: float,
    r_force: float,
    *,
    band: tuple[float, float],
    Ts: float = 1e-3,
    actuator_hz: float | None = 20.0,
    w_road: float | None = None,
    q_travel: float = 0.0,
) -> dict[str, Any]:
    """The LQG-optimal controller for the module's cost from ``sensors``, and its stationary RMS.

    ``sensors``: ``None`` (full information: the whole state, the road filter's included), a
    key of :data:`SENSOR_SETS` or ``((signal, rms), ...)`` with signals of
    :data:`SENSOR_SIGNALS`. Each channel carries white noise of RMS ``rms`` sampled every
    ``Ts`` seconds, modelled in continuous time by its equivalent intensity rms^2 Ts
    (the Kalman filter sees the same information density as a sampled filter at rates far
    above the loop's bandwidth; sampling and hold effects themselves are not in this bound).
    For a linear plant with Gaussian road and noise no causal controller with these measurements
    does better (separation theorem). Returns RMS of every output (``aw``, ``acc``, ``tyre``,
    ``travel``, ``u``: applied force) and the gains ``K`` (u = -K x_hat), ``L`` (Kalman).
    """
    chans = _sensors(sensors)
    check_range("Ts", Ts, low=0.0, unit="s")
    check_range("q_tyre", q_tyre, low=0.0)
    check_range("r_force", r_force, low=0.0)
    check_range("q_travel", q_travel, low=0.0, low_inclusive=True)
    p, w, s, A, B, E, rows = _design_model(car, band, actuator_hz, w_road)
    n = A.shape[0]
    (ca, da), (ct, _), (cr, _) = rows["aw"], rows["tyre"], rows["travel"]
    cr = cr / TRAVEL_REF
    Q = np.outer(ca, ca) + q_tyre * np.outer(ct, ct) + q_travel * np.outer(cr, cr)
    N = (ca * da)[:, None]
    R = np.array([[da**2 + r_force / FORCE_REF**2]])
    X = np.asarray(care(*(jnp.asarray(x) for x in (A, B[:, None], Q, R, N))))
    K = np.linalg.solve(R, B[None, :] @ X + N.T)[0]
    W = w * np.outer(E, E)
    F = A - np.outer(B, K)
    if chans is None:
        Acl = F
        cov = _lyap(F, W)
        out_rows = {k: c - d * K for k, (c, d) in rows.items()}
        cmd = -K
        L = None
    else:
        if any(rows[name][1] != 0.0 for name, _ in chans):
            raise AssertionError("sensor rows with a feed-through of u")
        rms = np.array([r for _, r in chans])
        if np.any(rms <= 0):
            raise ValueError("sensors: noise rms must be > 0 (None: full information)")
        Cn = np.stack([rows[name][0] for name, _ in chans]) / rms[:, None]  # in units of the noise RMS
        V = np.eye(len(chans)) * Ts
        Pf = np.asarray(care(jnp.asarray(A.T), jnp.asarray(Cn.T), jnp.asarray(W), jnp.asarray(V)))
        L = Pf @ Cn.T / Ts
        # [x; e], e = x - x_hat: x' = F x + B K e + E w,  e' = (A - L Cn) e + E w - L v
        Gm = A - L @ Cn
        H = np.outer(B, K)
        Q12 = W  # E w drives x and e alike
        Q22 = W + Ts * (L @ L.T)
        P22 = _lyap(Gm, Q22)
        P12 = _sylvester(F, Gm, H @ P22 + Q12)
        P11 = _lyap(F, W + H @ P12.T + P12 @ H.T)
        cov = np.block([[P11, P12], [P12.T, P22]])
        Acl = np.block([[F, H], [np.zeros((n, n)), Gm]])
        out_rows = {k: np.r_[c - d * K, d * K] for k, (c, d) in rows.items()}  # u = -K x + K e
        cmd = np.r_[-K, K]
    if np.max(np.linalg.eigvals(Acl).real) >= 0:
        raise ValueError("sensor_design: the optimal loop is not stable (a weight or the band is degenerate)")
    out = {k: float(np.sqrt(max(c @ cov @ c, 0.0))) for k, c in out_rows.items()}
    out["u_cmd"] = float(np.sqrt(max(cmd @ cov @ cmd, 0.0)))
    return {"rms": out, "K": K / s, "L": None if L is None else s[:, None] * L, "scale": s, "plant": p}


def passive_sensor_rms(car: QuarterCar, band: tuple[float, float], w_road: float | None = None) -> dict[str, float]:
    """Stationary RMS of the passive car on the band-limited road (the ratios' denominators)."""
    p = sensor_plant(car, band, None)
    w = iso_road_intensity() if w_road is None else float(w_road)
    _, P = _scaled(p, w)
    return {k: float(np.sqrt(max(c @ P @ c, 0.0))) for k, (c, _) in p["rows"].items()}


def sensor_bound(
    car: QuarterCar,
    sensors: Any,
    *,
    band: tuple[float, float],
    tyre_ratio: float = 1.0,
    travel_rms_max: float | None = None,
    r_force: float = 1e-4,
    Ts: float = 1e-3,
    actuator_hz: float | None = 20.0,
    w_road: float | None = None,
    iters: int = 30,
) -> dict[str, float]:
    """The lowest Wk comfort ratio (to the passive car) reachable from ``sensors`` with the RMS dynamic
    tyre load at ``tyre_ratio`` x passive (bisection on log q_tyre of :func:`sensor_design`).

    ``travel_rms_max`` [m]: also keep the RMS suspension travel at or below it (an outer bisection
    on log q_travel; without it the optimum lets the body float far from the wheel: with position
    sensors the travel RMS reaches 0.2-0.3 m)."""
    kw = dict(band=band, Ts=Ts, actuator_hz=actuator_hz, w_road=w_road)

    def rms(qt: float, q_travel: float) -> dict[str, float]:
        return sensor_design(car, sensors, qt, r_force, q_travel=q_travel, **kw)["rms"]

    return _bound(rms, car, band, w_road, r_force, tyre_ratio, travel_rms_max, iters, "sensor_bound")


def _bound(rms, car, band, w_road, r_force, tyre_ratio, travel_rms_max, iters, who) -> dict[str, float]:
    """The ``rms(q_tyre, q_travel)`` design with the lowest Wk ratio at the tyre ratio, the RMS travel
    at most ``travel_rms_max`` (bisections on log q_tyre inside log q_travel)."""
    check_range("tyre_ratio", tyre_ratio, low=0.0)
    passive = passive_sensor_rms(car, band, w_road)

    def at_tyre(q_travel: float) -> dict[str, float]:
        def point(qt: float) -> dict[str, float]:
            r = rms(qt, q_travel)
            row = {"q_tyre": qt, "q_travel": q_travel, "r_force": r_force, **r}
            for k in ("aw", "acc", "tyre", "travel"):
                row[f"{k}_ratio"] = r[k] / passive[k]
            return row

        return _bisect_q_tyre(point, tyre_ratio, iters, who)

    free = at_tyre(0.0)
    if travel_rms_max is None or free["travel"] <= travel_rms_max:
        return free
    check_range("travel_rms_max", travel_rms_max, low=0.0, unit="m")
    lo, hi = math.log(1e-4), math.log(1e4)  # RMS travel falls as q_travel grows
    best = at_tyre(math.exp(hi))
    if best["travel"] > travel_rms_max:
        raise ValueError(f"{who}: travel_rms_max = {travel_rms_max:g} m is below what any q_travel reaches")
    for _ in range(max(8, iters // 2)):
        mid = 0.5 * (lo + hi)
        pt = at_tyre(math.exp(mid))
        if pt["travel"] > travel_rms_max:
            lo = mid
        else:
            hi, best = mid, pt
    return best


# h2bound's sensor names -> the signals a digital controller reads (qcar_jax.loop.SAMPLED_SIGNALS)
SENSOR_MEASURES = {"zs": "zs", "zu": "zu", "acc": "zs_ddot", "travel": "travel"}


def sensor_controller(
    car: QuarterCar,
    sensors: Any,
    q_tyre: float,
    r_force: float,
    *,
    band: tuple[float, float],
    Ts: float = 1e-3,
    actuator_hz: float | None = 20.0,
    w_road: float | None = None,
    q_travel: float = 0.0,
    noise_scale: float = 1.0,
    label: str = "",
):
    """The LQG controller of :func:`sensor_design` as a :class:`~qcar_jax.controllers.StateSpace`.

    Its state is the Kalman filter's estimate of the design model's state (the car, the Wk
    filter, the road height filter and, with ``actuator_hz``, the applied force), fed the force
    it commands (``Bu``); u = -K x_hat. ``sensors`` must be a sensor set (not full information).
    ``noise_scale`` multiplies the noise RMS the filter assumes (> 1 makes it trust the model
    more and the sensors less; 1: the sensors' true RMS, the optimum for the design car).
    Designed for ``car`` (the nominal one); the matrices stay fixed whatever car it drives.
    """
    from .controllers import StateSpace

    chans = _sensors(sensors)
    if chans is None:
        raise ValueError("sensors = None (full information): sensor_controller needs a sensor set")
    check_range("noise_scale", noise_scale, low=0.0)
    scaled = tuple((name, rms * float(noise_scale)) for name, rms in chans)
    d = sensor_design(
        car, scaled, q_tyre, r_force, band=band, Ts=Ts, actuator_hz=actuator_hz, w_road=w_road, q_travel=q_travel
    )
    p = d["plant"]
    A, B, K, L = p["A"], p["B"], d["K"], d["L"]
    rms = np.array([r for _, r in scaled])
    Cm = np.stack([p["rows"][name][0] for name, _ in scaled])  # physical measurement rows
    By = L / rms[None, :]
    n = A.shape[0]
    S = np.zeros((n, 4))
    # x_hat estimates [zs - zu, zs', zu - zr, zu', ...]: the linear part in [zs, zs', zu, zu']
    S[0, 0], S[0, 2], S[1, 1], S[2, 2], S[3, 3] = 1.0, -1.0, 1.0, 1.0, 1.0
    return StateSpace(
        A=A - By @ Cm,
        Bu=B,
        By=By,
        C=-K,
        D=np.zeros(len(scaled)),
        S=S,
        measures=tuple(SENSOR_MEASURES[name] for name, _ in scaled),
        label=label,
    )


def _dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, N: np.ndarray | None = None) -> np.ndarray:
    """The stabilising X of X = A'XA - (A'XB + N)(R + B'XB)^-1 (B'XA + N') + Q (structure-preserving
    doubling, quadratically convergent; the cross term removed first)."""
    Ri = np.linalg.inv(R)
    if N is not None:
        A = A - B @ Ri @ N.T
        Q = Q - N @ Ri @ N.T
    G = B @ Ri @ B.T
    H = 0.5 * (Q + Q.T)
    n = A.shape[0]
    eye = np.eye(n)
    for _ in range(100):
        W = np.linalg.solve((eye + G @ H).T, np.eye(n)).T  # (I + G H)^-1
        A1 = A @ W @ A
        G1 = G + A @ W @ G @ A.T
        H1 = H + A.T @ H @ W @ A
        done = np.linalg.norm(H1 - H, 1) <= 1e-13 * max(np.linalg.norm(H1, 1), 1e-300)
        A, G, H = A1, 0.5 * (G1 + G1.T), 0.5 * (H1 + H1.T)
        if done:
            return H
    raise ValueError("sampled_controller: the discrete Riccati equation did not converge (a weight is degenerate)")


def _van_loan_cost(
    A: np.ndarray, B: np.ndarray, Wc: np.ndarray, Ts: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Phi, Gamma, M)``: the ZOH step of x' = A x + B u and M = the integral over one period of
    e^{F't} Wc e^{Ft}, F = [[A, B], [0, 0]] (the exact sampled-data cost of a held u)."""
    from .costs import _expm

    n, m = B.shape
    F = np.zeros((n + m, n + m))
    F[:n, :n], F[:n, n:] = A, B
    k = n + m
    H = np.zeros((2 * k, 2 * k))
    H[:k, :k], H[:k, k:], H[k:, k:] = -F.T, Wc, F
    E = _expm(H * Ts)
    eF = E[k:, k:]
    M = eF.T @ E[:k, k:]
    return eF[:n, :n], eF[:n, n:], 0.5 * (M + M.T)


def _van_loan_noise(A: np.ndarray, Wn: np.ndarray, Ts: float) -> np.ndarray:
    """The integral over one period of e^{At} Wn e^{A't} (a white input's covariance per step)."""
    from .costs import _expm

    n = A.shape[0]
    H = np.zeros((2 * n, 2 * n))
    H[:n, :n], H[:n, n:], H[n:, n:] = -A, Wn, A.T
    E = _expm(H * Ts)
    Q = E[n:, n:].T @ E[:n, n:]
    return 0.5 * (Q + Q.T)


def sampled_controller(
    car: QuarterCar,
    sensors: Any,
    q_tyre: float,
    r_force: float,
    *,
    band: tuple[float, float],
    Ts: float = 1e-3,
    delay: bool = False,
    actuator_hz: float | None = 20.0,
    w_road: float | None = None,
    q_travel: float = 0.0,
    quant_step: float = 0.0,
    noise_scale: float = 1.0,
    estimator: str = "model",
    force_noise: float = 0.0,
    label: str = "",
):
    """The sampled-data LQG of :func:`sensor_design`'s problem as a
    :class:`~qcar_jax.controllers.DiscreteStateSpace` at period ``Ts``.

    The design model (car, Wk filter, road height filter, actuator) is discretised exactly for a
    command held over each period (ZOH); the cost is the exact integral of the continuous cost over
    each period (Van Loan), the road's white velocity becomes its per-step covariance, and each
    sensor channel is a white sequence of variance rms^2 (+ quant_step^2 / 12 for the position
    channels, the ADC's rounding). Discrete LQR and a current-estimate Kalman filter (the sample y_k
    corrects the estimate before u_k is formed). With ``delay`` the command computed at t_k is
    applied at t_{k+1}: the design model carries the command in flight as a state (the controller
    stores its last command), so the loop is optimal for the delayed implementation too.
    ``noise_scale`` multiplies the sensor noise RMS the filter assumes (> 1: trust the sensors less,
    a robustness margin for a body mass the model does not know).
    ``force_noise`` [N^2/s]: the intensity of a white disturbance on the applied force's rate that
    the filter assumes (F' = wa (u - F) + w_F; needs ``actuator_hz``), another such margin: the
    filter then estimates the force from the sensors instead of trusting the actuator model, and the
    force a body of another mass seems to feel, (ms_design / ms - 1)(F + suspension forces), is what
    it absorbs. No such disturbance is in the loop's cost: the regulator is unchanged.
    ``estimator = "kinematic"`` (sensor sets with the accelerometer ``acc`` and a position channel):
    the filter does not use the body mass. The measured zs'' drives the body's states (zs' and the
    Wk filter) as a known input, its trapezoid over each period, its noise as process noise, and the
    other channels correct the estimate; the rest of the model (unsprung mass, spring, damper,
    tyre, road, actuator) is the design car's. The estimation error then evolves the same whatever
    the plant's body mass (up to the trapezoid's error between samples): only the state feedback
    ``u = -K x_hat`` (designed for ``car``) meets the mass it was not designed for.
    The continuous-time design of :func:`sensor_controller` ignores the sampling: from an
    accelerometer its loop is fast enough that its 1-kHz version is unstable.
    """
    from .controllers import DiscreteStateSpace

    chans = _sensors(sensors)
    if chans is None:
        raise ValueError("sensors = None (full information): sampled_controller needs a sensor set")
    check_range("Ts", Ts, low=0.0, unit="s")
    check_range("q_tyre", q_tyre, low=0.0)
    check_range("r_force", r_force, low=0.0)
    check_range("q_travel", q_travel, low=0.0, low_inclusive=True)
    check_range("quant_step", quant_step, low=0.0, low_inclusive=True, unit="m")
    p, w, s, A, B, E, rows = _design_model(car, band, actuator_hz, w_road)
    n = A.shape[0]
    (ca, da), (ct, _), (cr, _) = rows["aw"], rows["tyre"], rows["travel"]
    cr = cr / TRAVEL_REF
    # continuous cost |z|^2 on [x; u]: aw (with its feed-through), tyre, travel, force
    Z = [np.r_[ca, da], np.sqrt(q_tyre) * np.r_[ct, 0.0], np.sqrt(q_travel) * np.r_[cr, 0.0]]
    Z.append(np.r_[np.zeros(n), math.sqrt(r_force) / FORCE_REF])
    Zm = np.stack(Z)
    Phi, Gam, M = _van_loan_cost(A, B[:, None], Zm.T @ Zm, Ts)
    Qd, Nd, Rd = M[:n, :n], M[:n, n:], M[n:, n:]
    check_range("force_noise", force_noise, low=0.0, low_inclusive=True, unit="N^2/s")
    Wc = w * np.outer(E, E)  # the process noise's intensity: the road's white velocity
    if force_noise > 0:
        if actuator_hz is None:
            raise ValueError("force_noise > 0: needs the actuator model (actuator_hz), whose force state it drives")
        if estimator != "model":
            raise ValueError(f"force_noise > 0: allowed only with estimator = 'model' (got {estimator!r})")
        eF = np.zeros(n)
        eF[-1] = 1.0 / s[-1]  # the applied force, in the scaled state
        Wc = Wc + float(force_noise) * np.outer(eF, eF)
    Wd = _van_loan_noise(A, Wc, Ts)
    rms = np.array([r for _, r in chans])
    if np.any(rms <= 0):
        raise ValueError("sensors: noise rms must be > 0")
    pos = np.array([name in ("zs", "zu", "travel") for name, _ in chans])
    check_range("noise_scale", noise_scale, low=0.0)
    if estimator not in ("model", "kinematic"):
        raise ValueError(f"estimator = {estimator!r}; allowed: 'model', 'kinematic'")
    if estimator == "kinematic" and not ("acc" in [c for c, _ in chans] and len(chans) >= 2):
        raise ValueError("estimator = 'kinematic': needs the accelerometer ('acc') and at least one position channel")
    var = (rms * float(noise_scale)) ** 2 + np.where(pos, quant_step**2 / 12.0, 0.0)
    Cm = np.stack([rows[name][0] for name, _ in chans])  # scaled state -> physical signal
    if any(rows[name][1] != 0.0 for name, _ in chans):
        raise AssertionError("sensor rows with a feed-through of u")
    V = np.diag(var)
    if estimator == "model":
        # Kalman filter (a priori covariance P, current-estimate gain Mk)
        P = _dare(Phi.T, Cm.T, Wd, V)
        Mk = P @ Cm.T @ np.linalg.inv(Cm @ P @ Cm.T + V)
        IMC = np.eye(n) - Mk @ Cm
        Phi_e, Gam_e, Mz = Phi, Gam[:, 0], Phi @ Mk
    else:
        Phi_e, Gam_e, Mk, IMC, Mz = _kinematic_filter(A, B, E, rows, s, w, chans, var, Ts)
    if not delay:
        X = _dare(Phi, Gam, Qd, Rd, Nd)
        K = np.linalg.solve(Rd + Gam.T @ X @ Gam, Gam.T @ X @ Phi + Nd.T)[0]  # u = -K x
        Ad = Phi_e @ IMC  # the applied command enters through Bu
        Bu = Gam_e
        By = Mz
        Cc = -K @ IMC
        Dc = -K @ Mk
        T_w = s  # w = x_hat (scaled) -> physical
    else:
        # augmented x_a = [x; c] (c: the command applied now), u_k = the next one
        na = n + 1
        Pa = np.zeros((na, na))
        Pa[:n, :n], Pa[:n, n] = Phi, Gam[:, 0]
        Ga = np.zeros((na, 1))
        Ga[n, 0] = 1.0
        Qa = np.zeros((na, na))
        Qa[:n, :n], Qa[:n, n], Qa[n, :n], Qa[n, n] = Qd, Nd[:, 0], Nd[:, 0], Rd[0, 0]
        Ra = Rd * 1e-9  # the new command costs only through the stage it is applied in
        X = _dare(Pa, Ga, Qa, Ra)
        Ka = np.linalg.solve(Ra + Ga.T @ X @ Ga, Ga.T @ X @ Pa)[0]  # u_k = -Ka [x_k; c_k]
        Kx, Kc = Ka[:n], Ka[n]
        # controller state w = [x_hat_{k|k-1}; u_{k-1}] (u_{k-1} = the c applied now, unsaturated)
        Cc = np.r_[-Kx @ IMC, -Kc]
        Dc = -Kx @ Mk
        Ad = np.zeros((na, na))
        Ad[:n, :n] = Phi_e @ IMC
        Ad[n, :] = Cc
        Bu = np.r_[Gam_e, 0.0]
        By = np.zeros((na, len(chans)))
        By[:n] = Mz
        By[n] = Dc
        T_w = np.r_[s, 1.0]
    # to physical units: w_phys = T_w * w; the measurements are already physical
    Ad = (T_w[:, None] * Ad) / T_w[None, :]
    Bu = T_w * Bu
    By = T_w[:, None] * By
    Cc = Cc / T_w
    S = np.zeros((T_w.size, 4))  # x_hat's first rows estimate [zs - zu, zs', zu - zr, zu']
    S[0, 0], S[0, 2], S[1, 1], S[2, 2], S[3, 3] = 1.0, -1.0, 1.0, 1.0, 1.0
    return DiscreteStateSpace(
        Ad=Ad,
        Bu=Bu,
        By=By,
        C=Cc,
        D=Dc,
        S=S,
        Ts=float(Ts),
        measures=tuple(SENSOR_MEASURES[name] for name, _ in chans),
        label=label,
    )


def _kinematic_filter(A, B, E, rows, s, w, chans, var, Ts):
    """The mass-free filter of :func:`sampled_controller` (``estimator = "kinematic"``), in its scaled
    state: ``(Phi_e, Gam_e, Mk, IMC, Mz)`` with the current estimate x_hat_k = IMC w_k + Mk y_k and the
    controller's next state w_{k+1} = Phi_e IMC w_k + Mz y_k + Gam_e u_k (w_k = z_{k-1}: the time update
    up to the half of the acceleration's trapezoid that the next sample brings)."""
    names = [name for name, _ in chans]
    n = A.shape[0]
    ia = names.index("acc")
    # A = Ae + g c_acc: zs'' drives zs' and the Wk filter (physical state, scaled by s); Ae is free of ms
    Bw = _wk_state_space()[1]
    g = np.zeros(n)
    g[1], g[4 : 4 + Bw.size] = 1.0, Bw
    g = g / s
    Ae = A - np.outer(g, rows["acc"][0])
    Phi_e, G2, _ = _van_loan_cost(Ae, np.c_[B, g], np.zeros((n + 2, n + 2)), Ts)
    Gam_e, Ga = G2[:, 0], G2[:, 1]
    We = _van_loan_noise(Ae, w * np.outer(E, E), Ts) + var[ia] * np.outer(Ga, Ga)
    keep = [i for i in range(len(names)) if i != ia]
    Cm = np.stack([rows[names[i]][0] for i in keep])
    Vp = np.diag(var[keep])
    P = _dare(Phi_e.T, Cm.T, We, Vp)
    Mp = P @ Cm.T @ np.linalg.inv(Cm @ P @ Cm.T + Vp)
    IMC = np.eye(n) - Mp @ Cm
    Mk = np.zeros((n, len(names)))
    Mk[:, keep] = Mp
    Mk[:, ia] = IMC @ Ga / 2  # x_hat_{k|k-1} = w_k + Ga a_k / 2, then the position channels correct it
    Mz = Phi_e @ Mk
    Mz[:, ia] += Ga / 2  # z_k = Phi_e x_hat_{k|k} + Gam_e u_k + Ga a_k / 2
    return Phi_e, Gam_e, Mk, IMC, Mz


def _dlyap(F: np.ndarray, M: np.ndarray, who: str) -> np.ndarray:
    """The stationary covariance X = F X F' + M (doubling: X = sum_k F^k M F'^k; F's spectral radius
    must be < 1; close to 1 takes log2 of 1 / (1 - radius) doublings)."""
    X, Fk = 0.5 * (M + M.T), F
    for _ in range(80):
        dX = Fk @ X @ Fk.T
        X = X + dX
        Fk = Fk @ Fk
        if np.linalg.norm(dX, 1) <= 1e-15 * np.linalg.norm(X, 1) and np.linalg.norm(Fk, 1) < 1e-8:
            return 0.5 * (X + X.T)
    raise ValueError(f"{who}: the sampled loop's stationary covariance did not converge (radius too close to 1)")


def _within_period(A: np.ndarray, Wn: np.ndarray, Ts: float, nodes: int = 8) -> np.ndarray:
    """The integral over one period of P(tau), the covariance a white input of intensity ``Wn`` builds up
    tau after a sample (Gauss-Legendre; P is smooth in tau)."""
    x, wts = np.polynomial.legendre.leggauss(nodes)
    taus = 0.5 * Ts * (x + 1.0)
    return 0.5 * Ts * sum(w * _van_loan_noise(A, Wn, t) for w, t in zip(wts, taus, strict=True))


def sampled_loop_rms(
    car: QuarterCar,
    ctrl: Any,
    sensors: Any,
    *,
    band: tuple[float, float],
    delay: bool = False,
    actuator_hz: float | None = 20.0,
    w_road: float | None = None,
    quant_step: float = 0.0,
) -> dict[str, float]:
    """Stationary RMS of the linear sampled-data loop: the design model of ``car`` (:func:`sensor_plant`,
    the band-limited road) under the :class:`~qcar_jax.controllers.DiscreteStateSpace` ``ctrl`` at its
    period, the command held between samples (applied one period late with ``delay``), each sensor
    channel white noise of its RMS per sample (+ ``quant_step``^2 / 12 on the position channels,
    the ADC's rounding as white noise), no saturation.

    Exact between samples: each output's mean square is its integral over the period (the held command
    and the road noise that arrives within the period included) divided by the period. Returns the RMS
    of ``aw``, ``acc``, ``tyre``, ``travel``, ``u`` (applied force), ``u_cmd`` (the held command) and
    ``radius``, the loop's spectral radius (>= 1: a ValueError)."""
    chans = _sensors(sensors)
    if chans is None:
        raise ValueError("sensors = None (full information): sampled_loop_rms needs a sensor set")
    want = tuple(SENSOR_MEASURES[name] for name, _ in chans)
    if tuple(ctrl.measures) != want:
        raise ValueError(f"ctrl.measures = {tuple(ctrl.measures)}; these sensors give {want}")
    check_range("quant_step", quant_step, low=0.0, low_inclusive=True, unit="m")
    Ts = float(ctrl.Ts)
    p = sensor_plant(car, band, actuator_hz)
    w = iso_road_intensity() if w_road is None else float(w_road)
    A, B, E, rows = p["A"], p["B"], p["E"], p["rows"]
    n = A.shape[0]
    Wn = w * np.outer(E, E)
    Phi, Gam, _ = _van_loan_cost(A, B[:, None], np.zeros((n + 1, n + 1)), Ts)
    Gam = Gam[:, 0]
    Wd = _van_loan_noise(A, Wn, Ts)
    Cm = np.stack([rows[name][0] for name, _ in chans])
    pos = np.array([name in ("zs", "zu", "travel") for name, _ in chans])
    V = np.diag(np.array([r for _, r in chans]) ** 2 + np.where(pos, quant_step**2 / 12.0, 0.0))
    Ad, Bu, By, C, D = (np.asarray(getattr(ctrl, k), float) for k in ("Ad", "Bu", "By", "C", "D"))
    nc, ny = Ad.shape[0], len(chans)
    # xi = [x; w] (+ [c], the command applied now, with the delay); c = Tc xi + tv v
    if not delay:
        Tc, tv = np.r_[D @ Cm, C], D
        F = np.block(
            [[Phi + np.outer(Gam, D @ Cm), np.outer(Gam, C)], [np.outer(Bu, D @ Cm) + By @ Cm, Ad + np.outer(Bu, C)]]
        )
        Gv = np.vstack([np.outer(Gam, D), np.outer(Bu, D) + By])
        Gw = np.vstack([np.eye(n), np.zeros((nc, n))])
    else:
        Tc, tv = np.r_[np.zeros(n + nc), 1.0], np.zeros(ny)
        F = np.zeros((n + nc + 1,) * 2)
        F[:n, :n], F[:n, -1] = Phi, Gam
        F[n : n + nc, :n], F[n : n + nc, n : n + nc], F[n : n + nc, -1] = By @ Cm, Ad, Bu
        F[-1, :n], F[-1, n : n + nc] = D @ Cm, C
        Gv = np.vstack([np.zeros((n, ny)), By, D[None, :]])
        Gw = np.vstack([np.eye(n), np.zeros((nc + 1, n))])
    radius = float(np.max(np.abs(np.linalg.eigvals(F))))
    if radius >= 1.0:
        raise ValueError(f"sampled_loop_rms: the sampled loop is unstable (spectral radius {radius:.8f})")
    S = _dlyap(F, Gw @ Wd @ Gw.T + Gv @ V @ Gv.T, "sampled_loop_rms")
    Tx = np.hstack([np.eye(n), np.zeros((n, F.shape[0] - n))])
    T = np.vstack([Tx, Tc])
    t = np.vstack([np.zeros((n, ny)), tv[None, :]])
    Cxc = T @ S @ T.T + t @ V @ t.T  # covariance of [x_k; c_k]
    Pin = _within_period(A, Wn, Ts)
    out = {}
    for name in ("aw", "acc", "tyre", "travel", "u"):
        c, d = rows[name]
        h = np.r_[c, d]
        M = _van_loan_cost(A, B[:, None], np.outer(h, h), Ts)[2]
        out[name] = float(np.sqrt(max((np.sum(M * Cxc) + c @ Pin @ c) / Ts, 0.0)))
    out["u_cmd"] = float(np.sqrt(max(Cxc[-1, -1], 0.0)))
    out["radius"] = radius
    return out


def sampled_bound(
    car: QuarterCar,
    sensors: Any,
    *,
    band: tuple[float, float],
    tyre_ratio: float = 1.0,
    travel_rms_max: float | None = None,
    r_force: float = 1e-4,
    Ts: float = 1e-3,
    delay: bool = False,
    actuator_hz: float | None = 20.0,
    w_road: float | None = None,
    quant_step: float = 0.0,
    iters: int = 30,
) -> dict[str, float]:
    """:func:`sensor_bound` for a controller sampled every ``Ts``: the lowest Wk ratio of the sampled-data
    LQG (:func:`sampled_controller`, designed for ``car``: the mass known) in its own sampled loop
    (:func:`sampled_loop_rms`: the command held, with ``delay`` applied a period late, the ADC's
    rounding as noise), the RMS tyre load at ``tyre_ratio`` x passive. For this linear model and cost
    no controller sampled at ``Ts`` does better (the discrete separation theorem; the cost between
    samples is exact)."""
    kw = dict(band=band, actuator_hz=actuator_hz, w_road=w_road, quant_step=quant_step)

    def rms(qt: float, q_travel: float) -> dict[str, float]:
        ctrl = sampled_controller(car, sensors, qt, r_force, Ts=Ts, delay=delay, q_travel=q_travel, **kw)
        return sampled_loop_rms(car, ctrl, sensors, delay=delay, **kw)

    return _bound(rms, car, band, w_road, r_force, tyre_ratio, travel_rms_max, iters, "sampled_bound")
