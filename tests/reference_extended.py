"""Independent NumPy/SciPy reference of the *extended* controller structure.

Written from ``/tmp/me/extended_spec.md`` and ``shared/design/model.md``; it
must never import ``qcar_jax``. It borrows only :func:`reference.paper_road`
(the road profile) and SciPy's Radau with direct LAPACK calls from
``tests/reference.py``; the closed loop, the gains and the coordinates are
written here.

Closed loop (SI units). Plant state x = [zs, zs', zu, zu'] (the plant car);
the controller assumes ``nominal`` (a_nom, b_nom, ms_nom, mu_nom, kt_nom):

* measured flat output y = ms_nom zs + mu_nom zu;
* observer (14) ("model", a_obs = a_nom) or (23) ("lumped", a_obs = 0),
  n = 2m + 1 states eta1..eta4, xi1..xi_r (r = 2m - 3), gains from the design
  polynomial (s + po) prod_i (s^2 + 2 zo_i wo_i s + wo_i^2);
* optional low-pass xf' = w_xi (xi1 - xf) of the disturbance estimate;
* optional reference: two state-variable filters (w/(s+w))^4 of the plant's
  zu, p_lo (w_lo) and p_hi (w_hi), R_k = lam_s ms_nom p_lo_k + lam_u mu_nom p_hi_k;
* u = (1/b_nom)[a_nom . eta ("model" only) + R_4 - alpha . (eta - R_0..3)
  - kappa xi_used].

Numerics
--------
The closed loop is assembled in exact rational arithmetic (``Fraction``) from
the float parameters and float gains, transformed exactly to well-conditioned
coordinates Y and rounded once:

* plant states unchanged;
* observer *error* coordinates: eta_k = l_k - S_k w_k with
  l = (ms_nom zs + mu_nom zu, ms_nom zs' + mu_nom zu', kt_nom (zr - zu),
  kt_nom (zr' - zu')) -- the flat output's derivatives when plant == nominal,
  so w1..w4 are the (small) estimation errors -- and xi_j = S_{4+j} w_{4+j};
  S_k is proportional to the design coefficient c_{n-k+1} (c_n = 1), scaled so
  that one unit of w5 is one force unit F = ks_nom max|zr| of b_nom u;
* xf = S_5 w_xf; filter states p_k = max|zr| w^k q_k.

In Y every state is O(1) in its characteristic size (atol is a relative
floor), and cancellations such as a_nom . l against kt_nom zu'' happen exactly
in the rational assembly. The loop reads Y' = M Y + F_nl g + H @ (zr, zr', zr'')
with F_nl = kns d^3 + cns v|v| (d = zs - zu, v = zs' - zu') and Jacobian
M + g dF_nl/dY (dF_nl/dv = 2 cns |v|). Radau restarts at the road's knots.

Checks: :func:`self_check` (observer error polynomial, the transformed
right-hand side against the spec equations in exact arithmetic),
:func:`linear_eigen_check` (closed-loop characteristic polynomial of the
linear loop against the separation structure) and :func:`linear_sine_exact`
(integrator-free matrix-exponential solution for kns = cns = 0 on a sine road).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
from numpy.polynomial import polynomial as npoly
from scipy.linalg import expm
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).parent))
from reference import PAPER_KNOTS, integrate_segments, paper_road  # noqa: E402

__all__ = [
    "PAPER_KNOTS",
    "paper_road",
    "sine_road",
    "flat_coeffs",
    "controller_poly",
    "design_poly",
    "gains",
    "build_system",
    "reference_extended",
    "linear_sine_exact",
    "linear_eigen_check",
    "expected_charpoly",
    "self_check",
]

_CAR_KEYS = ("ms", "mu", "ks", "cs", "kt", "kns", "cns")
_SCHEMES = ("model", "lumped")
_DEFAULTS = dict(kappa=1.0, lowpass=False, w_xi=1.0, reference=False, lam_s=0.0, w_lo=1.0, lam_u=0.0, w_hi=1.0)


# ----------------------------------------------------------------------------
# Roads
# ----------------------------------------------------------------------------
def sine_road(amplitude: float, frequency: float, phase: float = 0.0):
    """zr = amplitude sin(2 pi frequency t + phase) and its derivatives (scalar or array t)."""
    w = 2.0 * math.pi * frequency

    def road(t):
        if np.ndim(t) == 0:
            arg = w * float(t) + phase
            s, c = math.sin(arg), math.cos(arg)
        else:
            arg = w * np.asarray(t, dtype=float) + phase
            s, c = np.sin(arg), np.cos(arg)
        return amplitude * s, amplitude * w * c, -amplitude * w * w * s

    road.knots = ()
    road.sine = (amplitude, w, phase)
    return road


# ----------------------------------------------------------------------------
# Coefficients and gains (floats, as any implementation would compute them)
# ----------------------------------------------------------------------------
def flat_coeffs(car: Mapping[str, float]) -> tuple[np.ndarray, float]:
    """(a (4,) = [a0..a3], b) of L'''' + a . (L..L''') = b u + xi (model.md (3)-(5))."""
    ms, mu, ks, cs, kt = (float(car[k]) for k in ("ms", "mu", "ks", "cs", "kt"))
    a = np.array([ks * kt / (ms * mu), cs * kt / (ms * mu), ks / ms + (ks + kt) / mu, cs / ms + cs / mu])
    return a, kt / mu


def controller_poly(wc, zc) -> np.ndarray:
    """Ascending coefficients [alpha0, alpha1, alpha2, alpha3, 1] of prod_i (s^2 + 2 zc_i wc_i s + wc_i^2)."""
    p = np.array([1.0])
    for w, z in zip(wc, zc, strict=True):
        p = npoly.polymul(p, [w * w, 2.0 * z * w, 1.0])
    return p


def design_poly(wo, zo, po) -> np.ndarray:
    """Ascending coefficients c_0..c_n (c_n = 1) of (s + po) prod_i (s^2 + 2 zo_i wo_i s + wo_i^2)."""
    p = np.array([po, 1.0])
    for w, z in zip(wo, zo, strict=True):
        p = npoly.polymul(p, [w * w, 2.0 * z * w, 1.0])
    return p


def gains(a_obs: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Observer gains K (n,), ordered eta1..eta4, xi1..xi_r (K_k multiplies e = y - eta1).

    Error dynamics det(sI - (A - K C)) = s^r P(s) + K5 s^(r-1) + ... + K_{4+r} with
    P(s) = s^4 + (K1 + a3) s^3 + (K2 + a3 K1 + a2) s^2 + (K3 + a3 K2 + a2 K1 + a1) s
    + (K4 + a3 K3 + a2 K2 + a1 K1 + a0); matching c (ascending, monic) is triangular.
    """
    n = c.size - 1
    r = n - 4
    a0, a1, a2, a3 = a_obs
    K = np.empty(n)
    K[0] = c[r + 3] - a3
    K[1] = c[r + 2] - a3 * K[0] - a2
    K[2] = c[r + 1] - a3 * K[1] - a2 * K[0] - a1
    K[3] = c[r] - a3 * K[2] - a2 * K[1] - a1 * K[0] - a0
    for j in range(1, r + 1):
        K[3 + j] = c[r - j]
    return K


# ----------------------------------------------------------------------------
# Closed loop assembly (exact) and coordinates
# ----------------------------------------------------------------------------
def _fr(x) -> Fraction:
    return Fraction(float(x))


def _mat(n: int, k: int) -> list:
    return [[Fraction(0)] * k for _ in range(n)]


def _matmul(A: list, B: list) -> list:
    cols = list(zip(*B, strict=True))
    return [[sum((a * b for a, b in zip(row, col, strict=True) if a and b), Fraction(0)) for col in cols] for row in A]


def _f(A) -> np.ndarray:
    return np.array(A, dtype=object).astype(float)


@dataclass(frozen=True)
class System:
    """Closed loop in the scaled coordinates Y; X = T Y + Q @ (zr, zr') are the original states.

    X = [zs, zs', zu, zu', eta1..eta4, xi1..xi_r, (xf), (p_lo0..3), (p_hi0..3)].
    """

    M: np.ndarray  # (N, N)
    g: np.ndarray  # (N,) direction of F_nl [N]
    H: np.ndarray  # (N, 3) directions of zr, zr', zr''
    T: np.ndarray  # (N, N)
    Q: np.ndarray  # (N, 2)
    TinvQ: np.ndarray  # (N, 2)
    ku_Y: np.ndarray  # (N,) u = ku_Y . Y + ku_r . (zr, zr')
    ku_r: np.ndarray  # (2,)
    MX: np.ndarray  # (N, N) linear part in X (float, for checks)
    ku: np.ndarray  # (N,) u = ku . X
    size: np.ndarray  # (N,) characteristic size of each Y component
    n_obs: int
    idx: dict  # slices of X: "eta", "xi", "xf", "plo", "phi"


def _check(plant, nominal, params, scheme):
    if scheme not in _SCHEMES:
        raise ValueError(f"scheme must be one of {_SCHEMES}, got {scheme!r}")
    plant = {k: float(plant[k]) for k in _CAR_KEYS}
    nominal = plant if nominal is None else {k: float(nominal[k]) for k in _CAR_KEYS}
    p = dict(_DEFAULTS)
    p.update(params)
    p["wc"], p["zc"] = [float(x) for x in p["wc"]], [float(x) for x in p["zc"]]
    p["wo"], p["zo"] = [float(x) for x in p["wo"]], [float(x) for x in p["zo"]]
    if len(p["wc"]) != 2 or len(p["zc"]) != 2 or len(p["wo"]) != len(p["zo"]) or len(p["wo"]) < 2:
        raise ValueError("wc, zc: 2 values each; wo, zo: m >= 2 values each")
    for k in ("po", "kappa", "w_xi", "lam_s", "w_lo", "lam_u", "w_hi"):
        p[k] = float(p[k])
    p["lowpass"], p["reference"] = bool(p["lowpass"]), bool(p["reference"])
    return plant, nominal, p


def build_system(plant, nominal, params, scheme: str, z0: float = 0.1) -> System:
    """Assemble the closed loop (see the module docstring); ``z0`` = max|zr| [m] sets the scales."""
    plant, nominal, p = _check(plant, nominal, params, scheme)
    F = Fraction
    ms, mu, ks, cs, kt = (F(plant[k]) for k in ("ms", "mu", "ks", "cs", "kt"))
    msn, mun, ktn = F(nominal["ms"]), F(nominal["mu"]), F(nominal["kt"])
    a_nom_f, b_f = flat_coeffs(nominal)
    a_nom = [_fr(x) for x in a_nom_f]
    b = _fr(b_f)
    a_obs = a_nom if scheme == "model" else [F(0)] * 4
    alpha = [_fr(x) for x in controller_poly(p["wc"], p["zc"])[:4]]
    c = design_poly(p["wo"], p["zo"], p["po"])
    K = [_fr(x) for x in gains(flat_coeffs(nominal)[0] if scheme == "model" else np.zeros(4), c)]
    m = len(p["wo"])
    n = 2 * m + 1
    r = n - 4

    idx = {"eta": slice(4, 8), "xi": slice(8, 8 + r)}
    N = 4 + n
    if p["lowpass"]:
        idx["xf"] = slice(N, N + 1)
        N += 1
    if p["reference"]:
        idx["plo"] = slice(N, N + 4)
        idx["phi"] = slice(N + 4, N + 8)
        N += 8
    e_ = [F(0)] * N

    def unit(i, v):
        vec = list(e_)
        vec[i] = v
        return vec

    def add(u_, v_, s):
        return [x + s * y for x, y in zip(u_, v_, strict=True)]

    # Reference R_k (k = 0..4) as linear forms in X.
    R = [list(e_) for _ in range(5)]
    filters = []
    if p["reference"]:
        for key, w, lam, mass in (("plo", p["w_lo"], p["lam_s"], msn), ("phi", p["w_hi"], p["lam_u"], mun)):
            i0 = idx[key].start
            wf = _fr(w)
            p4 = unit(2, wf**4)  # w^4 zu
            for k, coef in ((0, -(wf**4)), (1, -4 * wf**3), (2, -6 * wf**2), (3, -4 * wf)):
                p4[i0 + k] += coef
            filters.append((i0, p4, w))
            for k in range(4):
                R[k][i0 + k] += _fr(lam) * mass
            R[4] = add(R[4], p4, _fr(lam) * mass)

    # Control law u = ku . X.
    eta0 = idx["eta"].start
    xi_used = idx["xf"].start if p["lowpass"] else idx["xi"].start
    num = list(R[4])
    for k in range(4):
        if scheme == "model":
            num[eta0 + k] += a_nom[k]
        num[eta0 + k] -= alpha[k]
        num = add(num, R[k], alpha[k])
    num[xi_used] -= _fr(p["kappa"])
    ku = [x / b for x in num]

    # X' = MX X + gX F_nl + hX @ (zr, zr', zr'').
    MX = _mat(N, N)
    MX[0][1] = F(1)
    MX[2][3] = F(1)
    MX[1][:4] = [-ks / ms, -cs / ms, ks / ms, cs / ms]
    MX[3][:4] = [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu]
    MX[1] = add(MX[1], ku, 1 / ms)
    MX[3] = add(MX[3], ku, -1 / mu)
    cy = [msn, F(0), mun, F(0)]
    for k in range(n):  # observer rows
        row = MX[eta0 + k]
        if k + 1 < n:
            row[eta0 + k + 1] += 1
        for j in range(4):
            row[j] += K[k] * cy[j]
        row[eta0] -= K[k]
    row = MX[eta0 + 3]
    for k in range(4):
        row[eta0 + k] -= a_obs[k]
    MX[eta0 + 3] = add(row, ku, b)
    if p["lowpass"]:
        i = idx["xf"].start
        wx = _fr(p["w_xi"])
        MX[i][idx["xi"].start] += wx
        MX[i][i] -= wx
    for i0, p4, _ in filters:
        for k in range(3):
            MX[i0 + k][i0 + k + 1] = F(1)
        MX[i0 + 3] = list(p4)
    gX = list(e_)
    gX[1], gX[3] = -1 / ms, 1 / mu
    hX = _mat(N, 3)
    hX[3][0] = kt / mu

    # Coordinates X = T Y + Q (zr, zr').
    z0f = float(z0)
    force = float(nominal["ks"] if nominal["ks"] > 0 else nominal["kt"]) * z0f
    cf = c  # ascending, c[n] = 1
    scale = b_f * force / cf[n - 4]
    S = [_fr(cf[n - k] * scale) for k in range(n)]  # S_1 .. S_n (0-based k: c_{n-k})
    T = _mat(N, N)
    Q = _mat(N, 2)
    size = np.ones(N)
    for i in range(4):
        T[i][i] = F(1)
    size[:4] = np.nan  # filled by the caller from the road
    for k in range(n):
        T[eta0 + k][eta0 + k] = -S[k] if k < 4 else S[k]
    T[eta0][:4] = [msn, F(0), mun, F(0)]
    T[eta0 + 1][:4] = [F(0), msn, F(0), mun]
    T[eta0 + 2][2] = -ktn
    T[eta0 + 3][3] = -ktn
    Q[eta0 + 2][0] = ktn
    Q[eta0 + 3][1] = ktn
    if p["lowpass"]:
        i = idx["xf"].start
        T[i][i] = S[4]
    for i0, _, w in filters:
        for k in range(4):
            T[i0 + k][i0 + k] = _fr(z0f * w**k)
    # T is lower block triangular [[I, 0], [P, D]]: Tinv = [[I, 0], [-D^-1 P, D^-1]].
    Tinv = _mat(N, N)
    for i in range(N):
        d = 1 / T[i][i]
        Tinv[i][i] = d
        if i >= 4:
            for j in range(4):
                Tinv[i][j] = -d * T[i][j]
    # Y' = Tinv MX T Y + Tinv (MX Q r + hX rr - Q r') + Tinv gX F_nl.
    TiMX = _matmul(Tinv, MX)
    M = _matmul(TiMX, T)
    MQ = _matmul(TiMX, Q)  # (N, 2)
    TiQ = _matmul(Tinv, Q)
    Tih = _matmul(Tinv, hX)
    H = [[MQ[i][0] + Tih[i][0], MQ[i][1] + Tih[i][1] - TiQ[i][0], Tih[i][2] - TiQ[i][1]] for i in range(N)]
    g = [sum((Tinv[i][j] * gX[j] for j in range(N) if gX[j]), F(0)) for i in range(N)]
    ku_Y = [sum((ku[j] * T[j][i] for j in range(N) if ku[j] and T[j][i]), F(0)) for i in range(N)]
    ku_r = [sum((ku[j] * Q[j][k] for j in range(N) if ku[j]), F(0)) for k in range(2)]
    return System(
        M=_f(M),
        g=_f(g),
        H=_f(H),
        T=_f(T),
        Q=_f(Q),
        TinvQ=_f(TiQ),
        ku_Y=_f(ku_Y),
        ku_r=_f(ku_r),
        MX=_f(MX),
        ku=_f(ku),
        size=size,
        n_obs=n,
        idx=idx,
    )


# ----------------------------------------------------------------------------
# Simulation
# ----------------------------------------------------------------------------
def _outputs(sysm: System, plant: dict, ys: np.ndarray, rs: np.ndarray, t: np.ndarray) -> dict:
    X = sysm.T @ ys + sysm.Q @ rs
    zs, zs_d, zu, zu_d = X[:4]
    u = sysm.ku_Y @ ys + sysm.ku_r @ rs
    d, v = zs - zu, zs_d - zu_d
    fs = plant["ks"] * d + plant["kns"] * d**3 + plant["cs"] * v + plant["cns"] * v * np.abs(v)
    out = {
        "t": np.asarray(t, dtype=float).copy(),
        "zs": zs,
        "zs_dot": zs_d,
        "zu": zu,
        "zu_dot": zu_d,
        "u": u,
        "zs_ddot": (u - fs) / plant["ms"],
        "eta": X[sysm.idx["eta"]],
        "xi": X[sysm.idx["xi"]],
    }
    for key in ("xf", "plo", "phi"):
        if key in sysm.idx:
            out[key] = X[sysm.idx[key]]
    return out


def reference_extended(
    plant: Mapping[str, float],
    nominal: Mapping[str, float] | None,
    params: Mapping,
    scheme: str,
    road,
    T: float,
    t_eval,
    rtol: float = 1e-10,
    atol_scale: float = 1e-13,
    knots: Sequence[float] | None = None,
) -> dict:
    """Closed loop of the extended structure from rest, SciPy Radau with an analytic Jacobian.

    Args:
      plant: car keys ms mu ks cs kt kns cns (SI).
      nominal: the car the controller assumes (None: the plant).
      params: wc (2), zc (2), wo (m), zo (m), po, kappa, lowpass, w_xi,
        reference, lam_s, w_lo, lam_u, w_hi (missing optional keys: kappa 1,
        no low-pass, no reference).
      scheme: "model" or "lumped".
      road: callable t -> (zr, zr', zr'') (scalar t; pieces closed on the left).
      T: horizon [s]; t_eval: increasing output times in [0, T].
      rtol: Radau rtol; atol_scale: atol relative to each Y component's size.
      knots: restart times (default: ``road.knots`` if present, the paper
        road's knots for :func:`paper_road`, else none).

    Returns:
      dict of arrays at t_eval: t, zs, zs_dot, zu, zu_dot, u, zs_ddot, eta (4, N),
      xi (r, N) (and xf, plo, phi when present); ints nfev, njev, nlu; wall_s.
    """
    plant_d = {k: float(plant[k]) for k in _CAR_KEYS}
    t_eval = np.asarray(t_eval, dtype=float)
    T = float(T)
    if knots is None:
        knots = PAPER_KNOTS if road is paper_road else getattr(road, "knots", ())
    inner = sorted({float(k) for k in knots if 0.0 < float(k) < T})
    bounds = np.array([0.0, *inner, T])
    zr_s, zrd_s, _ = road(np.linspace(0.0, T, 20001))
    z0 = max(float(np.max(np.abs(zr_s))), 1e-6)
    z1 = max(float(np.max(np.abs(zrd_s))), 1e-6)
    sysm = build_system(plant_d, nominal, params, scheme, z0)
    size = sysm.size.copy()
    size[:4] = [z0, z1, z0, z1]
    atol = atol_scale * size
    kns, cns = plant_d["kns"], plant_d["cns"]
    M, gcol = sysm.M, sysm.g[:, None]
    Maug = np.hstack([M, gcol, sysm.H])

    def jac(t, y):
        d, v = y[0] - y[2], y[1] - y[3]
        dk, dc = 3.0 * kns * d * d, 2.0 * cns * abs(v)
        J = M.copy()
        J[:, :4] += gcol * np.array([dk, dc, -dk, -dc])
        return J

    def segment_road(ta, tb):
        # clamp t into the open segment: zr'' may jump at the bounds
        lo, hi = float(np.nextafter(ta, np.inf)), float(np.nextafter(tb, -np.inf))
        return lambda t: road(min(max(t, lo), hi))

    start = time.perf_counter()
    ys, rs, (nfev, njev, nlu) = integrate_segments(
        bounds, t_eval, Maug, kns, cns, jac, sysm.TinvQ, segment_road, rtol, atol
    )
    out = _outputs(sysm, plant_d, ys, rs, t_eval)
    out.update(nfev=nfev, njev=njev, nlu=nlu, wall_s=time.perf_counter() - start)
    return out


def linear_sine_exact(plant, nominal, params, scheme: str, road, T: float, dt: float = 1e-3) -> dict:
    """Exact solution (matrix exponential) for kns = cns = 0 on a :func:`sine_road`.

    The sine is the output of the oscillator q = [sin(w t + ph), cos(w t + ph)],
    so [Y; q](t + dt) = expm([[M, H C], [0, A_q]] dt) [Y; q](t).
    """
    plant_d = {k: float(plant[k]) for k in _CAR_KEYS}
    if plant_d["kns"] != 0.0 or plant_d["cns"] != 0.0:
        raise ValueError("linear_sine_exact needs kns = cns = 0")
    amp, w, ph = road.sine
    sysm = build_system(plant_d, nominal, params, scheme, max(abs(amp), 1e-6))
    N = sysm.M.shape[0]
    A_q = np.array([[0.0, w], [-w, 0.0]])
    C = np.array([[amp, 0.0], [0.0, amp * w], [-amp * w * w, 0.0]])
    A = np.zeros((N + 2, N + 2))
    A[:N, :N] = sysm.M
    A[:N, N:] = sysm.H @ C
    A[N:, N:] = A_q
    E = expm(A * dt)
    steps = round(T / dt)
    Z = np.concatenate([-sysm.TinvQ @ (C @ [math.sin(ph), math.cos(ph)])[:2], [math.sin(ph), math.cos(ph)]])
    Zs = np.empty((N + 2, steps + 1))
    Zs[:, 0] = Z
    for i in range(1, steps + 1):
        Z = E @ Z
        Zs[:, i] = Z
    rs = (C @ Zs[N:])[:2]
    return _outputs(sysm, plant_d, Zs[:N], rs, np.arange(steps + 1) * dt)


# ----------------------------------------------------------------------------
# Checks
# ----------------------------------------------------------------------------
def expected_charpoly(car, params, scheme: str = "model") -> tuple[np.ndarray, list]:
    """Characteristic polynomial of the linear loop (kns = cns = 0, plant == nominal, "model").

    Returns (ascending coefficients, factors) with factors the ascending monic
    polynomials whose product it is:

    * controller prod (s^2 + 2 zc wc s + wc^2) (L - R_0 obeys it);
    * observer design polynomial (error dynamics, autonomous for "model");
    * (s + w_xi) if lowpass;
    * with reference, the zu filter loop: zu = zr - L''/kt and L = R_0 + (L - R_0)
      close a loop through the filters, so their 8 modes are the roots of
      D(s) = (s+w_lo)^4 (s+w_hi)^4 + s^2 [lam_s ms w_lo^4 (s+w_hi)^4 + lam_u mu w_hi^4 (s+w_lo)^4] / kt,
      NOT (s+w_lo)^4 (s+w_hi)^4 unless lam_s = lam_u = 0 (lam_u = 0 keeps (s+w_hi)^4).
    """
    _, _, p = _check(car, None, params, scheme)
    factors = [controller_poly(p["wc"], p["zc"]), design_poly(p["wo"], p["zo"], p["po"])]
    if p["lowpass"]:
        factors.append(np.array([p["w_xi"], 1.0]))
    if p["reference"]:
        lo4 = npoly.polypow([p["w_lo"], 1.0], 4)
        hi4 = npoly.polypow([p["w_hi"], 1.0], 4)
        s2 = np.array([0.0, 0.0, 1.0])
        loop = npoly.polyadd(
            p["lam_s"] * float(car["ms"]) * p["w_lo"] ** 4 * hi4, p["lam_u"] * float(car["mu"]) * p["w_hi"] ** 4 * lo4
        )
        factors.append(npoly.polyadd(npoly.polymul(lo4, hi4), npoly.polymul(s2, loop) / float(car["kt"])))
    poly = np.array([1.0])
    for f in factors:
        poly = npoly.polymul(poly, f)
    return poly, factors


def _match_roots(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    """|got_i - want_i| / |want_i| after an optimal one-to-one matching."""
    cost = np.abs(got[:, None] - want[None, :])
    i, j = linear_sum_assignment(cost)
    return cost[i, j] / np.abs(want[j])


def linear_eigen_check(car, params, scheme: str = "model", z0: float = 0.1, naive: bool = False) -> dict:
    """Eigenvalues of the linear loop (kns = cns = 0, plant == nominal) against :func:`expected_charpoly`.

    Returns max relative root errors: ``roots`` (matched against the roots of
    every factor, computed separately) and ``coeffs`` (characteristic
    polynomial of the scaled matrix vs the product, relative to the coefficient
    sizes of |roots| products). ``naive=True`` compares with the spec's naive
    claim instead (filter roots -w_lo, -w_hi with multiplicity 4).
    """
    car = dict(car, kns=0.0, cns=0.0)
    sysm = build_system(car, None, params, scheme, z0)
    ev = np.linalg.eigvals(sysm.M)
    _, factors = expected_charpoly(car, params, scheme)
    if naive and params.get("reference"):
        factors = factors[:-1] + [
            npoly.polymul(npoly.polypow([params["w_lo"], 1.0], 4), npoly.polypow([params["w_hi"], 1.0], 4))
        ]
    want = np.concatenate([np.roots(f[::-1]) for f in factors])
    root_err = _match_roots(ev, want)
    # Coefficients: ascending poly of the computed eigenvalues vs the product of factors,
    # relative to the poly of |roots| (the natural size of each coefficient).
    got_c = np.poly(ev)[::-1].real
    want_c = np.array([1.0])
    for f in factors:
        want_c = npoly.polymul(want_c, f)
    size_c = np.poly(-np.abs(want))[::-1].real
    return {
        "roots": float(np.max(root_err)),
        "coeffs": float(np.max(np.abs(got_c - want_c) / size_c)),
        "n_states": int(ev.size),
        "max_real": float(np.max(ev.real)),
    }


def _spec_rhs(X, rr, plant, nominal, p, scheme, K, alpha, a_nom, b):
    """X' straight from the spec, any number type (for the exact check)."""
    F = type(X[0])
    pl = {k: F(v) for k, v in plant.items()}
    ms_n, mu_n = F(nominal["ms"]), F(nominal["mu"])
    m = len(p["wo"])
    n = 2 * m + 1
    r = n - 4
    zs, zsd, zu, zud = X[:4]
    eta = X[4:8]
    xi = X[8 : 8 + r]
    j = 8 + r
    if p["lowpass"]:
        xf = X[j]
        j += 1
    Rk = [F(0)] * 5
    dp = []
    if p["reference"]:
        for w, lam, mass in ((p["w_lo"], p["lam_s"], ms_n), (p["w_hi"], p["lam_u"], mu_n)):
            w = F(w)
            q = X[j : j + 4]
            j += 4
            p4 = w**4 * (zu - q[0]) - 4 * w * q[3] - 6 * w**2 * q[2] - 4 * w**3 * q[1]
            for k in range(4):
                Rk[k] += F(lam) * mass * q[k]
            Rk[4] += F(lam) * mass * p4
            dp += [q[1], q[2], q[3], p4]
    xi_used = xf if p["lowpass"] else xi[0]
    num = Rk[4] - sum(al * (e - rk) for al, e, rk in zip(alpha, eta, Rk[:4], strict=True)) - F(p["kappa"]) * xi_used
    if scheme == "model":
        num += sum(ai * e for ai, e in zip(a_nom, eta, strict=True))
    u = num / b
    d, v = zs - zu, zsd - zud
    fs = pl["ks"] * d + pl["kns"] * d**3 + pl["cs"] * v + pl["cns"] * v * abs(v)
    zr = rr[0]
    out = [zsd, (u - fs) / pl["ms"], zud, (-pl["kt"] * (zu - zr) + fs - u) / pl["mu"]]
    e = ms_n * zs + mu_n * zu - eta[0]
    a_obs = a_nom if scheme == "model" else [F(0)] * 4
    out += [eta[1] + K[0] * e, eta[2] + K[1] * e, eta[3] + K[2] * e]
    out += [-sum(ai * et for ai, et in zip(a_obs, eta, strict=True)) + xi[0] + b * u + K[3] * e]
    out += [xi[k + 1] + K[4 + k] * e for k in range(r - 1)] + [K[3 + r] * e]
    if p["lowpass"]:
        out += [F(p["w_xi"]) * (xi[0] - xf)]
    return out + dp, u


def self_check(plant, nominal, params, scheme: str, n_states: int = 10, seed: int = 0) -> dict:
    """Exact checks of the assembled system.

    * ``gain_poly``: char. polynomial of the scaled observer error matrix vs the design polynomial;
    * ``rhs``: float Y' = M Y + F_nl g + H rr at random states against the exact transform of
      the spec's equations (:func:`_spec_rhs`), relative to the size of the summed terms;
    * ``u``: u = ku_Y . Y + ku_r . r against the spec's u (exact), relative.
    """
    plant_d, nom_d, p = _check(plant, nominal, params, scheme)
    rng = np.random.default_rng(seed)
    sysm = build_system(plant_d, nom_d, p, scheme, 0.1)
    n = sysm.n_obs
    a_f, b_f = flat_coeffs(nom_d)
    a_obs = a_f if scheme == "model" else np.zeros(4)
    c = design_poly(p["wo"], p["zo"], p["po"])
    K = gains(a_obs, c)
    Eo = np.diag(np.ones(n - 1), 1)
    Eo[3, :4] = -a_obs
    Eo[:, 0] -= K
    S = c[n - np.arange(n)]
    pc = np.poly(Eo * S[None, :] / S[:, None])[::-1].real
    gain = float(np.max(np.abs(pc[:-1] - c[:-1]) / np.abs(c[:-1])))

    Kf = [Fraction(float(x)) for x in K]
    alf = [Fraction(float(x)) for x in controller_poly(p["wc"], p["zc"])[:4]]
    af = [Fraction(float(x)) for x in a_f]
    bf = Fraction(float(b_f))
    T_ = [[Fraction(x) for x in row] for row in sysm.T.tolist()]
    Q_ = [[Fraction(x) for x in row] for row in sysm.Q.tolist()]
    N = sysm.M.shape[0]
    err_rhs = err_u = 0.0
    for _ in range(n_states):
        Y = np.concatenate([rng.normal(0.0, [0.1, 0.5, 0.01, 1.0]), rng.normal(0.0, 1.0, N - 4)])
        rr = rng.normal(0.0, [0.1, 0.3, 1.0])
        d, v = Y[0] - Y[2], Y[1] - Y[3]
        fnl = plant_d["kns"] * d**3 + plant_d["cns"] * v * abs(v)
        parts = [sysm.M * Y[None, :], (fnl * sysm.g)[:, None], sysm.H * rr[None, :]]
        fY = sum(q.sum(axis=1) for q in parts)
        sz = sum(np.abs(q).sum(axis=1) for q in parts)
        Yf, rf = [Fraction(float(x)) for x in Y], [Fraction(float(x)) for x in rr]
        X = [
            sum((T_[i][j] * Yf[j] for j in range(N) if T_[i][j]), Fraction(0)) + Q_[i][0] * rf[0] + Q_[i][1] * rf[1]
            for i in range(N)
        ]
        dX, u = _spec_rhs(X, rf, plant_d, nom_d, p, scheme, Kf, alf, af, bf)
        rhs = [dX[i] - Q_[i][0] * rf[1] - Q_[i][1] * rf[2] for i in range(N)]
        # Solve T Y' = rhs (lower block triangular, plant block identity).
        dY = rhs[:4] + [(rhs[i] - sum(T_[i][j] * rhs[j] for j in range(4))) / T_[i][i] for i in range(4, N)]
        ex = np.array([float(x) for x in dY])
        err_rhs = max(err_rhs, float(np.max(np.abs(fY - ex) / np.maximum(sz, 1e-300))))
        uf = float(sysm.ku_Y @ Y + sysm.ku_r @ rr[:2])
        usz = float(np.abs(sysm.ku_Y * Y).sum() + np.abs(sysm.ku_r * rr[:2]).sum())
        err_u = max(err_u, abs(uf - float(u)) / usz)
    return {"gain_poly": gain, "rhs": err_rhs, "u": err_u}


# ----------------------------------------------------------------------------
# Study (python tests/reference_extended.py)
# ----------------------------------------------------------------------------
TABLE1 = {"ms": 216.75, "mu": 28.85, "ks": 21700.0, "cs": 1200.0, "kt": 184000.0, "kns": 2170.0, "cns": 120.0}
BASE = dict(wc=[6.0, 11.0], zc=[0.6, 1.3], wo=[60.0, 80.0, 100.0, 130.0], zo=[1.0, 1.5, 2.0, 3.0], po=90.0)


def _rel(a: dict, b: dict, keys=("zs", "zs_dot", "zu", "u", "zs_ddot")) -> dict:
    return {k: float(np.max(np.abs(a[k] - b[k])) / np.max(np.abs(b[k]))) for k in keys}


if __name__ == "__main__":
    cases = {
        "a": dict(BASE),
        "b": dict(BASE, kappa=0.6, lowpass=True, w_xi=40.0),
        "c": dict(BASE, reference=True, lam_s=1.0, w_lo=8.0, lam_u=1.0, w_hi=250.0),
    }
    for name, prm in cases.items():
        for scheme in _SCHEMES:
            print(name, scheme, "self_check", self_check(TABLE1, None, prm, scheme))
        print(name, "eig", linear_eigen_check(TABLE1, prm), "naive", linear_eigen_check(TABLE1, prm, naive=True))
    t = np.arange(12001) * 1e-3
    for name, prm in cases.items():
        a = reference_extended(TABLE1, None, prm, "model", paper_road, 12.0, t, rtol=1e-10)
        b = reference_extended(TABLE1, None, prm, "model", paper_road, 12.0, t, rtol=1e-12, atol_scale=1e-15)
        print(name, f"rtol 1e-10: {a['wall_s']:.1f} s nfev {a['nfev']}; 1e-12: {b['wall_s']:.1f} s", _rel(a, b))
