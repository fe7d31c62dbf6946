"""Parameters of the plant and of the pole placement, as pytrees.

Both :class:`QuarterCar` and :class:`Poles` are frozen dataclasses registered
with :func:`jax.tree_util.register_dataclass`: every field is a leaf, so
``jax.vmap`` maps over them, ``jax.grad`` returns an instance holding the
derivatives, and a batch is simply an instance whose fields are arrays with a
leading batch axis.

Validation runs only on concrete values (Python numbers, NumPy arrays,
concrete JAX arrays); traced values inside ``jit`` / ``vmap`` / ``grad`` pass
through untouched, so validation never enters traced code.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["QuarterCar", "Poles", "check_range", "check_numeric", "pytree_dataclass"]


def pytree_dataclass(cls: type) -> type:
    """A frozen dataclass registered as a pytree whose unflattening skips ``__init__``.

    JAX rebuilds pytrees when it transforms functions (``grad`` returns one
    holding derivatives, which may be negative); only user construction, and
    ``dataclasses.replace``, run the validating ``__post_init__``. Fields with
    ``metadata=dict(static=True)`` are auxiliary data, not leaves.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = tuple(f.name for f in fields if not f.metadata.get("static", False))
    meta = tuple(f.name for f in fields if f.metadata.get("static", False))

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data]
        return children, tuple(getattr(obj, n) for n in meta)

    def flatten(obj):
        return [getattr(obj, n) for n in data], tuple(getattr(obj, n) for n in meta)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for n, v in zip(data, children, strict=True):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta, aux, strict=True):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


def _concrete(value: Any) -> np.ndarray | None:
    """Return ``value`` as a NumPy array if it is concrete, else ``None``."""
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, (bool, np.bool_)):
        return np.asarray(value, dtype=float)
    if isinstance(value, (int, float, np.number, np.ndarray, jax.Array)):
        try:
            return np.asarray(value, dtype=float)
        except Exception:  # noqa: BLE001 - e.g. a deleted buffer: skip validation
            return None
    return None


def check_numeric(name: str, value: Any) -> np.ndarray | None:
    """``value`` as a float array, ``None`` if it is traced; ``ValueError`` naming ``name`` unless real numbers.

    Accepted: Python ints and floats, NumPy / JAX scalars and arrays of integer or
    floating dtype. Rejected: strings, ``None``, booleans, lists, complex numbers,
    other objects (validation must not skip what it cannot read).
    """
    if isinstance(value, jax.core.Tracer):
        return None
    ok = isinstance(value, (int, float, np.integer, np.floating, np.ndarray, jax.Array)) and not isinstance(
        value, (bool, np.bool_)
    )
    if ok and isinstance(value, (np.ndarray, jax.Array)):
        dt = value.dtype
        ok = jnp.issubdtype(dt, jnp.integer) or jnp.issubdtype(dt, jnp.floating)
    if not ok:
        text = repr(value)
        text = text if len(text) <= 40 else text[:37] + "..."
        raise ValueError(
            f"{name} = {text}: must be a real number or an array of real numbers (got {type(value).__name__})"
        )
    return _concrete(value)


def check_range(
    name: str,
    value: Any,
    *,
    low: float = -np.inf,
    high: float = np.inf,
    low_inclusive: bool = False,
    high_inclusive: bool = True,
    unit: str = "",
) -> None:
    """Raise ``ValueError`` naming ``name`` unless every element lies in the range.

    Non-finite values and values that are not real numbers are always rejected.
    Traced values are not checked.
    """
    arr = check_numeric(name, value)
    if arr is None:
        return
    lo = "[" if low_inclusive else "("
    hi = "]" if high_inclusive else ")"
    rng = f"{lo}{low:g}, {high:g}{hi}" + (f" {unit}" if unit else "")
    if arr.size == 0:
        raise ValueError(f"{name} is empty; allowed range is {rng}")
    bad_low = arr < low if low_inclusive else arr <= low
    bad_high = arr > high if high_inclusive else arr >= high
    bad = ~np.isfinite(arr) | bad_low | bad_high
    if np.any(bad):
        first = arr.ravel()[np.argmax(bad.ravel())]
        raise ValueError(f"{name} = {first:g} is out of range; allowed range is {rng}")


def _as_leaf(value: Any) -> Any:
    """Python / NumPy numbers become float64 JAX arrays; anything else passes."""
    if isinstance(value, (int, float, np.number, np.ndarray)) and not isinstance(value, bool):
        if np.asarray(value).dtype.kind not in "iuf":  # strings, complex, objects: left for check_range to reject
            return value
        return jnp.asarray(value, dtype=jnp.float64)
    return value


def as_leaves(obj: Any) -> None:
    """Convert every non-static field of a (frozen) pytree dataclass with :func:`_as_leaf`."""
    for f in dataclasses.fields(obj):
        if not f.metadata.get("static", False):
            object.__setattr__(obj, f.name, _as_leaf(getattr(obj, f.name)))


def _positive(name: str, value: Any, unit: str) -> None:
    check_range(name, value, low=0.0, unit=unit)


def _nonnegative(name: str, value: Any, unit: str) -> None:
    check_range(name, value, low=0.0, low_inclusive=True, unit=unit)


@pytree_dataclass
class QuarterCar:
    """Nonlinear quarter car, eqs. (1)-(2) of the chapter.

    Fsk = ks d + kns d^3 and Fsc = cs d' + cns d'|d'| with d = zs - zu.
    """

    ms: Any  # sprung (body) mass [kg], > 0
    mu: Any  # unsprung (wheel) mass [kg], > 0
    ks: Any  # linear suspension stiffness [N/m], > 0
    cs: Any  # linear suspension damping [N s/m], >= 0
    kt: Any  # tyre stiffness [N/m], > 0
    kns: Any  # cubic suspension stiffness [N/m^3], >= 0
    cns: Any  # quadratic suspension damping [N s^2/m^2], >= 0

    def __post_init__(self) -> None:
        as_leaves(self)
        _positive("QuarterCar.ms", self.ms, "kg")
        _positive("QuarterCar.mu", self.mu, "kg")
        _positive("QuarterCar.ks", self.ks, "N/m")
        _nonnegative("QuarterCar.cs", self.cs, "N s/m")
        _positive("QuarterCar.kt", self.kt, "N/m")
        _nonnegative("QuarterCar.kns", self.kns, "N/m^3")
        _nonnegative("QuarterCar.cns", self.cns, "N s^2/m^2")

    @classmethod
    def paper(cls) -> QuarterCar:
        """Table 1 of the chapter (Tahboub 2005)."""
        return cls(ms=216.75, mu=28.85, ks=21700.0, cs=1200.0, kt=184000.0, kns=2170.0, cns=120.0)

    @classmethod
    def electromagnetic(cls) -> QuarterCar:
        """Table 1 with the damper replaced by an electromagnetic actuator (cs = cns = 0)."""
        return dataclasses.replace(cls.paper(), cs=0.0, cns=0.0)

    def replace(self, **changes: Any) -> QuarterCar:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)

    # Coefficients of the flat-output dynamics (5): L'''' + a3 L''' + ... = b u + xi.
    def flat_coefficients(self) -> tuple[jax.Array, jax.Array]:
        """``(a, b)`` with ``a = [a0, a1, a2, a3]`` of eq. (5) and ``b = kt / mu``."""
        ms, mu, ks, cs, kt = self.ms, self.mu, self.ks, self.cs, self.kt
        a = jnp.stack(
            [
                ks * kt / (ms * mu),
                cs * kt / (ms * mu),
                ks / ms + (ks + kt) / mu,
                cs / ms + cs / mu,
            ]
        )
        return a, kt / mu


@pytree_dataclass
class Poles:
    """Pole placement of the flatness-based controller and the GPI observer.

    Controller: closed loop of the flat output (s^2 + 2 zc wc s + wc^2)^2.
    Observer: error dynamics (s + po)(s^2 + 2 zo wo s + wo^2)^m (m = 4 in the chapter).
    """

    wc: Any  # controller natural frequency [rad/s], > 0
    zc: Any  # controller damping ratio [-], > 0
    wo: Any  # observer natural frequency [rad/s], > 0
    zo: Any  # observer damping ratio [-], > 0
    po: Any  # observer real pole [rad/s], > 0

    def __post_init__(self) -> None:
        as_leaves(self)
        _positive("Poles.wc", self.wc, "rad/s")
        _positive("Poles.zc", self.zc, "")
        _positive("Poles.wo", self.wo, "rad/s")
        _positive("Poles.zo", self.zo, "")
        _positive("Poles.po", self.po, "rad/s")

    @classmethod
    def paper(cls) -> Poles:
        """Section 5 of the chapter: wc = 10, zc = 0.7071, wo = po = 300, zo = 20."""
        return cls(wc=10.0, zc=0.7071, wo=300.0, zo=20.0, po=300.0)

    def replace(self, **changes: Any) -> Poles:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)
