"""Road profiles zr(t) seen by the tyre, as pytrees.

Every road has ``evaluate(t) -> (zr, zr_d, zr_dd)`` (height [m], vertical
velocity [m/s], vertical acceleration [m/s^2]) for an array ``t`` [s], a
``duration`` (the last time it is defined at, ``inf`` for analytic roads) and
``knots`` (times where a derivative jumps, used by reference solvers).
Fields are JAX arrays, so a batch of roads of the same kind and length (stack
the fields with ``jax.tree.map(lambda *x: jnp.stack(x), *roads)``) maps under
``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .model import _concrete, as_leaves, check_numeric, check_range, pytree_dataclass

__all__ = [
    "PaperRoad",
    "SampledRoad",
    "SineRoad",
    "BumpRoad",
    "paper",
    "from_samples",
    "sine",
    "bump",
    "iso8608",
    "ISO8608_CLASSES",
    "on_grid",
    "stream",
    "stream_block",
]

# Geometric-mean displacement PSD Gd(n0) [m^3] at n0 = 0.1 cycles/m, ISO 8608.
ISO8608_CLASSES = {c: 16e-6 * 4.0**i for i, c in enumerate("ABCDEFGH")}


@pytree_dataclass
class PaperRoad:
    """The chapter's profile (Chen & Huang 2005): two sines plus a 0.1 m bump and dip.

    f(t) = 0.002 sin(2 pi t) + 0.002 sin(7.5 pi t), with cubic pieces on
    [3.5, 5), [5, 6.5) (bump) and [8.5, 10), [10, 11.5) (dip); zr and zr' are
    continuous, zr'' jumps at the knots. ``scale`` multiplies the whole profile.
    """

    scale: Any = 1.0  # amplitude factor [-]

    def __post_init__(self) -> None:
        as_leaves(self)
        check_range("paper scale", self.scale, unit="")

    duration = float("inf")
    knots = (3.5, 5.0, 6.5, 8.5, 10.0, 11.5)

    def evaluate(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        t = jnp.asarray(t, dtype=jnp.float64)
        w1, w2, a = 2 * jnp.pi, 7.5 * jnp.pi, 0.002
        z = a * (jnp.sin(w1 * t) + jnp.sin(w2 * t))
        zd = a * (w1 * jnp.cos(w1 * t) + w2 * jnp.cos(w2 * t))
        zdd = -a * (w1**2 * jnp.sin(w1 * t) + w2**2 * jnp.sin(w2 * t))
        # (start, end, t_ref, cubic coefficient, quadratic coefficient)
        pieces = (
            (3.5, 5.0, 3.5, -0.0592, 0.1332),
            (5.0, 6.5, 6.5, 0.0592, 0.1332),
            (8.5, 10.0, 8.5, 0.0592, -0.1332),
            (10.0, 11.5, 11.5, -0.0592, -0.1332),
        )
        for t0, t1, tr, c3, c2 in pieces:
            inside = (t >= t0) & (t < t1)
            s = t - tr
            z = z + jnp.where(inside, c3 * s**3 + c2 * s**2, 0.0)
            zd = zd + jnp.where(inside, 3 * c3 * s**2 + 2 * c2 * s, 0.0)
            zdd = zdd + jnp.where(inside, 6 * c3 * s + 2 * c2, 0.0)
        return self.scale * z, self.scale * zd, self.scale * zdd


@pytree_dataclass
class SampledRoad:
    """A road through samples ``(t[i], zr[i])``: piecewise linear, or a cubic B-spline.

    For measured or generated profiles. ``t`` must be strictly increasing and
    finite; ``duration`` is ``t[-1]``.

    ``interp`` (default: ``"bspline"`` when the samples are uniformly spaced,
    else ``"linear"``; the chosen one is stored in the field).
    ``interp = "linear"``: zr'' = 0 between samples and an impulse at
    each; the simulator is exact for such a road when the samples fall on its
    step grid (as :func:`iso8608` arranges). ``interp = "bspline"`` (uniform
    samples only; the default for them): the uniform cubic B-spline with the samples as control points,
    C2 (zr'' continuous, piecewise linear), exact for the simulator's cubic road
    polynomials when the samples fall on its grid. It smooths the samples
    slightly (gain (sinc(f h))^4 / (1 - (2/3) sin^2(pi f h)): -0.2 % at 0.03 /
    h) instead of interpolating them. Use it for band-limited roads such as ISO
    8608 profiles: with linear interpolation the road's second derivative is a
    train of impulses at the sample times, which a fast observer / controller
    answers with spikes that costs sampled at those same times mis-measure
    (RMS body acceleration of the chapter's design 5 % low on ISO C at 20 m/s,
    of a fast extended design 35 % low; with "bspline" the 1-ms costs are within
    0.3 % of a 0.1-ms resolution).
    """

    t: Any  # sample times [s], shape (N,), strictly increasing
    zr: Any  # heights [m], shape (N,)
    # Sample spacing [s] if the samples are uniform (found automatically for
    # concrete t): evaluation is then an index computation, not a search.
    spacing: float | None = dataclasses.field(default=None, metadata=dict(static=True))
    start: float | None = dataclasses.field(default=None, metadata=dict(static=True))  # t[0] [s]
    # "linear" | "bspline"; None: "bspline" for uniform samples (spacing known), else "linear"
    interp: str | None = dataclasses.field(default=None, metadata=dict(static=True))

    def __post_init__(self) -> None:
        as_leaves(self)
        if self.interp is not None and (not isinstance(self.interp, str) or self.interp not in INTERPOLATIONS):
            raise ValueError(f"road interp = {self.interp!r}; allowed: one of {', '.join(INTERPOLATIONS)}")
        t, z = check_numeric("road t", self.t), check_numeric("road zr", self.zr)
        if t is not None:
            if t.ndim < 1 or t.shape[-1] < 2:
                raise ValueError("road t: need at least 2 samples (1-D array of times [s])")
            if not np.all(np.isfinite(t)):
                raise ValueError("road t: sample times must be finite")
            dts = np.diff(t, axis=-1)
            if np.any(dts <= 0):
                raise ValueError("road t: sample times must be strictly increasing")
            with np.errstate(divide="ignore", over="ignore"):
                if not np.all(np.isfinite(1.0 / dts)):
                    raise ValueError(f"road t: samples {float(np.min(dts)):g} s apart; 1 / spacing overflows")
            if self.spacing is None and np.allclose(dts, dts.ravel()[0], rtol=1e-9, atol=0):
                object.__setattr__(self, "spacing", float(dts.ravel()[0]))
            if self.start is None and np.all(t[..., 0] == t.ravel()[0]):
                object.__setattr__(self, "start", float(t.ravel()[0]))
        if z is not None:
            if not np.all(np.isfinite(z)):
                raise ValueError("road zr: heights must be finite")
            if t is not None and z.shape != t.shape:
                raise ValueError(f"road zr: shape {z.shape} must equal the shape of t {t.shape}")
            if t is not None:
                with np.errstate(over="ignore", invalid="ignore"):
                    slopes = np.diff(z, axis=-1) / np.diff(t, axis=-1)
                if not np.all(np.isfinite(slopes)):
                    raise ValueError("road zr: the slope between two samples overflows (samples too close in t)")
        if self.interp is None:
            object.__setattr__(self, "interp", "bspline" if self.spacing is not None else "linear")
        if self.interp == "bspline" and t is not None and self.spacing is None:
            raise ValueError('road interp = "bspline": needs uniformly spaced samples t')

    @property
    def duration(self) -> float:
        t = _concrete(self.t)
        return float(np.min(t[..., -1])) if t is not None else float("inf")

    @property
    def knots(self) -> tuple[float, ...]:
        t = _concrete(self.t)
        return tuple(np.asarray(t).ravel()) if t is not None and t.ndim == 1 else ()

    def evaluate(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        t = jnp.asarray(t, dtype=jnp.float64)
        ts, zs = self.t, self.zr
        if self.interp == "bspline":
            # a static start (known t[0]) keeps the segment index unbatched under vmap: slices, not gathers
            return _bspline(zs, ts[0] if self.start is None else self.start, self.spacing, t)
        if self.spacing is not None:
            i = jnp.floor((t - ts[0]) / self.spacing).astype(jnp.int32)
        else:
            i = jnp.searchsorted(ts, t, side="right") - 1
        i = jnp.clip(i, 0, ts.shape[-1] - 2)
        t0, t1 = ts[i], ts[i + 1]
        slope = (zs[i + 1] - zs[i]) / (t1 - t0)
        z = zs[i] + slope * (t - t0)
        return z, slope, jnp.zeros_like(z)

    def _grid_steps(self, dt: float) -> int | None:
        """Samples per step ``dt`` if the (uniform, static-start) samples lie on that step's grid, else None."""
        if self.spacing is None or self.start is None:
            return None
        j = dt / self.spacing
        return round(j) if abs(j - round(j)) <= 1e-9 and round(j) >= 1 else None

    def _linear_steps(self, dt: float) -> int | None:
        """:meth:`_grid_steps` for a linear road starting at t = 0 (its sliced paths), else None."""
        return self._grid_steps(dt) if self.interp == "linear" and self.start == 0.0 else None

    def grid(self, dt: float, n: int, offsets: tuple[float, ...] = (0.0,)):
        """:func:`on_grid` for this road: strided slices when the samples lie on the grid."""
        j = self._linear_steps(dt)
        if j is None:
            return _generic_grid(self, dt, n, offsets)
        # One extrapolated sample at the end: the last segment continues, as in evaluate.
        z = jnp.concatenate([self.zr, 2 * self.zr[-1:] - self.zr[-2:-1]])
        heights, slopes = [], []
        for s, frac in _split_offsets(offsets, j):
            lo = z[s : s + (n - 1) * j + 1 : j]
            hi = z[s + 1 : s + (n - 1) * j + 2 : j]
            slope = (hi - lo) / self.spacing
            heights.append(lo + frac * (hi - lo))
            slopes.append(slope)
        zr = jnp.stack(heights, axis=-1)
        return zr, jnp.stack(slopes, axis=-1), jnp.zeros_like(zr)

    def stream(self, dt: float, offsets: tuple[float, ...] = (0.0,)):
        """:func:`stream` for this road: gathers of the samples when they lie on the grid (as :meth:`grid`)."""
        j = self._linear_steps(dt)
        if j is None:
            offs = jnp.asarray(offsets)
            return lambda k: self.evaluate((k + offs) * dt)
        n = self.zr.shape[-1]

        def sample(i):  # z[i] of grid's padded samples: one extrapolated sample at the end
            return jnp.where(i >= n, 2 * self.zr[n - 1] - self.zr[n - 2], self.zr[jnp.clip(i, 0, n - 1)])

        def at(k):
            heights, slopes = [], []
            for s, frac in _split_offsets(offsets, j):
                lo, hi = sample(s + k * j), sample(s + 1 + k * j)
                heights.append(lo + frac * (hi - lo))
                slopes.append((hi - lo) / self.spacing)
            zr = jnp.stack(heights)
            return zr, jnp.stack(slopes), jnp.zeros_like(zr)

        return at


INTERPOLATIONS = ("linear", "bspline")


def _split_offsets(offsets: tuple[float, ...], j: int) -> list[tuple[int, float]]:
    """(whole samples, fraction) of each offset of a step of ``j`` samples."""
    out = []
    for off in offsets:
        pos = off * j
        s = int(np.floor(pos + 1e-9))
        out.append((s, pos - s))
    return out


def _bspline_basis(u):
    """The uniform cubic B-spline's weights of control points i-1 .. i+2 at fraction ``u`` of segment i,
    for the height, slope and curvature, before their divisors 6, 6 h and 6 h^2."""
    z = ((1 - u) ** 3, 3 * u**3 - 6 * u**2 + 4, -3 * u**3 + 3 * u**2 + 3 * u + 1, u**3)
    zd = (-3 * (1 - u) ** 2, 9 * u**2 - 12 * u, -9 * u**2 + 6 * u + 3, 3 * u**2)
    zdd = (6 * (1 - u), 18 * u - 12, 6 - 18 * u, 6 * u)
    return z, zd, zdd


def _combine(w, p):
    """w[0] p[0] + w[1] p[1] + w[2] p[2] + w[3] p[3], in that order."""
    return w[0] * p[0] + w[1] * p[1] + w[2] * p[2] + w[3] * p[3]


def _bspline(c: jax.Array, t0: jax.Array, h: float, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Uniform cubic B-spline with control points ``c`` at t0 + k h (ends clamped by repetition)."""
    n = c.shape[-1]
    x = (t - t0) / h
    i = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, n - 2)
    u = x - i
    # control points i-1 .. i+2, the ends clamped by repetition (clipped gathers, no padded copy)
    p0, p1, p2, p3 = (c[jnp.clip(i + d, 0, n - 1)] for d in (-1, 0, 1, 2))
    w, wd, wdd = _bspline_basis(u)
    p = (p0, p1, p2, p3)
    return _combine(w, p) / 6, _combine(wd, p) / (6 * h), _combine(wdd, p) / (6 * h**2)


def stream(road: Any, dt: float, offsets: tuple[float, ...] = (0.0,)):
    """Row ``k`` of :func:`on_grid` (any ``n``), formed when called: ``f(k) -> (zr, zr', zr'')``, each of
    shape ``(len(offsets),)``, the road at t = (k + offset) dt, ``k`` a (traced) integer.

    For rollouts that read the road inside their scan instead of materialising ``(n, len(offsets))``
    arrays; the same arithmetic as :func:`on_grid`, so the same values.
    """
    if hasattr(road, "stream"):
        return road.stream(dt, offsets)
    offs = jnp.asarray(offsets)
    return lambda k: road.evaluate((k + offs) * dt)


def stream_block(road: Any, dt: float, offsets: tuple[float, ...] = (0.0,), n_rows: int | None = None):
    """Rows ``k0 .. k0 + length - 1`` of :func:`on_grid` at once: ``f(k0, length) -> (zr, zr', zr'')``,
    each of shape ``(length, len(offsets))``, ``k0`` a (traced) integer, ``length`` static.

    For a rollout that reads the road a chunk of steps at a time. Where the road's samples lie on
    the grid (a uniform B-spline or a linear road whose spacing divides ``dt``, static start) and
    every one of the ``n_rows`` rows the caller will read lies inside the samples, the rows are
    contiguous (strided) slices of the samples and fixed weights: no gathers. The B-spline's
    weights are then those of the exact fractions of the offsets, where ``evaluate`` computes the
    fraction from t = (k + offset) dt, rounded by ~k 1e-16 (the values agree to ~1e-13 relative
    at 5000 samples); the linear road's arithmetic is :func:`stream`'s, so the same values.
    Otherwise the rows of :func:`stream`, vmapped.
    """
    fast = _block_on_grid(road, dt, offsets, n_rows)
    if fast is not None:
        return fast
    at = stream(road, dt, offsets)
    return lambda k0, length: jax.vmap(at)(k0 + jnp.arange(length, dtype=jnp.int32))


def _block_on_grid(road: Any, dt: float, offsets: tuple[float, ...], n_rows: int | None):
    if not isinstance(road, SampledRoad) or n_rows is None or road.zr.ndim != 1:
        return None
    j = road._grid_steps(dt)
    if j is None:
        return None
    n, sp = road.zr.shape[-1], road.spacing
    if road.interp == "linear":
        if road._linear_steps(dt) is None:
            return None
        split = _split_offsets(offsets, j)  # stream's arithmetic
        ints = [s for s, _ in split]
        if (n_rows - 1) * j + max(ints) + 1 > n:  # past stream's one extrapolated sample
            return None
        z = road.zr
        lo_i = min(ints)

        def linear(k0, length):
            width = (length - 1) * j + (max(ints) - lo_i) + 2
            start = k0 * j + lo_i
            # the window read inside the samples (no padded copy of the road), shifted by at most
            # one sample at the end onto stream's extrapolated sample
            inner = min(width, n)
            s0 = jnp.clip(start, 0, n - inner)
            win = jax.lax.dynamic_slice_in_dim(z, s0, inner)
            extra = 2 * z[n - 1] - z[n - 2]  # stream's sample(i >= n)
            win = jax.lax.dynamic_slice_in_dim(jnp.concatenate([win, extra[None]]), start - s0, width)
            heights, slopes = [], []
            for s, frac in split:
                lo = win[s - lo_i :: j][:length]
                hi = win[s - lo_i + 1 :: j][:length]
                heights.append(lo + frac * (hi - lo))
                slopes.append((hi - lo) / sp)
            zr = jnp.stack(heights, axis=-1)
            return zr, jnp.stack(slopes, axis=-1), jnp.zeros_like(zr)

        return linear
    if road.interp != "bspline":
        return None
    # x = (t - start) / spacing = k j + b; B-spline segment floor(x), fraction u fixed per offset
    bs = [(off * dt - road.start) / sp for off in offsets]
    if min(bs) < -1e-9 or (n_rows - 1) * j + max(bs) > n - 1 + 1e-9:
        return None  # rows before the first or past the last sample: evaluate's clamped segments
    ints = [int(np.floor(b + 1e-9)) for b in bs]
    bases = [_bspline_basis(max(0.0, b - i)) for b, i in zip(bs, ints, strict=True)]
    divisors = (6.0, 6.0 * sp, 6.0 * sp**2)  # _bspline's
    c = road.zr
    lo_i = min(ints)  # control points ints + d - 1 (d = 0..3), the ends clamped by repetition

    def bspline(k0, length):
        width = (length - 1) * j + (max(ints) - lo_i) + 4
        start = k0 * j + lo_i - 1  # the window's first control point (-1 at the start: c[0] repeated)
        # The window read inside the samples (no padded copy of the road), then shifted by at most
        # one point at the start and two at the end onto the repeated end points.
        inner = min(width, n)
        s0 = jnp.clip(start, 0, n - inner)
        win = jax.lax.dynamic_slice_in_dim(c, s0, inner)
        padded = jnp.concatenate([win[:1], win, win[-1:], win[-1:]])
        win = jax.lax.dynamic_slice_in_dim(padded, start - s0 + 1, width)
        cols = ([], [], [])
        for i, basis in zip(ints, bases, strict=True):
            pts = [win[i - lo_i + d :: j][:length] for d in range(4)]
            for col, w, div in zip(cols, basis, divisors, strict=True):
                col.append(_combine([float(x) for x in w], pts) / div)
        return tuple(jnp.stack(col, axis=-1) for col in cols)

    return bspline


def _generic_grid(road: Any, dt: float, n: int, offsets: tuple[float, ...]):
    t = (jnp.arange(n)[:, None] + jnp.asarray(offsets)[None, :]) * dt
    return road.evaluate(t)


def on_grid(road: Any, dt: float, n: int, offsets: tuple[float, ...] = (0.0,)):
    """``road.evaluate`` at t = (k + offset) dt, k = 0..n-1: arrays of shape (n, len(offsets)).

    Sampled roads whose samples fall on the grid are sliced, not searched.
    """
    if hasattr(road, "grid"):
        return road.grid(dt, n, offsets)
    return _generic_grid(road, dt, n, offsets)


@pytree_dataclass
class SineRoad:
    """zr = amplitude sin(2 pi frequency t + phase)."""

    amplitude: Any  # [m]
    frequency: Any  # [Hz], > 0
    phase: Any = 0.0  # [rad]

    def __post_init__(self) -> None:
        as_leaves(self)
        check_range("sine frequency", self.frequency, low=0.0, unit="Hz")
        check_range("sine amplitude", self.amplitude, unit="m")
        check_range("sine phase", self.phase, unit="rad")

    duration = float("inf")
    knots = ()

    def evaluate(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        t = jnp.asarray(t, dtype=jnp.float64)
        w = 2 * jnp.pi * self.frequency
        arg = w * t + self.phase
        a = self.amplitude
        return a * jnp.sin(arg), a * w * jnp.cos(arg), -a * w**2 * jnp.sin(arg)


@pytree_dataclass
class BumpRoad:
    """Half-cosine bump (height > 0) or pothole (height < 0) on [start, start + length].

    zr = height/2 (1 - cos(2 pi (t - start) / length)) there, 0 elsewhere.
    """

    height: Any  # [m]
    start: Any  # [s], >= 0
    length: Any  # time the tyre spends on it [s], > 0

    def __post_init__(self) -> None:
        as_leaves(self)
        check_range("bump height", self.height, unit="m")
        check_range("bump start", self.start, low=0.0, low_inclusive=True, unit="s")
        check_range("bump length", self.length, low=0.0, unit="s")

    duration = float("inf")

    @property
    def knots(self) -> tuple[float, ...]:
        s, d = _concrete(self.start), _concrete(self.length)
        if s is None or d is None or s.ndim:
            return ()
        return (float(s), float(s + d))

    def evaluate(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        t = jnp.asarray(t, dtype=jnp.float64)
        w = 2 * jnp.pi / self.length
        s = t - self.start
        inside = (s >= 0) & (s < self.length)
        h = 0.5 * self.height
        z = jnp.where(inside, h * (1 - jnp.cos(w * s)), 0.0)
        zd = jnp.where(inside, h * w * jnp.sin(w * s), 0.0)
        zdd = jnp.where(inside, h * w**2 * jnp.cos(w * s), 0.0)
        return z, zd, zdd


def paper(scale: float = 1.0) -> PaperRoad:
    """The chapter's bump-and-dip profile (exact, analytic derivatives)."""
    return PaperRoad(scale=scale)


def from_samples(t: Any, zr: Any, interp: str | None = None) -> SampledRoad:
    """A road through the samples (measured or generated; lists are read as arrays): a smooth cubic
    B-spline when they are uniformly spaced, else piecewise linear (``interp`` chooses; see :class:`SampledRoad`)."""
    return SampledRoad(t=_list_array("road t", t), zr=_list_array("road zr", zr), interp=interp)


def _list_array(name: str, v: Any) -> Any:
    if not isinstance(v, (list, tuple)):
        return v
    try:
        return np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be an array of numbers, got {type(v).__name__} {str(v)[:40]}") from None


def sine(amplitude: float, frequency: float, phase: float = 0.0) -> SineRoad:
    """A sinusoidal road, ``frequency`` in Hz (temporal, as the tyre sees it)."""
    return SineRoad(amplitude=amplitude, frequency=frequency, phase=phase)


def bump(height: float = 0.05, start: float = 1.0, length: float = 0.2) -> BumpRoad:
    """A half-cosine bump (negative ``height``: a pothole)."""
    return BumpRoad(height=height, start=start, length=length)


def _check_key(name: str, key: Any) -> None:
    """``ValueError`` unless ``key`` is a PRNG key (``jax.random.PRNGKey(seed)`` or ``jax.random.key(seed)``)."""
    if isinstance(key, jax.core.Tracer):
        return
    dt = getattr(key, "dtype", None)
    typed = dt is not None and jnp.issubdtype(dt, jax.dtypes.prng_key) and np.ndim(key) == 0
    raw = dt is not None and not jnp.issubdtype(dt, jax.dtypes.prng_key) and dt == np.uint32 and np.shape(key) == (2,)
    if not (isinstance(key, (jax.Array, np.ndarray)) and (typed or raw)):
        raise ValueError(f"{name} = {str(key)[:40]}: must be a jax.random.PRNGKey(seed) or jax.random.key(seed)")


def _spectrum_bins(n_fft: int, dn: float, n_min: float, n_max: float) -> int:
    """How many of an ``n_fft``-point real FFT's ``n_fft // 2 + 1`` bins :func:`iso8608` fills: up
    to the last inside the band (the rest are zero, and ``irfft`` pads its input with zeros).

    Drawing the phases of those bins only is what makes a long road cheap (ISO 8608's band ends
    at 2.83 cycles/m: at 20 m/s and 1 ms about 1 in 9 bins). It gives the same road, bit for bit,
    because JAX's partitionable threefry (the default) draws element i of a shape-(n,) uniform
    array independently of n: the phases drawn are a prefix of the full draw. With
    ``jax_threefry_partitionable`` off that does not hold, and every bin is drawn as before.
    """
    full = n_fft // 2 + 1
    if not jax.config.jax_threefry_partitionable:
        return full
    k = np.arange(full)
    n = k * dn  # as iso8608 forms it (int64 times float64)
    inside = np.nonzero((n >= n_min) & (n <= n_max) & (k > 0) & (k < n_fft // 2))[0]
    return int(inside[-1]) + 1 if inside.size else 1


def iso8608(
    key: jax.Array,
    road_class: str,
    speed: float,
    duration: float,
    *,
    dt: float = 1e-3,
    waviness: float = 2.0,
    n_min: float = 0.011,
    n_max: float = 2.83,
    fade_in: float = 0.5,
    gd_n0: float | None = None,
    interp: str = "bspline",
) -> SampledRoad:
    """Random road of ISO 8608 class A-H, driven at ``speed`` [m/s] for ``duration`` [s].

    Displacement PSD Gd(n) = Gd(n0) (n / n0)^-waviness, n0 = 0.1 cycles/m,
    Gd(n0) the class's geometric mean (A: 16e-6 m^3, each class 4x the last;
    ``gd_n0`` overrides it), on spatial frequencies [n_min, n_max] cycles/m.
    Generated by harmonic superposition with uniform random phases (seeded by
    ``key``) on the frequency grid of an FFT, then sampled every ``dt`` seconds
    (``speed * dt`` metres): a :class:`SampledRoad` whose samples fall on the
    simulator's default step grid. The first ``fade_in`` seconds are faded in
    with a sin^2 ramp so the car starts at rest on a level road. ``interp``:
    how the samples are joined (default ``"bspline"``, a smooth road whose 1-ms
    costs are unbiased; ``"linear"`` joins them by straight lines, which biases
    the costs of fast designs low, see :class:`SampledRoad`).
    """
    if not isinstance(road_class, str) or road_class.upper() not in ISO8608_CLASSES:
        raise ValueError(f"road_class = {road_class!r}; allowed: one of A, B, C, D, E, F, G, H")
    _check_key("iso8608 key", key)
    for name, v in (("speed", speed), ("duration", duration), ("dt", dt), ("waviness", waviness)):
        if check_numeric(f"iso8608 {name}", v) is None or np.ndim(v) != 0:
            raise ValueError(f"iso8608 {name}: must be a concrete scalar, got shape {np.shape(v)}")
    for name, v in (("n_min", n_min), ("n_max", n_max), ("fade_in", fade_in), ("gd_n0", gd_n0)):
        if v is not None and (check_numeric(f"iso8608 {name}", v) is None or np.ndim(v) != 0):
            raise ValueError(f"iso8608 {name}: must be a concrete scalar, got shape {np.shape(v)}")
    check_range("iso8608 speed", speed, low=0.0, unit="m/s")
    check_range("iso8608 duration", duration, low=0.0, unit="s")
    check_range("iso8608 dt", dt, low=0.0, unit="s")
    check_range("iso8608 waviness", waviness, low=0.0, unit="")
    check_range("iso8608 n_min", n_min, low=0.0, unit="cycles/m")
    check_range("iso8608 n_max", n_max, low=0.0, unit="cycles/m")
    # plain floats from here (a huge TOML integer would overflow a jitted int64 argument)
    speed, duration, dt, waviness = float(speed), float(duration), float(dt), float(waviness)
    n_min, n_max, fade_in = float(n_min), float(n_max), float(fade_in)
    if not n_min < n_max:
        raise ValueError(f"iso8608 n_min = {n_min:g}, n_max = {n_max:g} cycles/m: allowed only n_min < n_max")
    if not dt <= duration:
        raise ValueError(f"iso8608 dt = {dt:g} s: allowed range is (0, duration = {duration:g}] s")
    check_range("iso8608 fade_in", fade_in, low=0.0, low_inclusive=True, unit="s")
    gd0 = ISO8608_CLASSES[road_class.upper()] if gd_n0 is None else gd_n0
    check_range("iso8608 gd_n0", gd0, low=0.0, unit="m^3")
    if not duration / dt <= 2**31 - 2:
        raise ValueError(
            f"iso8608 dt = {dt:g} s: duration / dt = {duration / dt:.3g} samples; allowed at most 2**31 - 2"
        )
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):  # the PSD at the band's ends
        edges = float(gd0) * (np.array([float(n_min), float(n_max)]) / 0.1) ** (-float(waviness)) * float(n_max)
    if not np.all(np.isfinite(edges)):
        raise ValueError(
            f"iso8608 waviness = {float(waviness):g}: the PSD Gd(n0) (n / n0)^-waviness overflows on "
            f"[n_min, n_max] = [{float(n_min):g}, {float(n_max):g}] cycles/m (gd_n0 = {float(gd0):g} m^3)"
        )

    n_samples = int(np.ceil(duration / dt - 1e-9)) + 1
    n_fft = int(2 ** np.ceil(np.log2(max(2 * n_samples, 16))))
    dx = speed * dt  # spatial sample spacing [m]
    if not (dx > 0.0 and np.isfinite(1.0 / (n_fft * dx))):
        raise ValueError(
            f"iso8608 speed = {speed:g} m/s, dt = {dt:g} s: the spatial sample spacing speed * dt = {dx:g} m "
            "is too small to resolve (it underflows)"
        )
    dn = 1.0 / (n_fft * dx)  # frequency resolution [cycles/m]
    n_bins = _spectrum_bins(n_fft, dn, n_min, n_max)
    k = jnp.arange(n_bins)
    n = k * dn
    band = (n >= n_min) & (n <= n_max) & (k > 0) & (k < n_fft // 2)
    psd = gd0 * (jnp.where(band, n, 0.1) / 0.1) ** (-waviness)
    amp = jnp.where(band, jnp.sqrt(2.0 * psd * dn), 0.0)
    phase = jax.random.uniform(key, (n_bins,), maxval=2 * jnp.pi, dtype=jnp.float64)
    spectrum = 0.5 * n_fft * amp * jnp.exp(1j * phase)
    z = jnp.fft.irfft(spectrum, n=n_fft)[:n_samples]  # (the bins above n_bins are zero)
    t = jnp.arange(n_samples) * dt
    if fade_in > 0:
        ramp = jnp.sin(0.5 * jnp.pi * jnp.clip(t / fade_in, 0.0, 1.0)) ** 2
        z = z * ramp
    return SampledRoad(t=t, zr=z, spacing=float(dt), start=0.0, interp=interp)
