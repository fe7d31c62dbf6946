"""A general fixed-order LTI output-feedback controller from zs and zu (:class:`FixedOrder`).

The analogue of a tunable state-space block in structured H2 tuning: order
n = n_real + 2 n_pair chosen by the user, in a modal (residue) form whose poles
are stable for EVERY parameter value, with no redundant scalings:

* real modes: x_i' = -exp(log_rate_i) x_i + B_i . v;
* complex pairs: [x_a, x_b]' = [[-s, w], [-w, -s]] [x_a, x_b] + B_ab v, with
  wn = exp(log_wn), zeta = sigmoid(zeta_logit) in (0, 1), s = zeta wn,
  w = wn sqrt(1 - zeta^2);
* u = U_REF (sum of the real modes' x_i + sum of the pairs' x_a + D . v),
  with v = (zs, zu) / Y_REF, Y_REF = 1 cm and U_REF = 1 kN: each mode's output
  weight is fixed, so B alone sets its residues (a real mode's numerator, a
  pair's two numerator coefficients per input) and the map from parameters to
  transfer function is one-to-one.

Scaling, for well-conditioned gradient steps: poles in log-rate / damping-logit
coordinates (scale-free over decades of frequency); B's rows are multiplied by
their mode's rate (exp(log_rate), or wn for a pair), so B_i is a real mode's DC
gain, and B, D are dimensionless: a unit entry is 1 kN per cm (1e5 N/m). Measures zs and zu (no road, no
velocities); no observer, so ``Trajectory.flat_hat`` and ``disturbance_hat``
are zeros. Bu = 0: the controller does not use the applied force.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ..loop import N_PLANT
from ..model import QuarterCar, pytree_dataclass
from .base import AbstractController, Realisation

__all__ = ["FixedOrder", "U_REF", "Y_REF"]

U_REF = 1000.0  # [N] the output weight of every mode
Y_REF = 0.01  # [m] the unit of the measured positions
_LOG_RATE_MAX = float(np.log(1e5))  # |log rate| bound of the validation [log(rad/s)]


def _array(name: str, v: Any, shape: tuple[int, ...] | None, ndim: int) -> Any:
    if isinstance(v, jax.core.Tracer):
        return v
    a = np.asarray(v, dtype=float)
    if a.ndim != ndim or (shape is not None and a.shape != shape):
        want = "(" + ", ".join(str(s) for s in shape) + ",)" if shape is not None and len(shape) == 1 else str(shape)
        raise ValueError(f"FixedOrder.{name}: shape {a.shape}; allowed: {want if shape is not None else f'{ndim}-d'}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"FixedOrder.{name}: must be finite, got {a.ravel().tolist()}")
    return jnp.asarray(a, dtype=jnp.float64)


@pytree_dataclass
class FixedOrder(AbstractController):
    """Fixed-order output feedback from (zs, zu); see the module docstring.

    Attributes:
      log_rate: (n_real,) log of the real poles' rates [log(1/s)] (pole = -exp(log_rate)).
      log_wn: (n_pair,) log of the complex pairs' natural frequencies [log(rad/s)].
      zeta_logit: (n_pair,) logit of their damping ratios (zeta = sigmoid(zeta_logit) in (0, 1)).
      B: (n, 2) input gains from (zs, zu) [-] (units of 1 kN/cm, rows scaled by the mode's rate),
        n = n_real + 2 n_pair (rows: the real modes, then each pair's two states).
      D: (2,) direct feedthrough from (zs, zu) [-] (units of 1 kN/cm).
    """

    log_rate: Any
    log_wn: Any
    zeta_logit: Any
    B: Any
    D: Any
    scheme: ClassVar[str] = "fixed_order"
    measures: ClassVar[tuple[str, ...]] = ("zs", "zu")

    def __post_init__(self) -> None:
        lr = _array("log_rate", self.log_rate, None, 1)
        lw = _array("log_wn", self.log_wn, None, 1)
        n_real, n_pair = int(np.shape(lr)[0]), int(np.shape(lw)[0])
        zl = _array("zeta_logit", self.zeta_logit, (n_pair,), 1)
        n = n_real + 2 * n_pair
        if n == 0:
            raise ValueError("FixedOrder.log_rate / FixedOrder.log_wn: order 0; allowed: at least one mode")
        B = _array("B", self.B, (n, 2), 2)
        D = _array("D", self.D, (2,), 1)
        for name, a in (("log_rate", lr), ("log_wn", lw)):
            c = None if isinstance(a, jax.core.Tracer) else np.asarray(a)
            if c is not None and c.size and np.max(np.abs(c)) > _LOG_RATE_MAX:
                raise ValueError(
                    f"FixedOrder.{name} = {c.tolist()}: out of range; allowed |value| <= {_LOG_RATE_MAX:.3g} "
                    "(rates between 1e-5 and 1e5 1/s)"
                )
        for name, v in (("log_rate", lr), ("log_wn", lw), ("zeta_logit", zl), ("B", B), ("D", D)):
            object.__setattr__(self, name, v)

    @classmethod
    def zeros(cls, n_real: int = 1, n_pair: int = 1, rate: float = 10.0, wn: float = 30.0, zeta: float = 0.7):
        """A controller of the given order with zero gains (the passive car) and the given poles."""
        for name, v in (("n_real", n_real), ("n_pair", n_pair)):
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"FixedOrder.zeros {name} = {v!r}; allowed: integer >= 0")
        if not 0 < zeta < 1:
            raise ValueError(f"FixedOrder.zeros zeta = {zeta!r}; allowed range (0, 1)")
        n = n_real + 2 * n_pair
        return cls(
            log_rate=np.full(n_real, np.log(rate)),
            log_wn=np.full(n_pair, np.log(wn)),
            zeta_logit=np.full(n_pair, np.log(zeta / (1 - zeta))),
            B=np.zeros((n, 2)),
            D=np.zeros(2),
        )

    @property
    def n_real(self) -> int:
        return int(np.shape(self.log_rate)[0])

    @property
    def n_pair(self) -> int:
        return int(np.shape(self.log_wn)[0])

    def poles(self) -> jax.Array:
        """The controller's poles [rad/s] (complex; every real part < 0)."""
        real = -jnp.exp(self.log_rate)
        wn, zeta = jnp.exp(self.log_wn), jax.nn.sigmoid(self.zeta_logit)
        s, w = zeta * wn, wn * jnp.sqrt(1 - zeta**2)
        return jnp.concatenate([real.astype(complex), -s + 1j * w, -s - 1j * w])

    def realisation(self, nominal: QuarterCar) -> Realisation:
        nr, npair = self.n_real, self.n_pair
        n = nr + 2 * npair
        A = jnp.zeros((n, n)).at[jnp.arange(nr), jnp.arange(nr)].set(-jnp.exp(self.log_rate))
        wn, zeta = jnp.exp(self.log_wn), jax.nn.sigmoid(self.zeta_logit)
        s, w = zeta * wn, wn * jnp.sqrt(1 - zeta**2)
        ia = nr + 2 * jnp.arange(npair)
        A = A.at[ia, ia].set(-s).at[ia + 1, ia + 1].set(-s).at[ia, ia + 1].set(w).at[ia + 1, ia].set(-w)
        C = jnp.zeros(n).at[jnp.arange(nr)].set(U_REF).at[ia].set(U_REF)
        return Realisation(A=A, Bu=jnp.zeros(n), By=self.B, C=C, D=self.D, Cy=jnp.eye(2), S=jnp.zeros((n, N_PLANT)))

    # Flat parameter names, for tuning (every one tuned on a linear scale: the fields are
    # already log-rates, logits and gains): log_rate1.., log_wn1.., zeta_logit1.., B1_1, B1_2, .., D1, D2.
    def flat_names(self) -> tuple[str, ...]:
        names = [f"log_rate{i + 1}" for i in range(self.n_real)]
        names += [f"log_wn{i + 1}" for i in range(self.n_pair)]
        names += [f"zeta_logit{i + 1}" for i in range(self.n_pair)]
        n = self.n_real + 2 * self.n_pair
        names += [f"B{i + 1}_{j + 1}" for i in range(n) for j in range(2)]
        return tuple(names + ["D1", "D2"])

    def flat_values(self) -> dict[str, float]:
        return {k: float(self._get(k)) for k in self.flat_names()}

    def _get(self, k: str) -> Any:
        if k.startswith("B"):
            i, j = (int(x) - 1 for x in k[1:].split("_"))
            return self.B[i, j]
        for f in ("log_rate", "log_wn", "zeta_logit", "D"):
            if k.startswith(f) and k[len(f) :].isdigit():
                return getattr(self, f)[int(k[len(f) :]) - 1]
        raise ValueError(f"FixedOrder parameter {k!r}: unknown (allowed: {', '.join(self.flat_names())})")

    def with_flat(self, values: dict[str, Any]) -> FixedOrder:
        """A copy with the named flat parameters replaced (traced values allowed; not validated)."""
        unknown = set(values) - set(self.flat_names())
        if unknown:
            raise ValueError(f"parameter {sorted(unknown)[0]!r}: unknown (allowed: {', '.join(self.flat_names())})")
        fields = {}
        for f, n in (("log_rate", self.n_real), ("log_wn", self.n_pair), ("zeta_logit", self.n_pair), ("D", 2)):
            old = jnp.asarray(getattr(self, f))
            items = [values.get(f"{f}{i + 1}") for i in range(n)]
            fields[f] = jnp.stack([old[i] if x is None else jnp.asarray(x) for i, x in enumerate(items)]) if n else old
        B = jnp.asarray(self.B)
        rows = []
        for i in range(B.shape[0]):
            rows.append(
                jnp.stack(
                    [
                        B[i, j] if values.get(f"B{i + 1}_{j + 1}") is None else jnp.asarray(values[f"B{i + 1}_{j + 1}"])
                        for j in range(2)
                    ]
                )
            )
        fields["B"] = jnp.stack(rows)
        leaves = [fields[f.name] for f in dataclasses.fields(self)]
        return jax.tree.unflatten(jax.tree.structure(self), leaves)

    def replace(self, **changes: Any) -> FixedOrder:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)
