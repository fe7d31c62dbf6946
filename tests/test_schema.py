"""The configuration schema (qcar_jax/schema.py) against the validators that use it.

For every table of every verb, on a small valid config of that verb: an unknown key is refused
with exactly the schema's keys as the allowed ones; each required key is required; each side
of each range and each list of choices is enforced with an error naming the key, and each
choice is accepted; each default is what the parser applies. The generated reference and JSON
Schemas are current, and the shipped configs validate against the JSON Schemas' key sets."""

from __future__ import annotations

import copy
import inspect
import json
import re
import tomllib
from operator import attrgetter
from pathlib import Path

import pytest

import qcar_jax as q
from qcar_jax import roads as roads_mod
from qcar_jax import schema as S
from qcar_jax.config import PAPER_CONFIG, parse_config
from qcar_jax.scenarios import Distribution
from qcar_jax.sweep import parse_sweep_config
from qcar_jax.tune import parse_tune_config

ROOT = Path(__file__).resolve().parents[1]
CAR = dict(PAPER_CONFIG["car"])
POLES = dict(PAPER_CONFIG["poles"])
LQR = {"q_acc": 1.0, "q_tyre": 0.3, "q_travel": 0.3, "r_force": 0.01}
KALMAN = {"w_road": 1e-4, "v_zs": 1e-8, "v_zu": 1e-8}
SIM_ROADS = {
    "paper": {"kind": "paper"},
    "sine": {"kind": "sine", "amplitude": 0.01, "frequency": 1.0},
    "bump": {"kind": "bump", "height": 0.05, "start": 1.0, "length": 0.2},
    "iso8608": {"kind": "iso8608", "road_class": "C", "speed": 20.0, "seed": 0},
    "samples": {"kind": "samples", "file": "road.csv"},
}
SCEN_ROADS = {
    "paper": {"kind": "paper"},
    "iso8608": {"kind": "iso8608", "classes": ["C"], "speeds": [20.0]},
    "bump": {"kind": "bump", "heights": [0.05], "lengths": [0.2]},
}
SWEEP_ROADS = {"paper": {"kind": "paper"}, "iso8608": {"kind": "iso8608", "road_class": "C", "speed": 20.0}}
DISTS = {
    "fixed": {"dist": "fixed", "value": 216.75},
    "uniform": {"dist": "uniform", "low": 200.0, "high": 230.0},
    "normal": {"dist": "normal", "mean": 216.75, "std": 5.0},
    "lognormal": {"dist": "lognormal", "median": 216.75, "sigma": 0.05},
    "truncnormal": {"dist": "truncnormal", "mean": 216.75, "std": 5.0, "low": 200.0, "high": 230.0},
}


def _simulate_base(tmp: Path) -> dict:
    (tmp / "road.csv").write_text("0.0,0.0\n0.5,0.01\n1.0,0.0\n1.5,0.0\n2.0,0.0\n")
    d = copy.deepcopy(PAPER_CONFIG)
    d["simulation"] = {"schemes": ["model"], "T": 1.0}
    return d


def _tune_base() -> dict:
    return {
        "car": dict(CAR),
        "poles": dict(POLES),
        "tuning": {"scheme": "model", "steps": 1, "batch_size": 1, "seed": 0, "T": 1.0},
        "objective": {"weights": {"wk_rms_acc": 1.0}},
        "scenarios": {"roads": [{"kind": "paper"}]},
    }


def _sweep_base() -> dict:
    return {
        "car": dict(CAR),
        "sweep": {"kind": "montecarlo", "seed": 0, "n": 2, "T": 1.0, "perturb": {"ms": dict(DISTS["uniform"])}},
        "roads": [{"kind": "paper"}],
        "designs": {"schemes": ["model"], "poles": {"paper": "paper"}},
    }


def _place(t: S.Table, verb: str, tmp: Path):
    """(config, the dict of table t inside it, parse(config), where the errors name it) for table t of verb."""
    tag = t.tag[1] if t.tag else None
    if verb == "simulate":
        d = _simulate_base(tmp)

        def parse(x):
            return parse_config(x, base_dir=tmp)

        path = t.path
        if path == "config":
            return d, d, parse
        if path == "nominal":
            d["nominal"] = {}
        elif path == "road":
            d["road"] = dict(SIM_ROADS[tag])
            if tag == "samples":
                d["simulation"]["T"] = 2.0
        elif path == "skyhook":
            d["skyhook"] = {"c_sky": 1000.0}
            d["simulation"]["schemes"] = ["skyhook"]
        elif path in ("lqr", "kalman"):
            d["lqr"], d["kalman"] = dict(LQR), dict(KALMAN)
            d["simulation"]["schemes"] = ["lqg"]
        elif path == "extended":
            d["extended"] = {}
        return d, d[path], parse
    if verb == "tune":
        d = _tune_base()
        parse = parse_tune_config
        path = t.path
        if path == "config":
            return d, d, parse
        if path == "scenarios.roads[]":
            d["scenarios"]["roads"] = [dict(SCEN_ROADS[tag])]
            return d, d["scenarios"]["roads"][0], parse
        if path == "scenarios.perturb.<field>":
            if tag == "normal":  # refused for every car field after Distribution.parse (see
                # test_normal_is_refused_for_car_fields): its keys are Distribution.parse's
                tab = dict(DISTS[tag])
                return {"t": tab}, tab, lambda x: Distribution.parse("scenarios.perturb.ms", x["t"])
            d["scenarios"]["perturb"] = {"ms": dict(DISTS[tag])}
            return d, d["scenarios"]["perturb"]["ms"], parse
        if path == "skyhook":
            d["tuning"]["scheme"] = "skyhook"
            d["tuning"]["free"] = ["c_sky"]  # c_ground (default 0) is tuned in log space: it must start > 0
            del d["poles"]
            d["skyhook"] = {"c_sky": 1000.0}
        if path in ("lqr", "kalman"):
            d["tuning"]["scheme"] = "lqg"
            del d["poles"]
            d["lqr"], d["kalman"] = dict(LQR), dict(KALMAN)
        if path == "extended":
            d["tuning"]["structure"] = "extended"
        if path == "fixed_order":
            del d["poles"]
            d["tuning"]["scheme"] = "fixed_order"
        if path == "digital":
            d["digital"] = {"rate_hz": 1000.0}
        d.setdefault(path, {})
        return d, d[path], parse
    d = _sweep_base()
    parse = parse_sweep_config
    if t.path == "config":
        return d, d, parse
    if t.path == "roads[]":
        d["roads"] = [dict(SWEEP_ROADS[tag])]
        return d, d["roads"][0], parse
    if t.path == "scenarios.perturb.<field>":
        if tag == "normal":
            tab = dict(DISTS[tag])
            return {"t": tab}, tab, lambda x: Distribution.parse("sweep.perturb.ms", x["t"])
        d["sweep"]["perturb"] = {"ms": dict(DISTS[tag])}
        return d, d["sweep"]["perturb"]["ms"], parse
    if t.path == "digital":
        d["digital"] = {"rate_hz": 1000.0}
    d.setdefault(t.path, {})
    return d, d[t.path], parse


def _cases():
    """(verb, table) for every table and every verb that uses it."""
    return [pytest.param(v, t, id=f"{v}:{t.title}") for t in S.TABLES if not t.free_keys for v in t.verbs]


def _parse_ok(d, parse):
    parse(copy.deepcopy(d))


def test_base_configs_are_valid(tmp_path):
    for t in S.TABLES:
        if t.free_keys:
            continue
        for verb in t.verbs:
            d, _, parse = _place(t, verb, tmp_path)
            _parse_ok(d, parse)


def _allowed_in(msg: str) -> set[str]:
    m = re.search(r"\(allowed: ([^)]*)\)", msg)
    assert m, msg
    return {x.strip() for x in m.group(1).split(",") if x.strip()}


@pytest.mark.parametrize("verb, t", _cases())
def test_unknown_key_lists_exactly_the_schema_keys(verb, t, tmp_path):
    d, tab, parse = _place(t, verb, tmp_path)
    tab["zz_unknown"] = 1.0
    with pytest.raises(ValueError, match="zz_unknown") as e:
        parse(d)
    allowed = _allowed_in(str(e.value))
    want = {k.name for k in t.keys}
    if t.tag:  # tagged unions name the tag's keys only
        allowed.add(t.tag[0])
    assert allowed == want, (t.title, sorted(allowed ^ want))


@pytest.mark.parametrize("verb, t", _cases())
def test_every_required_key_is_required(verb, t, tmp_path):
    for k in t.keys:
        if not k.required or (t.tag and k.name == t.tag[0]):
            continue
        d, tab, parse = _place(t, verb, tmp_path)
        if k.name not in tab:  # a required key the small base config leaves to its defaults cannot be
            raise AssertionError(f"{t.title}.{k.name}: the test's base config lacks a required key")
        del tab[k.name]
        with pytest.raises(ValueError, match=rf"\b{re.escape(k.name)}\b.*missing|missing.*\b{re.escape(k.name)}\b"):
            parse(d)


def _base_value(t: S.Table, k: S.Key):
    if k.type == "integer":
        return 1
    return 1.0


def _outside(k: S.Key) -> list:
    vals = []
    if k.low is not None:
        if k.type == "integer":
            vals.append(int(k.low) - 1)
        else:
            vals.append(k.low if k.low_open else k.low - 1.0)
    if k.high is not None:
        if k.type == "integer":
            vals.append(int(k.high) + 1)
        else:
            vals.append(k.high if k.high_open else k.high + 1.0)
    return vals


@pytest.mark.parametrize("verb, t", _cases())
def test_every_range_side_is_enforced_naming_the_key(verb, t, tmp_path):
    for k in t.keys:
        if k.type not in ("number", "integer", "number or list"):
            continue
        for v in _outside(k):
            d, tab, parse = _place(t, verb, tmp_path)
            if t.path == "digital" and k.name in ("rate_hz", "Ts"):
                tab.pop("rate_hz", None)
            tab[k.name] = v
            if k.name == "n_real":
                tab.pop("rate", None)
            with pytest.raises(ValueError, match=rf"(^|[\s.]){re.escape(k.name)}( =|:| is empty)") as e:
                parse(d)
            assert "unknown key" not in str(e.value), (t.title, k.name, str(e.value))


def _as_scheme(scheme: str, **tables):
    def f(d):
        d["tuning"]["scheme"] = scheme
        del d["poles"]
        d.update(tables)

    return f


# A choice that is valid only with another setting: that setting.
def _grid(d):
    del d["sweep"]["perturb"], d["sweep"]["n"]
    d["sweep"]["grid"] = {"car.ms": {"values": [200.0, 230.0]}}


def _with(scheme: str):
    tables = {
        "skyhook": {"skyhook": {"c_sky": 1000.0, "c_ground": 10.0}},
        "skyhook_semi": {"skyhook": {"c_sky": 1000.0, "c_ground": 10.0}},
        "lqr": {"lqr": dict(LQR)},
        "lqg": {"lqr": dict(LQR), "kalman": dict(KALMAN)},
    }
    return _as_scheme(scheme, **tables.get(scheme, {}))


CHOICE_CONTEXT = {
    ("tuning", "structure", "baseline"): _with("skyhook"),
    ("tuning", "structure", "fixed_order"): _as_scheme("fixed_order"),
    ("sweep", "kind", "grid"): _grid,
    **{("tuning", "scheme", s): _with(s) for s in ("skyhook", "skyhook_semi", "lqr", "lqg", "fixed_order")},
}


@pytest.mark.parametrize("verb, t", _cases())
def test_every_choice_list_is_enforced_and_each_choice_accepted(verb, t, tmp_path):
    for k in t.keys:
        if k.values is None:
            continue
        d, tab, parse = _place(t, verb, tmp_path)
        tab[k.name] = "zz_not_a_choice"
        with pytest.raises(ValueError, match=re.escape(k.name)) as e:
            parse(d)
        msg = str(e.value)
        missing = [v for v in k.values if not re.search(rf"\b{re.escape(v)}\b", msg)]
        assert not missing, (t.title, k.name, missing, msg)
        if t.tag and k.name == t.tag[0]:
            continue  # another tag value needs that kind's keys
        for v in k.values:
            d, tab, parse = _place(t, verb, tmp_path)
            tab[k.name] = v
            CHOICE_CONTEXT.get((t.title, k.name, v), lambda d: None)(d)
            parse(d)  # every choice is accepted (with the settings it needs, CHOICE_CONTEXT)


# Where each parser keeps what a default set: (verb, table title) -> {key: getter(parsed config)}
def _attrs(prefix: str, names) -> dict:
    return {k: attrgetter(prefix + k) for k in names}


def _floats(prefix: str, names) -> dict:
    return {k: (lambda g: lambda c: float(g(c)))(attrgetter(prefix + k)) for k in names}


def _spread(wc) -> float:
    """The relative spread of the two controller roots poles.wc (1 -+ spread)."""
    a, b = (float(x) for x in wc)
    return round((b - a) / (b + a), 12)


GETTERS = {
    ("simulate", "simulation"): _attrs("", ("save_dt", "m")),
    ("tune", "tuning"): _attrs("", ("T", "dt", "m", "validate_every", "checkpoint_every", "gradient", "road_interp")),
    ("tune", "optimizer"): _attrs(
        "optimizer.", ("name", "learning_rate", "schedule", "decay_rate", "warmup_steps", "clip_norm")
    ),
    ("tune", "objective"): _attrs("objective.limits.", ("t_start", "rattle_space", "force_limit"))
    | _attrs(
        "objective.",
        (
            "penalty_force",
            "penalty_rattle",
            "penalty_lift_off",
            "stability_margin",
            "stability_weight",
            "stability_measure",
            "stability_eps",
            "divergence_penalty",
            "power_scale",
        ),
    ),
    ("tune", "validation"): {"size": attrgetter("validation_size")},
    ("tune", "scenarios.roads[] (kind = 'bump')"): {"start": lambda c: c.scenarios.roads[0].start},
    ("tune", "fixed_order"): _attrs("poles.", ("n_real", "n_pair")) | {"measures": lambda c: list(c.poles.measures)},
    ("tune", "digital"): _attrs("digital.", ("method", "delay"))
    | _floats(
        "digital.",
        ("noise_rms_zs", "noise_rms_zu", "noise_rms_travel", "noise_rms_acc", "quant_step", "bias_zs", "bias_zu"),
    ),
    ("simulate", "extended"): _floats("extended.", ("kappa", "w_xi", "lam_s", "w_lo", "lam_u", "w_hi"))
    | _attrs("extended.", ("lowpass", "reference"))
    | {"spread": lambda c: _spread(c.extended.wc)},
    ("tune", "extended"): _floats("poles.", ("kappa", "w_xi", "lam_s", "w_lo", "lam_u", "w_hi"))
    | _attrs("poles.", ("lowpass", "reference"))
    | {"spread": lambda c: _spread(c.poles.wc)},
    ("simulate", "skyhook"): {"c_ground": lambda c: float(c.baselines["skyhook"].c_ground)},
    ("tune", "skyhook"): {"c_ground": lambda c: float(c.poles.c_ground)},
    ("simulate", "kalman"): {"w_force": lambda c: float(c.baselines["lqg"].noise.w_force)},
    ("tune", "kalman"): {"w_force": lambda c: float(c.poles.noise.w_force)},
    ("sweep", "digital"): _attrs("digital.", ("method", "delay"))
    | _floats(
        "digital.",
        ("noise_rms_zs", "noise_rms_zu", "noise_rms_travel", "noise_rms_acc", "quant_step", "bias_zs", "bias_zu"),
    ),
    ("sweep", "sweep"): _attrs(
        "", ("chunk_size", "T", "dt", "m", "flat_mass", "t_start", "rattle_space", "force_limit", "road_interp")
    ),
    ("sweep", "roads[] (kind = 'paper')"): {"name": lambda c: c.roads[0].name},
    ("sweep", "roads[] (kind = 'iso8608')"): {"seed": lambda c: c.roads[0].seed},
    ("sweep", "designs"): {"passive": lambda c: any(x.scheme == "passive" for x in c.designs)},
}
# Defaults applied by a function the parser passes the table to: the function's signature says them.
SIGNATURES = {
    ("simulate", "road (kind = 'paper')"): roads_mod.paper,
    ("simulate", "road (kind = 'sine')"): roads_mod.sine,
    ("simulate", "road (kind = 'iso8608')"): roads_mod.iso8608,
}
NOT_CHECKED = {
    # sweep.n: montecarlo's sample count; the base config gives n (grid sweeps refuse it)
    ("sweep", "sweep", "n"),
}


@pytest.mark.parametrize("verb, t", _cases())
def test_every_default_is_the_one_the_parser_applies(verb, t, tmp_path):
    for k in t.keys:
        if not k.has_default or (verb, t.title, k.name) in NOT_CHECKED:
            continue
        if (verb, t.title) in SIGNATURES:
            sig = inspect.signature(SIGNATURES[(verb, t.title)]).parameters
            assert sig[k.name].default == k.default, (t.title, k.name)
            continue
        getters = GETTERS.get((verb, t.title), {})
        assert k.name in getters, f"{t.title}.{k.name}: add a getter to GETTERS (or a NOT_CHECKED reason)"
        d, tab, parse = _place(t, verb, tmp_path)
        tab.pop(k.name, None)
        got = getters[k.name](parse(d))
        assert got == k.default, (t.title, k.name, got, k.default)


def test_generated_reference_and_json_schemas_are_current():
    assert S.main(["--root", str(ROOT), "--check"]) == 0, "run: python experiments/config_reference.py"


def _check_against(schema: dict, value, where: str) -> None:
    """A minimal JSON-Schema check of the features json_schema emits (object keys, required, enum,
    numeric bounds, oneOf by const tag)."""
    if "oneOf" in schema:
        tags = [
            s
            for s in schema["oneOf"]
            if all(
                value.get(k) == p["const"] for k, p in s["properties"].items() if isinstance(p, dict) and "const" in p
            )
        ]
        assert len(tags) == 1, (where, value)
        return _check_against(tags[0], value, where)
    t = schema.get("type")
    if t == "object":
        assert isinstance(value, dict), where
        props = schema.get("properties")
        if props is not None and schema.get("additionalProperties") is False:
            extra = set(value) - set(props)
            assert not extra, (where, extra)
        for r in schema.get("required", []):
            assert r in value, (where, r)
        for k, v in value.items():
            if props and k in props:
                _check_against(props[k], v, f"{where}.{k}")
    elif t == "array":
        assert isinstance(value, list), where
        if "items" in schema:
            for i, v in enumerate(value):
                _check_against(schema["items"], v, f"{where}[{i}]")
    if "enum" in schema:
        assert value in schema["enum"], (where, value)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema:
            assert value >= schema["minimum"], where
        if "exclusiveMinimum" in schema:
            assert value > schema["exclusiveMinimum"], where


@pytest.mark.parametrize(
    "verb, path",
    [
        ("simulate", "configs/paper.toml"),
        ("tune", "configs/tune.toml"),
        ("tune", "configs/tune_robust.toml"),
        ("tune", "configs/tune_fixed_order.toml"),
        ("sweep", "configs/mc_sprung_mass.toml"),
        ("sweep", "configs/mc_buildable.toml"),
    ],
)
def test_shipped_configs_satisfy_the_json_schema(verb, path):
    data = tomllib.loads((ROOT / path).read_text())
    sch = json.loads((ROOT / "docs" / "schema" / f"{verb}.schema.json").read_text())
    _check_against(sch, data, "config")


def test_json_schema_rejects_what_the_validator_rejects():
    sch = S.json_schema("tune")
    bad = _tune_base()
    bad["tuning"]["stepz"] = 3
    with pytest.raises(AssertionError):
        _check_against(sch, bad, "config")
    with pytest.raises(ValueError, match=r"tuning\.stepz: unknown key"):
        parse_tune_config(bad)
    assert isinstance(q.__version__, str)


def test_normal_is_refused_for_car_fields():
    """The schema's note on dist = "normal": its support reaches below 0, which no car field allows."""
    d = _tune_base()
    d["scenarios"]["perturb"] = {"ms": dict(DISTS["normal"])}
    with pytest.raises(ValueError, match=r"scenarios\.perturb\.ms: the distribution reaches -inf"):
        parse_tune_config(d)
    assert "truncnormal" in S.table("scenarios.perturb.<field>", tag="normal").doc


@pytest.mark.parametrize("verb, t", _cases())
def test_every_closed_range_end_is_accepted(verb, t, tmp_path):
    """A closed end of a range ([0, inf): 0 allowed) is not refused for that key."""
    for k in t.keys:
        if k.type not in ("number", "integer", "number or list"):
            continue
        ends = [(k.low, k.low_open), (k.high, k.high_open)]
        for v, is_open in ends:
            if v is None or is_open:
                continue
            d, tab, parse = _place(t, verb, tmp_path)
            if t.path == "digital" and k.name in ("rate_hz", "Ts"):
                tab.pop("rate_hz", None)
            tab[k.name] = int(v) if k.type == "integer" else float(v)
            CLOSED_END_CONTEXT.get((t.title, k.name), lambda d: None)(d)
            try:
                parse(d)
            except ValueError as err:
                if verb == "tune" and str(err).startswith("tuning.free:"):
                    continue  # a tuned parameter must start inside its range (tuning.free's rule)
                assert not re.search(rf"\b{re.escape(k.name)} = ", str(err)), (t.title, k.name, v, str(err))


# A closed range end valid only with another setting: that setting (none needed today).
CLOSED_END_CONTEXT: dict = {}


def test_each_verbs_top_level_tables_are_its_tables():
    """The top level of each verb lists exactly the tables the schema defines for that verb."""
    for verb in S.VERBS:
        top = {k.name for k in S.table("config", verb).keys}
        tables = {t.path.removesuffix("[]") for t in S.TABLES if verb in t.verbs and t.path != "config"}
        tables = {p for p in tables if "." not in p}
        assert top - {"meta"} == tables, (verb, sorted(top ^ tables))


def test_scheme_lists_follow_the_registered_families():
    from qcar_jax.baselines import BASELINES
    from qcar_jax.closed_loop import check_scheme

    assert S.choices("tuning", "scheme") == ("model", "lumped") + tuple(BASELINES) + ("fixed_order",)
    for s in S.SCHEMES:
        check_scheme(s)
    d = copy.deepcopy(PAPER_CONFIG)
    d["simulation"]["schemes"] = ["fixed_order"]
    with pytest.raises(ValueError, match=r"simulation\.schemes: 'fixed_order' cannot be configured here"):
        parse_config(d)
