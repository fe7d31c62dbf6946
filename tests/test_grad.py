"""jax.grad through the whole rollout against central finite differences.

Step choice by a convergence study (numerics.md, "Finite differences are
noisy here"): measured on this case, the rollout's round-off makes central
differences noisy below relative steps of ~3e-3 (wo, po: 3e-3 relative error at
a step of 1e-3; kns, cns, whose effect on the cost is tiny, are noisy even at
2e-2), while at 1e-1 the O(h^2) truncation reaches 1e-2 (po). So for each
field the test forms central differences at relative steps 16, 8, 4 and 2 %,
Richardson-extrapolates consecutive pairs (removing the h^2 term), picks the
pair whose estimate agrees best with the next one (the converged one), and
requires that estimate to match autodiff to 1e-3 relative. The differences
are computed one rollout at a time (a vmapped batch rounds differently in
different SIMD lanes, which is noise of the same order for kns and cns).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qcar_jax as q

CAR = q.QuarterCar.paper()
POLES = q.Poles.paper()
ROAD = q.roads.paper()
STEPS = (1.6e-1, 8e-2, 4e-2, 2e-2)


def rms_acc(car, poles, scheme):
    tr = q.simulate(car, poles, ROAD, scheme=scheme, T=15.0)
    return jnp.sqrt(jnp.mean(tr.zs_ddot**2))


@pytest.mark.parametrize("scheme", ["model", "lumped"])
def test_gradient_matches_richardson_central_differences(scheme):
    g_car, g_poles = jax.jit(jax.grad(rms_acc, argnums=(0, 1)), static_argnums=2)(CAR, POLES, scheme)
    assert isinstance(g_car, q.QuarterCar) and isinstance(g_poles, q.Poles)

    fields = [("car", f.name) for f in dataclasses.fields(CAR)] + [("poles", f.name) for f in dataclasses.fields(POLES)]
    J = jax.jit(rms_acc, static_argnums=2)
    for which, name in fields:
        base = float(getattr(CAR if which == "car" else POLES, name))
        ad = float(getattr(g_car if which == "car" else g_poles, name))
        assert np.isfinite(ad) and ad != 0.0, name
        D = []
        for rel in STEPS:
            vals = []
            for v in (base * (1 + rel), base * (1 - rel)):
                car = CAR.replace(**{name: v}) if which == "car" else CAR
                poles = POLES.replace(**{name: v}) if which == "poles" else POLES
                vals.append(float(J(car, poles, scheme)))
            D.append((vals[0] - vals[1]) / (2 * rel * base))
        R = [(4 * D[k + 1] - D[k]) / 3 for k in range(len(D) - 1)]
        k = int(np.argmin([abs(R[k] - R[k + 1]) for k in range(len(R) - 1)]))
        assert abs(R[k] - R[k + 1]) <= 1e-3 * abs(ad), (name, R, ad)  # converged
        assert abs(R[k] - ad) <= 1e-3 * abs(ad), (name, R[k], ad)


def test_grad_is_finite_with_traced_parameters_inside_vmap():
    """Pytrees built from traced arrays inside vmap/grad (validation skipped for tracers)."""

    def f(wo, ms):
        poles = q.Poles(wc=10.0, zc=0.7071, wo=wo, zo=20.0, po=300.0)
        car = q.QuarterCar(ms=ms, mu=28.85, ks=21700.0, cs=1200.0, kt=184000.0, kns=2170.0, cns=120.0)
        tr = q.simulate(car, poles, ROAD, scheme="model", T=2.0)
        return jnp.mean(tr.zs**2)

    g = jax.vmap(jax.grad(f, argnums=(0, 1)))(jnp.array([250.0, 300.0]), jnp.array([216.75, 216.75]))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
