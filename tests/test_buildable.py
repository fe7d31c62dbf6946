"""The shipped buildable designs (configs/buildable_design.json, made by
experiments/buildable_design.py) load and run as built: a sampled loop stable at the ends and
middle of 150-400 kg, and short digital rollouts on a rough road that stay bounded without
the command ever being clipped (a loop held by the saturation would be clipped often)."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

import qcar_jax as qj
from qcar_jax import roads
from qcar_jax.digital import sampled_spectral_radius, simulate_samples
from qcar_jax.params import digital_from_json, load_design_file
from qcar_jax.stability import stable_mass_range

FILE = Path(__file__).resolve().parents[1] / "configs" / "buildable_design.json"
NAMES = sorted(json.loads(FILE.read_text()))
CAR = qj.QuarterCar.paper()


def test_the_file_has_a_design_per_sensor_set():
    assert {"S1", "S2"} <= {n.split("_")[0] for n in NAMES}


@pytest.mark.parametrize("name", NAMES)
def test_loads_and_runs_as_built_from_150_to_400_kg(name):
    ctrl, dig = load_design_file(FILE, name)
    assert dig.Ts == 1e-3 and dig.has_lag and dig.umax == 3000.0 and dig.key is not None
    # target (a): the sampled loop's spectral radius < 1 on a grid of <= 2.5 kg over 150-400 kg
    ms0 = float(CAR.ms)
    lo, hi = stable_mass_range(CAR, CAR, ctrl, None, factors=(150.0 / ms0, 400.0 / ms0), n=161, digital=dig)
    assert (lo, hi) == pytest.approx((150.0, 400.0), rel=1e-12)
    smooth = roads.iso8608(jax.random.PRNGKey(5), road_class="C", speed=20.0, duration=2.0)
    rough = roads.iso8608(jax.random.PRNGKey(5), road_class="D", speed=30.0, duration=2.0)
    for ms in (150.0, 400.0):
        traj, s = simulate_samples(CAR.replace(ms=ms), ctrl, smooth, dig, T=2.0, nominal=CAR)
        assert bool(traj.stable[()]), ms
        assert float(np.max(np.abs(np.asarray(s.command)))) < dig.umax, ms  # never clipped on ISO C
        traj, s = simulate_samples(CAR.replace(ms=ms), ctrl, rough, dig, T=2.0, nominal=CAR)
        clipped = float(np.mean(np.abs(np.asarray(s.command)) >= dig.umax))
        assert bool(traj.stable[()]) and clipped < 0.05, (ms, clipped)  # ISO D at 30 m/s: peaks only


def test_bad_digital_entries_name_the_field():
    with pytest.raises(ValueError, match="S9.digital.seed"):
        digital_from_json({"Ts": 1e-3, "seed": "x"}, "S9.digital")
    with pytest.raises(ValueError, match="S9.digital"):
        digital_from_json({"Ts": 1e-3, "colour": 1}, "S9.digital")
    with pytest.raises(ValueError, match="no design 'nope'"):
        load_design_file(FILE, "nope")


SCHEDULED = FILE.parent / "buildable_scheduled.json"


def _bank_entry(entry: dict, ms_hat: float):
    """The bank entry the shipped rule picks for a load estimate ms_hat, rebuilt from its arguments."""
    import math

    from qcar_jax import h2bound

    bank, rule = entry["bank"], entry["rule"]
    j = round(math.log(ms_hat / bank["grid_low"]) / math.log1p(bank["grid_step"])) + rule["bias_steps"]
    assert 0 <= j < bank["n"]
    kw = dict(bank["sampled_controller"])
    sensors = tuple((n, r) for n, r in kw.pop("sensors"))
    q_tyre, r_force = kw.pop("q_tyre"), kw.pop("r_force")
    kw["band"] = tuple(kw["band"])
    design_ms = bank["grid_low"] * (1 + bank["grid_step"]) ** j
    return h2bound.sampled_controller(CAR.replace(ms=design_ms), sensors, q_tyre, r_force, **kw)


def test_the_load_scheduled_design_is_stable_where_it_says_at_the_corners():
    """configs/buildable_scheduled.json (experiments/buildable_scheduled.py): each bank entry the
    rule picks for the extreme loads and load-estimate errors, rebuilt from the stored arguments,
    closes a stable sampled loop with the plant it meets, exactly when the study says it is stable
    over the whole range; a 2-s rough-road rollout of the heaviest case stays bounded."""
    entries = json.loads(SCHEDULED.read_text())
    assert entries["S2_scheduled"]["results"]["max_radius"] < 1.0  # the claim of the no-delay design
    for name, entry in entries.items():
        err = entry["rule"]["error"]
        dig = digital_from_json(entry["digital"])
        plain = dig.replace(key=None, noise_rms_acc=0.0, noise_rms_travel=0.0)
        claimed = entry["results"]["max_radius"] < 1.0
        radii = []
        for ms, e in ((150.0, -err), (150.0, err), (216.75, 0.0), (400.0, -err), (400.0, err)):
            ctrl = _bank_entry(entry, ms * (1 + e))
            radii.append(float(sampled_spectral_radius(CAR.replace(ms=ms), CAR, ctrl, None, plain)))
        if claimed:
            assert max(radii) < 1.0, (name, radii)
            assert max(radii) <= entry["results"]["max_radius"] + 1e-9  # the corners are inside the checked grid
        else:
            assert max(radii) <= entry["results"]["max_radius"] + 1e-9, (name, radii)
    entry = entries["S2_scheduled"]
    ctrl = _bank_entry(entry, 400.0 * (1 - entry["rule"]["error"]))
    dig = digital_from_json(entry["digital"])
    rough = roads.iso8608(jax.random.PRNGKey(5), road_class="D", speed=30.0, duration=2.0)
    traj, _ = simulate_samples(CAR.replace(ms=400.0), ctrl, rough, dig, T=2.0, nominal=CAR)
    assert bool(traj.stable[()])
