"""The continuous rollout: one ``lax.scan`` of the exponential integrator, for any controller.

Also the pieces every rollout shares: :class:`Trajectory`, :data:`BOUNDS`, the plant
substep :func:`plant_substep` (carry :class:`PlantState`) and the checkpointed scan.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .controllers.skyhook import semi_active_force
from .integrators import ROAD_NODES, balance, etd_weights, step_matrix
from .loop import N_PLANT, ClosedLoop
from .roads import stream_block

__all__ = [
    "Trajectory",
    "BOUNDS",
    "BLOCK",
    "PlantState",
    "Reducer",
    "blocked_vmap",
    "drive",
    "plant_nl",
    "plant_substep",
    "rollout",
]

# A rollout is flagged (ok = False) and frozen once a state leaves these bounds.
BOUNDS = {
    "suspension travel |zs - zu| [m]": 1.0,
    "tyre deflection |zu - zr| [m]": 1.0,
    "body displacement |zs| [m]": 10.0,
    "velocities |zs'|, |zu'| [m/s]": 100.0,
}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A rollout on the save grid t = 0, save_dt, ..., T (shape (n,) unless noted).

    After a failure (``ok`` False from some sample on) the state is frozen at
    the last good sample: values stay finite, use ``ok`` to mask them.

    Baselines (:mod:`qcar_jax.baselines`) have no disturbance observer:
    ``disturbance_hat`` and ``flat_hat`` are zeros for them, while
    ``disturbance`` and ``flat`` are the plant's true xi and y..y''' (y =
    ms_nom zs + mu_nom zu), as for the passive car. ``u`` is the whole
    actuator force, the semi-active clipped force included. Only the Kalman
    families ("lqg", :class:`~qcar_jax.controllers.EstimatedSkyhook`) fill ``x_hat``;
    :class:`~qcar_jax.controllers.FixedOrder` has no estimates (zeros).
    """

    t: jax.Array  # time [s]
    zs: jax.Array  # body displacement [m]
    zs_dot: jax.Array  # body velocity [m/s]
    zu: jax.Array  # wheel displacement [m]
    zu_dot: jax.Array  # wheel velocity [m/s]
    zr: jax.Array  # road height [m]
    zr_dot: jax.Array  # road vertical velocity [m/s]
    u: jax.Array  # actuator force [N] (0 for the passive car)
    zs_ddot: jax.Array  # body acceleration [m/s^2]
    zu_ddot: jax.Array  # wheel acceleration [m/s^2]
    disturbance: jax.Array  # true xi ("model", "passive") or lumped term ("lumped") [m kg/s^4]
    disturbance_hat: jax.Array  # its estimate, the observer's xi1
    flat: jax.Array  # (n, 4): y, y', y'', y''' of the measured flat output y = ms_nom zs + mu_nom zu
    flat_hat: jax.Array  # (n, 4): the observer's eta1..eta4
    ok: jax.Array  # bool: True while every state is finite and inside BOUNDS
    save_dt: float = dataclasses.field(metadata=dict(static=True))  # spacing of t [s] (static)
    # (n, 5): the "lqg" Kalman filter's estimate of [zs, zs', zu, zu', zr]; None for every other scheme
    x_hat: jax.Array | None = None
    # digital loop only (None in continuous time): the fraction of the controller samples of the
    # save interval ending at t whose command was at the force limit (saturated) [0..1]
    saturated: jax.Array | None = None

    @property
    def stable(self) -> jax.Array:
        """True if the whole rollout stayed finite and in bounds."""
        return self.ok[..., -1]


def plant_nl(kns, cns, dd, dv):
    """The plant nonlinearity kns d^3 + cns d' |d'|, its arguments clipped far outside BOUNDS so a
    diverging rollout cannot overflow (and poison gradients) before it is frozen."""
    dd = jnp.clip(dd, -10.0, 10.0)
    dv = jnp.clip(dv, -1e3, 1e3)
    return kns * dd**3 + cns * dv * jnp.abs(dv)


class PlantState(NamedTuple):
    """The carry of one plant substep: balanced state, nonlinearity history, in-bounds flag."""

    X: jax.Array  # balanced loop (or plant) state
    hist: jax.Array  # nl at the road nodes' history (the integrator's polynomial)
    ok: jax.Array  # bool: finite and inside BOUNDS so far


def plant_substep(sm, d: jax.Array, nl, n_pred: int, state: PlantState, zr4: jax.Array) -> PlantState:
    """One exponential-integrator step of the plant (and of any linear states carried with it).

    ``sm`` from :func:`~qcar_jax.integrators.step_matrix`, ``d`` the balancing (X = d * Xb; the
    first four states are zs, zs', zu, zu'), ``nl(d, d', *velocities)`` the scalar nonlinearity
    (``n_pred`` predictor rows: 2, or 4 with the velocities), ``zr4`` the road at the step's
    nodes. BOUNDS are checked on the physical (unbalanced) states; a failing step is not
    taken (the state is frozen) and ``ok`` turns False. Shared by the continuous rollout,
    the digital rollout and the benchmark harness.
    """
    Xb, hist, ok = state
    N = Xb.shape[0]
    o = sm.G @ jnp.concatenate([Xb, zr4, hist])
    Xc = o[:N] + sm.g_new * nl(*(o[N + k] for k in range(n_pred)))
    zs, zs_d, zu, zu_d = d[0] * Xc[0], d[1] * Xc[1], d[2] * Xc[2], d[3] * Xc[3]
    good = (
        ok
        & jnp.isfinite(jnp.sum(Xc))
        & (jnp.abs(zs - zu) <= BOUNDS["suspension travel |zs - zu| [m]"])
        & (jnp.abs(zu - zr4[-1]) <= BOUNDS["tyre deflection |zu - zr| [m]"])
        & (jnp.abs(zs) <= BOUNDS["body displacement |zs| [m]"])
        & (jnp.maximum(jnp.abs(zs_d), jnp.abs(zu_d)) <= BOUNDS["velocities |zs'|, |zu'| [m/s]"])
    )
    new_hist = jnp.concatenate([hist[1:], nl(zs - zu, zs_d - zu_d, zs_d, zu_d)[None]])
    return PlantState(jnp.where(good, Xc, Xb), jnp.where(good, new_hist, hist), good)


BLOCK = 128  # rollouts vmapped at once by blocked_vmap (see there: measured)


def blocked_vmap(f, *xs, block: int = BLOCK):
    """``jax.vmap(f)(*xs)`` run ``block`` rows at a time (``lax.map`` over blocks, each vmapped).

    A batch of rollouts whose cars differ has a step matrix per scenario (17 x 21 float64, 2.9
    KiB), read at every step: at 512 scenarios that is 1.5 MiB a step, past the core's L2
    cache, and the sequential loop waits on memory. Blocks of 128 keep each block's matrices
    and carries in cache: measured on this 2-core host, 512 Monte Carlo rollouts (one car each)
    took 230 instead of 291 ns per scenario-step, 1024 took 247 instead of 351 (medians of 9
    and 5 interleaved runs; docs/benchmarks.md). With one car for every scenario (one step
    matrix, already in cache) blocks were not reliably faster on one device (docs/benchmarks.md,
    the cost-only section). Rows beyond a multiple of ``block`` are run
    in a last block padded by repeating the last row (one program, compiled once); batches
    of at most ``block`` rows are plain ``vmap``. The values equal ``vmap``'s up to rounding:
    XLA may pick another kernel for a block's batched products than for the whole batch's
    (measured: <= 4e-16 relative on 1024 15-s cost-only rollouts; 1.4e-11 between batches of
    256 and 128 on 1-s ones; bit-identical on a 2048-rollout Monte Carlo sweep).
    """
    if isinstance(block, bool) or not isinstance(block, int) or block < 1:
        raise ValueError(f"blocked_vmap block = {block!r}: allowed range is integers >= 1")
    leaves = jax.tree.leaves(xs)
    if not leaves:
        raise ValueError("blocked_vmap: no array to map over")
    n = leaves[0].shape[0]
    if n <= block:
        return jax.vmap(f)(*xs)
    pad = -n % block

    def padded(a):
        return jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a

    ys = jax.lax.map(lambda x: f(*x), jax.tree.map(padded, xs), batch_size=block)
    return jax.tree.map(lambda a: a[:n], ys)


def _chunk_size(n: int) -> int:
    """The divisor of ``n`` closest to sqrt(n) (1 if n is prime)."""
    divisors = [c for c in range(1, int(math.isqrt(n)) + 1) if n % c == 0]
    root = math.sqrt(n)
    best = min(divisors + [n // c for c in divisors], key=lambda c: abs(c - root))
    return best


def _scan(f, carry, xs, n: int, checkpoint: bool = True, unroll: int = 1, xs_fn=None):
    """``lax.scan(f, carry, xs, length=n)`` as a scan over chunks of ~sqrt(n) steps (final carry, outputs).

    With ``checkpoint`` each chunk is ``jax.checkpoint``-ed: reverse mode stores the
    carry at the chunk boundaries and the residuals of one chunk at a time
    (recomputed in the backward pass), so memory grows like sqrt(n) instead of n,
    at the cost of one extra forward pass. Forward-only use is unaffected.
    ``checkpoint`` is static (a Python bool): it changes the traced program. ``unroll``:
    ``lax.scan``'s unrolling of the (inner) loop over steps.

    ``xs_fn`` (with ``xs`` None): ``xs_fn(i0, length)`` -> the inputs of steps i0 .. i0 + length - 1
    (leading axis ``length``, static), formed for a whole chunk at once (one vectorised
    evaluation, e.g. :func:`qcar_jax.roads.stream_block`, instead of one per step inside the
    sequential loop) and held for that chunk only; for n prime, step by step (length 1).
    """
    c = _chunk_size(n)
    if xs_fn is not None:
        if xs is not None:
            raise ValueError("_scan: give xs or xs_fn, not both")
        if c == n:  # (n = 1)
            xs = xs_fn(jnp.int32(0), n)
        elif c == 1:  # n prime: no chunks

            def one(a, i):
                return f(a, jax.tree.map(lambda v: v[0], xs_fn(i, 1)))

            return jax.lax.scan(one, carry, jnp.arange(n, dtype=jnp.int32), unroll=unroll)
        else:
            body = _inner(f, c, unroll)
            carry, outs = _over_chunks(body, carry, None, n, c, checkpoint, xs_fn)
            return carry, jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), outs)
    if not checkpoint or c == 1 or c == n:
        return jax.lax.scan(f, carry, xs, length=n, unroll=unroll)
    carry, outs = _over_chunks(_inner(f, c, unroll), carry, xs, n, c, checkpoint, None)
    return carry, jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), outs)


def _inner(f, c: int, unroll: int):
    """The sequential scan of ``f`` over one chunk of ``c`` steps."""
    return lambda carry, xs_chunk: jax.lax.scan(f, carry, xs_chunk, length=c, unroll=unroll)


def _over_chunks(body, carry, xs, n: int, c: int, checkpoint: bool, xs_fn):
    """``body(carry, xs_chunk) -> (carry, out)`` scanned over the n // c chunks of c steps, each
    chunk ``jax.checkpoint``-ed with ``checkpoint``; a chunk's inputs are ``xs`` cut into chunks
    or ``xs_fn(i0, c)``. Returns the final carry and the outputs stacked over the chunks."""

    def chunk(carry, x):
        i, xs_c = x
        if xs_fn is not None:
            xs_c = xs_fn(i * c, c)
        return body(carry, xs_c)

    if checkpoint:
        chunk = jax.checkpoint(chunk)
    if xs is not None:
        xs = jax.tree.map(lambda a: a.reshape((n // c, c) + a.shape[1:]), xs)
    return jax.lax.scan(chunk, carry, (jnp.arange(n // c, dtype=jnp.int32), xs))


def _checkpointed_scan(f, carry, xs, n: int, checkpoint: bool = True):
    """The outputs of :func:`_scan` (the old entry point)."""
    return _scan(f, carry, xs, n, checkpoint)[1]


class Reducer:
    """What a rollout does with the outputs of each saved sample, inside its scan (a protocol).

    ``init(car, out0)`` -> state from the sample at t = 0, ``update(car, state, out)`` ->
    state for each further sample, ``finish(car, state)`` -> the rollout's result, ``car``
    the plant (traced). ``out`` is the dict of signal groups the rollout's output function
    forms (``plant``, ``truth``, ``estimates``, ``ok``, ...), ``plant`` itself a dict of the
    signals by name (:data:`_PLANT_SIGNALS`: ``zs`` .. ``zu_ddot``, the names of
    :class:`Trajectory`'s fields), each its own array; JAX's DCE drops the signals a
    reducer does not read. A reducer is a static argument of the jitted rollouts: make it
    hashable by value (a frozen dataclass of its settings), or each new instance recompiles.
    """

    def init(self, car, out0):
        raise NotImplementedError

    def update(self, car, state, out):
        raise NotImplementedError

    def finish(self, car, state):
        raise NotImplementedError

    def update_chunk(self, car, state, outs):
        """Fold a chunk of consecutive samples (``outs``: each signal with a leading axis over the
        chunk, in time order). By default :meth:`update` sample by sample; a reducer overrides it
        with a vectorised fold (the rollout then runs only the plant and controller sequentially)."""
        return jax.lax.scan(lambda s, o: (self.update(car, s, o), None), state, outs)[0]


def drive(
    advance,
    carry0,
    xs,
    n_save: int,
    first,
    *,
    outputs,
    car=None,
    reducer: Reducer | None = None,
    checkpoint: bool = True,
    unroll: int = 1,
    xs_fn=None,
):
    """Run a rollout's scan over its ``n_save`` save intervals, the ONE loop of every rollout.

    ``advance(carry, xs_j) -> (carry, raw)`` advances one save interval; ``outputs(raw)``
    forms the outputs at its end from what ``advance`` kept (states, road, flags); ``first``
    are the outputs at t = 0. Without ``reducer`` the outputs are formed inside the scan and
    stacked (shape (n_save + 1, ...), ``first`` prepended: a Trajectory's signals). With one,
    nothing is stored per sample beyond one chunk: the scan runs over chunks of ~sqrt(n_save)
    intervals (the chunks of :func:`_scan`, each ``jax.checkpoint``-ed with ``checkpoint``),
    the sequential loop inside a chunk only advances the loop and keeps ``raw``, and after it
    the chunk's outputs are formed and folded into the reducer's state vectorised
    (``vmap(outputs)``, :meth:`Reducer.update_chunk`: :func:`qcar_jax.costs.rollout_costs`).
    For ``n_save`` prime (no chunks) sample by sample. ``xs_fn(j0, length)``: the inputs of
    intervals j0 .. j0 + length - 1, formed a chunk at a time (see :func:`_scan`), instead of ``xs``.
    """

    def save_step(c, x):
        c, raw = advance(c, x)
        return c, outputs(raw)

    if reducer is None:
        _, outs = _scan(save_step, carry0, xs, n_save, checkpoint, unroll, xs_fn)
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, outs)

    r0 = reducer.init(car, first)
    c = _chunk_size(n_save)
    if c == 1 or c == n_save:  # n_save prime (or 1): sample by sample

        def body(cr, x):
            carry, r = cr
            carry, out = save_step(carry, x)
            return (carry, reducer.update(car, r, out)), None

        (_, r), _ = _scan(body, (carry0, r0), xs, n_save, checkpoint, unroll, xs_fn)
        return reducer.finish(car, r)

    def chunk(cr, xs_c):
        carry, r = cr
        carry, raws = jax.lax.scan(advance, carry, xs_c, length=c, unroll=unroll)
        return (carry, reducer.update_chunk(car, r, jax.vmap(outputs)(raws))), None

    if xs_fn is not None and xs is not None:
        raise ValueError("drive: give xs or xs_fn, not both")
    (_, r), _ = _over_chunks(chunk, (carry0, r0), xs, n_save, c, checkpoint, xs_fn)
    return reducer.finish(car, r)


_PLANT_SIGNALS = ("zs", "zs_dot", "zu", "zu_dot", "zr", "zr_dot", "u", "zs_ddot", "zu_ddot")


def rollout(
    car,
    nominal,
    ctrl,
    road,
    *,
    n_save: int,
    n_sub: int,
    h: float,
    reducer: Reducer | None = None,
    checkpoint: bool = True,
    unroll: int = 1,
):
    """The continuous loop of plant ``car`` and controller ``ctrl`` (designed on ``nominal``), from rest.

    Returns a :class:`Trajectory`, or with ``reducer`` (see :func:`drive`) what it makes of
    the saved samples inside the scan. ``checkpoint`` (static): chunked
    ``jax.checkpoint`` of the scan for reverse mode (see :func:`_scan`); ``unroll`` (static):
    ``lax.scan`` unrolling of the loop over save intervals.
    """
    cl = ctrl.loop(car, nominal)
    N = cl.A.shape[0]
    # Coordinates: Y = Tm X (observer part = estimation error), then Y = d * Yb
    # with d a power-of-two balancing of the loop matrix in Y.
    Tm, Ti = cl.error_coordinates()
    A_y = Tm @ cl.A @ Ti
    d = jnp.exp2(balance(A_y))
    A_bal = A_y * d[None, :] / d[:, None]
    w = etd_weights(A_bal, (Tm @ cl.b_nl) / d, (Tm @ cl.b_road) / d, h)

    # The road is read inside the scan, a chunk of steps at a time (nothing per step materialised
    # for the whole horizon): the nodes of integration step k, and (height, slope, curvature) at
    # save point j, as strided slices of a sampled road's samples (roads.stream_block).
    nodes = stream_block(road, h, ROAD_NODES, n_save * n_sub)
    save_pt = stream_block(road, n_sub * h, (0.0,), n_save + 1)

    def zr_save(j0, length):  # (length, 3): height, slope, curvature at save points j0 ..
        return jnp.concatenate(save_pt(j0, length), axis=-1)

    gains = ctrl.semi_gains()
    semi = gains is not None
    sm = step_matrix(w, d, velocities=semi)

    def nl(dd, dv, *vel):
        spring = plant_nl(cl.kns, cl.cns, dd, dv)
        if not semi:
            return spring
        # The clipped skyhook force is a force u between the masses: along -b_nl.
        vs, vu = jnp.clip(vel[0], -1e3, 1e3), jnp.clip(vel[1], -1e3, 1e3)
        return spring - semi_active_force(cl.semi, vs, vu)

    n_pred = 4 if semi else 2  # predictor rows: d, d' (and zs', zu')

    def step(state, zr4):
        return plant_substep(sm, d, nl, n_pred, state, zr4), None

    def road_x(j0, length):  # save intervals j0 ..: their substeps' nodes and save points j0 + 1 ..
        rows = nodes(j0 * n_sub, length * n_sub)[0].reshape(length, n_sub, len(ROAD_NODES))
        return rows, zr_save(j0 + 1, length)

    # Outputs are formed inside the scan, one sample at a time: JAX's scan DCE
    # then drops every signal the caller does not use (a cost needs a few),
    # and no (n, N) state history is materialised.
    TiD = Ti * d[None, :]  # X = TiD @ Xb
    signals = _output_fn(cl, ctrl, TiD)

    def outputs(raw):
        Xb, zr3, ok = raw
        out = signals(Xb, zr3) | {"ok": ok}
        return out if reducer is not None else _packed(out)

    X0 = jnp.zeros(N)
    carry0 = (PlantState(X0, jnp.zeros(len(ROAD_NODES)), jnp.array(True)), jnp.array(0, dtype=jnp.int32))

    def advance(carry, x):
        state, j = carry  # j: save intervals done
        node_rows, zr3 = x
        if n_sub == 1:
            state, _ = step(state, node_rows[0])
        else:
            state, _ = jax.lax.scan(step, state, node_rows)
        return (state, j + 1), (state.X, zr3, state.ok)

    first = outputs((X0, zr_save(0, 1)[0], jnp.array(True)))
    kw = dict(outputs=outputs, car=car, reducer=reducer, checkpoint=checkpoint, unroll=unroll, xs_fn=road_x)
    outs = drive(advance, carry0, None, n_save, first, **kw)
    if reducer is not None:
        return outs
    t = jnp.arange(n_save + 1) * (n_sub * h)
    plant, est, truth = outs["plant"], outs["estimates"], outs["truth"]
    extra = {"x_hat": outs["x_hat"]} if "x_hat" in outs else {}
    return Trajectory(
        t=t,
        **{name: plant[:, k] for k, name in enumerate(_PLANT_SIGNALS)},
        disturbance=truth[:, 4],
        disturbance_hat=est[:, 4],
        flat=truth[:, :4],
        flat_hat=est[:, :4],
        ok=outs["ok"],
        save_dt=n_sub * h,
        **extra,
    )


def _packed(out: dict) -> dict:
    """``out`` with its ``plant`` signals (a dict by name) stacked into one array, in
    :data:`_PLANT_SIGNALS` order: what a rollout stores per sample (one store per step) for a
    :class:`Trajectory`. A reducer gets the signals unstacked (each its own array, so a chunk's
    fold reads only the signals it uses)."""
    return out | {"plant": jnp.stack([out["plant"][k] for k in _PLANT_SIGNALS], axis=-1)}


def _output_fn(cl: ClosedLoop, ctrl, TiD: jax.Array):
    """Signals at one saved state, from its balanced coordinates ``Xb`` and the road.

    Every signal is a linear functional of ``Xb`` plus known scalars, so the
    functionals are folded into small matrices once per rollout and each
    group of signals is its own product: JAX's scan DCE drops the groups the
    caller does not use (a cost typically needs only zs'', zu - zr, zs - zu).
    Time derivatives along the trajectory come from X' = G(X, t):
    X1 = A X + b_nl nl + b_road zr, X2 = A X1 + b_nl nl' + b_road zr',
    X3 = A X2 + b_nl nl'' + b_road zr'' (velocity rows, for y''''), with the
    derivatives of nl = kns d^3 + cns v |v| written out.
    """
    A, bn, br = cl.A, cl.b_nl, cl.b_road
    vel = jnp.array([1, 3])
    A1 = A @ TiD  # X1 = A1 Xb + bn nl0 + br zr
    A2 = A @ A1  # X2 = A2 Xb + (A bn) nl0 + (A br) zr + bn nl1 + br zr'
    rows2 = jnp.array([0, 1, 2, 3])
    H = jnp.concatenate([A2[rows2], (A[vel] @ A2)])  # X2[0..3], X3[1], X3[3]
    Abn, Abr = A @ bn, A @ br
    h_nl0 = jnp.concatenate([Abn[rows2], A[vel] @ Abn])
    h_zr = jnp.concatenate([Abr[rows2], A[vel] @ Abr])
    h_nl1 = jnp.concatenate([bn[rows2], A[vel] @ bn])
    h_zrd = jnp.concatenate([br[rows2], A[vel] @ br])
    h_nl2 = jnp.concatenate([jnp.zeros(4), bn[vel]])
    h_zrdd = jnp.concatenate([jnp.zeros(4), br[vel]])
    G_acc = jnp.concatenate([A1[vel], (cl.F @ TiD)[None]])  # zs'', zu'' (linear part), u
    o = N_PLANT
    baseline = ctrl.estimates != "observer"  # no GPI observer: estimates are zeros, u may feed zr through
    semi = ctrl.semi_gains() is not None
    kalman = ctrl.estimates == "kalman"
    if not baseline:
        G_obs = TiD[o : o + 5, :]  # eta1..eta4, xi1
    elif kalman:
        G_est = TiD[o : o + 5, :]  # the Kalman filter's [zs, zs', zu, zu', zr]
    ms_n, mu_n = cl.c_y[0], cl.c_y[2]
    dd = jnp.diagonal(TiD)[:N_PLANT]

    def outputs(Xb, zr3):
        zr, zr_d, zr_dd = zr3[0], zr3[1], zr3[2]
        zs, zs_d, zu, zu_d = (dd[i] * Xb[i] for i in range(N_PLANT))
        d0, v0 = zs - zu, zs_d - zu_d
        nl0 = cl.kns * d0**3 + cl.cns * v0 * jnp.abs(v0)
        au = G_acc @ Xb
        u = au[2]
        if baseline:
            u = u + cl.F_road * zr
        if semi:
            # The clipped force is part of the nonlinearity along b_nl (and of u); the
            # derivatives below hold between switches (-c_sky zs'' + c_ground zu'', ...).
            u_semi = semi_active_force(cl.semi, zs_d, zu_d)
            on = (u_semi != 0).astype(u_semi.dtype)
            nl0 = nl0 - u_semi
            u = u + u_semi
        acc = au[:2] + bn[vel] * nl0 + br[vel] * zr
        z = jnp.zeros(5) if baseline else G_obs @ Xb
        # y''' and y'''' (flat, disturbance)
        d1, v1 = zs_d - zu_d, acc[0] - acc[1]
        nl1 = 3 * cl.kns * d0**2 * d1 + 2 * cl.cns * jnp.abs(v0) * v1
        if semi:
            nl1 = nl1 - on * (-cl.semi[0] * acc[0] + cl.semi[1] * acc[1])
        part = H @ Xb + h_nl0 * nl0 + h_zr * zr + h_nl1 * nl1 + h_zrd * zr_d
        d2, v2 = part[0] - part[2], part[1] - part[3]
        nl2 = 6 * cl.kns * d0 * d1**2 + 3 * cl.kns * d0**2 * d2 + 2 * cl.cns * (jnp.sign(v0) * v1**2 + jnp.abs(v0) * v2)
        if semi:
            nl2 = nl2 - on * (-cl.semi[0] * part[1] + cl.semi[1] * part[3])
        X23 = part + h_nl2 * nl2 + h_zrdd * zr_dd
        y = jnp.stack(
            [
                ms_n * zs + mu_n * zu,
                ms_n * zs_d + mu_n * zu_d,
                ms_n * acc[0] + mu_n * acc[1],
                ms_n * X23[1] + mu_n * X23[3],
            ]
        )
        y4 = ms_n * X23[4] + mu_n * X23[5]
        # The observer's own input: "passive" feeds it u = 0 (which F already is).
        # Baselines: the chapter's xi of the plant, as for "passive".
        if ctrl.lumped:
            disturbance = y4 - cl.b_nom * u
        else:
            disturbance = y4 + cl.a_nom @ y - cl.b_nom * u
        # Groups of signals; the plant's by name (a reducer's chunk fold reads only those it uses),
        # stacked by _packed into one store per step for a Trajectory. DCE keeps only what is used.
        out = dict(
            plant=dict(zip(_PLANT_SIGNALS, (zs, zs_d, zu, zu_d, zr, zr_d, u, acc[0], acc[1]), strict=True)),
            estimates=z,
            truth=jnp.concatenate([y, disturbance[None]]),
        )
        if kalman:
            out["x_hat"] = G_est @ Xb
        return out

    return outputs
