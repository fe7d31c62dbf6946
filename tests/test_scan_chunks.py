"""rollout._scan with ``xs_fn``: each step's input formed a chunk at a time (vmap over the chunk)
gives what a plain ``lax.scan`` over the materialised inputs gives, for every chunking case
(n composite, n prime: step by step, n = 1), with and without checkpointing,
and so does its gradient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax.rollout import _chunk_size, _scan


def _xs_fn(theta):
    def one(i):  # a nonlinear function of the index, as a road read at step i
        t = 0.01 * (i.astype(jnp.float64) + 1.0)
        return jnp.stack([jnp.sin(theta * t), jnp.cos(t) ** 2]), t

    def xs_fn(i0, length):  # steps i0 .. i0 + length - 1 at once
        return jax.vmap(one)(i0 + jnp.arange(length, dtype=jnp.int32))

    xs_fn.one = one
    return xs_fn


def _f(carry, x):
    v, t = x
    new = 0.9 * carry + v[0] * carry[::-1] * 0.1 + v[1]
    return new, jnp.sum(new) * t


def _plain(theta, n):
    xs = jax.vmap(_xs_fn(theta).one)(jnp.arange(n, dtype=jnp.int32))
    return jax.lax.scan(_f, jnp.array([1.0, -0.5]), xs)


def _chunked(theta, n, checkpoint):
    return _scan(_f, jnp.array([1.0, -0.5]), None, n, checkpoint, xs_fn=_xs_fn(theta))


@pytest.mark.parametrize("n", [600, 997, 1])  # chunks of 24 / prime: step by step / one step
@pytest.mark.parametrize("checkpoint", [True, False])
def test_chunked_inputs_equal_the_materialised_scan(n, checkpoint):
    assert _chunk_size(n) == {600: 24, 997: 1, 1: 1}[n]
    theta = jnp.asarray(1.7)
    (c1, o1), (c2, o2) = _plain(theta, n), _chunked(theta, n, checkpoint)
    np.testing.assert_allclose(c2, c1, rtol=1e-13)
    np.testing.assert_allclose(o2, o1, rtol=1e-13, atol=1e-15)
    assert o2.shape == (n,)

    def loss(fn):
        return lambda th: jnp.sum(fn(th)[1]) + jnp.sum(fn(th)[0] ** 2)

    g1 = jax.grad(loss(lambda th: _plain(th, n)))(theta)
    g2 = jax.grad(loss(lambda th: _chunked(th, n, checkpoint)))(theta)
    np.testing.assert_allclose(g2, g1, rtol=1e-12)
    assert abs(float(g1)) > 1e-4  # the inputs matter to the result


def test_xs_and_xs_fn_together_are_refused():
    with pytest.raises(ValueError, match="xs or xs_fn"):
        _scan(_f, jnp.zeros(2), jnp.zeros((4, 2)), 4, xs_fn=_xs_fn(1.0))


def test_blocked_vmap_equals_vmap_with_padding_and_gradients():
    """blocked_vmap: vmap's values (rounding aside) for a batch that is not a multiple of the block
    (its last block padded), plain vmap's bit for bit at most one block, and reverse mode through it."""
    import qcar_jax as q
    from qcar_jax.rollout import blocked_vmap

    car = q.QuarterCar.paper()
    ms = jnp.linspace(200.0, 235.0, 11)  # the moderate design is stable on all of them (checked below)
    road = q.roads.iso8608(jax.random.PRNGKey(1), "C", 20.0, 1.0)
    slow = q.Poles(wc=4.0, zc=0.7, wo=80.0, zo=3.0, po=80.0)

    def one(m, wc):
        c = q.costs.rollout_costs(car.replace(ms=m), slow.replace(wc=wc), road, scheme="model", T=1.0, nominal=car)
        return c["wk_rms_acc"] + c["rms_tyre"] + 1e3 * (1.0 - c["stable"])

    wcs = jnp.linspace(3.5, 4.5, 11)
    ref = jax.vmap(one)(ms, wcs)
    assert np.all(np.asarray(ref) < 1e3)
    got = blocked_vmap(one, ms, wcs, block=4)  # blocks 4 + 4 + (3 padded to 4)
    assert got.shape == ref.shape
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-10)  # rounding (kernels per shape)
    np.testing.assert_array_equal(np.asarray(blocked_vmap(one, ms, wcs, block=16)), np.asarray(ref))
    g_ref = jax.grad(lambda w: jnp.sum(jax.vmap(one)(ms, w)))(wcs)
    g = jax.grad(lambda w: jnp.sum(blocked_vmap(one, ms, w, block=4)))(wcs)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-10)
    assert np.all(np.asarray(g) != 0.0)
    with pytest.raises(ValueError, match="no array"):
        blocked_vmap(one)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="block = .*integers >= 1"):
            blocked_vmap(one, ms, wcs, block=bad)
