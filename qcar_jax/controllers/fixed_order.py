"""A general fixed-order LTI output-feedback controller (:class:`FixedOrder`).

The analogue of a tunable state-space block in structured H2 tuning: order
n = n_real + 2 n_pair chosen by the user, in a modal (residue) form whose poles
are stable for EVERY parameter value, with no redundant scalings:

* real modes: x_i' = -r_i x_i + r_i B_i . v, r_i = exp(log_rate_i);
* complex pairs: [x_a, x_b]' = [[-s, w], [-w, -s]] [x_a, x_b] + wn B_ab v, with
  wn = exp(log_wn), zeta = sigmoid(zeta_logit) in (0, 1), s = zeta wn,
  w = wn sqrt(1 - zeta^2);
* u = U_REF (sum of the real modes' x_i + sum of the pairs' x_a + D . v),

with v_j = y_j / Y_REF[signal j] the measured signals (``measures``, default zs and zu;
any of :data:`qcar_jax.loop.SAMPLED_SIGNALS`, e.g. ``("zs_ddot", "travel")`` for a body
accelerometer and a deflection sensor in a digital loop with an actuator model) in
reference units: 1 cm for positions and the travel, 0.1 m/s for velocities, 1 m/s^2 for the
acceleration (:data:`Y_REFS`), and U_REF = 1 kN. Each mode's output weight is fixed, so B
alone sets its residues (a real mode's numerator, a pair's two numerator coefficients per
input) and the map from parameters to transfer function is one-to-one.

Scaling, for well-conditioned gradient steps: poles in log-rate / damping-logit
coordinates (scale-free over decades of frequency); B's rows are multiplied by their mode's
rate (r_i, or wn for a pair), so B_i is a real mode's DC gain, and B, D are dimensionless: a
unit entry is 1 kN per reference unit (1e5 N/m on a position). No road, no velocities by
default; no observer, so ``Trajectory.flat_hat`` and ``disturbance_hat`` are zeros. Bu = 0:
the controller does not use the applied force.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ..integrators import balance
from ..loop import N_PLANT, SAMPLED_SIGNALS
from ..model import QuarterCar, pytree_dataclass
from .base import AbstractController, Realisation, check_measures

__all__ = ["FixedOrder", "U_REF", "Y_REF", "Y_REFS", "hankel_singular_values"]

U_REF = 1000.0  # [N] the output weight of every mode
Y_REF = 0.01  # [m] the unit of the measured positions
# the reference unit of each measurable signal (positions [m], velocities [m/s], acceleration [m/s^2])
Y_REFS = {"zs": Y_REF, "zu": Y_REF, "travel": Y_REF, "zr": Y_REF, "zs_dot": 0.1, "zu_dot": 0.1, "zs_ddot": 1.0}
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


def _real_modal(A: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(T, T^-1)``: A = T blockdiag(real l_i, [[s, w], [-w, s]]) T^-1 (the real modal form).

    Raises ValueError unless A is Hurwitz with distinct, well-separated eigenvalues. A is
    balanced first (an exact power-of-two diagonal scaling): a badly scaled controller state
    (an estimator's metres beside its Wk filter's states) does not count as ill-conditioned."""
    d = np.exp2(np.asarray(balance(jnp.asarray(A))))
    lam, V = np.linalg.eig(A * d[None, :] / d[:, None])
    if np.any(lam.real >= 0):
        raise ValueError(
            f"FixedOrder.from_lti: {what} has eigenvalues with real part >= 0 "
            f"({', '.join(f'{x:.4g}' for x in lam[lam.real >= 0])}); FixedOrder's poles are stable"
        )
    if np.linalg.cond(V) > 1e12:
        raise ValueError(f"FixedOrder.from_lti: {what} has (nearly) repeated eigenvalues; allowed: distinct ones")
    cols = []
    for i in np.argsort(-lam.real):
        li, v = lam[i], V[:, i]
        if abs(li.imag) <= 1e-12 * abs(li):
            cols.append(v.real / np.linalg.norm(v.real))
        elif li.imag > 0:
            v = v / np.linalg.norm(v)
            cols += [v.real, v.imag]
    T = np.stack(cols, axis=1)
    return d[:, None] * T, np.linalg.inv(T) / d[None, :]


def _lyap(A: np.ndarray, M: np.ndarray) -> np.ndarray:
    """X with A X + X A' + M = 0 (a Kronecker solve: fine for the orders of a controller)."""
    n = A.shape[0]
    L = np.kron(A, np.eye(n)) + np.kron(np.eye(n), A)
    X = np.linalg.solve(L, -M.reshape(n * n)).reshape(n, n)
    return 0.5 * (X + X.T)


def _psd_sqrt(X: np.ndarray) -> np.ndarray:
    w, U = np.linalg.eigh(X)
    return U * np.sqrt(np.maximum(w, 0.0))[None, :]


def hankel_singular_values(A: Any, B: Any, C: Any) -> np.ndarray:
    """The Hankel singular values (descending) of a stable (A, B, C) (C one output row or a matrix)."""
    A, B, C = (np.asarray(x, dtype=float) for x in (A, B, C))
    C = C.reshape(-1, A.shape[0])
    P, Q = _lyap(A, B @ B.T), _lyap(A.T, C.T @ C)
    return np.linalg.svd(_psd_sqrt(Q).T @ _psd_sqrt(P), compute_uv=False)


def _balanced_truncation(A: np.ndarray, B: np.ndarray, C: np.ndarray, order: int):
    """Square-root balanced truncation of (A, B, C) to ``order`` states (one more if the cut would
    fall between two equal Hankel singular values, i.e. split a complex pair)."""
    P, Q = _lyap(A, B @ B.T), _lyap(A.T, np.outer(C, C))
    Lp, Lq = _psd_sqrt(P), _psd_sqrt(Q)
    U, sv, Vt = np.linalg.svd(Lq.T @ Lp)
    k = order
    while k < len(sv) and sv[k] > (1 - 1e-6) * sv[k - 1]:
        k += 1
    if sv[k - 1] <= 1e-14 * sv[0]:
        n_sig = int(np.sum(sv > 1e-14 * sv[0]))
        raise ValueError(f"FixedOrder.from_lti order = {order}: the system has only {n_sig} significant states")
    s = 1.0 / np.sqrt(sv[:k])
    Tl = (U[:, :k] * s[None, :]).T @ Lq.T  # (k, n)
    Tr = Lp @ (Vt[:k].T * s[None, :])  # (n, k)
    return Tl @ A @ Tr, Tl @ B, C @ Tr


@pytree_dataclass
class FixedOrder(AbstractController):
    """Fixed-order output feedback from (zs, zu); see the module docstring.

    Attributes:
      log_rate: (n_real,) log of the real poles' rates [log(1/s)] (pole = -exp(log_rate)).
      log_wn: (n_pair,) log of the complex pairs' natural frequencies [log(rad/s)].
      zeta_logit: (n_pair,) logit of their damping ratios (zeta = sigmoid(zeta_logit) in (0, 1)).
      B: (n, p) input gains from the p measured signals [-] (1 kN per reference unit, rows
        scaled by the mode's rate), n = n_real + 2 n_pair (rows: the real modes, then each
        pair's two states).
      D: (p,) direct feedthrough [-] (1 kN per reference unit).
      measures: static tuple of the p signals read (default ``("zs", "zu")``).
    """

    log_rate: Any
    log_wn: Any
    zeta_logit: Any
    B: Any
    D: Any
    measures: tuple[str, ...] = dataclasses.field(default=("zs", "zu"), metadata=dict(static=True))
    scheme: ClassVar[str] = "fixed_order"

    def __post_init__(self) -> None:
        object.__setattr__(self, "measures", check_measures("FixedOrder", self.measures))
        p = len(self.measures)
        lr = _array("log_rate", self.log_rate, None, 1)
        lw = _array("log_wn", self.log_wn, None, 1)
        n_real, n_pair = int(np.shape(lr)[0]), int(np.shape(lw)[0])
        zl = _array("zeta_logit", self.zeta_logit, (n_pair,), 1)
        n = n_real + 2 * n_pair
        if n == 0:
            raise ValueError("FixedOrder.log_rate / FixedOrder.log_wn: order 0; allowed: at least one mode")
        B = _array("B", self.B, (n, p), 2)
        D = _array("D", self.D, (p,), 1)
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
    def zeros(
        cls,
        n_real: int = 1,
        n_pair: int = 1,
        rate: float = 10.0,
        wn: float = 30.0,
        zeta: float = 0.7,
        measures: tuple[str, ...] = ("zs", "zu"),
    ):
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
            B=np.zeros((n, len(measures))),
            D=np.zeros(len(measures)),
            measures=tuple(measures),
        )

    @classmethod
    def from_lti(
        cls,
        A: Any,
        B: Any,
        C: Any,
        D: Any,
        *,
        measures: tuple[str, ...] = ("zs", "zu"),
        order: int | None = None,
    ) -> FixedOrder:
        """The FixedOrder with transfer function C (sI - A)^-1 B + D from the measured signals
        (SI units) to the force [N]; with ``order`` < n, reduced first by balanced truncation.

        ``A`` (n, n) must be Hurwitz with distinct eigenvalues (FixedOrder's poles are stable
        for every parameter value); ``B`` (n, p), ``C`` (n,), ``D`` (p,). The truncation runs
        in the controller's reference units (:data:`Y_REFS`, :data:`U_REF`) on the real modal
        form, and keeps the bound |H - H_r| <= 2 (sum of the dropped Hankel singular values)
        at every frequency (:func:`hankel_singular_values` gives them). A reduced pair is never
        split: the kept order is ``order`` or one more. Use it to start gradient tuning from
        any LTI design (an LQG, say: :meth:`from_discrete`).
        """
        meas = tuple(measures)
        for name in meas:
            if name not in Y_REFS:
                allowed = ", ".join(SAMPLED_SIGNALS)
                raise ValueError(f"FixedOrder.from_lti measures: {name!r}; allowed: one of {allowed}")
        A, B, C, D = (np.asarray(x, dtype=float) for x in (A, B, C, D))
        n = A.shape[0]
        p = len(meas)
        if A.shape != (n, n) or B.shape != (n, p) or C.shape != (n,) or D.shape != (p,):
            raise ValueError(
                f"FixedOrder.from_lti: shapes A {A.shape}, B {B.shape}, C {C.shape}, D {D.shape}; "
                f"allowed (n, n), (n, {p}), (n,), ({p},) for measures {meas}"
            )
        if not all(np.all(np.isfinite(x)) for x in (A, B, C, D)):
            raise ValueError("FixedOrder.from_lti: A, B, C, D must be finite")
        yref = np.array([Y_REFS[m] for m in meas])
        Bs, Cs, Ds = B * yref[None, :], C / U_REF, D * yref / U_REF  # reference units
        T, Tinv = _real_modal(A, "A")
        Am, Bm, Cm = Tinv @ A @ T, Tinv @ Bs, Cs @ T
        if order is not None:
            if not isinstance(order, int) or isinstance(order, bool) or order < 1:
                raise ValueError(f"FixedOrder.from_lti order = {order!r}; allowed: an integer >= 1")
            if order < n:
                Am, Bm, Cm = _balanced_truncation(Am, Bm, Cm, order)
        lam, V = np.linalg.eig(Am)
        W = np.linalg.inv(V)
        rates, wns, zetas, rows_r, rows_p = [], [], [], [], []
        for i in np.argsort(-lam.real):
            li = lam[i]
            if li.imag < -1e-12 * abs(li):
                continue  # the conjugate of a pair handled with its partner
            g = complex(Cm @ V[:, i])
            b = W[i] @ Bm
            if abs(li.imag) <= 1e-12 * abs(li):  # a real mode: x' = l x + b v, u += g x
                r = -li.real
                rates.append(r)
                rows_r.append((g * b).real / r)
            else:  # a pair: z' = l z + b v, u += 2 Re(g z); x_a = Re z~, x_b = -Im z~, z~ = 2 g z
                wn = abs(li)
                wns.append(wn)
                zetas.append(-li.real / wn)
                bt = 2.0 * g * b
                rows_p += [bt.real / wn, -bt.imag / wn]
        zetas_a = np.asarray(zetas)
        return cls(
            log_rate=np.log(np.asarray(rates)),
            log_wn=np.log(np.asarray(wns)),
            zeta_logit=np.log(zetas_a / (1.0 - zetas_a)),
            B=np.asarray(rows_r + rows_p).reshape(-1, p),
            D=Ds,
            measures=meas,
        )

    @classmethod
    def from_discrete(cls, ctrl: Any, order: int | None = None) -> FixedOrder:
        """A :class:`~qcar_jax.controllers.DiscreteStateSpace` (e.g. the sampled-data LQG of
        :func:`qcar_jax.h2bound.sampled_controller`) as a FixedOrder whose ``"tustin"``
        discretisation at the same Ts has the same transfer function from the samples to the
        command (the exact inverse of the bilinear map), optionally reduced to ``order``.

        The controller's own command input is closed first (u fed back through Bu), so the two
        differ only while the command saturates (FixedOrder does not see the applied force).
        """
        Ad, Bu, By, Cd, Dd = (np.asarray(getattr(ctrl, f), dtype=float) for f in ("Ad", "Bu", "By", "C", "D"))
        A2, B2 = Ad + np.outer(Bu, Cd), By + np.outer(Bu, Dd)
        n = A2.shape[0]
        Ts = float(ctrl.Ts)
        P = np.linalg.inv(np.eye(n) + A2)  # s = (2 / Ts) (z - 1) / (z + 1)
        A = (2.0 / Ts) * (A2 - np.eye(n)) @ P
        B = (2.0 / Ts) * P @ B2
        C = 2.0 * Cd @ P
        D = Dd - Cd @ P @ B2
        return cls.from_lti(A, B, C, D, measures=tuple(ctrl.measures), order=order)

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
        rate = jnp.concatenate([jnp.exp(self.log_rate), jnp.repeat(wn, 2)])  # each row's mode rate
        yref = jnp.asarray([Y_REFS[m] for m in self.measures])
        By = rate[:, None] * self.B / yref[None, :]
        D = U_REF * self.D / yref
        p = len(self.measures)
        return Realisation(A=A, Bu=jnp.zeros(n), By=By, C=C, D=D, Cy=jnp.eye(p), S=jnp.zeros((n, N_PLANT)))

    # Flat parameter names, for tuning (every one tuned on a linear scale: the fields are
    # already log-rates, logits and gains): log_rate1.., log_wn1.., zeta_logit1.., B1_1, B1_2, .., D1, D2..
    def flat_names(self) -> tuple[str, ...]:
        names = [f"log_rate{i + 1}" for i in range(self.n_real)]
        names += [f"log_wn{i + 1}" for i in range(self.n_pair)]
        names += [f"zeta_logit{i + 1}" for i in range(self.n_pair)]
        n = self.n_real + 2 * self.n_pair
        p = len(self.measures)
        names += [f"B{i + 1}_{j + 1}" for i in range(n) for j in range(p)]
        return tuple(names + [f"D{j + 1}" for j in range(p)])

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
        p = len(self.measures)
        for f, n in (("log_rate", self.n_real), ("log_wn", self.n_pair), ("zeta_logit", self.n_pair), ("D", p)):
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
                        for j in range(p)
                    ]
                )
            )
        fields["B"] = jnp.stack(rows)
        leaves = [fields[f.name] for f in dataclasses.fields(self) if not f.metadata.get("static", False)]
        return jax.tree.unflatten(jax.tree.structure(self), leaves)

    def replace(self, **changes: Any) -> FixedOrder:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)
