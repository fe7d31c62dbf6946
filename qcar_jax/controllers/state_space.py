"""Any LTI output-feedback controller given by its matrices (:class:`StateSpace`).

x_c' = A x_c + Bu u + By y_m,   u = C x_c + D y_m,

with y_m the signals named in ``measures`` (:data:`qcar_jax.loop.SAMPLED_SIGNALS`: zs, zu,
the suspension travel zs - zu, the body acceleration zs'' for a digital controller with an
actuator model, ...). ``Bu`` feeds the controller the force it commanded (an estimator's model
input; the digital loop gives it the command actually applied, saturated and delayed). ``S``
(optional) is the linear part of the controller state's true value in terms of the plant's
[zs, zs', zu, zu'] (an estimator's), used only to choose well-conditioned error coordinates;
zeros are always correct.

The matrices are fixed: the controller was designed for some nominal car and does not change
with the ``nominal`` a rollout passes (unlike the chapter's families, which recompute their gains
from it). Made, for example, by :func:`qcar_jax.h2bound.sensor_controller` (the LQG-optimal
controller of a sensor set, Kalman filter included) or imported from python-control / MATLAB.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ..loop import N_PLANT
from ..model import QuarterCar, pytree_dataclass
from .base import AbstractController, Realisation, check_measures

__all__ = ["StateSpace", "DiscreteStateSpace"]


def _matrix(name: str, v: Any, shape: tuple[int, ...]) -> Any:
    if isinstance(v, jax.core.Tracer):
        return v
    a = np.asarray(v, dtype=float)
    if a.shape != shape:
        raise ValueError(f"StateSpace.{name}: shape {a.shape}; allowed: {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"StateSpace.{name}: must be finite")
    return jnp.asarray(a, dtype=jnp.float64)


@pytree_dataclass
class StateSpace(AbstractController):
    """A fixed LTI controller from its matrices; see the module docstring.

    Attributes:
      A: (n, n) [1/s]; Bu: (n,) [per N]; By: (n, p); C: (n,) [N]; D: (p,) [N per unit of each
        measured signal]; S: (n, 4) or ``None`` (zeros).
      measures: static tuple of p signal names (:data:`qcar_jax.loop.SAMPLED_SIGNALS`).
      label: static free text saying where the design came from (reported, not used).
    """

    A: Any
    Bu: Any
    By: Any
    C: Any
    D: Any
    S: Any = None
    measures: tuple[str, ...] = dataclasses.field(default=("zs", "zu"), metadata=dict(static=True))
    label: str = dataclasses.field(default="", metadata=dict(static=True))
    scheme: ClassVar[str] = "state_space"

    def __post_init__(self) -> None:
        object.__setattr__(self, "measures", check_measures("StateSpace", self.measures))
        if not isinstance(self.label, str):
            raise ValueError(f"StateSpace.label = {self.label!r}; allowed: a string")
        A = self.A
        n = int(np.shape(A)[0]) if np.ndim(A) == 2 else -1
        if n < 1:
            raise ValueError(f"StateSpace.A: shape {np.shape(A)}; allowed: (n, n) with n >= 1")
        p = len(self.measures)
        S = jnp.zeros((n, N_PLANT)) if self.S is None else self.S
        for name, v, shape in (
            ("A", A, (n, n)),
            ("Bu", self.Bu, (n,)),
            ("By", self.By, (n, p)),
            ("C", self.C, (n,)),
            ("D", self.D, (p,)),
            ("S", S, (n, N_PLANT)),
        ):
            object.__setattr__(self, name, _matrix(name, v, shape))

    def realisation(self, nominal: QuarterCar) -> Realisation:
        p = len(self.measures)
        return Realisation(A=self.A, Bu=self.Bu, By=self.By, C=self.C, D=self.D, Cy=jnp.eye(p), S=self.S)

    def to_json(self) -> dict[str, Any]:
        """Its matrices as nested lists (with ``measures`` and ``label``)."""
        d = {k: np.asarray(getattr(self, k)).tolist() for k in ("A", "Bu", "By", "C", "D", "S")}
        return {"measures": list(self.measures), "label": self.label, **d}

    @classmethod
    def from_json(cls, d: dict[str, Any], where: str = "state_space") -> StateSpace:
        missing = [k for k in ("A", "Bu", "By", "C", "D", "measures") if k not in d]
        if missing:
            raise ValueError(f"{where}: missing {', '.join(missing)}")
        try:
            return cls(
                A=d["A"],
                Bu=d["Bu"],
                By=d["By"],
                C=d["C"],
                D=d["D"],
                S=d.get("S"),
                measures=tuple(d["measures"]),
                label=str(d.get("label", "")),
            )
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {e}") from None

    def replace(self, **changes: Any) -> StateSpace:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)


@pytree_dataclass
class DiscreteStateSpace(AbstractController):
    """A discrete-time LTI controller at a fixed sample period (runs only in the digital loop):

    w_{k+1} = Ad w_k + Bu c_k + By y_k,   u_k = C w_k + D y_k,

    y_k the sampled ``measures``, c_k the command applied over [t_k, t_{k+1}) (saturated; with
    ``Digital(delay=True)`` the one computed at t_{k-1}). ``Ts`` [s] must equal the
    ``Digital.Ts`` it runs with. Made by :func:`qcar_jax.h2bound.sampled_controller` (the
    sampled-data LQG: discrete Kalman filter and LQR of the ZOH-discretised design model).
    ``S`` as for :class:`StateSpace` (error coordinates only).
    """

    Ad: Any
    Bu: Any
    By: Any
    C: Any
    D: Any
    S: Any = None
    Ts: float = dataclasses.field(default=1e-3, metadata=dict(static=True))
    measures: tuple[str, ...] = dataclasses.field(default=("zs", "zu"), metadata=dict(static=True))
    label: str = dataclasses.field(default="", metadata=dict(static=True))
    scheme: ClassVar[str] = "discrete_state_space"

    def __post_init__(self) -> None:
        if not isinstance(self.Ts, int | float) or isinstance(self.Ts, bool) or not (0 < self.Ts < np.inf):
            raise ValueError(f"DiscreteStateSpace.Ts = {self.Ts!r}; allowed range (0, inf) s")
        object.__setattr__(self, "Ts", float(self.Ts))
        try:
            proxy = StateSpace(
                A=self.Ad,
                Bu=self.Bu,
                By=self.By,
                C=self.C,
                D=self.D,
                S=self.S,
                measures=self.measures,
                label=self.label,
            )
        except ValueError as e:
            raise ValueError(
                str(e).replace("StateSpace.A", "StateSpace.Ad").replace("StateSpace.", "DiscreteStateSpace.")
            ) from None
        for name, src in (("Ad", "A"), ("Bu", "Bu"), ("By", "By"), ("C", "C"), ("D", "D"), ("S", "S")):
            object.__setattr__(self, name, getattr(proxy, src))
        object.__setattr__(self, "measures", proxy.measures)

    def realisation(self, nominal: QuarterCar) -> Realisation:
        raise ValueError(
            "DiscreteStateSpace: a discrete-time controller runs only in the digital loop "
            f"(simulate(..., digital=Digital(Ts={self.Ts:g}, ...)))"
        )

    def loop(self, car: QuarterCar, nominal: QuarterCar):
        self.realisation(nominal)

    def order(self, nominal: QuarterCar) -> int:
        return int(np.shape(self.Ad)[0])

    def discrete(self, Ts: Any):
        """The :class:`~qcar_jax.digital.DiscreteController` the digital loop runs (``Ts`` checked)."""
        from ..digital import DiscreteController

        if not isinstance(Ts, jax.core.Tracer) and abs(float(Ts) - self.Ts) > 1e-12 * self.Ts:
            raise ValueError(
                f"Digital.Ts = {float(Ts):g} s: this DiscreteStateSpace was designed for Ts = {self.Ts:g} s"
            )
        n, p = self.By.shape
        eye = jnp.eye(n)
        return DiscreteController(
            Ad=self.Ad,
            Bu=self.Bu,
            By=self.By,
            C=eye,
            Du=jnp.zeros(n),
            Dy=jnp.zeros((n, p)),
            F=self.C,
            Dd=self.D,
            Cy=jnp.eye(p),
            d=jnp.ones(n),
            dAd=(self.Ad - eye) / self.Ts,
            dBu=self.Bu / self.Ts,
            dBy=self.By / self.Ts,
        )

    def to_json(self) -> dict[str, Any]:
        d = {k: np.asarray(getattr(self, k)).tolist() for k in ("Ad", "Bu", "By", "C", "D", "S")}
        return {"Ts": self.Ts, "measures": list(self.measures), "label": self.label, **d}

    @classmethod
    def from_json(cls, d: dict[str, Any], where: str = "discrete_state_space") -> DiscreteStateSpace:
        missing = [k for k in ("Ad", "Bu", "By", "C", "D", "Ts", "measures") if k not in d]
        if missing:
            raise ValueError(f"{where}: missing {', '.join(missing)}")
        try:
            return cls(
                Ad=d["Ad"],
                Bu=d["Bu"],
                By=d["By"],
                C=d["C"],
                D=d["D"],
                S=d.get("S"),
                Ts=d["Ts"],
                measures=tuple(d["measures"]),
                label=str(d.get("label", "")),
            )
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {e}") from None

    def replace(self, **changes: Any) -> DiscreteStateSpace:
        return dataclasses.replace(self, **changes)
