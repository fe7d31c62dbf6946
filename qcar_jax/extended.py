"""Extensions of the chapter's controller beyond pole placement (each off by default).

:class:`Extended` takes the place of :class:`~qcar_jax.Poles` for the chapter's
schemes ("model", "lumped"; ``simulate(car, Extended(...), road, scheme="model", ...)``):

* **distinct roots**: the controller polynomial is a product of two quadratic
  factors (s^2 + 2 zc_i wc_i s + wc_i^2) and the observer's design polynomial
  (s + po) prod_i (s^2 + 2 zo_i wo_i s + wo_i^2), i = 1..m: every root is a free
  parameter (a factor with zeta >= 1 is a pair of real roots
  w (-zeta +- sqrt(zeta^2 - 1)), one with zeta < 1 a complex pair);
* **partial disturbance cancellation**: the control law subtracts
  ``kappa * xi_used`` instead of the estimate xi1, with ``xi_used = xf`` the
  output of a first-order low-pass xf' = w_xi (xi1 - xf) when ``lowpass``
  (else xi1 itself);
* **a reference for the flat output from the measured wheel position**: two
  fourth-order state-variable filters (w / (s + w))^4 of the measured zu give
  p_lo (w_lo) and p_hi (w_hi) with their derivatives up to the fourth, and
  R = lam_s ms_nom p_lo + lam_u mu_nom p_hi is the reference of L: the control
  law becomes (scheme "model")

      u = (1/b) [ a . eta + R'''' - alpha . (eta - (R, R', R'', R''')) - kappa xi_used ]

  ("lumped": without a . eta). With lam_s = lam_u = 1 the loop asks for
  L - R = ms_nom (zs - p_lo) + mu_nom (zu - p_hi) = 0: the body follows the
  low-passed wheel, instead of being driven against the wheel (L = 0 forces
  zs'' = -(mu / ms) zu'').

``Extended.from_poles(poles, m)`` is the chapter's design (repeated roots,
kappa = 1, no filter, no reference); it reproduces the chapter's loop to
rounding. Loop state: ``[plant (4), observer (2 m + 1), xf (lowpass),
p_lo (4), p_hi (4) (reference)]``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .gains import M_MAX
from .model import Poles, as_leaves, check_range, pytree_dataclass

__all__ = [
    "Extended",
    "controller_alpha_factors",
    "design_coefficients_factors",
    "check_extended",
    "N_REF",
    "filter_block",
]

N_REF = 4  # order of each reference filter
W_MAX = 1e5  # [rad/s] upper end of every frequency's allowed range
Z_MAX = 100.0  # upper end of every damping ratio's allowed range
LAM_MAX = 2.0  # allowed lam_s, lam_u in [-LAM_MAX, LAM_MAX]
KAPPA_MAX = 2.0  # allowed kappa in [0, KAPPA_MAX]


@dataclasses.dataclass(frozen=True)
class Range:
    """The values a scalar of :class:`Extended` may take: ``(low, high]`` (``[low, high]`` where
    ``low_inclusive``)."""

    low: float
    high: float
    unit: str = ""
    low_inclusive: bool = False


# Every scalar of Extended, in the order the constructor checks them: the one table that the
# constructor's validation, the tuner's ceilings (params.value_ceiling) and the bounds of the
# linearly tuned scalars (params.default_bounds) read.
RANGES = {
    "wc": Range(0.0, W_MAX, "rad/s"),
    "zc": Range(0.0, Z_MAX),
    "wo": Range(0.0, W_MAX, "rad/s"),
    "zo": Range(0.0, Z_MAX),
    "po": Range(0.0, W_MAX, "rad/s"),
    "kappa": Range(0.0, KAPPA_MAX, low_inclusive=True),
    "w_xi": Range(0.0, W_MAX, "rad/s"),
    "lam_s": Range(-LAM_MAX, LAM_MAX, low_inclusive=True),
    "lam_u": Range(-LAM_MAX, LAM_MAX, low_inclusive=True),
    "w_lo": Range(0.0, W_MAX, "rad/s"),
    "w_hi": Range(0.0, W_MAX, "rad/s"),
}


def _quad_product(w: jax.Array, z: jax.Array) -> jax.Array:
    """Ascending coefficients (with the leading 1) of prod_i (s^2 + 2 z_i w_i s + w_i^2)."""
    poly = jnp.ones(1)
    for i in range(w.shape[0]):
        poly = jnp.convolve(poly, jnp.stack([w[i] ** 2, 2 * z[i] * w[i], jnp.ones_like(w[i])]))
    return poly


def controller_alpha_factors(wc: jax.Array, zc: jax.Array) -> jax.Array:
    """``[alpha0..alpha3]`` of (s^2 + 2 zc1 wc1 s + wc1^2)(s^2 + 2 zc2 wc2 s + wc2^2)."""
    return _quad_product(jnp.asarray(wc), jnp.asarray(zc))[:-1]


def design_coefficients_factors(wo: jax.Array, zo: jax.Array, po: jax.Array) -> jax.Array:
    """Ascending c_0..c_{2m} (leading 1 omitted) of (s + po) prod_i (s^2 + 2 zo_i wo_i s + wo_i^2)."""
    q = _quad_product(jnp.asarray(wo), jnp.asarray(zo))
    po = jnp.asarray(po)
    return jnp.convolve(q, jnp.stack([po, jnp.ones_like(po)]))[:-1]


def _vector(name: str, v: Any, n: int | None) -> Any:
    if isinstance(v, jax.core.Tracer):
        return v
    a = v
    if not isinstance(v, jax.Array):
        items = list(v) if isinstance(v, (list, tuple)) else [v]
        try:
            if any(isinstance(x, (str, bool, np.bool_, complex)) for x in items):
                raise TypeError
            a = np.asarray(v)
            if a.dtype.kind not in "iuf":
                raise TypeError
        except (TypeError, ValueError):
            raise ValueError(f"Extended.{name} = {str(v)[:40]}: must be a vector of real numbers") from None
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        want = f"({n},)" if n is not None else "(m,)"
        raise ValueError(f"Extended.{name}: shape {tuple(np.shape(a))}; allowed: a vector of shape {want}")
    return jnp.asarray(a, dtype=jnp.float64)


@pytree_dataclass
class Extended:
    """Parameters of the extended chapter controller (see the module docstring).

    Attributes:
      wc, zc: (2,) natural frequencies [rad/s] and damping ratios of the two controller factors.
      wo, zo: (m,) the observer's quadratic factors; po: its real root [rad/s].
      kappa: gain on the estimated disturbance, in [0, 2] (1: full cancellation, the chapter).
      w_xi: cutoff of the disturbance low-pass [rad/s] (used only if ``lowpass``).
      lam_s, w_lo, lam_u, w_hi: reference of the flat output (used only if ``reference``):
        weights in [-2, 2] of ms_nom p_lo and mu_nom p_hi, and the filters' bandwidths [rad/s].
      lowpass, reference: static switches (they change the loop's size).
    """

    wc: Any
    zc: Any
    wo: Any
    zo: Any
    po: Any
    kappa: Any = 1.0
    w_xi: Any = 100.0
    lam_s: Any = 0.0
    w_lo: Any = 6.0
    lam_u: Any = 0.0
    w_hi: Any = 300.0
    lowpass: bool = dataclasses.field(default=False, metadata=dict(static=True))
    reference: bool = dataclasses.field(default=False, metadata=dict(static=True))

    def __post_init__(self) -> None:
        for name in ("lowpass", "reference"):
            v = getattr(self, name)
            if not isinstance(v, (bool, np.bool_)):
                raise ValueError(f"Extended.{name} = {v!r}: allowed true or false")
            object.__setattr__(self, name, bool(v))
        object.__setattr__(self, "wc", _vector("wc", self.wc, 2))
        object.__setattr__(self, "zc", _vector("zc", self.zc, 2))
        object.__setattr__(self, "wo", _vector("wo", self.wo, None))
        object.__setattr__(self, "zo", _vector("zo", self.zo, None))
        if np.shape(self.zo) != np.shape(self.wo):
            raise ValueError(
                f"Extended.zo: shape {np.shape(self.zo)} must match Extended.wo {np.shape(self.wo)} (one per factor)"
            )
        as_leaves(self)
        for name, r in RANGES.items():
            v = getattr(self, name)
            check_range(f"Extended.{name}", v, low=r.low, high=r.high, unit=r.unit, low_inclusive=r.low_inclusive)

    @property
    def m(self) -> int:
        """Number of the observer's quadratic factors (the design polynomial's m)."""
        return int(np.shape(self.wo)[0])

    @property
    def n_extra(self) -> int:
        """Controller states beyond the observer's: xf (lowpass) and 2 x 4 filter states (reference)."""
        return int(self.lowpass) + 2 * N_REF * int(self.reference)

    @classmethod
    def from_poles(cls, poles: Poles, m: int = 4, **changes: Any) -> Extended:
        """The chapter's design ``poles`` (repeated roots) as an :class:`Extended`; ``changes`` set other fields."""
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= M_MAX:
            raise ValueError(
                f"Extended.from_poles: m = {m!r}; allowed: integer >= 1 (at most {M_MAX}, observer factors)"
            )
        wc, zc = jnp.asarray(poles.wc), jnp.asarray(poles.zc)
        wo, zo = jnp.asarray(poles.wo), jnp.asarray(poles.zo)
        base = dict(
            wc=jnp.stack([wc, wc]),
            zc=jnp.stack([zc, zc]),
            wo=jnp.stack([wo] * m),
            zo=jnp.stack([zo] * m),
            po=jnp.asarray(poles.po),
        )
        return cls(**{**base, **changes})

    def replace(self, **changes: Any) -> Extended:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)

    # Flat parameter names, for tuning: wc1, wc2, zc1, zc2, wo1..wom, zo1..zom, po, kappa, ...
    def flat_names(self) -> tuple[str, ...]:
        names = ["wc1", "wc2", "zc1", "zc2"]
        names += [f"wo{i + 1}" for i in range(self.m)] + [f"zo{i + 1}" for i in range(self.m)]
        names += ["po", "kappa"]
        if self.lowpass:
            names.append("w_xi")
        if self.reference:
            names += ["lam_s", "w_lo", "lam_u", "w_hi"]
        return tuple(names)

    def flat_values(self) -> dict[str, float]:
        return {k: float(_get(self, k)) for k in self.flat_names()}

    def with_flat(self, values: dict[str, Any]) -> Extended:
        """A copy with the named flat parameters replaced (traced values allowed; not validated)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for vec in _VECTORS:
            n = np.shape(fields[vec])[0]
            items = [values.get(f"{vec}{i + 1}") for i in range(n)]
            if any(x is not None for x in items):
                old = fields[vec]
                fields[vec] = jnp.stack([old[i] if x is None else jnp.asarray(x) for i, x in enumerate(items)])
        for k in set(values) & set(fields) - set(_VECTORS):
            fields[k] = values[k]
        leaves = [fields[f.name] for f in dataclasses.fields(self) if not f.metadata.get("static", False)]
        return jax.tree.unflatten(jax.tree.structure(self), leaves)


_VECTORS = ("wc", "zc", "wo", "zo")  # vector fields, named wc1, wc2, ... in the flat form


def _get(ex: Extended, k: str) -> Any:
    for vec in _VECTORS:
        if k.startswith(vec) and k[len(vec) :].isdigit():
            return getattr(ex, vec)[int(k[len(vec) :]) - 1]
    return getattr(ex, k)


def check_extended(params: Any, scheme: str, m: int) -> None:
    """``ValueError`` unless ``params`` is an :class:`Extended` usable with ``scheme`` and ``m``."""
    if scheme not in ("model", "lumped"):
        raise ValueError(f"scheme = {scheme!r} with qcar_jax.extended.Extended; allowed: model, lumped")
    if params.m != m:
        raise ValueError(
            f"Extended.wo: {params.m} observer factors, but m = {m} (pass m = len(wo) to simulate / the config)"
        )


def filter_block(w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(A_f, b_f)`` of the state-variable filter (w / (s + w))^4: p' = A_f p + b_f zu, p = [p, p', p'', p''']."""
    A = jnp.zeros((N_REF, N_REF))
    A = A.at[jnp.arange(N_REF - 1), jnp.arange(1, N_REF)].set(1.0)
    A = A.at[N_REF - 1].set(-jnp.stack([w**4, 4 * w**3, 6 * w**2, 4 * w]))
    b = jnp.zeros(N_REF).at[N_REF - 1].set(w**4)
    return A, b
