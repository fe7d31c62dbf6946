"""Independent NumPy/SciPy reference for the closed-loop quarter-car simulation.

This module re-implements, from ``shared/design/model.md`` only, the nonlinear
quarter car (1)-(2) under the chapter's flatness-based controllers with
disturbance observers, so that tests can validate the JAX simulator against
something written separately. It must never import ``qcar_jax``.

Schemes
-------
``"model"``   control law (7) with the model-based GPI observer (14);
``"lumped"``  control law (20) with the lumped-disturbance observer (23);
``"passive"`` u = 0, while the observer of ``"model"`` runs open loop.

Units are SI throughout: m, m/s, m/s^2, N, kg, N/m, N s/m, N/m^3, N s^2/m^2.

Numerics
--------
The observer state spans L ~ 20 up to xi'''' ~ 1e20 and its gains span 5e4 to
2e22, so it is integrated in balanced coordinates ``w``:

* diagonal balancing ``z_k = S_k w_k`` with ``S_k`` proportional to the design
  polynomial coefficient ``c_{n-k+1}`` (``c_n = 1``); then every
  super-diagonal entry and every gain entry of row k of the scaled error
  matrix equals ``c_{n-k}/c_{n-k+1}``;
* the first ``n_diff`` observer states are replaced by estimation errors
  against the measurement: ``w_1 = (y - eta_1)/S_1`` and
  ``w_2 = (y' - eta_2)/S_2`` with ``y = ms_nom zs + mu_nom zu`` and
  ``y' = ms_nom zs' + mu_nom zu'`` (plant-state functions). The estimate
  ``eta_1`` sits ~1e-9 (relative) from y, and that tiny gap drives the
  1e22-gain chain, so it has to be a state of its own to be integrated to a
  meaningful relative accuracy;
* the overall scale is fixed so that one unit of ``w_5`` (xi_1) is worth one
  force unit ``F`` of actuator command (``S_5 = b_nom F``).

The similarity transform of the linear part is computed in exact rational
arithmetic (``fractions.Fraction``) and rounded once, so that no cancellation
of 1e22-sized products leaks into the scaled matrix. The closed loop is
``Y' = M Y + F_nl(x) g + zr(t) h`` with ``F_nl = kns d^3 + cns v|v|``, so the
analytic Jacobian is ``M + g dF_nl/dY``. SciPy's Radau is restarted at every
road knot (zr'' jumps there) and, for sampled roads, at every sample time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from types import MappingProxyType

import numpy as np
from numpy.polynomial import polynomial as npoly
from scipy.integrate import solve_ivp

__all__ = [
    "PAPER_KNOTS",
    "PAPER_POLES",
    "TABLE1_CAR",
    "controller_gains",
    "design_coeffs",
    "flat_output_coeffs",
    "observer_error_matrix",
    "observer_gain_check",
    "observer_gains",
    "observer_scaling",
    "paper_road",
    "reference_simulate",
    "true_disturbance_model",
]

#: Times [s] where the paper road's second derivative jumps.
PAPER_KNOTS = (3.5, 5.0, 6.5, 8.5, 10.0, 11.5)

#: Table 1 (Tahboub 2005) quarter car, SI units.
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

#: Section 5 poles: controller (wc [rad/s], zc) and observer (wo [rad/s], zo, po [rad/s]).
PAPER_POLES = MappingProxyType(
    {"wc": 10.0, "zc": 0.7071, "wo": 300.0, "zo": 20.0, "po": 300.0}
)

_CAR_KEYS = ("ms", "mu", "ks", "cs", "kt", "kns", "cns")
_SCHEMES = ("model", "lumped", "passive")

# Paper road bump/dip pieces: (start, end, centre, cubic coeff, quadratic coeff),
# piece = a3 (t - centre)^3 + a2 (t - centre)^2 on [start, end).
_PAPER_PIECES = (
    (3.5, 5.0, 3.5, -0.0592, 0.1332),
    (5.0, 6.5, 6.5, 0.0592, 0.1332),
    (8.5, 10.0, 8.5, 0.0592, -0.1332),
    (10.0, 11.5, 11.5, -0.0592, -0.1332),
)
_W1 = 2.0 * math.pi  # [rad/s]
_W2 = 7.5 * math.pi  # [rad/s]
_AMP = 0.002  # [m]

Road = Callable[[np.ndarray | float], tuple]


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

    Args:
      t: time [s], a scalar or an array of any shape.

    Returns:
      ``(zr [m], zr_d [m/s], zr_dd [m/s^2])``: floats for a scalar ``t``,
      otherwise float64 arrays of ``t``'s shape. zr and zr_d are continuous;
      zr_dd jumps at :data:`PAPER_KNOTS`. Pieces are closed on the left.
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


def _sampled_road(t_samples: np.ndarray, zr_samples: np.ndarray) -> Road:
    """Piecewise-linear road through samples (zr' right-continuous, zr'' = 0)."""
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
# Flat output, gains, observer matrices
# ----------------------------------------------------------------------------
def _car(params: Mapping[str, float], name: str) -> dict[str, float]:
    missing = [k for k in _CAR_KEYS if k not in params]
    if missing:
        raise ValueError(f"{name}: missing keys {missing}")
    car = {k: float(params[k]) for k in _CAR_KEYS}
    for k in ("ms", "mu", "kt"):
        if not car[k] > 0.0:
            raise ValueError(f"{name}[{k!r}] must be > 0, got {car[k]}")
    return car


def flat_output_coeffs(car: Mapping[str, float]) -> tuple[np.ndarray, float]:
    """Flat-output model coefficients of (3)-(5).

    Returns:
      ``(a, b)``: ``a`` (4,) = [a0 [1/s^4], a1 [1/s^3], a2 [1/s^2], a3 [1/s]]
      and ``b = kt/mu`` [1/kg... i.e. (kg m/s^4)/N], so that
      ``L'''' + a3 L''' + a2 L'' + a1 L' + a0 L = b u + xi``.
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
    """Controller gains alpha (4,) = [alpha0..alpha3], eqs (9)-(10).

    Ascending coefficients of (s^2 + 2 zc wc s + wc^2)^2 without the leading 1.
    """
    quad = np.array([wc * wc, 2.0 * zc * wc, 1.0])
    return npoly.polymul(quad, quad)[:4]


def design_coeffs(wo: float, zo: float, po: float, m: int = 4) -> np.ndarray:
    """Observer design polynomial (s + po)(s^2 + 2 zo wo s + wo^2)^m.

    Returns:
      (2m+1,) ascending coefficients c_0..c_{2m} of the monic degree-(2m+1)
      polynomial, the leading 1 omitted.
    """
    if m < 2:
        raise ValueError(f"m must be >= 2 (at least one xi state), got {m}")
    quad = np.array([wo * wo, 2.0 * zo * wo, 1.0])
    p = np.array([po, 1.0])
    for _ in range(m):
        p = npoly.polymul(p, quad)
    return p[:-1]


def _observer_a(nominal: Mapping[str, float], scheme: str) -> np.ndarray:
    """Model row a (4,) used by the observer: nominal a, or 0 for 'lumped'."""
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
    """Observer gains (2m+1,), ordered by state: eta1..eta4, xi1..xi_r.

    r = 2m - 3. Gain k multiplies e = y - eta1 in the equation of state k
    (the chapter's beta_{2m-k+1} / lambda_{2m-k+1}).

    For "lumped" (observer (23), pure integrator chain) gain k is c_{2m+1-k}.
    For "model" / "passive" (observer (14), row eta4' has -a . eta), matching
    det(sI - (A - K C)) to the design polynomial gives, with
    s^r P(s) + sum_j K_{4+j} s^{r-j} as the characteristic polynomial and
    P(s) = (s + a3)(s^3 + K1 s^2 + K2 s + K3) + a2 (s^2 + K1 s + K2)
           + a1 (s + K1) + a0 + K4,
    the triangular solution K_{4+j} = c_{r-j} and
    K1 = c_{r+3} - a3, K2 = c_{r+2} - a3 K1 - a2,
    K3 = c_{r+1} - a3 K2 - a2 K1 - a1, K4 = c_r - a3 K3 - a2 K2 - a1 K1 - a0.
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
    """Observer drift A (n, n): integrator chain with -a on row eta4."""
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
    """Balancing scales S (n,), S_1 = 1, S_k = c_{n-k+1}: z_k = S_k w_k.

    In w coordinates row k of the lumped error matrix is
    ``rho_k (w_{k+1} - w_1)`` with ``rho_k = c_{n-k}/c_{n-k+1}``: every entry
    of the matrix is a ratio of consecutive design coefficients (a root-size
    rate, 7.5 to 5e4 rad/s for the paper poles) instead of 1..2e22.
    """
    c = np.append(design_coeffs(wo, zo, po, m), 1.0)  # c_0..c_n, c_n = 1
    n = 2 * m + 1
    return np.array([c[n - k + 1] for k in range(1, n + 1)])


def observer_gain_check(
    nominal: Mapping[str, float],
    wo: float,
    zo: float,
    po: float,
    scheme: str,
    m: int = 4,
) -> float:
    """Max relative error of the error matrix's characteristic polynomial.

    Computes ``np.poly`` of the balanced error matrix ``S^-1 (A - K C) S``
    (same characteristic polynomial, condition ~1e5 instead of ~1e22) and
    returns max_k |p_k - c_k| / |c_k| over the design coefficients.
    """
    S = observer_scaling(wo, zo, po, m)
    E = observer_error_matrix(nominal, wo, zo, po, scheme, m)
    Es = E * S[None, :] / S[:, None]
    p = np.poly(Es)[1:][::-1].real  # ascending c_0..c_{2m}
    c = design_coeffs(wo, zo, po, m)
    return float(np.max(np.abs(p - c) / np.abs(c)))


def true_disturbance_model(car, zs, zs_dot, zu, zu_dot, zr, zr_d, zr_dd):
    """Closed-form xi(t) of model.md (3)-(5), valid when plant == nominal.

    Args:
      car: parameters (mapping, SI units).
      zs, zs_dot, zu, zu_dot: plant state [m, m/s, m, m/s], arrays (N,).
      zr, zr_d, zr_dd: road and its derivatives [m, m/s, m/s^2], arrays (N,).

    Returns:
      xi (N,) [kg m/s^4], so that L'''' + a . (L..L''') = b u + xi.
    """
    c = _car(car, "car")
    ms, mu, ks, cs, kt = c["ms"], c["mu"], c["ks"], c["cs"], c["kt"]
    d = np.asarray(zs) - np.asarray(zu)
    v = np.asarray(zs_dot) - np.asarray(zu_dot)
    nl = c["kns"] * d**3 + c["cns"] * v * np.abs(v)
    zr, zr_d, zr_dd = (np.asarray(x) for x in (zr, zr_d, zr_dd))
    return -(kt / mu) * nl + kt * zr_dd + (kt / ms + kt / mu) * (cs * zr_d + ks * zr)


# ----------------------------------------------------------------------------
# Closed loop in balanced coordinates
# ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _System:
    """Closed loop in balanced error coordinates.

    X = [zs, zs', zu, zu', eta1..eta4, xi1..xi_r] (original units) and
    Y = [zs, zs', zu, zu', w1..w_n] are related by
    ``X = T Y + zr(t) q0 + zr'(t) q1``, and
    ``Y' = M Y + F_nl(Y[:4]) g + H @ (zr, zr', zr'')``.
    """

    M: np.ndarray  # (N, N) linear part in Y coordinates, N = 4 + n
    g: np.ndarray  # (N,) direction of F_nl = kns d^3 + cns v|v| [N]
    H: np.ndarray  # (N, 3) directions of zr [m], zr' [m/s], zr'' [m/s^2]
    T: np.ndarray  # (N, N) X = T Y + Q @ (zr, zr')
    Tinv: np.ndarray  # (N, N) Y = Tinv (X - Q @ (zr, zr'))
    Q: np.ndarray  # (N, 2) road part of the transform
    ku: np.ndarray  # (N,) u = ku . X [N]
    kns: float  # plant cubic stiffness [N/m^3]
    cns: float  # plant quadratic damping [N s^2/m^2]

    def to_y(self, X: np.ndarray, zr: float, zr_d: float) -> np.ndarray:
        return self.Tinv @ (X - self.Q @ np.array([zr, zr_d]))


def _fr(A) -> list:
    """Exact rational copy of a float array (every float is a dyadic rational)."""
    A = np.asarray(A, dtype=float)
    if A.ndim == 1:
        return [Fraction(x) for x in A.tolist()]
    return [[Fraction(x) for x in row] for row in A.tolist()]


def _fmatmul(A: list, B: list) -> list:
    """Exact product of rational matrices (lists of rows) or matrix @ vector."""
    if not isinstance(B[0], list):
        return [sum((a * b for a, b in zip(row, B, strict=True) if a and b),
                    Fraction(0)) for row in A]
    cols = list(zip(*B, strict=True))
    return [[sum((a * b for a, b in zip(row, col, strict=True) if a and b),
                 Fraction(0)) for col in cols] for row in A]


def _build_system(plant, nom, poles, scheme, m, force_scale) -> _System:
    """Assemble the closed loop and move it to balanced error coordinates.

    Observer coordinates (S_k: balancing scales of :func:`observer_scaling`
    times one overall factor so that S_5 = b_nom * force_scale):
      eta1 = y - S1 w1,  eta2 = y' - S2 w2           (y = ms_nom zs + mu_nom zu)
      eta3 = kt_nom (zr - zu) - S3 w3,  eta4 = kt_nom (zr' - zu') - S4 w4,
      xi_j = S_{4+j} w_{4+j}.
    The eta references are the flat output's derivatives when plant ==
    nominal, so w1..w4 are the (small) estimation errors. The similarity
    transform is exact (rational arithmetic) and rounded once.
    """
    n = 2 * m + 1
    N = 4 + n
    ms, mu, ks, cs, kt = (plant[k] for k in ("ms", "mu", "ks", "cs", "kt"))
    a_nom, b_nom = flat_output_coeffs(nom)
    alpha = controller_gains(poles["wc"], poles["zc"])
    obs_scheme = "model" if scheme == "passive" else scheme
    a_obs = _observer_a(nom, obs_scheme)
    K = observer_gains(nom, poles["wo"], poles["zo"], poles["po"], obs_scheme, m)

    # u = ku . X: control laws (7) / (20) on the estimates, nominal b.
    ku = np.zeros(N)
    if scheme != "passive":
        ku[4:8] = (a_obs - alpha) / b_nom
        ku[8] = -1.0 / b_nom

    cy = np.array([nom["ms"], 0.0, nom["mu"], 0.0])  # y = cy . x

    # X' = MX X + F_nl gX + zr hX.
    MX = np.zeros((N, N))
    MX[0, 1] = 1.0
    MX[1, :4] = np.array([-ks, -cs, ks, cs]) / ms
    MX[1] += ku / ms
    MX[2, 3] = 1.0
    MX[3, :4] = np.array([ks, cs, -kt - ks, -cs]) / mu
    MX[3] -= ku / mu
    MX[4:, 4:] = _observer_chain(a_obs, n)
    MX[4:, 4] -= K
    MX[4:, :4] += np.outer(K, cy)
    MX[7] += b_nom * ku  # eta4' gets + b u
    gX = np.zeros(N)
    gX[1], gX[3] = -1.0 / ms, 1.0 / mu
    hX = np.zeros(N)
    hX[3] = kt / mu

    # X = T Y + Q (zr, zr'), eta_k = R_k . x + Q_k . (zr, zr') - S_k w_k.
    c = design_coeffs(poles["wo"], poles["zo"], poles["po"], m)
    S = observer_scaling(poles["wo"], poles["zo"], poles["po"], m)
    S = S * (b_nom * force_scale / c[n - 4])
    ktn = nom["kt"]
    R = np.zeros((4, 4))
    R[0] = cy
    R[1] = [0.0, nom["ms"], 0.0, nom["mu"]]
    R[2, 2] = -ktn
    R[3, 3] = -ktn
    Q = np.zeros((N, 2))
    Q[6, 0] = ktn
    Q[7, 1] = ktn
    sign = np.where(np.arange(n) < 4, -1.0, 1.0)
    T = np.eye(N)
    T[4:, 4:] = np.diag(sign * S)
    T[4:8, :4] = R

    fT, fQ = _fr(T), _fr(Q)
    fTinv = _fr(np.eye(N))
    for k in range(n):
        inv_d = 1 / (Fraction(float(sign[k])) * Fraction(float(S[k])))
        fTinv[4 + k][4 + k] = inv_d
        if k < 4:
            for j in range(4):
                fTinv[4 + k][j] = -inv_d * fT[4 + k][j]
    fMX = _fr(MX)
    q0 = [row[0] for row in fQ]
    q1 = [row[1] for row in fQ]
    fM = _fmatmul(fTinv, _fmatmul(fMX, fT))
    fg = _fmatmul(fTinv, _fr(gX))
    mq0 = _fmatmul(fMX, q0)
    mq1 = _fmatmul(fMX, q1)
    h0 = _fmatmul(fTinv, [x + y for x, y in zip(mq0, _fr(hX), strict=True)])
    h1 = _fmatmul(fTinv, [x - y for x, y in zip(mq1, q0, strict=True)])
    h2 = [-x for x in _fmatmul(fTinv, q1)]
    to_f = np.vectorize(float, otypes=[float])
    return _System(
        M=to_f(np.array(fM, dtype=object)),
        g=to_f(np.array(fg, dtype=object)),
        H=to_f(np.array([h0, h1, h2], dtype=object).T),
        T=T,
        Tinv=to_f(np.array(fTinv, dtype=object)),
        Q=Q,
        ku=ku,
        kns=plant["kns"],
        cns=plant["cns"],
    )


def _segments(T_end: float, knots: Sequence[float]) -> np.ndarray:
    """Integration segment bounds: 0, the knots inside (0, T_end), T_end."""
    inner = sorted({float(k) for k in knots if 0.0 < float(k) < T_end})
    return np.array([0.0, *inner, T_end])


def _simulate(car, poles, road, *, scheme, T, t_eval, nominal, knots, rtol,
              atol_scale, m):
    """Implementation of :func:`reference_simulate` (same arguments)."""
    plant = _car(car, "car")
    nom = plant if nominal is None else _car(nominal, "nominal")
    for key in ("wc", "zc", "wo", "zo", "po"):
        if key not in poles:
            raise ValueError(f"poles: missing key {key!r}")
    if scheme not in _SCHEMES:
        raise ValueError(f"scheme must be one of {_SCHEMES}, got {scheme!r}")
    T = float(T)
    t_eval = np.asarray(t_eval, dtype=float)
    if t_eval.ndim != 1 or np.any(np.diff(t_eval) <= 0):
        raise ValueError("t_eval must be 1-D and strictly increasing")
    if t_eval.size and (t_eval[0] < 0.0 or t_eval[-1] > T):
        raise ValueError("t_eval must lie in [0, T]")

    # Road: callable, or ("samples", t, zr) for a piecewise-linear road.
    knots = list(knots)
    sampled = isinstance(road, tuple)
    if sampled:
        if len(road) != 3 or road[0] != "samples":
            raise ValueError("a tuple road must be ('samples', t, zr)")
        t_s = np.asarray(road[1], dtype=float)
        road_fn = _sampled_road(t_s, road[2])
        knots += t_s.tolist()
        scale_t = np.concatenate([t_s[(t_s >= 0) & (t_s <= T)], [0.0, T]])
    elif callable(road):
        road_fn = road
        scale_t = np.linspace(0.0, T, 20001)
    else:
        raise ValueError("road must be a callable or ('samples', t, zr)")
    bounds = _segments(T, knots)

    # Characteristic magnitudes: positions z0 [m], velocities z1 [m/s], and
    # the force unit F [N] of the balanced observer coordinates.
    zr_s, zrd_s, _ = road_fn(scale_t)
    z0 = max(float(np.max(np.abs(zr_s))), 1e-6)
    z1 = max(float(np.max(np.abs(zrd_s))), 1e-6)
    force = (nom["ks"] if nom["ks"] > 0 else nom["kt"]) * z0
    sysm = _build_system(plant, nom, poles, scheme, m, force)
    n = 2 * m + 1
    atol = atol_scale * np.concatenate([[z0, z1, z0, z1], np.ones(n)])

    M, g, H, kns, cns = sysm.M, sysm.g, sysm.H, sysm.kns, sysm.cns
    g4 = g[:, None]
    h0, h1, h2 = H.T.copy()

    def road_segment(ta, tb):
        """Scalar road (zr, zr', zr'') for t in [ta, tb]."""
        if sampled:
            z_a, s_a, _ = (float(x) for x in road_fn(ta))
            return lambda t: (z_a + s_a * (t - ta), s_a, 0.0)
        # Clamp t into the open segment: zr'' may jump at the bounds, and
        # Radau evaluates the right-hand side at the segment end itself.
        lo = float(np.nextafter(ta, np.inf))
        hi = float(np.nextafter(tb, -np.inf))
        return lambda t: road_fn(min(max(t, lo), hi))

    def jac(t, y):
        d = y[0] - y[2]
        v = y[1] - y[3]
        dk, dc = 3.0 * kns * d * d, 2.0 * cns * abs(v)
        J = M.copy()
        J[:, :4] += g4 * np.array([dk, dc, -dk, -dc])
        return J

    X = np.zeros(4 + n)
    ys = np.empty((4 + n, t_eval.size))
    rs = np.empty((2, t_eval.size))  # (zr, zr') used to map Y back to X
    nfev = njev = nlu = 0
    start = time.perf_counter()
    for i, (ta, tb) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        rd = road_segment(ta, tb)

        def fun(t, y, rd=rd):
            zr, zr_d, zr_dd = rd(t)
            d = y[0] - y[2]
            v = y[1] - y[3]
            f = M @ y
            f += (kns * d * d * d + cns * v * abs(v)) * g
            f += zr * h0 + zr_d * h1 + zr_dd * h2
            return f

        r_a = rd(ta)
        Y = sysm.to_y(X, r_a[0], r_a[1])  # right limits of the road at ta
        last = i == bounds.size - 2
        sel = (t_eval >= ta) & ((t_eval <= tb) if last else (t_eval < tb))
        te = t_eval[sel]
        if te.size == 0 or te[-1] != tb:
            te = np.append(te, tb)  # the state at tb starts the next segment
        sol = solve_ivp(fun, (ta, tb), Y, method="Radau", t_eval=te, rtol=rtol,
                        atol=atol, jac=jac)
        if sol.status != 0:
            raise RuntimeError(f"Radau failed on [{ta}, {tb}]: {sol.message}")
        nfev, njev, nlu = nfev + sol.nfev, njev + sol.njev, nlu + sol.nlu
        k = int(sel.sum())
        ys[:, sel] = sol.y[:, :k]
        rs[:, sel] = np.array([rd(t)[:2] for t in te[:k]]).T.reshape(2, k)
        r_b = rd(tb)  # left limits at tb, from this segment's road piece
        X = sysm.T @ sol.y[:, -1] + sysm.Q @ np.array(r_b[:2])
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
    """Simulate the closed loop with SciPy's Radau (stiff, implicit, order 5).

    Args:
      car: plant parameters, keys ms mu ks cs kt kns cns (SI).
      poles: wc [rad/s], zc, wo [rad/s], zo, po [rad/s].
      road: callable ``t -> (zr, zr_d, zr_dd)`` (like :func:`paper_road`), or
        ``("samples", t_samples (K,), zr_samples (K,))`` for a piecewise-linear
        road (the integration then restarts at every sample inside (0, T)).
      scheme: "model", "lumped" or "passive".
      T: horizon [s]; the state starts at zero at t = 0.
      t_eval: (N,) increasing output times in [0, T] [s].
      nominal: parameters the controller and observer assume (default: car);
        y = ms_nom zs + mu_nom zu, b = kt_nom/mu_nom, a from nominal.
      knots: times where the road is not smooth; the integration restarts at
        those in (0, T). Pass :data:`PAPER_KNOTS` for :func:`paper_road`.
      rtol: Radau relative tolerance.
      atol_scale: absolute tolerance relative to each component's
        characteristic magnitude: max|zr| for positions, max|zr'| for
        velocities, one force unit F = ks_nom max|zr| for each balanced
        observer coordinate.
      m: Taylor degree parameter; the observer has 4 + r states, r = 2m - 3.

    Returns:
      dict of arrays at t_eval: t, zs, zs_dot, zu, zu_dot, zr (N,) [m, m/s];
      u (N,) [N]; zs_ddot (N,) [m/s^2] = (u - Fsk - Fsc)/ms; eta (4, N) =
      estimates of L..L''' and xi (r, N) of xi..xi^(r-1), original units;
      plus ints nfev, njev, nlu and float wall_s [s].
    """
    return _simulate(car, poles, road, scheme=scheme, T=T, t_eval=t_eval,
                     nominal=nominal, knots=knots, rtol=rtol,
                     atol_scale=atol_scale, m=m)
