"""Cost-only rollouts (costs.rollout_costs): the costs reduced inside the scan.

Reference: the Trajectory path, ``costs.all_costs`` / ``costs.limit_penalties`` of
``simulate(...)`` with the same arguments (the costs themselves are checked against
SciPy and closed forms in tests/test_costs.py), and central finite differences for
the gradient. Short horizons and tight limits, so that every penalty is active.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qcar_jax as q
from qcar_jax import controllers as C
from qcar_jax.costs import CostLimits, all_costs, limit_penalties, rollout_costs
from qcar_jax.digital import Digital

CAR = q.QuarterCar.paper()
NOM = CAR.replace(ms=1.1 * CAR.ms, cs=0.8 * CAR.cs)  # a mismatched nominal car
SLOW = q.Poles(wc=11.0, zc=1.2, wo=33.0, zo=1.9, po=160.0)  # stable as a ZOH loop at 2 kHz
W = q.LQRWeights.default()
NOISE = q.KalmanNoise.iso8608("C", 20.0)
EX = q.Extended.from_poles(SLOW, 4, kappa=0.8, w_xi=150.0, lowpass=True, reference=True, lam_s=1.0, lam_u=0.5)
FO = C.FixedOrder(
    log_rate=[np.log(20.0)],
    log_wn=[np.log(40.0)],
    zeta_logit=[0.5],
    B=[[5e-4, -5e-4], [1.25e-4, 5e-5], [0.0, 7.5e-5]],
    D=[-0.02, 0.005],
)
FAMILIES = {
    "model": C.ModelBased(SLOW),
    "lumped": C.Lumped(SLOW),
    "passive": C.Passive(SLOW),
    "extended_model": C.ChapterExtended(EX, "model"),
    "extended_lumped": C.ChapterExtended(EX, "lumped"),
    "skyhook": C.IdealSkyhook(q.Skyhook(2500.0, 300.0)),
    "skyhook_semi": C.SemiActiveSkyhook(q.Skyhook(2500.0, 300.0)),
    "skyhook_estimated": C.EstimatedSkyhook(q.Skyhook(2500.0, 300.0), NOISE),
    "lqr": C.LQR(W),
    "lqg": C.LQG(q.LQG(W, NOISE)),
    "fixed_order": FO,
}
ROAD = q.roads.bump(0.08, 0.1, 0.15)  # big enough for lift-off and the limits below
LIMITS = CostLimits(t_start=0.05, rattle_space=0.01, force_limit=300.0)
T = 1.0


def _check(got, traj, car, t_start, limits=LIMITS, rtol=1e-9):
    ref = all_costs(traj, car, t_start)
    assert set(got) == set(ref) | {"penalties"}
    for k, v in ref.items():
        a, b = float(got[k]), float(v)
        assert abs(a - b) <= rtol * abs(b) + 1e-300, (k, a, b)
    pen = limit_penalties(traj, car, limits)
    for k, v in pen.items():
        a, b = float(got["penalties"][k]), float(v)
        assert abs(a - b) <= rtol * abs(b) + 1e-300, ("penalty", k, a, b)
    return ref, pen


@pytest.mark.parametrize("name", list(FAMILIES))
def test_every_family_equals_the_trajectory_path(name):
    ctrl = FAMILIES[name]
    kw = dict(T=T, nominal=NOM)
    got = rollout_costs(CAR, ctrl, ROAD, t_start=0.1, limits=LIMITS, **kw)
    ref, pen = _check(got, q.simulate(CAR, ctrl, ROAD, **kw), CAR, 0.1)
    assert ref["stable"] == 1.0 and ref["wk_rms_acc"] > 0
    if name not in ("passive", "fixed_order"):  # (the fixed-order design stays below 300 N here)
        assert pen["force"] > 0  # the force penalty is active (a non-trivial check)
    assert pen["rattle"] > 0


@pytest.mark.parametrize("scheme", ["model", "lumped"])
def test_chapter_schemes_by_name_with_substeps_and_t_start(scheme):
    """(scheme, poles) as simulate takes them, dt < save_dt, t_start > 0 and limits' own t_start."""
    kw = dict(scheme=scheme, T=T, save_dt=2e-3, dt=1e-3)
    lim = CostLimits(t_start=0.3, rattle_space=0.01, force_limit=300.0)
    got = rollout_costs(CAR, SLOW, ROAD, t_start=0.2, limits=lim, **kw)
    ref, _ = _check(got, q.simulate(CAR, SLOW, ROAD, **kw), CAR, 0.2, limits=lim)
    assert ref["lift_off"] > 0  # the lift-off count is exercised


@pytest.mark.parametrize(
    "digital",
    [
        Digital(Ts=5e-4, method="zoh"),
        Digital(Ts=5e-4, method="tustin", delay=True, noise_rms_zs=1e-5, key=jax.random.PRNGKey(3), umax=2000.0),
    ],
    ids=["zoh", "tustin-delay-noise"],
)
def test_digital_loop_equals_the_trajectory_path(digital):
    kw = dict(scheme="model", T=T, digital=digital, nominal=NOM)
    got = rollout_costs(CAR, SLOW, ROAD, t_start=0.1, limits=LIMITS, **kw)
    ref, _ = _check(got, q.simulate(CAR, SLOW, ROAD, **kw), CAR, 0.1)
    assert ref["stable"] == 1.0


def test_diverging_rollout():
    """ok goes False mid-rollout: both paths mask the same samples (and agree on stable = 0)."""
    car = CAR.replace(ms=1.2 * CAR.ms)
    kw = dict(scheme="model", T=2.0, nominal=CAR)
    tr = q.simulate(car, q.Poles.paper(), q.roads.paper(), **kw)
    ok = np.asarray(tr.ok)
    assert ok[0] and not ok[-1]  # it diverges within the horizon
    got = rollout_costs(car, q.Poles.paper(), q.roads.paper(), t_start=0.0, limits=CostLimits(), **kw)
    ref, _ = _check(got, tr, car, 0.0, limits=CostLimits())
    assert ref["stable"] == 0.0


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="t_start"):
        rollout_costs(CAR, SLOW, ROAD, scheme="model", T=T, t_start=-1.0)
    with pytest.raises(ValueError, match="limits"):
        rollout_costs(CAR, SLOW, ROAD, scheme="model", T=T, limits=(0.0, 1.0))
    with pytest.raises(ValueError, match="scheme"):
        rollout_costs(CAR, SLOW, ROAD, scheme="nope", T=T)


def _loss_costs(c):
    return c["wk_rms_acc"] + 3.0 * c["rms_tyre"] + c["vdv"] + sum(c["penalties"].values())


def test_gradient_equals_trajectory_path_and_finite_differences():
    lim = CostLimits(t_start=0.1, rattle_space=0.02, force_limit=1500.0)

    def via_costs(logp):
        p = q.Poles(*jnp.exp(logp))
        return _loss_costs(rollout_costs(CAR, p, ROAD, scheme="model", T=T, t_start=0.1, limits=lim))

    def via_traj(logp):
        p = q.Poles(*jnp.exp(logp))
        tr = q.simulate(CAR, p, ROAD, scheme="model", T=T)
        return _loss_costs(all_costs(tr, CAR, 0.1) | {"penalties": limit_penalties(tr, CAR, lim)})

    x0 = jnp.log(jnp.array([SLOW.wc, SLOW.zc, SLOW.wo, SLOW.zo, SLOW.po]))
    v, g = jax.value_and_grad(via_costs)(x0)
    v_ref, g_ref = jax.value_and_grad(via_traj)(x0)
    assert abs(float(v) - float(v_ref)) <= 1e-9 * abs(float(v_ref))
    g, g_ref = np.asarray(g), np.asarray(g_ref)
    np.testing.assert_allclose(g, g_ref, rtol=1e-7, atol=1e-7 * np.max(np.abs(g_ref)))
    # central differences in each log-pole (a step where truncation and round-off are both small)
    f = jax.jit(via_costs)
    eps = 1e-4
    fd = np.array([(float(f(x0.at[i].add(eps))) - float(f(x0.at[i].add(-eps)))) / (2 * eps) for i in range(5)])
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-4 * np.max(np.abs(fd)))
    assert np.max(np.abs(g)) > 0


def _primitives(jaxpr) -> set[str]:
    """Every primitive name in a (closed) jaxpr, nested ones included."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for v in eqn.params.values():
            for sub in v if isinstance(v, (list, tuple)) else (v,):
                if hasattr(sub, "eqns") or hasattr(getattr(sub, "jaxpr", None), "eqns"):
                    names |= _primitives(sub)
    return names


@pytest.mark.parametrize("path", ["simulate", "rollout_costs"])
def test_checkpoint_is_a_static_argument_that_changes_the_program(path):
    """checkpoint=False traces a plain scan (no remat), True the chunked checkpointed one."""

    def loss(wc, checkpoint):
        p = SLOW.replace(wc=wc)
        if path == "simulate":
            return jnp.sum(q.simulate(CAR, p, ROAD, scheme="model", T=0.3, checkpoint=checkpoint).zs ** 2)
        return rollout_costs(CAR, p, ROAD, scheme="model", T=0.3, checkpoint=checkpoint)["rms_acc"]

    def remat(checkpoint):
        names = _primitives(jax.make_jaxpr(jax.grad(lambda w: loss(w, checkpoint)))(SLOW.wc))
        return any(n.startswith("remat") or n == "checkpoint" for n in names)

    assert remat(True)
    assert not remat(False)
    g_ck, g_plain = (float(jax.grad(lambda w, c=c: loss(w, c))(SLOW.wc)) for c in (True, False))
    assert abs(g_ck - g_plain) <= 1e-12 * abs(g_plain) and g_plain != 0  # the same derivative either way
    with pytest.raises(ValueError, match="checkpoint"):
        loss(SLOW.wc, "no")


def test_no_recompile_for_new_values():
    """The reducer is static but hashed by its settings: new poles, cars, roads reuse the compiled rollout."""
    from qcar_jax.costs import _rollout_costs

    kw = dict(scheme="model", T=0.2, t_start=0.05, limits=LIMITS)
    rollout_costs(CAR, SLOW, ROAD, **kw)
    before = _rollout_costs._cache_size()
    a = rollout_costs(CAR.replace(ms=250.0), SLOW.replace(wc=12.0), q.roads.bump(0.05, 0.05, 0.1), **kw)
    b = rollout_costs(CAR, SLOW, q.roads.bump(0.02, 0.08, 0.1), **kw)
    assert _rollout_costs._cache_size() == before
    assert float(a["rms_acc"]) != float(b["rms_acc"])  # different results from the one program


@pytest.mark.parametrize("digital", [None, Digital(Ts=5e-4, method="zoh")], ids=["continuous", "digital"])
def test_unrolled_scan_gives_the_same_rollout_and_costs(digital):
    """unroll (static) changes only how the scan is emitted: the Trajectory and the cost-only
    result equal unroll = 1's (3 does not divide the 300 save steps' chunks of 15 or 20, so
    lax.scan's remainder path runs too); a bad value is named."""
    kw = dict(scheme="model", T=0.3, digital=digital, nominal=NOM)
    a, b = (q.simulate(CAR, SLOW, ROAD, unroll=u, **kw) for u in (1, 3))
    for name in ("zs", "zu", "u", "zs_ddot", "disturbance_hat"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(y, x, rtol=1e-12, atol=1e-12 * np.max(np.abs(x)), err_msg=name)
    c1, c3 = (rollout_costs(CAR, SLOW, ROAD, t_start=0.05, limits=LIMITS, unroll=u, **kw) for u in (1, 3))
    for k, v in jax.tree_util.tree_leaves_with_path(c1):
        w = dict(jax.tree_util.tree_leaves_with_path(c3))[k]
        assert abs(float(w) - float(v)) <= 1e-12 * abs(float(v)) + 1e-300, (k, float(v), float(w))
    for bad in (0, 1.5, True, "4"):
        with pytest.raises(ValueError, match="unroll"):
            q.simulate(CAR, SLOW, ROAD, unroll=bad, **kw)
        with pytest.raises(ValueError, match="unroll"):
            rollout_costs(CAR, SLOW, ROAD, unroll=bad, **kw)


@pytest.mark.parametrize("T", [0.997, 1.2], ids=["n-prime-sample-by-sample", "chunks-of-30"])
def test_chunked_and_sample_by_sample_folds_equal_the_trajectory_path(T):
    """The reducer folds a chunk of samples at once (vectorised) where the save count has a divisor
    near its square root, sample by sample where it is prime (997): both equal the Trajectory path,
    on an ISO road read a chunk at a time (roads.stream_block)."""
    from qcar_jax.rollout import _chunk_size

    n = round(T / 1e-3)
    assert _chunk_size(n) == {997: 1, 1200: 30}[n]
    road = q.roads.iso8608(jax.random.PRNGKey(2), "D", 30.0, 1.5)
    kw = dict(scheme="model", T=T, nominal=NOM)
    got = rollout_costs(CAR, SLOW, road, t_start=0.1, limits=LIMITS, **kw)
    ref, _ = _check(got, q.simulate(CAR, SLOW, road, **kw), CAR, 0.1)
    assert ref["vdv"] > 0 and ref["peak_travel"] > LIMITS.rattle_space


@pytest.mark.parametrize("b", [1, 7, 40])
def test_wk_block_products_equal_the_sequential_filter(b):
    """costs._wk_chunk_matrices: the Wk filter over blocks of b samples as products (from a nonzero
    state) equals wk_filter's sample-by-sample recursion."""
    from qcar_jax.costs import _wk_chunk_matrices, wk_filter, wk_filter_matrices

    dt = 1e-3
    a = np.random.default_rng(0).standard_normal(1 + 5 * b)
    ref = np.asarray(wk_filter(jnp.asarray(a), dt))
    Phi, g0, g1, C, D = wk_filter_matrices(dt)
    x = np.zeros(Phi.shape[0])  # the filter at rest at sample 0 (as wk_filter)
    Pb, Mx, L, K = _wk_chunk_matrices(dt, b)
    out = [C @ x + D * a[0]]
    for q0 in range(0, 5 * b, b):
        a_ext = a[q0 : q0 + b + 1]
        out.extend(Mx @ x + L @ a_ext)
        x = Pb @ x + K @ a_ext
    np.testing.assert_allclose(np.asarray(out), ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))
