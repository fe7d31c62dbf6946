"""Independent NumPy/SciPy reference for the closed-loop quarter-car simulation.

Written from ``shared/design/model.md`` alone, so that tests can validate the
JAX simulator against something made separately. It must never import
``qcar_jax``. Run it as a script for the paper-case accuracy/timing study.

Schemes
-------
``"model"``   control law (7) with the model-based GPI observer (14);
``"lumped"``  control law (20) with the lumped-disturbance observer (23);
``"passive"`` u = 0, while the observer of ``"model"`` runs open loop.

Units are SI throughout: m, m/s, m/s^2, N, kg, N/m, N s/m, N/m^3, N s^2/m^2.

Numerics
--------
The observer state spans L ~ 20 up to xi'''' ~ 1e20 and its gains span 5e4 to
2e22. It is integrated in balanced *error* coordinates w (n = 2m + 1 states):

    eta1 = y - S1 w1,                 y  = ms_nom zs  + mu_nom zu   (measured)
    eta2 = y' - S2 w2,                y' = ms_nom zs' + mu_nom zu'
    eta3 = kt_nom (zr - zu) - S3 w3,  eta4 = kt_nom (zr' - zu') - S4 w4,
    xi_j = S_{4+j} w_{4+j}            (j = 1..r),

* ``S_k`` proportional to the design coefficient ``c_{n-k+1}`` (``c_n = 1``)
  balances the error dynamics: row k of the scaled lumped error matrix is
  ``rho_k (w_{k+1} - w_1)`` with ``rho_k = c_{n-k}/c_{n-k+1}`` (7.5 to 5e4
  rad/s for the paper poles, instead of entries from 1 to 2e22);
* the overall factor makes one unit of ``w5`` (xi1) worth one force unit
  ``F = ks_nom max|zr|`` of actuator command (``S5 = b_nom F``);
* the references y, y', kt(zr - zu), kt(zr' - zu') are the flat output's
  derivatives when plant == nominal, so w1..w4 are the estimation errors.
  This matters: eta1 sits ~1e-9 (relative) from y and that gap drives the
  1e22-gain chain. With plain diagonal balancing Radau's Newton iteration
  stalls on round-off (paper case, 1 s at rtol 1e-6: 1.8e6 right-hand-side
  calls, against 5e3 here) and rtol 1e-9 becomes impractical. In these
  coordinates every state stays O(1) in its characteristic size, so
  ``atol_scale`` is a relative floor.

The similarity transform is computed in exact rational arithmetic
(``fractions.Fraction``) and rounded once, so no cancellation of 1e22-sized
products leaks into the scaled matrix. The closed loop reads

    Y' = M Y + F_nl(zs - zu, zs' - zu') g + H @ (zr, zr', zr''),
    F_nl = kns d^3 + cns v |v|,

with the analytic Jacobian ``M + g dF_nl/dY``. SciPy's Radau is restarted at
each road knot (zr'' jumps there) and, for sampled roads, at every sample;
the state is carried across restarts in Y (never round-tripped through the
original coordinates: rounding eta1 to double precision alone would move w1
by ~3e-6 units, i.e. kick u by ~1e-2 N). ``_Radau`` is SciPy's Radau with
direct LAPACK getrf/getrs calls (bit-identical results, ~30 % faster).

Sensitivity worth knowing when validating another simulator: building the
13x13 matrix in original coordinates with ordinary float products (K_k * ms
and so on, each rounded at 1e-16) and only then transforming exactly moved
the paper-case zs by 5e-5 and zs'' by 4.5e-5 of their peaks (u by 6e-6). In
the coordinates used here a random 1e-15 relative perturbation of M moves
zs'' by 5e-9 only. A simulator working in original coordinates has a
rounding floor of roughly that 5e-5 size.

Checks: :func:`self_check` (gains, the transformed right-hand side against
the model.md equations in exact arithmetic, the disturbance formula) and
:func:`linear_paper_exact` (matrix-exponential solution for kns = cns = 0,
an integrator-free cross-check of Radau).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from types import MappingProxyType

import numpy as np
from numpy.polynomial import polynomial as npoly
from scipy.integrate import Radau, solve_ivp
from scipy.linalg import expm
from scipy.linalg.lapack import dgetrf, dgetrs, zgetrf, zgetrs

__all__ = [
    "PAPER_KNOTS",
    "PAPER_POLES",
    "TABLE1_CAR",
    "controller_gains",
    "design_coeffs",
    "flat_output_coeffs",
    "linear_paper_exact",
    "observer_error_matrix",
    "observer_gain_check",
    "observer_gains",
    "observer_scaling",
    "paper_reference",
    "paper_road",
    "reference_simulate",
    "self_check",
    "true_disturbance_model",
]

#: Times [s] where the paper road's second derivative jumps.
PAPER_KNOTS = (3.5, 5.0, 6.5, 8.5, 10.0, 11.5)

#: Table 1 (Tahboub 2005) quarter car, SI units (read-only mapping).
TABLE1_CAR = MappingProxyType(
    {
        "ms": 216.75,  # sprung mass [kg]
        "mu": 28.85,  # unsprung mass [kg]
        "ks": 21700.0,  # linear suspension stiffness [N/m]
        "cs": 1200.0,  # linear suspension damping [N s/m]
        "kt": 184000.0,  # tyre stiffness [N/m]
        "kns": 2170.0,  # cubic suspension stiffness [N/m^3]
        "cns": 120.0,  # quadratic suspension damping [N s^2/m^2]
    }
)

#: Section 5 poles: controller wc [rad/s], zc; observer wo [rad/s], zo, po [rad/s].
PAPER_POLES = MappingProxyType({"wc": 10.0, "zc": 0.7071, "wo": 300.0, "zo": 20.0, "po": 300.0})

_CAR_KEYS = ("ms", "mu", "ks", "cs", "kt", "kns", "cns")
_POLE_KEYS = ("wc", "zc", "wo", "zo", "po")
_SCHEMES = ("model", "lumped", "passive")
_DIVERGED = 1e6  # |Y| / characteristic size that counts as divergence

# Bump/dip pieces of the paper road: (start, end, centre, a3, a2) meaning
# a3 (t - centre)^3 + a2 (t - centre)^2 on [start, end).
_PAPER_PIECES = (
    (3.5, 5.0, 3.5, -0.0592, 0.1332),
    (5.0, 6.5, 6.5, 0.0592, 0.1332),
    (8.5, 10.0, 8.5, 0.0592, -0.1332),
    (10.0, 11.5, 11.5, -0.0592, -0.1332),
)
_W1 = 2.0 * math.pi  # [rad/s]
_W2 = 7.5 * math.pi  # [rad/s]
_AMP = 0.002  # [m]

RoadFn = Callable[..., tuple]


# ----------------------------------------------------------------------------
# Road
# ----------------------------------------------------------------------------
def _paper_road_scalar(t: float) -> tuple[float, float, float]:
    """Scalar fast path of :func:`paper_road` (plain floats, math module)."""
    s1, c1 = math.sin(_W1 * t), math.cos(_W1 * t)
    s2, c2 = math.sin(_W2 * t), math.cos(_W2 * t)
    zr = _AMP * (s1 + s2)
    zr_d = _AMP * (_W1 * c1 + _W2 * c2)
    zr_dd = -_AMP * (_W1 * _W1 * s1 + _W2 * _W2 * s2)
    for start, end, centre, a3, a2 in _PAPER_PIECES:
        if start <= t < end:
            tau = t - centre
            zr += (a3 * tau + a2) * tau * tau
            zr_d += (3.0 * a3 * tau + 2.0 * a2) * tau
            zr_dd += 6.0 * a3 * tau + 2.0 * a2
            break
    return zr, zr_d, zr_dd


def paper_road(t):
    """The chapter's bump-and-dip road and its analytic time derivatives.

    f(t) = 0.002 sin(2 pi t) + 0.002 sin(7.5 pi t) plus the cubic pieces
    f1..f4 of model.md on [3.5, 5), [5, 6.5), [8.5, 10), [10, 11.5).

    Args:
      t: time [s], a scalar or an array of any shape.

    Returns:
      ``(zr [m], zr_d [m/s], zr_dd [m/s^2])``: floats for a scalar ``t``,
      otherwise float64 arrays of ``t``'s shape. zr and zr_d are continuous;
      zr_dd jumps at :data:`PAPER_KNOTS` (pieces are closed on the left).
    """
    if np.ndim(t) == 0:
        return _paper_road_scalar(float(t))
    t = np.asarray(t, dtype=float)
    s1, c1 = np.sin(_W1 * t), np.cos(_W1 * t)
    s2, c2 = np.sin(_W2 * t), np.cos(_W2 * t)
    zr = _AMP * (s1 + s2)
    zr_d = _AMP * (_W1 * c1 + _W2 * c2)
    zr_dd = -_AMP * (_W1**2 * s1 + _W2**2 * s2)
    for start, end, centre, a3, a2 in _PAPER_PIECES:
        inside = (t >= start) & (t < end)
        tau = np.where(inside, t - centre, 0.0)
        zr = zr + np.where(inside, (a3 * tau + a2) * tau * tau, 0.0)
        zr_d = zr_d + np.where(inside, (3.0 * a3 * tau + 2.0 * a2) * tau, 0.0)
        zr_dd = zr_dd + np.where(inside, 6.0 * a3 * tau + 2.0 * a2, 0.0)
    return zr, zr_d, zr_dd


def _sampled_road(t_samples, zr_samples) -> RoadFn:
    """Piecewise-linear road through samples: zr' right-continuous, zr'' = 0.

    Outside the samples zr is held constant and zr' = 0.
    """
    ts = np.asarray(t_samples, dtype=float)
    zs = np.asarray(zr_samples, dtype=float)
    if ts.ndim != 1 or ts.shape != zs.shape or ts.size < 2:
        raise ValueError("road samples: t and zr must be 1-D, same length >= 2")
    if np.any(np.diff(ts) <= 0.0):
        raise ValueError("road samples: t must be strictly increasing")
    slopes = np.diff(zs) / np.diff(ts)

    def road(t):
        ta = np.asarray(t, dtype=float)
        zr = np.interp(ta, ts, zs)
        idx = np.searchsorted(ts, ta, side="right") - 1
        inside = (idx >= 0) & (idx < slopes.size)
        zr_d = np.where(inside, slopes[np.clip(idx, 0, slopes.size - 1)], 0.0)
        return zr, zr_d, np.zeros_like(zr)

    return road


# ----------------------------------------------------------------------------
# Flat output and gains
# ----------------------------------------------------------------------------
def _car(params: Mapping[str, float], name: str) -> dict[str, float]:
    """Validated float copy of a car parameter mapping."""
    missing = [k for k in _CAR_KEYS if k not in params]
    if missing:
        raise ValueError(f"{name}: missing keys {missing}")
    car = {k: float(params[k]) for k in _CAR_KEYS}
    for k in ("ms", "mu", "kt"):
        if not car[k] > 0.0:
            raise ValueError(f"{name}[{k!r}] must be > 0, got {car[k]}")
    return car


def flat_output_coeffs(car: Mapping[str, float]) -> tuple[np.ndarray, float]:
    """Coefficients of the flat-output model (3)-(5).

    Returns:
      ``(a, b)``: a (4,) = [a0 [1/s^4], a1 [1/s^3], a2 [1/s^2], a3 [1/s]] and
      b = kt/mu [1/s^2], so that L'''' + a3 L''' + a2 L'' + a1 L' + a0 L
      = b u + xi with L = ms zs + mu zu [kg m].
    """
    c = _car(car, "car")
    ms, mu, ks, cs, kt = c["ms"], c["mu"], c["ks"], c["cs"], c["kt"]
    a = np.array(
        [
            ks * kt / (ms * mu),
            cs * kt / (ms * mu),
            ks / ms + (ks + kt) / mu,
            cs / ms + cs / mu,
        ]
    )
    return a, kt / mu


def controller_gains(wc: float, zc: float) -> np.ndarray:
    """Controller gains alpha (4,) = [alpha0..alpha3] of eqs (9)-(10).

    Ascending coefficients of (s^2 + 2 zc wc s + wc^2)^2, leading 1 omitted:
    alpha0 = wc^4 [1/s^4], ..., alpha3 = 4 zc wc [1/s].
    """
    quad = np.array([wc * wc, 2.0 * zc * wc, 1.0])
    return npoly.polymul(quad, quad)[:4]


def design_coeffs(wo: float, zo: float, po: float, m: int = 4) -> np.ndarray:
    """Observer design polynomial (s + po)(s^2 + 2 zo wo s + wo^2)^m.

    Returns:
      (2m+1,) ascending coefficients c_0..c_{2m} of this monic polynomial of
      degree 2m+1, the leading 1 omitted (c_k has units 1/s^(2m+1-k)).
    """
    if m < 2:
        raise ValueError(f"m must be >= 2 (at least one xi state), got {m}")
    quad = np.array([wo * wo, 2.0 * zo * wo, 1.0])
    p = np.array([po, 1.0])
    for _ in range(m):
        p = npoly.polymul(p, quad)
    return p[:-1]


def _observer_a(nominal: Mapping[str, float], scheme: str) -> np.ndarray:
    """Model row a (4,) of the observer: nominal a, or zeros for "lumped"."""
    if scheme not in _SCHEMES:
        raise ValueError(f"scheme must be one of {_SCHEMES}, got {scheme!r}")
    if scheme == "lumped":
        return np.zeros(4)
    return flat_output_coeffs(nominal)[0]


def observer_gains(
    nominal: Mapping[str, float],
    wo: float,
    zo: float,
    po: float,
    scheme: str,
    m: int = 4,
) -> np.ndarray:
    """Observer gains K (2m+1,), ordered by state: eta1..eta4, xi1..xi_r.

    r = 2m - 3. K_k multiplies e = y - eta1 in the equation of state k (the
    chapter's beta_{2m+1-k} for (14), lambda_{2m+1-k} for (23)).

    Derivation (error e_k of state k, Laplace variable s, x = e_1): the xi
    chain gives e_5 = -x (K5 s^(r-1) + ... + K_{4+r}) / s^r and the eta chain
    e_{k+1} = (s^k + K1 s^(k-1) + ... + K_k) x, so

        det(sI - (A - K C)) = s^r P(s) + K5 s^(r-1) + ... + K_{4+r},
        P(s) = (s + a3)(s^3 + K1 s^2 + K2 s + K3) + a2 (s^2 + K1 s + K2)
               + a1 (s + K1) + a0 + K4.

    Matching the design polynomial is triangular: K_{4+j} = c_{r-j} and
    K1 = c_{r+3} - a3, K2 = c_{r+2} - a3 K1 - a2,
    K3 = c_{r+1} - a3 K2 - a2 K1 - a1, K4 = c_r - a3 K3 - a2 K2 - a1 K1 - a0.
    "lumped" (a = 0) reduces to K_k = c_{2m+1-k}. "passive" uses the "model"
    observer. :func:`observer_gain_check` verifies the result numerically.
    """
    a = _observer_a(nominal, scheme)
    c = design_coeffs(wo, zo, po, m)
    r = 2 * m - 3
    k = np.empty(2 * m + 1)
    k[0] = c[r + 3] - a[3]
    k[1] = c[r + 2] - a[3] * k[0] - a[2]
    k[2] = c[r + 1] - a[3] * k[1] - a[2] * k[0] - a[1]
    k[3] = c[r] - a[3] * k[2] - a[2] * k[1] - a[1] * k[0] - a[0]
    for j in range(1, r + 1):
        k[3 + j] = c[r - j]
    return k


def _observer_chain(a: np.ndarray, n: int) -> np.ndarray:
    """Observer drift A (n, n): integrator chain with -a on the eta4 row."""
    A = np.diag(np.ones(n - 1), 1)
    A[3, :4] = -a
    return A


def observer_error_matrix(
    nominal: Mapping[str, float],
    wo: float,
    zo: float,
    po: float,
    scheme: str,
    m: int = 4,
) -> np.ndarray:
    """Estimation-error matrix A - K C (n, n), n = 2m+1, original coordinates."""
    n = 2 * m + 1
    E = _observer_chain(_observer_a(nominal, scheme), n)
    E[:, 0] -= observer_gains(nominal, wo, zo, po, scheme, m)
    return E


def observer_scaling(wo: float, zo: float, po: float, m: int = 4) -> np.ndarray:
    """Balancing scales S (n,) with S_1 = 1 and S_k = c_{n-k+1} (z_k = S_k w_k).

    In w coordinates every super-diagonal and gain entry of row k of the
    lumped error matrix equals c_{n-k}/c_{n-k+1}, a rate of the size of the
    design roots.
    """
    c = np.append(design_coeffs(wo, zo, po, m), 1.0)  # c_0..c_n with c_n = 1
    n = 2 * m + 1
    return c[n - np.arange(n)]


def observer_gain_check(
    nominal: Mapping[str, float],
    wo: float,
    zo: float,
    po: float,
    scheme: str,
    m: int = 4,
) -> float:
    """Max relative coefficient error of the observer's error dynamics.

    ``np.poly`` of the balanced error matrix ``S^-1 (A - K C) S`` (the same
    characteristic polynomial, entries 1..5e4 instead of 1..2e22), compared
    with :func:`design_coeffs`: returns max_k |p_k - c_k| / |c_k|.
    """
    S = observer_scaling(wo, zo, po, m)
    E = observer_error_matrix(nominal, wo, zo, po, scheme, m)
    p = np.poly(E * S[None, :] / S[:, None])[1:][::-1].real  # ascending
    c = design_coeffs(wo, zo, po, m)
    return float(np.max(np.abs(p - c) / np.abs(c)))


def true_disturbance_model(car, zs, zs_dot, zu, zu_dot, zr, zr_d, zr_dd):
    """Closed-form disturbance xi(t) of model.md, valid when plant == nominal.

    xi = -(kt/mu)[kns d^3 + cns v^2 sgn v] + kt zr'' + (kt/ms + kt/mu)(cs zr' + ks zr)
    with d = zs - zu, v = zs' - zu'.

    Args:
      car: parameters (mapping, SI units).
      zs, zs_dot, zu, zu_dot: plant state [m, m/s, m, m/s], arrays (N,).
      zr, zr_d, zr_dd: road and its derivatives [m, m/s, m/s^2], arrays (N,).

    Returns:
      xi (N,) [kg m/s^4], so that L'''' + a . (L, L', L'', L''') = b u + xi.
    """
    c = _car(car, "car")
    ms, mu, ks, cs, kt = c["ms"], c["mu"], c["ks"], c["cs"], c["kt"]
    d = np.asarray(zs) - np.asarray(zu)
    v = np.asarray(zs_dot) - np.asarray(zu_dot)
    nl = c["kns"] * d**3 + c["cns"] * v * np.abs(v)
    zr, zr_d, zr_dd = (np.asarray(x) for x in (zr, zr_d, zr_dd))
    return -(kt / mu) * nl + kt * zr_dd + (kt / ms + kt / mu) * (cs * zr_d + ks * zr)


# ----------------------------------------------------------------------------
# Closed loop in balanced error coordinates
# ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _System:
    """Closed loop in balanced error coordinates (N = 4 + n states).

    X = [zs, zs', zu, zu', eta1..eta4, xi1..xi_r] (original units) and
    Y = [zs, zs', zu, zu', w1..w_n] are related by X = T Y + Q @ (zr, zr'),
    and Y' = M Y + F_nl g + H @ (zr, zr', zr'').
    """

    M: np.ndarray  # (N, N) linear part
    g: np.ndarray  # (N,) direction of F_nl = kns d^3 + cns v|v| [N]
    H: np.ndarray  # (N, 3) directions of zr [m], zr' [m/s], zr'' [m/s^2]
    T: np.ndarray  # (N, N)
    Q: np.ndarray  # (N, 2) road part of X = T Y + Q @ (zr, zr')
    TinvQ: np.ndarray  # (N, 2) Y = Tinv X - TinvQ @ (zr, zr')
    Tinv: np.ndarray  # (N, N)
    ku: np.ndarray  # (N,) u = ku . X [N]


def _fr(A) -> list:
    """Exact rational copy of a float array (every float is a dyadic rational)."""
    A = np.asarray(A, dtype=float)
    if A.ndim == 1:
        return [Fraction(x) for x in A.tolist()]
    return [[Fraction(x) for x in row] for row in A.tolist()]


def _fdot(row: Sequence[Fraction], vec: Sequence[Fraction]) -> Fraction:
    return sum((a * b for a, b in zip(row, vec, strict=True) if a and b), Fraction(0))


def _fmatvec(A: list, v: Sequence[Fraction]) -> list:
    return [_fdot(row, v) for row in A]


def _fmatmul(A: list, B: list) -> list:
    cols = list(zip(*B, strict=True))
    return [[_fdot(row, col) for col in cols] for row in A]


def _to_float(A: list) -> np.ndarray:
    return np.array(A, dtype=object).astype(float)


def _build_system(plant, nom, poles, scheme, m, force_scale) -> _System:
    """Assemble X' = MX X + F_nl gX + zr hX and move it to Y coordinates.

    Observer coordinates (module docstring): eta_k = P_k . x + Q_k . (zr, zr')
    - S_k w_k for k <= 4, xi_j = S_{4+j} w_{4+j}, with S the balancing scales
    times one factor that makes S_5 = b_nom * force_scale.

    Everything is computed in exact rational arithmetic from the float
    parameters, the float gains K and alpha and the float scales S, and
    rounded once at the end: rounding even K1 * mu_nom in MX would leave a
    spurious coupling of relative size 1e-7 in the w1 row once divided by S1.
    """
    F = Fraction
    n = 2 * m + 1
    N = 4 + n
    ms, mu, ks, cs, kt = (F(plant[k]) for k in ("ms", "mu", "ks", "cs", "kt"))
    ms_n, mu_n, ks_n, cs_n, kt_n = (F(nom[k]) for k in ("ms", "mu", "ks", "cs", "kt"))
    b = kt_n / mu_n
    obs_scheme = "model" if scheme == "passive" else scheme
    if obs_scheme == "model":
        a = [
            ks_n * kt_n / (ms_n * mu_n),
            cs_n * kt_n / (ms_n * mu_n),
            ks_n / ms_n + (ks_n + kt_n) / mu_n,
            cs_n / ms_n + cs_n / mu_n,
        ]
    else:
        a = [F(0)] * 4
    alpha = _fr(controller_gains(poles["wc"], poles["zc"]))
    K = _fr(observer_gains(nom, poles["wo"], poles["zo"], poles["po"], obs_scheme, m))

    # u = ku . X: control law (7) or (20) on the estimates, nominal b.
    ku = [F(0)] * N
    if scheme != "passive":
        for k in range(4):
            ku[4 + k] = (a[k] - alpha[k]) / b
        ku[8] = -1 / b

    zero = [F(0)] * N
    MX = [list(zero) for _ in range(N)]
    MX[0][1] = F(1)
    MX[1][:4] = [-ks / ms, -cs / ms, ks / ms, cs / ms]
    MX[3][:4] = [ks / mu, cs / mu, -(kt + ks) / mu, -cs / mu]
    for j in range(N):
        MX[1][j] += ku[j] / ms
        MX[3][j] -= ku[j] / mu
        MX[7][j] += b * ku[j]  # eta4' gets + b u
    MX[2][3] = F(1)
    cy = [ms_n, F(0), mu_n, F(0)]  # y = cy . x
    for k in range(n):
        row = MX[4 + k]
        if k + 1 < n:
            row[5 + k] += 1  # chain
        row[4] -= K[k]  # K_k (y - eta1)
        for j in range(4):
            row[j] += K[k] * cy[j]
    for k in range(4):
        MX[7][4 + k] -= a[k]
    gX = list(zero)
    gX[1], gX[3] = -1 / ms, 1 / mu
    hX = list(zero)
    hX[3] = kt / mu

    # X = T Y + Q (zr, zr'), T = [[I, 0], [P, D]], Tinv = [[I, 0], [-D^-1 P, D^-1]].
    c = design_coeffs(poles["wo"], poles["zo"], poles["po"], m)
    S = observer_scaling(poles["wo"], poles["zo"], poles["po"], m)
    S = _fr(S * (float(b) * force_scale / c[n - 4]))
    T = [list(zero) for _ in range(N)]
    for i in range(4):
        T[i][i] = F(1)
    for k in range(n):
        T[4 + k][4 + k] = -S[k] if k < 4 else S[k]
    T[4][:4] = cy
    T[5][:4] = [F(0), ms_n, F(0), mu_n]
    T[6][2] = -kt_n
    T[7][3] = -kt_n
    Q = [[F(0), F(0)] for _ in range(N)]
    Q[6][0] = kt_n
    Q[7][1] = kt_n
    Tinv = [list(zero) for _ in range(N)]
    for i in range(N):
        inv_d = 1 / T[i][i]
        Tinv[i][i] = inv_d
        if i >= 4:
            for j in range(4):
                Tinv[i][j] = -inv_d * T[i][j]

    # Y' = Tinv (X' - Q (zr', zr'')).
    q0 = [row[0] for row in Q]
    q1 = [row[1] for row in Q]
    mq0, mq1 = _fmatvec(MX, q0), _fmatvec(MX, q1)
    h0 = _fmatvec(Tinv, [x + y for x, y in zip(mq0, hX, strict=True)])
    h1 = _fmatvec(Tinv, [x - y for x, y in zip(mq1, q0, strict=True)])
    h2 = [-x for x in _fmatvec(Tinv, q1)]
    return _System(
        M=_to_float(_fmatmul(Tinv, _fmatmul(MX, T))),
        g=_to_float(_fmatvec(Tinv, gX)),
        H=_to_float([h0, h1, h2]).T.copy(),
        T=_to_float(T),
        Q=_to_float(Q),
        TinvQ=_to_float(_fmatmul(Tinv, Q)),
        Tinv=_to_float(Tinv),
        ku=_to_float(ku),
    )


class _Radau(Radau):
    """SciPy's Radau with its LU factor/solve done by direct LAPACK calls.

    Same algorithm and the same LAPACK routines (getrf/getrs) as
    ``scipy.linalg.lu_factor``/``lu_solve``, minus their per-call wrapper
    overhead, which is a third of the run time for a 13-state system.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)

        def lu(A):
            self.nlu += 1
            getrf, getrs = (zgetrf, zgetrs) if np.iscomplexobj(A) else (dgetrf, dgetrs)
            lu_, piv, info = getrf(A, overwrite_a=True)
            if info < 0:
                raise ValueError(f"getrf: illegal argument {-info}")
            return lu_, piv, getrs

        def solve_lu(LU, b):
            lu_, piv, getrs = LU
            x, info = getrs(lu_, piv, b, overwrite_b=True)
            if info != 0:
                raise ValueError(f"getrs: illegal argument {-info}")
            return x

        self.lu = lu
        self.solve_lu = solve_lu


def _segments(T_end: float, knots: Sequence[float]) -> np.ndarray:
    """Integration segment bounds: 0, the knots inside (0, T_end), T_end."""
    inner = sorted({float(k) for k in knots if 0.0 < float(k) < T_end})
    return np.array([0.0, *inner, T_end])


def _validate(car, nominal, poles, scheme, T, t_eval, m):
    plant = _car(car, "car")
    nom = plant if nominal is None else _car(nominal, "nominal")
    missing = [k for k in _POLE_KEYS if k not in poles]
    if missing:
        raise ValueError(f"poles: missing keys {missing}")
    poles = {k: float(poles[k]) for k in _POLE_KEYS}
    if scheme not in _SCHEMES:
        raise ValueError(f"scheme must be one of {_SCHEMES}, got {scheme!r}")
    if not (isinstance(m, int) and m >= 2):
        raise ValueError(f"m must be an int >= 2, got {m!r}")
    T = float(T)
    if not T > 0.0:
        raise ValueError(f"T must be > 0, got {T}")
    t_eval = np.asarray(t_eval, dtype=float)
    if t_eval.ndim != 1 or np.any(np.diff(t_eval) <= 0.0):
        raise ValueError("t_eval must be 1-D and strictly increasing")
    if t_eval.size and (t_eval[0] < 0.0 or t_eval[-1] > T):
        raise ValueError(f"t_eval must lie in [0, T] = [0, {T}]")
    return plant, nom, poles, T, t_eval


def integrate_segments(bounds, t_eval, M_aug, kns, cns, jac, jump, segment_road, rtol, atol, events=None):
    """Radau from Y(0) = 0 over the road's smooth segments ``bounds``.

    Y' = M_aug @ [Y, F_nl, zr, zr', zr''] with F_nl = kns d^3 + cns v |v| (d, v from Y[0..3]);
    ``segment_road(ta, tb)`` gives t -> (zr, zr', zr'') on one segment; at each bound Y jumps
    by -jump @ (change of (zr, zr')) so that the original state is continuous. ``events``: a
    terminal divergence event (status 1 raises). Returns ``(ys, rs, (nfev, njev, nlu))``, rs the
    (zr, zr') at t_eval that map Y back to X.
    """
    N = M_aug.shape[0]
    buf = np.empty(N + 4)  # scratch [Y, F_nl, zr, zr', zr'']
    ys = np.empty((N, t_eval.size))
    rs = np.empty((2, t_eval.size))
    # X(0) = 0; at later bounds X is continuous (Y jumps only if zr' does).
    Y = np.zeros(N)
    r_prev = np.zeros(2)
    nfev = njev = nlu = 0
    for i, (ta, tb) in enumerate(itertools.pairwise(bounds)):
        rd = segment_road(ta, tb)

        def fun(t, y, rd=rd):
            # Y' = [M | g | H] @ [Y, F_nl, zr, zr', zr''], one matrix product.
            x1, x2, x3, x4 = y[:4].tolist()
            d, v = x1 - x3, x2 - x4
            buf[:N] = y
            buf[N] = kns * d * d * d + cns * v * abs(v)
            buf[N + 1 :] = rd(t)
            return M_aug @ buf

        r_a = np.array(rd(ta)[:2], dtype=float)  # right limits at ta
        Y = Y - jump @ (r_a - r_prev)
        last = i == len(bounds) - 2
        sel = (t_eval >= ta) & ((t_eval <= tb) if last else (t_eval < tb))
        te = t_eval[sel]
        if te.size == 0 or te[-1] != tb:
            te = np.append(te, tb)  # the state at tb starts the next segment
        sol = solve_ivp(fun, (ta, tb), Y, method=_Radau, t_eval=te, rtol=rtol, atol=atol, jac=jac, events=events)
        if sol.status == 1:
            raise RuntimeError(
                f"closed loop diverged: |state| > {_DIVERGED:.0e} x its "
                f"characteristic size at t = {sol.t_events[0][0]:.6g} s"
            )
        if sol.status != 0:
            raise RuntimeError(f"Radau failed on [{ta}, {tb}]: {sol.message}")
        nfev, njev, nlu = nfev + sol.nfev, njev + sol.njev, nlu + sol.nlu
        k = int(sel.sum())
        ys[:, sel] = sol.y[:, :k]
        rs[:, sel] = np.array([rd(t)[:2] for t in te[:k]], dtype=float).reshape(k, 2).T
        Y = sol.y[:, -1]
        r_prev = np.array(rd(tb)[:2], dtype=float)  # left limits at tb
    return ys, rs, (nfev, njev, nlu)


def reference_simulate(
    car: Mapping[str, float],
    poles: Mapping[str, float],
    road,
    *,
    scheme: str,
    T: float,
    t_eval,
    nominal: Mapping[str, float] | None = None,
    knots: Sequence[float] = (),
    rtol: float = 1e-9,
    atol_scale: float = 1e-12,
    m: int = 4,
) -> dict:
    """Simulate the closed loop with SciPy's Radau (implicit, order 5, L-stable).

    Args:
      car: plant parameters, keys ms mu ks cs kt kns cns (SI units).
      poles: wc [rad/s], zc, wo [rad/s], zo, po [rad/s].
      road: callable ``t -> (zr, zr_d, zr_dd)`` for scalar t (like
        :func:`paper_road`, pieces closed on the left), or
        ``("samples", t_samples (K,), zr_samples (K,))`` for a piecewise-linear
        road; the integration then also restarts at every sample in (0, T).
      scheme: "model", "lumped" or "passive".
      T: horizon [s]; plant and observer start at zero at t = 0.
      t_eval: (N,) increasing output times in [0, T] [s].
      nominal: parameters the controller and observer assume (default: car):
        y = ms_nom zs + mu_nom zu, b = kt_nom/mu_nom, a from nominal.
      knots: times where the road is not smooth; the integration restarts at
        those in (0, T). Pass :data:`PAPER_KNOTS` with :func:`paper_road`.
      rtol: Radau relative tolerance.
      atol_scale: absolute tolerance relative to each component's
        characteristic size: max|zr| for zs and zu, max|zr'| for zs' and zu'
        (both over [0, T]), and one force unit F = ks_nom max|zr| [N] for
        each balanced observer coordinate.
      m: the observer has 4 + r states, r = 2m - 3 (m = 4: the chapter's).

    Returns:
      dict of float64 arrays at t_eval: t, zs, zs_dot, zu, zu_dot, zr (N,)
      [s, m, m/s]; u (N,) [N]; zs_ddot (N,) [m/s^2] = (u - Fsk - Fsc)/ms;
      eta (4, N) estimates of L..L''' [kg m/s^k] and xi (r, N) of
      xi..xi^(r-1), in original (unscaled) coordinates; plus ints nfev, njev,
      nlu (summed over restarts) and wall_s [s] (integration wall time).

    Raises:
      RuntimeError: if the loop diverges (a state exceeds 1e6 times its
        characteristic size, e.g. with a sprung-mass mismatch) or Radau fails.
    """
    plant, nom, poles, T, t_eval = _validate(car, nominal, poles, scheme, T, t_eval, m)
    knots = [float(k) for k in knots]
    sampled = isinstance(road, tuple)
    if sampled:
        if len(road) != 3 or road[0] != "samples":
            raise ValueError("a tuple road must be ('samples', t, zr)")
        road_fn = _sampled_road(road[1], road[2])
        t_s = np.asarray(road[1], dtype=float)
        knots += t_s.tolist()
        size_t = np.concatenate([t_s[(t_s >= 0.0) & (t_s <= T)], [0.0, T]])
    elif callable(road):
        road_fn = road
        size_t = np.linspace(0.0, T, 20001)
    else:
        raise ValueError("road must be a callable or ('samples', t, zr)")
    bounds = _segments(T, knots)

    # Characteristic sizes: positions z0 [m], velocities z1 [m/s], force F [N].
    zr_s, zrd_s, _ = road_fn(size_t)
    z0 = max(float(np.max(np.abs(zr_s))), 1e-6)
    z1 = max(float(np.max(np.abs(zrd_s))), 1e-6)
    force = (nom["ks"] if nom["ks"] > 0.0 else nom["kt"]) * z0
    sysm = _build_system(plant, nom, poles, scheme, m, force)
    n = 2 * m + 1
    size = np.concatenate([[z0, z1, z0, z1], np.ones(n)])  # Y is O(1) in these
    atol = atol_scale * size
    inv_size = 1.0 / size

    def diverged(t, y):
        return _DIVERGED - np.max(np.abs(y) * inv_size)

    diverged.terminal = True

    M, g_col = sysm.M, sysm.g[:, None]
    M_aug = np.hstack([M, g_col, sysm.H])  # (N, N + 4), N = 4 + n
    kns, cns = plant["kns"], plant["cns"]

    def jac(t, y):
        d = y[0] - y[2]
        v = y[1] - y[3]
        dk, dc = 3.0 * kns * d * d, 2.0 * cns * abs(v)
        J = M.copy()
        J[:, :4] += g_col * np.array([dk, dc, -dk, -dc])
        return J

    def segment_road(ta: float, tb: float):
        """Scalar t -> (zr, zr', zr'') on [ta, tb], one smooth piece."""
        if sampled:
            z_a, s_a, _ = (float(x) for x in road_fn(ta))
            return lambda t: (z_a + s_a * (t - ta), s_a, 0.0)
        # Clamp t into the open segment: zr'' may jump at the bounds, and
        # Radau evaluates the right-hand side at the segment end itself.
        lo = float(np.nextafter(ta, np.inf))
        hi = float(np.nextafter(tb, -np.inf))
        fn = _paper_road_scalar if road_fn is paper_road else road_fn
        return lambda t: fn(min(max(t, lo), hi))

    start = time.perf_counter()
    ys, rs, (nfev, njev, nlu) = integrate_segments(
        bounds, t_eval, M_aug, kns, cns, jac, sysm.TinvQ, segment_road, rtol, atol, events=diverged
    )
    wall = time.perf_counter() - start

    X = sysm.T @ ys + sysm.Q @ rs
    x1, x2, x3, x4 = X[:4]
    u = sysm.ku @ X
    d, v = x1 - x3, x2 - x4
    fsk = plant["ks"] * d + plant["kns"] * d**3
    fsc = plant["cs"] * v + plant["cns"] * v * np.abs(v)
    return {
        "t": t_eval.copy(),
        "zs": x1,
        "zs_dot": x2,
        "zu": x3,
        "zu_dot": x4,
        "zr": np.asarray(road_fn(t_eval)[0], dtype=float),
        "u": u,
        "zs_ddot": (u - fsk - fsc) / plant["ms"],
        "eta": X[4:8],
        "xi": X[8:],
        "nfev": nfev,
        "njev": njev,
        "nlu": nlu,
        "wall_s": wall,
    }


def linear_paper_exact(
    car: Mapping[str, float],
    poles: Mapping[str, float],
    *,
    scheme: str,
    T: float,
    dt: float = 1e-3,
    nominal: Mapping[str, float] | None = None,
    m: int = 4,
) -> dict:
    """Exact (matrix-exponential) solution for a linear car on the paper road.

    An integrator-free cross-check of :func:`reference_simulate`: with
    kns = cns = 0 the closed loop is linear, and the paper road is the output
    of a linear exosystem (two oscillators and, between knots, a cubic in
    t - centre), so on each knot interval
    [Y; q](t + dt) = expm([[M, H C], [0, A_q]] dt) [Y; q](t) holds exactly;
    in the balanced error coordinates this expm is accurate.

    Args:
      car: plant with kns = cns = 0 (ValueError otherwise).
      poles, scheme, nominal, m: as for :func:`reference_simulate`.
      T: horizon [s]; dt: output step [s]; T and the knots in (0, T) must be
        multiples of dt.

    Returns:
      dict like :func:`reference_simulate` at t = 0, dt, ..., T (no counters).
    """
    plant, nom, poles, T, _ = _validate(car, nominal, poles, scheme, T, [], m)
    if plant["kns"] != 0.0 or plant["cns"] != 0.0:
        raise ValueError("linear_paper_exact needs kns = cns = 0")
    steps = round(T / dt)
    bounds = _segments(T, PAPER_KNOTS)
    idx = np.rint(bounds / dt).astype(int)
    if abs(steps * dt - T) > 1e-9 * T or np.any(np.abs(idx * dt - bounds) > 1e-9):
        raise ValueError("T and the knots in (0, T) must be multiples of dt")
    zr_s, _, _ = paper_road(np.linspace(0.0, T, 20001))
    force = (nom["ks"] if nom["ks"] > 0.0 else nom["kt"]) * max(float(np.max(np.abs(zr_s))), 1e-6)
    sysm = _build_system(plant, nom, poles, scheme, m, force)
    N = sysm.M.shape[0]

    # Exosystem q = [sin w1 t, cos w1 t, sin w2 t, cos w2 t, tau^3, tau^2, tau, 1].
    A_q = np.zeros((8, 8))
    A_q[0, 1], A_q[1, 0], A_q[2, 3], A_q[3, 2] = _W1, -_W1, _W2, -_W2
    A_q[4, 5], A_q[5, 6], A_q[6, 7] = 3.0, 2.0, 1.0
    Ys = np.empty((N, steps + 1))
    rs = np.empty((2, steps + 1))
    Y = None
    for ta, i0, i1 in zip(bounds[:-1], idx[:-1], idx[1:], strict=True):
        centre, a3, a2 = 0.0, 0.0, 0.0
        for start, end, cen, p3, p2 in _PAPER_PIECES:
            if start <= ta < end:
                centre, a3, a2 = cen, p3, p2
        C = np.zeros((3, 8))  # (zr, zr', zr'') = C q
        C[0, [0, 2, 4, 5]] = [_AMP, _AMP, a3, a2]
        C[1, [1, 3, 5, 6]] = [_AMP * _W1, _AMP * _W2, 3.0 * a3, 2.0 * a2]
        C[2, [0, 2, 6, 7]] = [-_AMP * _W1**2, -_AMP * _W2**2, 6.0 * a3, 2.0 * a2]
        A = np.zeros((N + 8, N + 8))
        A[:N, :N] = sysm.M
        A[:N, N:] = sysm.H @ C
        A[N:, N:] = A_q
        E = expm(A * dt)
        tau = ta - centre
        q = np.array(
            [math.sin(_W1 * ta), math.cos(_W1 * ta), math.sin(_W2 * ta), math.cos(_W2 * ta), tau**3, tau**2, tau, 1.0]
        )
        if Y is None:
            Y = -sysm.TinvQ @ (C @ q)[:2]  # X(0) = 0
        Z = np.concatenate([Y, q])
        for i in range(i0, i1 + 1):
            if i > i0:
                Z = E @ Z
            Ys[:, i] = Z[:N]
            rs[:, i] = (C @ Z[N:])[:2]
        Y = Z[:N]  # zr, zr' continuous: Y carries over unchanged
    t = np.arange(steps + 1) * dt
    X = sysm.T @ Ys + sysm.Q @ rs
    u = sysm.ku @ X
    d, v = X[0] - X[2], X[1] - X[3]
    return {
        "t": t,
        "zs": X[0],
        "zs_dot": X[1],
        "zu": X[2],
        "zu_dot": X[3],
        "zr": rs[0],
        "u": u,
        "zs_ddot": (u - plant["ks"] * d - plant["cs"] * v) / plant["ms"],
        "eta": X[4:8],
        "xi": X[8:],
    }


# ----------------------------------------------------------------------------
# Self-check
# ----------------------------------------------------------------------------
def _plant_and_observer_rhs(X, road, plant, nom, poles, scheme, m):
    """X' of the closed loop written straight from model.md, any number type.

    X = [zs, zs', zu, zu', eta1..eta4, xi1..xi_r]; road = (zr, zr', zr'').
    Works with Fractions (exact) as well as floats; shares only the gains
    with the integrated system.
    """
    F = type(X[0])
    p = {k: F(v) for k, v in plant.items()}
    q = {k: F(v) for k, v in nom.items()}
    obs_scheme = "model" if scheme == "passive" else scheme
    K = [F(float(x)) for x in observer_gains(nom, poles["wo"], poles["zo"], poles["po"], obs_scheme, m)]
    alpha = [F(float(x)) for x in controller_gains(poles["wc"], poles["zc"])]
    if obs_scheme == "model":
        a = [
            q["ks"] * q["kt"] / (q["ms"] * q["mu"]),
            q["cs"] * q["kt"] / (q["ms"] * q["mu"]),
            q["ks"] / q["ms"] + (q["ks"] + q["kt"]) / q["mu"],
            q["cs"] / q["ms"] + q["cs"] / q["mu"],
        ]
    else:
        a = [F(0)] * 4
    b = q["kt"] / q["mu"]
    x1, x2, x3, x4 = X[:4]
    eta, xi = list(X[4:8]), list(X[8:])
    zr = road[0]
    if scheme == "passive":
        u = F(0)
    else:
        u = (sum((ai - al) * e for ai, al, e in zip(a, alpha, eta, strict=True)) - xi[0]) / b
    d, v = x1 - x3, x2 - x4
    fsk = p["ks"] * d + p["kns"] * d**3
    fsc = p["cs"] * v + p["cns"] * v * abs(v)
    e = q["ms"] * x1 + q["mu"] * x3 - eta[0]
    out = [x2, (u - fsk - fsc) / p["ms"], x4, (-p["kt"] * (x3 - zr) + fsk + fsc - u) / p["mu"]]
    out += [
        eta[1] + K[0] * e,
        eta[2] + K[1] * e,
        eta[3] + K[2] * e,
        -sum(ai * et for ai, et in zip(a, eta, strict=True)) + xi[0] + b * u + K[3] * e,
    ]
    r = len(xi)
    out += [xi[j + 1] + K[4 + j] * e for j in range(r - 1)] + [K[3 + r] * e]
    return out


def self_check(
    car: Mapping[str, float] = TABLE1_CAR,
    poles: Mapping[str, float] = PAPER_POLES,
    m: int = 4,
    n_states: int = 20,
    seed: int = 0,
) -> dict[str, float]:
    """Check gains, the coordinate transform and the disturbance formula.

    * ``gain_poly``: :func:`observer_gain_check` for "model" and "lumped";
    * ``rhs``: at random states, times and schemes (matched and mismatched
      nominal), the float right-hand side in balanced error coordinates
      against the exact (rational) transform of the model.md equations,
      relative to the size of the terms summed in each row;
    * ``xi_formula``: :func:`true_disturbance_model` against
      L'''' + a . (L..L''') - b u from the plant equations (rational).

    Returns:
      dict of max relative errors. Raises AssertionError when one exceeds
      1e-10 (gains) or 1e-12 (the others).
    """
    rng = np.random.default_rng(seed)
    plant = _car(car, "car")
    poles = {k: float(poles[k]) for k in _POLE_KEYS}
    gain = max(observer_gain_check(plant, poles["wo"], poles["zo"], poles["po"], s, m) for s in ("model", "lumped"))

    mismatched = dict(plant, ms=plant["ms"] * 1.05, kt=plant["kt"] * 0.97, cs=plant["cs"] * 1.1)
    n = 2 * m + 1
    rhs = 0.0
    for i in range(n_states):
        scheme = _SCHEMES[i % 3]
        nom = plant if i % 2 == 0 else mismatched
        sysm = _build_system(plant, nom, poles, scheme, m, 2170.0)
        t = float(rng.uniform(0.0, 15.0))
        road = paper_road(t)
        Y = np.concatenate([rng.normal(0.0, [0.1, 0.5, 0.01, 1.0]), rng.normal(0.0, 1.0, n)])
        d, v = Y[0] - Y[2], Y[1] - Y[3]
        fnl = plant["kns"] * d**3 + plant["cns"] * v * abs(v)
        parts = [sysm.M * Y[None, :], (fnl * sysm.g)[:, None], sysm.H * np.asarray(road)[None, :]]
        f_float = sum(p.sum(axis=1) for p in parts)
        size = sum(np.abs(p).sum(axis=1) for p in parts)
        # Exact: X = T Y + Q r, X' from model.md, then solve T Y' = X' - Q r'.
        fY, fr = _fr(Y), _fr(road)
        fT, fQ = _fr(sysm.T), _fr(sysm.Q)
        X = [_fdot(fT[j], fY) + _fdot(fQ[j], fr[:2]) for j in range(4 + n)]
        dX = _plant_and_observer_rhs(X, fr, plant, nom, poles, scheme, m)
        rhs_x = [dX[j] - _fdot(fQ[j], fr[1:]) for j in range(4 + n)]
        dY = rhs_x[:4] + [(rhs_x[j] - _fdot(fT[j][:4], rhs_x[:4])) / fT[j][j] for j in range(4, 4 + n)]
        err = np.abs(f_float - _to_float(dY)) / np.maximum(size, 1e-300)
        rhs = max(rhs, float(err.max()))

    xi_err = 0.0
    p = {k: Fraction(v) for k, v in plant.items()}
    fa = [
        p["ks"] * p["kt"] / (p["ms"] * p["mu"]),
        p["cs"] * p["kt"] / (p["ms"] * p["mu"]),
        p["ks"] / p["ms"] + (p["ks"] + p["kt"]) / p["mu"],
        p["cs"] / p["ms"] + p["cs"] / p["mu"],
    ]
    for _ in range(n_states):
        x1, x2, x3, x4, u = (Fraction(float(x)) for x in rng.normal(0.0, [0.1, 0.5, 0.01, 1.0, 2000.0]))
        zr, zr_d, zr_dd = (Fraction(float(x)) for x in rng.normal(0.0, [0.1, 0.3, 1.0]))
        d, v = x1 - x3, x2 - x4
        force = p["ks"] * d + p["kns"] * d**3 + p["cs"] * v + p["cns"] * v * abs(v)
        x4_d = (-p["kt"] * (x3 - zr) + force - u) / p["mu"]
        ell = [p["ms"] * x1 + p["mu"] * x3, p["ms"] * x2 + p["mu"] * x4, p["kt"] * (zr - x3), p["kt"] * (zr_d - x4)]
        ell4 = p["kt"] * (zr_dd - x4_d)
        xi_exact = ell4 + sum(ai * li for ai, li in zip(fa, ell, strict=True)) - p["kt"] / p["mu"] * u
        xi = float(true_disturbance_model(plant, *(float(x) for x in (x1, x2, x3, x4, zr, zr_d, zr_dd))))
        size = float(abs(ell4)) + abs(float(p["kt"] / p["mu"] * u))
        xi_err = max(xi_err, abs(xi - float(xi_exact)) / size)

    out = {"gain_poly": gain, "rhs": rhs, "xi_formula": xi_err}
    if gain > 1e-10 or rhs > 1e-12 or xi_err > 1e-12:
        raise AssertionError(f"reference self-check failed: {out}")
    return out


# ----------------------------------------------------------------------------
# Paper-case study (python tests/reference.py)
# ----------------------------------------------------------------------------
def _rel_diff(a: dict, b: dict, keys, mask) -> list[float]:
    """max |a - b| / max |b| over mask, per key (absolute where b is all zero)."""
    out = []
    for k in keys:
        diff, peak = np.max(np.abs(a[k][mask] - b[k][mask])), np.max(np.abs(b[k][mask]))
        out.append(float(diff / peak if peak > 0.0 else diff))
    return out


def _paper_study(rtols=(1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10), budget_s=300.0) -> None:
    """Accuracy/timing table for the paper case, all three schemes."""
    print("self_check (max rel. errors):", {k: f"{v:.1e}" for k, v in self_check().items()})
    car, poles = dict(TABLE1_CAR), dict(PAPER_POLES)
    T = 15.0
    t_eval = np.linspace(0.0, T, 15001)
    late = t_eval >= 0.05
    keys = ("u", "zs", "zs_ddot")
    zr, zr_d, zr_dd = paper_road(t_eval)
    for scheme in _SCHEMES:
        print(
            f"\n== scheme {scheme!r}: Table 1 car, paper poles, T = {T} s, "
            "t_eval every 1 ms; maxima over t >= 0.05 s =="
        )
        print(f"{'rtol':>7} {'wall_s':>7} {'nfev':>8} {'max|u| [N]':>14} {'max|zs| [m]':>12} {'max|zs_dd| [m/s2]':>18}")
        runs = {}
        wall = 0.0
        for rtol in rtols:
            if 2.0 * wall > budget_s:
                print(f"{rtol:7.0e}  skipped: predicted > {budget_s:.0f} s")
                continue
            r = reference_simulate(
                car, poles, paper_road, scheme=scheme, T=T, t_eval=t_eval, knots=PAPER_KNOTS, rtol=rtol
            )
            runs[rtol] = r
            wall = r["wall_s"]
            mx = [np.max(np.abs(r[k][late])) for k in keys]
            print(f"{rtol:7.0e} {wall:7.1f} {r['nfev']:8d} {mx[0]:14.6f} {mx[1]:12.8f} {mx[2]:18.8f}")
        tight = min(runs)
        best = runs[tight]
        print(f"max |r - r(rtol {tight:.0e})| / max|r(rtol {tight:.0e})|, t >= 0.05 s:")
        print(f"{'rtol':>7} " + " ".join(f"{k:>10}" for k in keys))
        for rtol, r in runs.items():
            if rtol != tight:
                rel = _rel_diff(r, best, keys, late)
                print(f"{rtol:7.0e} " + " ".join(f"{x:10.2e}" for x in rel))

        lin_car = dict(car, kns=0.0, cns=0.0)
        exact = linear_paper_exact(lin_car, poles, scheme=scheme, T=T)
        for rtol in (1e-6, 1e-8):
            r = reference_simulate(
                lin_car, poles, paper_road, scheme=scheme, T=T, t_eval=t_eval, knots=PAPER_KNOTS, rtol=rtol
            )
            rel = _rel_diff(r, exact, keys, late)
            print(
                f"linear car (kns = cns = 0), Radau rtol {rtol:.0e} vs exact "
                "expm: " + ", ".join(f"{k} {x:.2e}" for k, x in zip(keys, rel, strict=True))
            )

        b = best
        print(
            f"max |zs - zu| = {np.max(np.abs(b['zs'] - b['zu'])):.4f} m, "
            f"max |zu - zr| = {np.max(np.abs(b['zu'] - zr)):.3e} m, "
            f"max |zs''| (all t) = {np.max(np.abs(b['zs_ddot'])):.3f} m/s^2, "
            f"max |xi1| = {np.max(np.abs(b['xi'][0])):.3e}"
        )
        if scheme != "lumped":
            xi_true = true_disturbance_model(car, b["zs"], b["zs_dot"], b["zu"], b["zu_dot"], zr, zr_d, zr_dd)
            after = t_eval >= 2.0
            err = np.max(np.abs(b["xi"][0][after] - xi_true[after]))
            print(
                f"observer: max |xi1 - xi_true| over t >= 2 s = {err:.3e} "
                f"({err / np.max(np.abs(xi_true[after])):.1e} of max |xi_true|)"
            )
    print(
        "\nmodel.md magnitudes: scheme model max|u| ~ 2480 N; passive max|zs| "
        "~ 0.104 m, max|zs''| ~ 0.84 m/s^2, max tyre deflection ~ 1.0e-3 m; "
        "active max suspension deflection ~ 0.115 m; |xi| up to ~ 1.5e7."
    )


if __name__ == "__main__":
    _paper_study()


def paper_reference(scheme: str, t_eval, rtol: float = 1e-7) -> dict:
    """:func:`reference_simulate` on the chapter's case (Table 1, paper poles and road, 15 s)."""
    return reference_simulate(
        dict(TABLE1_CAR),
        dict(PAPER_POLES),
        paper_road,
        scheme=scheme,
        T=15.0,
        t_eval=t_eval,
        knots=PAPER_KNOTS,
        rtol=rtol,
    )
