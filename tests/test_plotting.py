"""Figures a reader can learn from: the estimation error on its own axis, and a start-up peak
kept from compressing the scale (qcar_jax.plotting)."""

import matplotlib.pyplot as plt
import numpy as np

from qcar_jax.plotting import _error_axis, _limit_startup


def _axis():
    fig, ax = plt.subplots()
    return fig, ax


def test_a_start_up_peak_is_off_scale_and_named():
    t = np.linspace(0.0, 10.0, 10001)
    y = np.sin(2 * np.pi * t)
    y[1] = 250.0  # an observer's start-up peak
    fig, ax = _axis()
    ax.plot(t, y)
    _limit_startup(ax, t, y)
    lo, hi = ax.get_ylim()
    assert -1.3 < lo < -1.0 and 1.0 < hi < 1.3  # the later signal fills the axis
    texts = [x.get_text() for x in ax.texts]
    assert len(texts) == 1 and "250" in texts[0] and "t = 0.001 s" in texts[0]
    plt.close(fig)


def test_no_spike_leaves_the_scale_alone():
    t = np.linspace(0.0, 10.0, 10001)
    y = np.sin(2 * np.pi * t) * (1 + 0.2 * np.exp(-t))  # a mild start-up: 1.2 against 1.0 later
    fig, ax = _axis()
    ax.plot(t, y)
    before = ax.get_ylim()
    _limit_startup(ax, t, y)
    assert ax.get_ylim() == before and not ax.texts
    plt.close(fig)


def test_error_axis_plots_the_difference_around_zero():
    t = np.linspace(0.0, 2.0, 2001)
    err = 1e-3 * np.cos(t)
    err[0] = 5.0
    fig, ax = _axis()
    _error_axis(ax, t, err, "[m]")
    (line,) = [ln for ln in ax.lines if len(ln.get_xdata()) == t.size]
    np.testing.assert_array_equal(line.get_ydata(), err)
    lo, hi = ax.get_ylim()
    assert lo < 0 < hi and hi < 0.01 and "error [m]" == ax.get_ylabel()
    plt.close(fig)
