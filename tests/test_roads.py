"""Roads: the chapter's profile, sampled roads, and ISO 8608 statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qcar_jax as q


def test_paper_road_is_c1_and_has_the_bump_and_dip():
    road = q.roads.paper()
    for knot in road.knots:
        lo = [float(v) for v in road.evaluate(jnp.array(knot - 1e-9))]
        hi = [float(v) for v in road.evaluate(jnp.array(knot + 1e-9))]
        assert abs(lo[0] - hi[0]) < 1e-9 and abs(lo[1] - hi[1]) < 1e-6  # zr, zr' continuous
    t = jnp.linspace(0, 15, 150001)
    z, zd, zdd = (np.asarray(v) for v in road.evaluate(t))
    assert 0.099 < z.max() < 0.106 and -0.106 < z.min() < -0.099
    # derivatives are consistent with the profile (central differences)
    dt = float(t[1] - t[0])
    np.testing.assert_allclose(np.gradient(z, dt)[1:-1], zd[1:-1], atol=2e-4 * np.abs(zd).max())


def test_sampled_road_is_piecewise_linear_and_grid_slicing_matches_evaluate():
    t = np.linspace(0.0, 2.0, 201)
    zr = np.sin(3 * t)
    road = q.roads.from_samples(t, zr, interp="linear")
    assert road.spacing == pytest.approx(0.01)
    tt = jnp.array([0.005, 0.015, 1.234])
    z, zd, zdd = (np.asarray(v) for v in road.evaluate(tt))
    np.testing.assert_allclose(z, np.interp(np.asarray(tt), t, zr), rtol=1e-12)
    assert np.all(zdd == 0)
    fast = q.roads.on_grid(road, 0.01, 200, (0.0, 0.5, 1.0))
    slow = road.evaluate((jnp.arange(200)[:, None] + jnp.array([0.0, 0.5, 1.0])[None, :]) * 0.01)
    np.testing.assert_allclose(np.asarray(fast[0]), np.asarray(slow[0]), rtol=0, atol=1e-14)


def test_default_joins_are_smooth_for_uniform_samples_and_linear_otherwise():
    """B-spline joins (unbiased 1-ms costs) wherever they are defined; straight joins only when asked
    for or when the samples are not uniformly spaced."""
    t = np.linspace(0.0, 2.0, 201)
    assert q.roads.from_samples(t, np.sin(3 * t)).interp == "bspline"
    assert q.roads.iso8608(jax.random.PRNGKey(0), "C", 20.0, 1.0).interp == "bspline"
    assert q.roads.iso8608(jax.random.PRNGKey(0), "C", 20.0, 1.0, interp="linear").interp == "linear"
    tn = np.sort(np.concatenate([t, [0.0051]]))
    uneven = q.roads.from_samples(tn, np.sin(3 * tn))
    assert uneven.interp == "linear" and uneven.spacing is None
    with pytest.raises(ValueError, match="bspline"):
        q.roads.from_samples(tn, np.sin(3 * tn), interp="bspline")
    # the default survives flattening (jit / vmap see a static field)
    road = q.roads.from_samples(t, np.sin(3 * t))
    again = jax.tree.unflatten(jax.tree.structure(road), jax.tree.leaves(road))
    assert again.interp == "bspline"


def test_iso8608_is_seeded_and_scales_with_class():
    key = jax.random.PRNGKey(5)
    c1 = q.roads.iso8608(key, "C", 20.0, 5.0)
    c2 = q.roads.iso8608(key, "C", 20.0, 5.0)
    d = q.roads.iso8608(key, "D", 20.0, 5.0)
    np.testing.assert_array_equal(np.asarray(c1.zr), np.asarray(c2.zr))
    np.testing.assert_allclose(np.asarray(d.zr), 2.0 * np.asarray(c1.zr), rtol=1e-12)  # Gd x4 -> height x2
    other = q.roads.iso8608(jax.random.PRNGKey(6), "C", 20.0, 5.0)
    assert not np.allclose(np.asarray(other.zr), np.asarray(c1.zr))
    assert float(c1.zr[0]) == 0.0  # faded in: the car starts on a level road


def test_iso8608_spectrum_matches_the_class_psd():
    """Mean periodogram over seeds vs Gd(n) = Gd(n0) (n/n0)^-2 in octave bands (class C)."""
    speed, dt, T = 20.0, 1e-3, 40.0
    keys = jax.random.split(jax.random.PRNGKey(0), 48)
    z = np.asarray(jax.vmap(lambda k: q.roads.iso8608(k, "C", speed, T, dt=dt, fade_in=0.0).zr)(keys))
    n = z.shape[1]
    dx = speed * dt
    spec = np.abs(np.fft.rfft(z * np.hanning(n)[None, :], axis=1)) ** 2
    psd = 2 * dx * spec.mean(0) / np.sum(np.hanning(n) ** 2)  # one-sided, per cycle/m
    freq = np.fft.rfftfreq(n, d=dx)
    for lo in (0.05, 0.1, 0.2, 0.4, 0.8, 1.6):
        band = (freq >= lo) & (freq < 2 * lo) & (freq <= 2.83)
        gd = 256e-6 * (freq[band] / 0.1) ** -2.0
        ratio = psd[band].sum() / gd.sum()
        assert 0.85 < ratio < 1.15, (lo, ratio)


def _iso8608_full_spectrum(key, gd0, speed, duration, dt=1e-3, n_min=0.011, n_max=2.83, fade_in=0.5):
    """The harmonic superposition drawn over every bin of the FFT (iso8608 before it drew only the
    band's): the reference its faster form must equal bit for bit."""
    n_samples = int(np.ceil(duration / dt - 1e-9)) + 1
    n_fft = int(2 ** np.ceil(np.log2(max(2 * n_samples, 16))))
    dn = 1.0 / (n_fft * speed * dt)
    k = jnp.arange(n_fft // 2 + 1)
    n = k * dn
    band = (n >= n_min) & (n <= n_max) & (k > 0) & (k < n_fft // 2)
    amp = jnp.where(band, jnp.sqrt(2.0 * gd0 * (jnp.where(band, n, 0.1) / 0.1) ** -2.0 * dn), 0.0)
    phase = jax.random.uniform(key, (k.shape[0],), maxval=2 * jnp.pi, dtype=jnp.float64)
    z = jnp.fft.irfft(0.5 * n_fft * amp * jnp.exp(1j * phase), n=n_fft)[:n_samples]
    t = jnp.arange(n_samples) * dt
    return z * jnp.sin(0.5 * jnp.pi * jnp.clip(t / fade_in, 0.0, 1.0)) ** 2


@pytest.mark.parametrize(
    "cls, speed, T, dt, n_max",
    [
        ("C", 20.0, 15.0, 1e-3, 2.83),
        ("D", 10.0, 3.0, 2.5e-4, 2.83),
        ("B", 30.0, 0.7, 1e-3, 40.0),
        ("C", 1.0, 8.0, 1e-3, 2.83),
    ],
)
def test_iso8608_draws_only_the_band_and_gives_the_same_road(cls, speed, T, dt, n_max):
    """The phases of the bins above the band are not drawn (partitionable threefry: a shorter draw is
    a prefix of the longer one), and the road is the full draw's bit for bit."""
    from qcar_jax.roads import ISO8608_CLASSES, _spectrum_bins

    for s in range(3):
        key = jax.random.PRNGKey(70 + s)
        got = q.roads.iso8608(key, cls, speed, T, dt=dt, n_max=n_max).zr
        want = _iso8608_full_spectrum(key, ISO8608_CLASSES[cls], speed, T, dt=dt, n_max=n_max)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    n_fft = int(2 ** np.ceil(np.log2(2 * (int(np.ceil(T / dt - 1e-9)) + 1))))
    bins = _spectrum_bins(n_fft, 1.0 / (n_fft * speed * dt), 0.011, n_max)
    if n_max * speed * dt < 0.25:  # the band ends well below the sampling's Nyquist frequency
        assert bins < (n_fft // 2 + 1) / 3
    with jax.threefry_partitionable(False):  # no prefix property: every bin is drawn, as before
        assert _spectrum_bins(n_fft, 1.0 / (n_fft * speed * dt), 0.011, n_max) == n_fft // 2 + 1
