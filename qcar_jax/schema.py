"""The configuration schema: every TOML table and key of the ``simulate``, ``tune`` and ``sweep`` configs.

One definition per key (type, required or default, allowed range or values, unit, meaning),
from which

* the validators take their key sets, defaults and choices (``config``, ``tune``,
  ``sweep``, ``scenarios``: :func:`keys`, :func:`default`, :func:`choices`);
* :func:`reference_markdown` writes the configuration reference, ``docs/config_reference.md``;
* :func:`json_schema` writes a JSON Schema of each verb's config for editors
  (``docs/schema/<verb>.schema.json``; TOML editors such as Taplo / Even Better TOML read
  them via a ``#:schema`` comment on the first line of the file);

and ``tests/test_schema.py`` holds the validators to it: for every table it reaches, an unknown
key is refused with exactly the allowed keys of the schema, every required key is required,
every range side and every choice list is enforced with an error naming the key, every default
is the one the parser applies, and the generated files are current. So the reference and the
errors cannot disagree without a test failing.

    python experiments/config_reference.py          # rewrite docs/config_reference.md, docs/schema/*.json
    python experiments/config_reference.py --check  # exit 1 if they are stale
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

from .extended import W_MAX
from .gains import M_MAX

__all__ = [
    "Key",
    "Table",
    "TABLES",
    "VERBS",
    "keys",
    "default",
    "choices",
    "table",
    "reference_markdown",
    "json_schema",
]

VERBS = ("simulate", "tune", "sweep")
_NO_DEFAULT = object()


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of a table.

    ``type``: number | integer | string | bool | list | table | number or list (the TOML types it takes).
    ``default``: applied when the key is absent (``_NO_DEFAULT``: none; see ``doc``).
    ``low`` / ``high`` (with ``low_open`` / ``high_open``): the allowed range the validator checks.
    ``values``: the allowed strings (``any_case``: in upper or lower case)."""

    name: str
    type: str
    doc: str
    required: bool = False
    default: Any = _NO_DEFAULT
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    values: tuple[str, ...] | None = None
    unit: str = ""
    any_case: bool = False  # the values are accepted in either case

    @property
    def has_default(self) -> bool:
        return self.default is not _NO_DEFAULT

    def allowed(self) -> str:
        """The allowed values in words (the reference's column)."""
        if self.values is not None:
            return "one of " + ", ".join(f"`{v}`" for v in self.values)
        if self.low is None and self.high is None:
            return ""
        lo = "-inf" if self.low is None else f"{self.low:g}"
        hi = "inf" if self.high is None else f"{self.high:g}"
        left = "(" if self.low is None or self.low_open else "["
        right = ")" if self.high is None or self.high_open else "]"
        if self.type == "integer":
            if self.high is None:
                return f"integer >= {lo}"
            return f"integer in [{lo}, {hi}]"
        return f"{left}{lo}, {hi}{right}" + (f" {self.unit}" if self.unit else "")


@dataclasses.dataclass(frozen=True)
class Table:
    """A TOML table (or one kind of a table tagged by ``kind`` / ``dist``)."""

    path: str  # as errors name it: "tuning", "road", "scenarios.roads[]", "sweep.perturb.<field>"
    verbs: tuple[str, ...]
    doc: str
    keys: tuple[Key, ...]
    tag: tuple[str, str] | None = None  # ("kind", "iso8608"): the keys when that tag has that value
    free_keys: str = ""  # the table's keys are names (a parameter, a cost): what they name

    def key(self, name: str) -> Key:
        for k in self.keys:
            if k.name == name:
                return k
        raise KeyError(f"{self.title}: no key {name!r}")

    @property
    def title(self) -> str:
        return self.path + (f" ({self.tag[0]} = {self.tag[1]!r})" if self.tag else "")

    def required(self) -> set[str]:
        return {k.name for k in self.keys if k.required}

    def optional(self) -> set[str]:
        return {k.name for k in self.keys if not k.required}


def _k(name: str, type_: str, doc: str, **kw: Any) -> Key:
    return Key(name, type_, doc, **kw)


def _rate(name: str, doc: str, **kw: Any) -> Key:
    """An extended-structure frequency: a number in (0, W_MAX] rad/s."""
    return Key(name, "number", doc, low=0.0, high=W_MAX, low_open=True, unit="rad/s", **kw)


def _req(name: str, type_: str, doc: str, **kw: Any) -> Key:
    return Key(name, type_, doc, required=True, **kw)


_CAR_KEYS = (
    ("ms", "sprung (body) mass", "kg"),
    ("mu", "unsprung (wheel) mass", "kg"),
    ("ks", "linear suspension stiffness", "N/m"),
    ("cs", "suspension damping", "N s/m"),
    ("kt", "tyre stiffness", "N/m"),
    ("kns", "cubic suspension stiffness (F = ks d + kns d^3)", "N/m^3"),
    ("cns", "quadratic damping coefficient (F = cs d' + cns d' |d'|)", "N s^2/m^2"),
)
_POLE_KEYS = (
    ("wc", "controller natural frequency (the chapter's characteristic polynomial)", "rad/s"),
    ("zc", "controller damping ratio", ""),
    ("wo", "observer natural frequency (the GPI observer's repeated factors)", "rad/s"),
    ("zo", "observer damping ratio", ""),
    ("po", "observer real pole", "rad/s"),
)
SCHEMES = ("model", "lumped", "passive", "skyhook", "skyhook_semi", "lqr", "lqg")
INTERP = ("linear", "bspline")
_CLASSES = ("A", "B", "C", "D", "E", "F", "G", "H")


def _car(path: str, verbs: tuple[str, ...], required: bool, doc: str) -> Table:
    return Table(
        path,
        verbs,
        doc,
        tuple(
            Key(n, "number", f"{d} [{u}]", required=required, low=0.0, low_open=True, unit=u)
            if n in ("ms", "mu", "ks", "kt")
            else Key(n, "number", f"{d} [{u}]", required=required, low=0.0, unit=u)
            for n, d, u in _CAR_KEYS
        ),
    )


_ALL = ("simulate", "tune", "sweep")
_SIM_TUNE = ("simulate", "tune")
_DIGITAL = Table(
    "digital",
    ("tune", "sweep"),
    "Optional: run the sampled-data (digital) loop instead of the continuous one: the controller's "
    "realisation discretised at the sample period, with the sensors and actuator below "
    "(`qcar_jax.Digital`). Give exactly one of `rate_hz` and `Ts`; the period must divide "
    "`tuning.dt` / `sweep.dt` (the plant's step), so at the default dt = 1 ms the rate is 1 kHz or a "
    "multiple of it (500 Hz is refused).",
    (
        _k("rate_hz", "number", "sample rate [Hz] (or give Ts)", low=0.0, low_open=True, unit="Hz"),
        _k("Ts", "number", "sample period [s] (or give rate_hz)", low=0.0, low_open=True, unit="s"),
        _k("method", "string", "discretisation of the controller", default="zoh", values=("zoh", "euler", "tustin")),
        _k("delay", "bool", "one-sample computation delay (the command computed at t_k acts at t_k+1)", default=False),
        _k("noise_rms_zs", "number", "RMS white noise on the zs sensor [m]", default=0.0, low=0.0, unit="m"),
        _k("noise_rms_zu", "number", "RMS white noise on the zu sensor [m]", default=0.0, low=0.0, unit="m"),
        _k(
            "noise_rms_travel", "number", "RMS noise on a deflection sensor zs - zu [m]", default=0.0, low=0.0, unit="m"
        ),
        _k("noise_rms_acc", "number", "RMS noise on a body accelerometer [m/s^2]", default=0.0, low=0.0, unit="m/s^2"),
        _k("quant_step", "number", "ADC step of the position channels [m] (0: off)", default=0.0, low=0.0, unit="m"),
        _k("umax", "number", "actuator force limit [N] (absent: no limit)", low=0.0, low_open=True, unit="N"),
        _k(
            "actuator_hz",
            "number",
            "first-order actuator bandwidth [Hz] (absent: ideal)",
            low=0.0,
            low_open=True,
            unit="Hz",
        ),
        _k("bias_zs", "number", "constant bias of the zs sensor [m]", default=0.0, unit="m"),
        _k("bias_zu", "number", "constant bias of the zu sensor [m]", default=0.0, unit="m"),
        _k("seed", "integer", "seed of the measurement noise (required when a noise RMS > 0)", low=0),
    ),
)
_EXTENDED = Table(
    "extended",
    _SIM_TUNE,
    "Optional: the extended structure (`qcar_jax.Extended`, docs/beyond.md) started from `[poles]`; "
    "with it, the schemes model and lumped run the extended controller (tune: with "
    '`tuning.structure = "extended"`).',
    (
        _k(
            "wc",
            "list",
            "2 natural frequencies of the controller, each in (0, 1e5] rad/s (default: poles.wc spread by `spread`)",
        ),
        _k("zc", "list", "2 damping ratios of the controller, each in (0, 100] (default: poles.zc)"),
        _k(
            "wo",
            "list",
            "m natural frequencies of the observer (m: simulation.m / tuning.m), each in (0, 1e5] rad/s "
            "(default: poles.wo spread by `spread`)",
        ),
        _k("zo", "list", "m damping ratios of the observer, each in (0, 100] (default: poles.zo)"),
        _rate("po", "the observer's real pole [rad/s] (default: poles.po)"),
        _k(
            "kappa",
            "number",
            "disturbance cancellation gain (1: the chapter's full cancellation)",
            default=1.0,
            low=0.0,
            high=2.0,
        ),
        _k("lowpass", "bool", "low-pass the cancelled disturbance estimate", default=False),
        _rate("w_xi", "bandwidth of that low-pass [rad/s]", default=100.0),
        _k("reference", "bool", "track a reference that lets the body ride over the road", default=False),
        _k("lam_s", "number", "reference weight on the body", default=0.0, low=-2.0, high=2.0),
        _rate("w_lo", "reference low corner [rad/s]", default=6.0),
        _k("lam_u", "number", "reference weight on the wheel", default=0.0, low=-2.0, high=2.0),
        _rate("w_hi", "reference high corner [rad/s]", default=300.0),
        _k(
            "spread",
            "number",
            "relative spread of the roots not given (repeated roots cannot be split by a gradient)",
            default=0.1,
            low=0.0,
            high=0.5,
            high_open=True,
        ),
    ),
)
_SKYHOOK = Table(
    "skyhook",
    _SIM_TUNE,
    "The skyhook baselines (schemes skyhook, skyhook_semi): u = -c_sky zs' (+ c_ground zu').",
    (
        _req("c_sky", "number", "skyhook damping [N s/m]", low=0.0, unit="N s/m"),
        _k("c_ground", "number", "groundhook damping [N s/m]", default=0.0, low=0.0, unit="N s/m"),
    ),
)
_LQR = Table(
    "lqr",
    _SIM_TUNE,
    "The LQR / LQG baselines' weights (`qcar_jax.LQRWeights`) of J = E[q_acc (zs''/g)^2 + q_tyre (dynamic "
    "tyre load / static wheel load)^2 + q_travel (travel / 0.1 m)^2 + r_force (u / 1 kN)^2].",
    (
        _req("q_acc", "number", "weight of the body acceleration", low=0.0),
        _req("q_tyre", "number", "weight of the dynamic tyre load", low=0.0),
        _req("q_travel", "number", "weight of the suspension travel", low=0.0),
        _req("r_force", "number", "weight of the force (0 only with q_acc > 0)", low=0.0),
    ),
)
_KALMAN = Table(
    "kalman",
    _SIM_TUNE,
    "The LQG baseline's Kalman filter (`qcar_jax.KalmanNoise`), from zs and zu.",
    (
        _req("w_road", "number", "road velocity intensity [m^2/s]", low=0.0, low_open=True),
        _req("v_zs", "number", "zs measurement noise intensity [m^2 s]", low=0.0, low_open=True),
        _req("v_zu", "number", "zu measurement noise intensity [m^2 s]", low=0.0, low_open=True),
        _k("w_force", "number", "force disturbance intensity [N^2 s]", default=0.0, low=0.0),
    ),
)
_FIXED_ORDER = Table(
    "fixed_order",
    ("tune",),
    'The start of `tuning.scheme = "fixed_order"`: a `qcar_jax.controllers.FixedOrder`, a general '
    "fixed-order output-feedback controller in modal form (n = n_real + 2 n_pair states).",
    (
        _k("n_real", "integer", "real modes (n_real + n_pair >= 1)", default=1, low=0),
        _k("n_pair", "integer", "complex pairs", default=1, low=0),
        _k(
            "rate",
            "number or list",
            "real poles' rates [rad/s]: one for all or one per mode",
            low=0.0,
            low_open=True,
            unit="rad/s",
        ),
        _k(
            "wn",
            "number or list",
            "pairs' natural frequencies [rad/s]: one for all or one per pair",
            low=0.0,
            low_open=True,
            unit="rad/s",
        ),
        _k(
            "zeta",
            "number or list",
            "pairs' damping ratios: one for all or one per pair",
            low=0.0,
            high=1.0,
            low_open=True,
            high_open=True,
        ),
        _k("B", "list", "n x p input gains in reference units (default 0: the passive car)"),
        _k("D", "list", "p feed-through gains in reference units (default 0)"),
        _k("measures", "list", "the measured signals (e.g. zs, zu, travel, zs_ddot)", default=["zs", "zu"]),
    ),
)
_SCENARIO_ROADS = (
    Table(
        "scenarios.roads[]",
        ("tune",),
        "The chapter's road profile.",
        (_req("kind", "string", "road kind", values=("paper", "iso8608", "bump")),),
        tag=("kind", "paper"),
    ),
    Table(
        "scenarios.roads[]",
        ("tune",),
        "Random ISO 8608 roads, class and speed drawn uniformly from the lists, phases from the seed.",
        (
            _req("kind", "string", "road kind", values=("paper", "iso8608", "bump")),
            _req("classes", "list", "road classes, each one of A-H"),
            _req("speeds", "list", "speeds [m/s], each > 0"),
        ),
        tag=("kind", "iso8608"),
    ),
    Table(
        "scenarios.roads[]",
        ("tune",),
        "A half-cosine bump (a negative height: a pothole), height and length drawn from the lists.",
        (
            _req("kind", "string", "road kind", values=("paper", "iso8608", "bump")),
            _req("heights", "list", "heights [m], each 0 < |h| <= 0.5"),
            _req("lengths", "list", "durations [s], each > 0"),
            _k("start", "number", "start time [s]", default=1.0, low=0.0, unit="s"),
        ),
        tag=("kind", "bump"),
    ),
)
_DISTS = (
    ("fixed", (("value", "the value"),)),
    ("uniform", (("low", "lower end"), ("high", "upper end (> low)"))),
    ("normal", (("mean", "mean"), ("std", "standard deviation (> 0)"))),
    ("lognormal", (("median", "median (> 0)"), ("sigma", "standard deviation of the log (> 0)"))),
    (
        "truncnormal",
        (("mean", "mean"), ("std", "standard deviation (> 0)"), ("low", "lower end"), ("high", "upper end (> low)")),
    ),
)
_DIST_TABLES = tuple(
    Table(
        "scenarios.perturb.<field>",
        ("tune", "sweep"),
        f"A {name} distribution of one perturbed field (`scenarios.perturb`, `validation.perturb`, "
        "`sweep.perturb`). tune: a car field (`ms`, the plant; the controller keeps the nominal value); "
        "sweep: a car field, `car.<field>`, `nominal.<field>` or `poles.<pole>`."
        + (
            " Its support reaches below 0, which no car field or pole allows: use truncnormal or lognormal."
            if name == "normal"
            else ""
        ),
        (_req("dist", "string", "distribution", values=tuple(d for d, _ in _DISTS)),)
        + tuple(_req(p, "number", doc) for p, doc in params),
        tag=("dist", name),
    )
    for name, params in _DISTS
)
_TUNE_TOP = (
    _req("car", "table", "the plant"),
    _req("tuning", "table", "what is tuned and how long"),
    _req("objective", "table", "the cost"),
    _req("scenarios", "table", "the roads and perturbations of the training batches"),
    _k("nominal", "table", "what the controller assumes"),
    _k("meta", "table", "free-form notes (kept in the run's config.json)"),
    _k("optimizer", "table", "the optax optimizer"),
    _k("validation", "table", "the held-out validation set"),
    _k("digital", "table", "tune the sampled-data loop"),
    _k("poles", "table", "the initial poles (schemes model, lumped)"),
    _k("extended", "table", "the extended structure's start"),
    _k("fixed_order", "table", "the FixedOrder start (scheme fixed_order)"),
    _k("skyhook", "table", "a skyhook baseline's start"),
    _k("lqr", "table", "an LQR / LQG baseline's start"),
    _k("kalman", "table", "the LQG's Kalman filter"),
)

TABLES: tuple[Table, ...] = (
    # --- simulate -------------------------------------------------------------------------
    Table(
        "config",
        ("simulate",),
        "The top level of a `qcar-jax simulate` config (configs/paper.toml).",
        (
            _req("car", "table", "the plant"),
            _req("poles", "table", "the chapter's five poles"),
            _req("road", "table", "the road"),
            _req("simulation", "table", "schemes and time grid"),
            _k("nominal", "table", "what the controller assumes"),
            _k("meta", "table", "free-form notes"),
            _k("skyhook", "table", "skyhook baselines' parameters"),
            _k("lqr", "table", "LQR / LQG weights"),
            _k("kalman", "table", "the LQG's Kalman filter"),
            _k("extended", "table", "run the extended structure"),
        ),
    ),
    _car(
        "car",
        _ALL,
        True,
        "The plant: Table 1 of the chapter is ms 216.75, mu 28.85, ks 21700, cs 1200, kt 184000, kns 2170, cns 120.",
    ),
    _car(
        "nominal",
        _ALL,
        False,
        "Optional: what the controller and observer assume, any subset of the car's "
        "fields (the rest copied from [car]).",
    ),
    Table(
        "poles",
        _SIM_TUNE,
        "The chapter's five poles (simulate; tune: the start of the schemes model and lumped).",
        tuple(
            _req(n, "number", f"{d}" + (f" [{u}]" if u else ""), low=0.0, low_open=True, unit=u)
            for n, d, u in _POLE_KEYS
        ),
    ),
    Table(
        "road",
        ("simulate",),
        "The chapter's road: a 0.1 m bump (3.5-6.5 s) and dip (8.5-11.5 s).",
        (
            _req("kind", "string", "road kind", values=("paper", "sine", "bump", "iso8608", "samples")),
            _k("scale", "number", "height scale", default=1.0),
        ),
        tag=("kind", "paper"),
    ),
    Table(
        "road",
        ("simulate",),
        "A sine road zr = amplitude sin(2 pi frequency t + phase).",
        (
            _req("kind", "string", "road kind", values=("paper", "sine", "bump", "iso8608", "samples")),
            _req("amplitude", "number", "amplitude [m]", unit="m"),
            _req("frequency", "number", "frequency [Hz]", low=0.0, low_open=True, unit="Hz"),
            _k("phase", "number", "phase [rad]", default=0.0, unit="rad"),
        ),
        tag=("kind", "sine"),
    ),
    Table(
        "road",
        ("simulate",),
        "A half-cosine bump (a negative height: a pothole).",
        (
            _req("kind", "string", "road kind", values=("paper", "sine", "bump", "iso8608", "samples")),
            _req("height", "number", "height [m]", unit="m"),
            _req("start", "number", "start [s]", low=0.0, unit="s"),
            _req("length", "number", "duration [s]", low=0.0, low_open=True, unit="s"),
        ),
        tag=("kind", "bump"),
    ),
    Table(
        "road",
        ("simulate",),
        "A random ISO 8608 road (harmonic superposition, phases from the seed), faded in.",
        (
            _req("kind", "string", "road kind", values=("paper", "sine", "bump", "iso8608", "samples")),
            _req("road_class", "string", "road class (either case)", values=_CLASSES, any_case=True),
            _req("speed", "number", "speed [m/s]", low=0.0, low_open=True, unit="m/s"),
            _req("seed", "integer", "seed of the phases", low=0),
            _k("dt", "number", "sample period [s]", default=1e-3, low=0.0, low_open=True, unit="s"),
            _k("waviness", "number", "PSD exponent", default=2.0, low=0.0, low_open=True),
            _k(
                "n_min",
                "number",
                "lowest spatial frequency [cycles/m]",
                default=0.011,
                low=0.0,
                low_open=True,
                unit="cycles/m",
            ),
            _k(
                "n_max",
                "number",
                "highest spatial frequency [cycles/m] (> n_min)",
                default=2.83,
                low=0.0,
                low_open=True,
                unit="cycles/m",
            ),
            _k("fade_in", "number", "sin^2 fade-in [s]", default=0.5, low=0.0, unit="s"),
            _k(
                "interp",
                "string",
                "how samples are joined (linear biases fast designs' 1-ms costs low)",
                default="bspline",
                values=INTERP,
            ),
        ),
        tag=("kind", "iso8608"),
    ),
    Table(
        "road",
        ("simulate",),
        "A road from a CSV file of two columns t [s], zr [m] (relative to the config's folder).",
        (
            _req("kind", "string", "road kind", values=("paper", "sine", "bump", "iso8608", "samples")),
            _req("file", "string", "the CSV file"),
            _k(
                "interp",
                "string",
                "how samples are joined (bspline needs uniform t; default: bspline if uniform, else linear)",
                values=INTERP,
            ),
        ),
        tag=("kind", "samples"),
    ),
    Table(
        "simulation",
        ("simulate",),
        "What to run and on which grid.",
        (
            _req("schemes", "list", "schemes to run, each one of " + ", ".join(SCHEMES)),
            _req("T", "number", "duration [s]", low=0.0, low_open=True, unit="s"),
            _k(
                "save_dt",
                "number",
                "output sample period [s] (at most T, T a whole multiple of it)",
                default=1e-3,
                low=0.0,
                low_open=True,
                unit="s",
            ),
            _k(
                "dt",
                "number",
                "integrator step [s], at most save_dt and dividing it (default: save_dt)",
                low=0.0,
                low_open=True,
                unit="s",
            ),
            _k("m", "integer", "order of the GPI observer's disturbance model", default=4, low=2, high=M_MAX),
        ),
    ),
    _SKYHOOK,
    _LQR,
    _KALMAN,
    _EXTENDED,
    # --- tune -----------------------------------------------------------------------------
    Table("config", ("tune",), "The top level of a `qcar-jax tune` config (configs/tune.toml).", _TUNE_TOP),
    Table(
        "tuning",
        ("tune",),
        "What is tuned, on which grid and for how long.",
        (
            _req(
                "scheme",
                "string",
                "the controller family",
                values=("model", "lumped", "skyhook", "skyhook_semi", "lqr", "lqg", "fixed_order"),
            ),
            _req("steps", "integer", "optimizer steps", low=0),
            _req("batch_size", "integer", "scenarios per step", low=1),
            _req("seed", "integer", "seed of the training batches", low=0),
            _k(
                "structure",
                "string",
                "poles / extended (schemes model, lumped), baseline, fixed_order (default: the scheme's own)",
                values=("poles", "extended", "baseline", "fixed_order"),
            ),
            _k("T", "number", "rollout duration [s]", default=10.0, low=0.0, low_open=True, unit="s"),
            _k(
                "dt",
                "number",
                "integrator step [s] (T a whole multiple)",
                default=1e-3,
                low=0.0,
                low_open=True,
                unit="s",
            ),
            _k("m", "integer", "GPI observer order", default=4, low=2, high=M_MAX),
            _k(
                "free",
                "list",
                "the parameters tuned (default: all but noise.*); a positive parameter is tuned in log space and "
                "must start > 0, a bounded one strictly inside its range",
            ),
            _k("validate_every", "integer", "steps between validations", default=10, low=1),
            _k("checkpoint_every", "integer", "steps between checkpoints", default=10, low=1),
            _k(
                "gradient", "string", "automatic differentiation mode", default="reverse", values=("reverse", "forward")
            ),
            _k("road_interp", "string", "how road samples are joined", default="bspline", values=INTERP),
            _k("bounds", "table", "`name = [low, high]` box of tuned parameters (table tuning.bounds)"),
        ),
    ),
    Table(
        "tuning.bounds",
        ("tune",),
        "`name = [low, high]`: a box for a tuned parameter (log-space parameters: 0 < low < high; the "
        "initial value inside).",
        (),
        free_keys="a parameter name of the structure (wc, zo, wo1, B1_2, ...)",
    ),
    Table(
        "optimizer",
        ("tune",),
        "The optax optimizer.",
        (
            _k(
                "name",
                "string",
                "optax optimizer",
                default="adam",
                values=("adam", "adamw", "sgd", "rmsprop", "adabelief"),
            ),
            _k("learning_rate", "number", "peak learning rate", default=0.05, low=0.0, low_open=True),
            _k(
                "schedule",
                "string",
                "learning-rate schedule",
                default="constant",
                values=("constant", "cosine", "exponential"),
            ),
            _k(
                "decay_rate",
                "number",
                "exponential schedule's decay over the run",
                default=0.1,
                low=0.0,
                high=1.0,
                low_open=True,
            ),
            _k("warmup_steps", "integer", "linear warm-up steps", default=0, low=0),
            _k("clip_norm", "number", "global-norm gradient clipping (0: off)", default=1.0, low=0.0),
        ),
    ),
    Table(
        "objective",
        ("tune",),
        "J = sum of weight x cost / passive cost + penalties, averaged over the batch.",
        (
            _req("weights", "table", "`cost = weight` (weights >= 0, one > 0): wk_rms_acc, rms_tyre, ..."),
            _k("t_start", "number", "costs from this time on [s] (below tuning.T)", default=0.0, low=0.0, unit="s"),
            _k("rattle_space", "number", "travel limit [m]", default=0.08, low=0.0, low_open=True, unit="m"),
            _k("force_limit", "number", "force limit [N]", default=3000.0, low=0.0, low_open=True, unit="N"),
            _k("penalty_force", "number", "weight of the force-limit penalty", default=100.0, low=0.0),
            _k("penalty_rattle", "number", "weight of the rattle-space penalty", default=100.0, low=0.0),
            _k("penalty_lift_off", "number", "weight of the wheel lift-off penalty", default=100.0, low=0.0),
            _k(
                "stability_margin",
                "number",
                "required decay rate of the linearised loop [1/s]",
                default=1.0,
                low=0.0,
                low_open=True,
                unit="1/s",
            ),
            _k("stability_weight", "number", "weight of the stability penalty", default=1.0, low=0.0),
            _k(
                "stability_measure",
                "string",
                "the penalty's measure",
                default="abscissa",
                values=("abscissa", "smoothed"),
            ),
            _k(
                "stability_eps",
                "number",
                "smoothing of the smoothed measure [1/s]",
                default=1e-6,
                low=0.0,
                low_open=True,
                unit="1/s",
            ),
            _k("divergence_penalty", "number", "added for a rollout that diverged", default=100.0, low=0.0),
            _k(
                "power_scale", "number", "normaliser of rms_power [W]", default=1000.0, low=0.0, low_open=True, unit="W"
            ),
        ),
    ),
    Table(
        "objective.weights",
        ("tune",),
        "`cost = weight`: the costs the objective weighs, each a ratio to the passive car on the same road.",
        (),
        free_keys="a weightable cost (wk_rms_acc, rms_tyre, rms_travel, ...)",
    ),
    Table(
        "scenarios",
        ("tune",),
        "The training scenarios: each batch draws roads (equal shares of the options) and perturbations.",
        (
            _req("roads", "list", "road options, tables of scenarios.roads[]"),
            _k("perturb", "table", "`field = {dist = ...}`: perturbed car fields (the plant's)"),
        ),
    ),
    *_SCENARIO_ROADS,
    Table(
        "validation",
        ("tune",),
        "The validation set: the scenarios' roads and perturbations unless given, a fixed draw.",
        (
            _k("size", "integer", "scenarios", default=32, low=1),
            _k("seed", "integer", "seed of the draw (default: tuning.seed + 1000003)", low=0),
            _k("roads", "list", "road options (default: scenarios.roads)"),
            _k("perturb", "table", "perturbations (default: scenarios.perturb)"),
        ),
    ),
    _FIXED_ORDER,
    _DIGITAL,
    *_DIST_TABLES,
    # --- sweep ----------------------------------------------------------------------------
    Table(
        "config",
        ("sweep",),
        "The top level of a `qcar-jax sweep` config (configs/mc_sprung_mass.toml).",
        (
            _req("car", "table", "the plant"),
            _req("sweep", "table", "grid or Monte Carlo"),
            _req("roads", "list", "the roads, tables of roads[]"),
            _req("designs", "table", "the controllers swept"),
            _k("nominal", "table", "what the controllers assume"),
            _k("meta", "table", "free-form notes"),
            _k("digital", "table", "run every design as a sampled-data loop"),
        ),
    ),
    Table(
        "sweep",
        ("sweep",),
        "A grid (one or two axes) or a Monte Carlo study of perturbed cars.",
        (
            _req("kind", "string", "study kind", values=("grid", "montecarlo")),
            _req("seed", "integer", "seed of the draws", low=0),
            _k("n", "integer", "Monte Carlo samples (montecarlo only)", default=1000, low=1),
            _k(
                "perturb",
                "table",
                "`field = {dist = ...}` (montecarlo): car fields, car.<field>, nominal.<field>, poles.<pole>",
            ),
            _k("grid", "table", '`"car.ms" = {low, high, num[, log]}` or `{values = [...]}` (grid): one or two axes'),
            _k("chunk_size", "integer", "rollouts per compiled batch (and per resumable chunk)", default=256, low=1),
            _k("T", "number", "rollout duration [s]", default=15.0, low=0.0, low_open=True, unit="s"),
            _k(
                "dt",
                "number",
                "integrator step [s] (at most T / 2, T a whole multiple of it)",
                default=1e-3,
                low=0.0,
                low_open=True,
                unit="s",
            ),
            _k("m", "integer", "GPI observer order", default=4, low=2, high=M_MAX),
            _k(
                "flat_mass",
                "string",
                "the mass in the chapter's flat output",
                default="nominal",
                values=("nominal", "true"),
            ),
            _k("t_start", "number", "costs from this time on [s] (below T)", default=0.5, low=0.0, unit="s"),
            _k("rattle_space", "number", "travel limit [m]", default=0.12, low=0.0, low_open=True, unit="m"),
            _k("force_limit", "number", "force limit [N]", default=3000.0, low=0.0, low_open=True, unit="N"),
            _k("road_interp", "string", "how road samples are joined", default="bspline", values=INTERP),
        ),
    ),
    Table(
        "roads[]",
        ("sweep",),
        "The chapter's road.",
        (
            _req("kind", "string", "road kind", values=("paper", "iso8608")),
            _k("name", "string", "its name", default="paper road"),
        ),
        tag=("kind", "paper"),
    ),
    Table(
        "roads[]",
        ("sweep",),
        "A random ISO 8608 road.",
        (
            _req("kind", "string", "road kind", values=("paper", "iso8608")),
            _req("road_class", "string", "road class (either case)", values=_CLASSES, any_case=True),
            _req("speed", "number", "speed [m/s]", low=0.0, low_open=True, unit="m/s"),
            _k("name", "string", "its name (default: ISO <class> <speed> m/s)"),
            _k("seed", "integer", "seed of the phases", default=0, low=0),
        ),
        tag=("kind", "iso8608"),
    ),
    Table(
        "designs",
        ("sweep",),
        "The controllers swept: the chapter's poles under its schemes and/or design files "
        "(`best_poles.json` of qcar-jax tune, or configs/buildable_design.json).",
        (
            _k(
                "schemes",
                "list",
                "model and/or lumped; schemes and poles go together (both required unless only files)",
            ),
            _k("poles", "table", '`name = "paper" | "tuned" | "tuned:robust" | {wc, zc, wo, zo, po}`'),
            _k(
                "tuned_file",
                "string",
                "the JSON file of the `tuned` / `tuned:robust` poles (e.g. ../configs/tuned_poles.json, "
                "relative to the config's folder); needed by those poles",
            ),
            _k("passive", "bool", "sweep the passive car too", default=True),
            _k(
                "files",
                "table",
                '`name = "path/to/best_poles.json"` (a qcar-jax tune run) or `"FILE#NAME"` (entry NAME of a file of '
                "named designs, e.g. configs/buildable_design.json#S1): designs of any structure, relative to the "
                "config's folder",
            ),
        ),
    ),
)


def _find(path: str, verb: str | None = None, tag: str | None = None) -> Table:
    hits = [t for t in TABLES if t.path == path and (verb is None or verb in t.verbs)]
    if tag is not None:
        hits = [t for t in hits if t.tag is not None and t.tag[1] == tag]
    if len(hits) != 1:
        raise KeyError(f"schema: {len(hits)} tables {path!r} (verb {verb}, tag {tag})")
    return hits[0]


def table(path: str, verb: str | None = None, tag: str | None = None) -> Table:
    """The table ``path`` (of ``verb``, with tag value ``tag`` for a tagged table)."""
    return _find(path, verb, tag)


def keys(path: str, verb: str | None = None, tag: str | None = None) -> tuple[set[str], set[str]]:
    """(required, optional) key names of a table: what the validator's key check takes."""
    t = _find(path, verb, tag)
    return t.required(), t.optional()


def default(path: str, name: str, verb: str | None = None, tag: str | None = None) -> Any:
    """The default of a key (KeyError if it has none)."""
    k = _find(path, verb, tag).key(name)
    if not k.has_default:
        raise KeyError(f"schema: {path}.{name} has no default")
    return k.default


def choices(path: str, name: str, verb: str | None = None, tag: str | None = None) -> tuple[str, ...]:
    """The allowed strings of a key."""
    v = _find(path, verb, tag).key(name).values
    if v is None:
        raise KeyError(f"schema: {path}.{name} takes no fixed strings")
    return v


def _cell(x: Any) -> str:
    return str(x).replace("|", "\\|")


def _fmt_default(k: Key) -> str:
    if not k.has_default:
        return "required" if k.required else "-"
    d = k.default
    if isinstance(d, bool):
        return f"`{str(d).lower()}`"
    if isinstance(d, str):
        return f'`"{d}"`'
    if isinstance(d, float) and math.isinf(d):
        return "`inf`"
    return f"`{json.dumps(d)}`"


def reference_markdown() -> str:
    """docs/config_reference.md: every table of every verb, generated from :data:`TABLES`."""
    lines = [
        "# Configuration reference",
        "",
        "Generated from `qcar_jax/schema.py` by `python experiments/config_reference.py`: the same definitions the "
        "validators take their keys, defaults and choices from, and which `tests/test_schema.py` holds them "
        "to (unknown keys, required keys, ranges, choices and defaults). Every error names the key as "
        "`table.key`; an unknown key's error lists the allowed ones. JSON Schemas for editors: "
        "`docs/schema/simulate.schema.json`, `tune.schema.json`, `sweep.schema.json` (put "
        "`#:schema ./docs/schema/tune.schema.json` on a config's first line for Taplo / Even Better TOML).",
        "",
        "Columns: `default` (`required`: the key must be given; `-`: optional without a fixed default, "
        "see its meaning); `allowed`: the range or values the validator checks (cross-key rules, e.g. "
        "`dt` dividing `T`, in the meaning).",
        "",
    ]
    titles = {"simulate": "qcar-jax simulate", "tune": "qcar-jax tune", "sweep": "qcar-jax sweep"}
    for verb in VERBS:
        lines += [f"## {titles[verb]}", ""]
        for t in sorted((t for t in TABLES if verb in t.verbs), key=lambda t: t.path != "config"):
            if len(t.verbs) > 1 and t.verbs[0] != verb:
                lines += [f"### [{t.title}]", "", f"As under {titles[t.verbs[0]]}.", ""]
                continue
            head = "the top level" if t.path == "config" else f"[{t.title}]"
            lines += [f"### {head}", "", t.doc, ""]
            if len(t.verbs) > 1:
                lines += ["Used by: " + ", ".join(titles[v] for v in t.verbs) + ".", ""]
            if t.free_keys:
                lines += [f"Keys: {t.free_keys}.", ""]
            if not t.keys:
                continue
            lines += ["| key | type | default | allowed | meaning |", "|---|---|---|---|---|"]
            for k in t.keys:
                lines.append(f"| `{k.name}` | {k.type} | {_fmt_default(k)} | {_cell(k.allowed())} | {_cell(k.doc)} |")
            lines.append("")
    return "\n".join(lines)


def _key_schema(k: Key) -> dict[str, Any]:
    types = {
        "number": {"type": "number"},
        "integer": {"type": "integer"},
        "string": {"type": "string"},
        "bool": {"type": "boolean"},
        "list": {"type": "array"},
        "table": {"type": "object"},
        "number or list": {"type": ["number", "array"]},
    }
    s: dict[str, Any] = dict(types[k.type])
    s["description"] = k.doc
    if k.values is not None:
        s["enum"] = list(k.values) + ([v.lower() for v in k.values] if k.any_case else [])
    if k.type in ("number", "integer"):
        if k.low is not None:
            s["exclusiveMinimum" if k.low_open else "minimum"] = k.low
        if k.high is not None:
            s["exclusiveMaximum" if k.high_open else "maximum"] = k.high
    if k.has_default and not (isinstance(k.default, float) and not math.isfinite(k.default)):
        s["default"] = k.default
    return s


def _table_schema(t: Table) -> dict[str, Any]:
    if t.free_keys:
        return {"type": "object", "description": t.doc}
    s = {
        "type": "object",
        "description": t.doc,
        "properties": {k.name: _key_schema(k) for k in t.keys},
        "additionalProperties": False,
    }
    if t.required():
        s["required"] = sorted(t.required())
    return s


def _tagged(path: str, verb: str) -> dict[str, Any]:
    alts = [t for t in TABLES if t.path == path and verb in t.verbs]
    out = []
    for t in alts:
        s = _table_schema(t)
        tag, val = t.tag
        s["properties"][tag] = {"const": val}
        out.append(s)
    return {"oneOf": out}


def json_schema(verb: str) -> dict[str, Any]:
    """A JSON Schema (draft 2020-12) of ``verb``'s config: tables, keys, types, ranges, choices."""
    if verb not in VERBS:
        raise ValueError(f"verb = {verb!r}: allowed one of {', '.join(VERBS)}")
    top = _find("config", verb)
    props: dict[str, Any] = {}
    for k in top.keys:
        hits = [t for t in TABLES if t.path == k.name and verb in t.verbs]
        if k.name == "road" and verb == "simulate":
            props[k.name] = _tagged("road", verb)
        elif k.name == "roads" and verb == "sweep":
            props[k.name] = {"type": "array", "minItems": 1, "items": _tagged("roads[]", verb)}
        elif len(hits) == 1:
            props[k.name] = _table_schema(hits[0])
        else:
            props[k.name] = {"type": "object", "description": k.doc}
    if verb == "tune":
        props["scenarios"]["properties"]["roads"] = {
            "type": "array",
            "minItems": 1,
            "items": _tagged("scenarios.roads[]", verb),
        }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"qcar-jax {verb} configuration",
        "description": top.doc + " Generated from qcar_jax/schema.py.",
        "type": "object",
        "properties": props,
        "required": sorted(top.required()),
        "additionalProperties": False,
    }


def _outputs(root: Path) -> dict[Path, str]:
    out = {root / "docs" / "config_reference.md": reference_markdown()}
    for verb in VERBS:
        out[root / "docs" / "schema" / f"{verb}.schema.json"] = json.dumps(json_schema(verb), indent=2) + "\n"
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    from .io import write_text

    ap = argparse.ArgumentParser(
        prog="python experiments/config_reference.py", description="Write the configuration reference."
    )
    ap.add_argument("--root", default=str(Path(__file__).resolve().parents[1]), help="the repository root")
    ap.add_argument("--check", action="store_true", help="exit 1 if the written files are stale")
    args = ap.parse_args(argv)
    stale = []
    for path, text in _outputs(Path(args.root)).items():
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(str(path))
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_text(path, text)
            print(f"wrote {path}")
    if stale:
        print("stale (run python experiments/config_reference.py): " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
