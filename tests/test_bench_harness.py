"""The benchmark harness runs on tiny cases and reports what it measured (no timing assertions)."""

from __future__ import annotations

import json
import math

import pytest

from qcar_jax import cli
from qcar_jax.bench import harness as H


def test_batch_case_rows_are_consistent():
    r = H.batch_case("roads", 2, 0.05, repeats=1)
    assert r["batch"] == 2 and r["devices"] == 1 and r["median_s"] > 0
    assert math.isclose(r["rollouts_per_s"], 2 / r["median_s"])
    assert math.isclose(r["sim_s_per_wall_s"], 2 * 0.05 / r["median_s"])
    assert math.isclose(r["ns_per_scenario_step"], 1e9 * r["median_s"] / (2 * 50))
    m = H.batch_case("masses", 3, 0.05, repeats=1)
    assert 0.0 <= m["stable_fraction"] <= 1.0


def test_rebuilt_step_matches_simulate():
    """The profile times the real step: the rebuilt step (level 2) reproduces simulate's states."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import qcar_jax as q
    from qcar_jax.integrators import ROAD_NODES

    car, poles = q.QuarterCar.paper(), q.Poles(*H.SLOW)
    road = jax.tree.map(lambda a: a[0], H._iso_roads(1, 0.2))
    tr = q.simulate(car, poles, road, scheme="model", T=0.2)
    make, N, nh, d = H._rebuilt_step(car, poles)
    zr = q.roads.on_grid(road, 1e-3, 200, ROAD_NODES)[0][:, None, :]  # (n, 1, 4)
    carry = (jnp.zeros((1, N)), jnp.zeros((1, nh)), jnp.ones(1, bool))
    step = make(2)
    zs = []
    for k in range(200):
        carry, _ = step(carry, zr[k])
        zs.append(carry[0][0, 0])
    # The plant rows of the error coordinates are the identity: zs = d[0] * Xb[0].
    zs = float(d[0]) * np.asarray(zs)
    ref = np.asarray(tr.zs[1:])
    np.testing.assert_allclose(zs, ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref)))


def test_profile_limits_compile_tiny():
    rows = H.step_profile(quick=True, batch=2, horizon=0.05)
    assert [r["piece"] for r in rows][:1] == ["matrix-vector product (15 x 21) only"] and len(rows) == 5
    assert all(r["median_s"] > 0 for r in rows)
    lim = H.limits(quick=True, horizon=0.05)
    # At least the matrix-vector product (2 x 15 x 21 flops) is counted.
    assert lim["xla_flops_step"] >= 2 * 15 * 21
    assert lim["gemm_gflops"] > 0
    assert {m["case"] for m in lim["memory"]} <= {"costs", "full"}
    full = [m for m in lim["memory"] if m["case"] == "full"]
    costs = [m for m in lim["memory"] if m["case"] == "costs"]
    if full and costs:  # a full trajectory returns more than a few costs
        assert full[0]["out_bytes"] > costs[0]["out_bytes"]
    comp = H.compile_times(quick=True, horizon=0.05, tuning=False)  # the tuner's jits: tests/test_retrace.py
    assert comp["retrace"]["simulate_new_compiles"] == 0 and comp["rows"][0]["compile_s"] > 0
    text = H.render({"meta": _meta(), "profile": rows, "limits": lim, "compile": comp})
    for head in ("## Where a step's time goes", "## Limits", "## Compile time"):
        assert head in text
    json.dumps({"profile": rows, "limits": lim, "compile": comp})  # JSON-able


def _meta():
    return {"date": "today", "cpu": "cpu", "versions": {"jax": "x"}, "quick": True}


def test_cli_rejects_unknown_section(capsys):
    assert cli.main(["bench", "--only", "solvers,nope"]) == 2
    assert "--only" in capsys.readouterr().err


@pytest.mark.parametrize("devices", [0])
def test_cli_rejects_bad_devices(devices, capsys):
    assert cli.main(["bench", "--only", "limits", "--devices", str(devices)]) == 2
    assert "--devices" in capsys.readouterr().err


def _cost_only_result(ratio: float, temp_kib: float) -> dict:
    B = 64
    mem = {
        "path": "costs",
        "batch": B,
        "temp_bytes": temp_kib * 1024 * B,
        "arg_bytes": 117.2 * 1024 * B,
        "out_bytes": 0,
    }
    grad = {"path": "costs", "checkpoint": True, "batch": B, "value_s": 0.1, "value_and_grad_s": 0.1 * ratio}
    return {"horizon_s": 15.0, "throughput": [], "memory": [mem], "grad": [grad | {"ratio": ratio}], "unroll": []}


@pytest.mark.parametrize(
    "ratio, temp, grad_verdict, mem_verdict", [(4.65, 37.1, "NOT met", "met"), (2.9, 150.0, "met", "NOT met")]
)
def test_cost_only_report_states_its_gradient_and_memory_verdicts(ratio, temp, grad_verdict, mem_verdict):
    text = "\n".join(H.render_cost_only(_cost_only_result(ratio, temp)))
    assert (
        f"value + gradient <= 3x the value (cost-only, checkpointed, batch 64): **{grad_verdict}** ({ratio:.2f}x)"
        in text
    )
    assert f"256 KiB per scenario for a cost-only rollout: **{mem_verdict}** ({temp + 117.2:.1f} KiB in all)" in text


def _throughput_row(batch: float, median: float, devices: int | None, path: str = "costs") -> dict:
    row = {"path": path, "batch": batch, "median_s": median, "first_call_s": 5.0}
    row["ns_per_scenario_step"] = 1e9 * median / (batch * 15000)
    return row if devices is None else row | {"devices": devices}


@pytest.mark.parametrize("two_cores, verdict", [(1.1, "met"), (1.3, "NOT met"), (None, "not measured")])
def test_cost_only_report_states_the_two_core_target_apart_from_one_device(two_cores, verdict):
    res = _cost_only_result(4.0, 37.1)
    res["throughput"] = [_throughput_row(1024, 2.5, None)]  # a one-device row (no "devices": older runs)
    if two_cores is not None:
        res["throughput"].append(_throughput_row(1024, two_cores, 2))
    text = "\n".join(H.render_cost_only(res))
    # the sharded row does not stand in for the one-device one
    assert "1024 rollouts < 2 s on one device: **NOT met** (2.50 s, one `vmap`)" in text
    if two_cores is None:
        assert "1024 rollouts < 1.2 s over the machine's 2 cores: not measured in this run." in text
    else:
        assert (
            f"1024 rollouts < 1.2 s over the machine's 2 cores: **{verdict}** ({two_cores:.2f} s, one `vmap`)" in text
        )
        assert f"| costs | 2 | 1024 | {two_cores:.3g} |" in text


@pytest.mark.parametrize("blocked, verdict, how", [(1.9, "met", "in blocks"), (2.6, "NOT met", "one `vmap`")])
def test_cost_only_report_takes_the_faster_way_of_running_the_batch_and_names_it(blocked, verdict, how):
    """The 1024-rollout targets read the faster of one vmap and blocks (rollout.blocked_vmap) on the
    same device count, and say which; the Trajectory path never counts."""
    res = _cost_only_result(4.0, 37.1)
    res["throughput"] = [
        _throughput_row(1024, 2.5, 1),
        _throughput_row(1024, blocked, 1, H._BLOCKED),
        _throughput_row(1024, 0.5, 1, "trajectory"),
        _throughput_row(1024, 1.5, 2),
        _throughput_row(1024, blocked / 2, 2, H._BLOCKED),
    ]
    text = "\n".join(H.render_cost_only(res))
    best1 = min(2.5, blocked)
    assert f"1024 rollouts < 2 s on one device: **{verdict}** ({best1:.2f} s, {how}" in text
    best2 = min(1.5, blocked / 2)
    ok2 = "met" if best2 < 1.2 else "NOT met"
    how2 = "in blocks" if blocked / 2 < 1.5 else "one `vmap`"
    assert f"2 cores: **{ok2}** ({best2:.2f} s, {how2}" in text
    assert f"| {H._BLOCKED} | 1 | 1024 | {blocked:.3g} |" in text


@pytest.mark.parametrize("wall, verdict20, verdict60", [(50.2, "NOT met", "met"), (12.0, "met", "met")])
def test_sweep_report_states_the_20_s_target(wall, verdict20, verdict60):
    row = {"n": 10_000, "chunk": 512, "wall_s": wall, "scenario_s_per_wall_s": 1.5e5 / wall, "diverged_rate": 0.1}
    text = "\n".join(H.render_sweeps([row]))
    assert f"in under 60 s: **{verdict60}**" in text
    assert f"in under 20 s (issue 14's target): **{verdict20}** (best {wall:.1f} s)" in text
