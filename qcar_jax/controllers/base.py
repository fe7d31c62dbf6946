"""The controller interface: every controller family is a linear realisation (+ an optional clip).

Like diffrax's ``AbstractSolver``: one class per family, each a pytree
(parameters as array leaves, settings static), and one loop assembly
(:func:`qcar_jax.loop.assemble`), one continuous rollout and one digital
rollout that take any of them.

A family, given the NOMINAL car (what the controller assumes), returns its
continuous-time :class:`Realisation` from the signals it measures
(:attr:`AbstractController.measures`, names of :data:`qcar_jax.loop.SIGNALS`):

    x_c' = A x_c + Bu u + By v,     u = C x_c + D v,     v = Cy y_m

``Bu`` is the controller's own use of the applied force (an observer's model
input; zero for a plain output-feedback law): the digital loop feeds it the
command actually applied (saturated, delayed). ``Cy`` combines the measured
signals y_m into the controller's inputs v (the chapter forms y = ms zs + mu zu
from zs and zu). ``S`` is the linear part of the controller state's "true"
value, x_c_true ~ S x_plant (an observer's estimate of the plant), for the error
coordinates the integrator uses (zeros where there is none).

A family that idealises (reads true velocities or the road) says so in its
docstring; "zr" in ``measures`` is a road feed-through.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from ..loop import SAMPLED_SIGNALS, ClosedLoop, assemble
from ..model import QuarterCar

__all__ = ["Realisation", "AbstractController"]


class Realisation(NamedTuple):
    """x_c' = A x_c + Bu u + By v, u = C x_c + D v, v = Cy y_m; x_c_true ~ S x_plant."""

    A: jax.Array  # (n, n)
    Bu: jax.Array  # (n,)
    By: jax.Array  # (n, p)
    C: jax.Array  # (n,)
    D: jax.Array  # (p,)
    Cy: jax.Array  # (p, len(measures))
    S: jax.Array  # (n, 4)


class AbstractController:
    """Base of every controller family (subclasses are pytree dataclasses).

    Implement :meth:`realisation` and set the class attributes; override
    :meth:`loop` only to keep a specialised assembly, :meth:`check` for eager
    validation against the nominal car.

    Class attributes:
      scheme: the scheme name (:data:`qcar_jax.closed_loop.SCHEMES`) this family answers to.
      measures: the signals it reads (``qcar_jax.loop.SIGNALS``).
      estimates: ``"observer"`` (the first five states are the chapter's eta1..eta4, xi1:
        ``Trajectory.flat_hat`` / ``disturbance_hat``), ``"kalman"`` (``Trajectory.x_hat``
        holds the five states) or ``None``.
      lumped: the ``Trajectory.disturbance`` is the chapter's lumped term (y'''' - b u).
    """

    scheme: ClassVar[str] = ""
    measures: ClassVar[tuple[str, ...]] = ()
    estimates: ClassVar[str | None] = None
    lumped: ClassVar[bool] = False
    m: int = 4

    def realisation(self, nominal: QuarterCar) -> Realisation:
        raise NotImplementedError

    def semi_gains(self) -> jax.Array | None:
        """``[c_sky, c_ground]`` of a clipped (semi-active) force, or ``None`` (a linear law)."""
        return None

    def force(self, u: jax.Array, v: jax.Array) -> jax.Array:
        """The static force nonlinearity applied to the linear law's u (identity unless semi-active)."""
        return u

    def loop(self, car: QuarterCar, nominal: QuarterCar) -> ClosedLoop:
        """The closed loop with plant ``car`` (the generic assembly of the realisation)."""
        return assemble(car, nominal, self.realisation(nominal), self.measures, self.semi_gains())

    def check(self, nominal: QuarterCar) -> None:
        """``ValueError`` (naming the field) unless usable with ``nominal`` (concrete values only)."""

    def order(self, nominal: QuarterCar) -> int:
        """Number of controller states."""
        return int(jax.eval_shape(lambda n: self.realisation(n).A, nominal).shape[0])


def check_measures(owner: str, meas) -> tuple[str, ...]:
    """A controller's ``measures`` validated (a non-empty tuple of distinct :data:`SAMPLED_SIGNALS`)."""
    if isinstance(meas, str) or not isinstance(meas, tuple | list) or not meas:
        raise ValueError(f"{owner}.measures = {meas!r}; allowed: a non-empty tuple of {', '.join(SAMPLED_SIGNALS)}")
    for name in meas:
        if name not in SAMPLED_SIGNALS:
            raise ValueError(f"{owner}.measures: {name!r}; allowed: one of {', '.join(SAMPLED_SIGNALS)}")
    if len(set(meas)) != len(meas):
        raise ValueError(f"{owner}.measures = {tuple(meas)!r}: a signal is repeated")
    return tuple(meas)


def zeros_realisation(n_meas: int) -> Realisation:
    """A static law (no controller state)."""
    return Realisation(
        A=jnp.zeros((0, 0)),
        Bu=jnp.zeros(0),
        By=jnp.zeros((0, n_meas)),
        C=jnp.zeros(0),
        D=jnp.zeros(n_meas),
        Cy=jnp.eye(n_meas),
        S=jnp.zeros((0, 4)),
    )
