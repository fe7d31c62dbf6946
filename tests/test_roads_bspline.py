"""Smooth (cubic B-spline) sampled roads, and why band-limited roads need them."""

import jax
import numpy as np
import pytest

import qcar_jax as q
from qcar_jax.costs import all_costs
from qcar_jax.roads import SampledRoad

CAR = q.QuarterCar.paper()


def _road(z, h=1e-3, interp="bspline"):
    return SampledRoad(t=np.arange(len(z)) * h, zr=np.asarray(z, float), spacing=h, start=0.0, interp=interp)


def test_bspline_reproduces_lines_and_is_c2():
    t = np.arange(50) * 1e-3
    r = _road(0.3 + 2.0 * t)
    tt = np.linspace(0.002, 0.045, 400)
    z, zd, zdd = (np.asarray(x) for x in r.evaluate(tt))
    np.testing.assert_allclose(z, 0.3 + 2.0 * tt, rtol=0, atol=1e-14)
    np.testing.assert_allclose(zd, 2.0, rtol=1e-10)
    np.testing.assert_allclose(zdd, 0.0, atol=1e-7)
    rng = np.random.default_rng(0)
    r = _road(rng.standard_normal(40) * 1e-3)
    knots = np.arange(3, 35) * 1e-3
    for k in range(3):  # value, slope, curvature continuous at every knot
        left = np.asarray(r.evaluate(knots - 1e-12)[k])
        right = np.asarray(r.evaluate(knots + 1e-12)[k])
        np.testing.assert_allclose(left, right, rtol=1e-6, atol=1e-9 * np.max(np.abs(right)))
    # derivatives are the derivatives of the value
    tt = np.linspace(0.004, 0.03, 57)
    e = 1e-7
    z_p, z_m = np.asarray(r.evaluate(tt + e)[0]), np.asarray(r.evaluate(tt - e)[0])
    np.testing.assert_allclose((z_p - z_m) / (2 * e), np.asarray(r.evaluate(tt)[1]), rtol=1e-5, atol=1e-9)


def test_bspline_needs_uniform_samples_and_a_known_interp():
    with pytest.raises(ValueError, match=r'road interp = "bspline": needs uniformly spaced samples'):
        SampledRoad(t=np.array([0.0, 0.1, 0.3]), zr=np.zeros(3), interp="bspline")
    with pytest.raises(ValueError, match=r"road interp = 'cubic'; allowed: one of linear, bspline"):
        SampledRoad(t=np.array([0.0, 0.1]), zr=np.zeros(2), interp="cubic")
    from qcar_jax.scenarios import ScenarioSpec, draw

    spec = ScenarioSpec.parse("s", {"roads": [{"kind": "paper"}]}, CAR)
    with pytest.raises(ValueError, match=r"road_interp = 'smooth'; allowed"):
        draw(spec, CAR, jax.random.PRNGKey(0), 1, 1.0, road_interp="smooth")


def test_simulator_is_exact_for_a_bspline_road_on_its_grid():
    """Cubic between the samples: the integrator's cubic road polynomials are exact, so the
    linear car's rollout does not change when the step is refined."""
    lin = CAR.replace(kns=0.0, cns=0.0)
    road = q.roads.iso8608(jax.random.PRNGKey(1), "C", 20.0, 2.0, interp="bspline")
    a = q.simulate(lin, q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0), road, scheme="model", T=2.0)
    b = q.simulate(lin, q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0), road, scheme="model", T=2.0, dt=1e-4)
    for k in ("zs", "zu", "u", "zs_ddot"):
        x, y = np.asarray(getattr(a, k)), np.asarray(getattr(b, k))
        assert np.max(np.abs(x - y)) <= 1e-7 * np.max(np.abs(y)), k


def test_costs_on_the_1ms_grid_are_resolved_only_for_a_smooth_road():
    """The paper's poles on ISO C at 20 m/s: Wk comfort from 1-ms samples vs 0.1-ms samples of the
    same rollout. Linear joins: several % low (the body's answer to the road's curvature impulses
    falls between the samples); B-spline joins: within 0.5 %."""
    key = jax.random.PRNGKey(5)
    errs = {}
    for interp in ("linear", "bspline"):
        road = q.roads.iso8608(key, "C", 20.0, 4.0, interp=interp)
        wk = []
        for save_dt in (1e-3, 1e-4):
            tr = q.simulate(CAR, q.Poles.paper(), road, scheme="model", T=4.0, save_dt=save_dt, dt=1e-4)
            wk.append(float(all_costs(tr, CAR, 1.0)["wk_rms_acc"]))
        errs[interp] = abs(wk[0] / wk[1] - 1)
    assert errs["linear"] > 0.02
    assert errs["bspline"] < 0.005


@pytest.mark.parametrize("interp", ["bspline", "linear"])
@pytest.mark.parametrize("dt, offsets", [(1e-3, (0.0, 1 / 3, 2 / 3, 1.0)), (2e-3, (0.0,))])
def test_stream_block_equals_the_rows_of_stream(interp, dt, offsets):
    """roads.stream_block: a chunk of rows at once (strided slices, fixed weights) equals stream's rows
    at the road's start, middle and end (the last node on the last sample), for a B-spline to
    rounding (stream's fraction comes from t, rounded by ~k 1e-16) and for a linear road to 1e-15 of
    its peak (the same arithmetic, fused differently);
    rows past the road fall back to stream's own (clamped) evaluation."""
    import jax.numpy as jnp

    from qcar_jax.roads import _block_on_grid, stream, stream_block

    t = np.arange(2001) * 1e-3
    z = 0.01 * np.sin(2 * np.pi * 3.0 * t) + 0.002 * np.random.default_rng(1).standard_normal(t.size)
    road = SampledRoad(t, z, interp=interp)
    n_rows = round((2.0 - max(offsets) * dt) / dt) + 1  # the most rows inside: the last node on t = 2 s
    blk, one = stream_block(road, dt, offsets, n_rows), stream(road, dt, offsets)
    assert _block_on_grid(road, dt, offsets, n_rows) is not None  # the slicing path is the one tested
    for k0, length in ((0, 50), (n_rows // 2 - 7, 40), (n_rows - 25, 25)):
        got = jax.jit(lambda k, m=length: blk(k, m))(jnp.int32(k0))
        ref = jax.vmap(one)(k0 + jnp.arange(length))
        for g, r in zip(got, ref, strict=True):
            g, r = np.asarray(g), np.asarray(r)
            assert g.shape == (length, len(offsets))
            tol = 1e-15 if interp == "linear" else 1e-12  # linear: the same arithmetic, fused differently
            np.testing.assert_allclose(g, r, rtol=0, atol=tol * max(np.max(np.abs(r)), 1e-300))
    # a road no longer than one block: the window is the whole road, both ends clamped at once
    short = SampledRoad(t[:31], z[:31], interp=interp)
    m = round((0.03 - max(offsets) * dt) / dt) + 1
    got, ref = stream_block(short, dt, offsets, m)(0, m), jax.vmap(stream(short, dt, offsets))(jnp.arange(m))
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), rtol=0, atol=1e-12 * np.max(np.abs(np.asarray(r))))
    # one row more than the road holds: no slicing path, stream's rows exactly
    assert _block_on_grid(road, dt, offsets, n_rows + 1) is None or interp == "linear"
    if interp == "bspline":
        late = stream_block(road, dt, offsets, n_rows + 1)(n_rows - 4, 5)
        for g, r in zip(late, jax.vmap(one)(n_rows - 4 + jnp.arange(5)), strict=True):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(r))
