"""Run configuration: the car's limits and the optimiser settings.

A configuration is four flat sections read from TOML or YAML, overridden by
CLI flags, validated, and written back next to every result as ``config.toml``
so a run can be repeated exactly:

* ``[vehicle]``: what the *planner* assumes (limits, wheelbase, steering, margin);
* ``[optimizer]``: the raceline's resolution and the CMA-ES / polish budget;
* ``[adapt]``: the closed loop's feedback gains and per-lap budget;
* ``[sim]``: the *simulated car* and its controller (plant, rates, MPC, actuators).

Every default is written here once; ``jaxrace.problem`` derives the numeric
parameter tuples (``ObjectiveParams``, ``FeedbackParams``, ``VehicleParams``,
``MPCConfig``, ...) from a Config, one function each.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import fields
from pathlib import Path
from typing import Any

from jaxrace.config_sections import (AdaptConfig, Config, ConfigError, OptimizerConfig,  # noqa: F401
                                     SimConfig, VehicleConfig)

_SECTIONS = {"vehicle": VehicleConfig, "optimizer": OptimizerConfig, "adapt": AdaptConfig,
             "sim": SimConfig}
_POSITIVE = {
    "vehicle": {"v_max", "a_par", "a_perp", "wheelbase", "delta_max"},
    "optimizer": {"n_samples", "sigma0", "std_control", "generations", "block", "dense_factor",
                  "nlp_per_span"},
    "adapt": {"map_resolution", "e_th", "e_max", "R", "V0", "radius", "M_max", "max_region",
              "grip_window"},
    "sim": {"dt", "substeps", "lap_budget", "mpc_horizon", "mpc_dt", "mpc_iterations", "mpc_substeps", "lr",
            "width", "length", "delta_dot_max", "a_max", "speed_max", "grip_knee", "C_Sf", "C_Sr",
            "h", "mass", "inertia", "tyre_C", "v_kin", "max_yaw_rate", "max_beta"},
}
_NONNEGATIVE = {
    "vehicle": {"margin"},
    "optimizer": {"popsize", "std_weight", "std_knot", "lambda_dist", "lambda_curv", "seed",
                  "polish_steps", "nlp_refine", "nlp_rounds"},
    "adapt": {"laps", "generations_per_lap", "polish_steps", "w_plus", "Q", "M_min",
              "relative_progress", "explore", "crash_variance"},
    "sim": {"q_pos", "q_head", "q_v", "r_da", "r_ddd", "r_a", "r_dd", "w_bound", "mpc_slip_mu", "mpc_slip_heading", "mpc_load_transfer", "disturbance_gain", "disturbance_lateral", "disturbance_yaw", "v_switch",
            "delay_steps", "noise_pos", "noise_heading", "noise_steer", "noise_speed"},
}
#: Plants the simulator offers (``[sim] plant``).
PLANTS = ("st_pacejka", "st", "kinematic")
#: The MPC's prediction models (``[sim] mpc_model``, ``jaxrace.mpc.MODELS``).
MPC_MODELS = ("ks", "dst")
#: Where the MPC's horizon starts on the reference (``[sim] reference_clock``).
CLOCKS = ("time", "progress")
#: Largest sizes a run accepts: beyond them memory or time would explode before any output.
MAX_CONTROL_POINTS = 2000
MAX_SAMPLES = 200_000
#: Smallest constraint-map cell [m] (a 400 m track at 1 cm would need 1.6e9 cells).
MIN_MAP_RESOLUTION = 0.02


def _coerce(section: str, key: str, value: Any, typ: type, source: str):
    where = f"{source}: [{section}] {key}"
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not (isinstance(value, int) or
                                           (isinstance(value, float) and value.is_integer())):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return int(value)
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    raise TypeError(typ)


def _field_types(cls) -> dict[str, type]:
    hints = {"float": float, "int": int, "str": str, "bool": bool}
    return {f.name: hints[f.type] if isinstance(f.type, str) else f.type for f in fields(cls)}


def validate(config: Config, source: str = "config") -> Config:
    """Check ranges of every value; raises ConfigError naming the key. Returns ``config``."""
    for section, cls in _SECTIONS.items():
        obj = getattr(config, section)
        for key in _POSITIVE[section]:
            if not getattr(obj, key) > 0:
                raise ConfigError(f"{source}: [{section}] {key} must be > 0, got {getattr(obj, key)!r}")
        for key in _NONNEGATIVE[section]:
            if not getattr(obj, key) >= 0:
                raise ConfigError(f"{source}: [{section}] {key} must be >= 0, got {getattr(obj, key)!r}")
    _validate_optimizer(config.optimizer, source)
    _validate_vehicle_adapt(config, source)
    _validate_sim(config, source)
    return config


def _validate_optimizer(opt: OptimizerConfig, source: str) -> None:
    """[optimizer]: choices, the closed curve's minimum size, the size caps."""
    if opt.degree < 1:
        raise ConfigError(f"{source}: [optimizer] degree must be >= 1, got {opt.degree}")
    if opt.n_control < opt.degree + 2:
        raise ConfigError(f"{source}: [optimizer] n_control must be at least degree + 2 = "
                          f"{opt.degree + 2} for a closed curve, got {opt.n_control}")
    if opt.popsize != 0 and opt.popsize < 4:
        raise ConfigError(f"{source}: [optimizer] popsize must be 0 (default) or >= 4, got {opt.popsize}")
    if opt.dtype not in ("float32", "float64"):
        raise ConfigError(f"{source}: [optimizer] dtype must be 'float32' or 'float64', got {opt.dtype!r}")
    if opt.init not in ("mincurv", "centerline"):
        raise ConfigError(f"{source}: [optimizer] init must be 'mincurv' or 'centerline', got {opt.init!r}")
    if opt.n_control > MAX_CONTROL_POINTS:
        raise ConfigError(f"{source}: [optimizer] n_control must be <= {MAX_CONTROL_POINTS} "
                          f"(a CMA-ES covariance of dimension 4 n = {4 * opt.n_control} needs "
                          f"{(4 * opt.n_control) ** 2 * 8 / 2 ** 30:.1f} GiB and an "
                          f"eigendecomposition per generation), got {opt.n_control}")
    if opt.n_samples * opt.dense_factor > MAX_SAMPLES * 10 or opt.n_samples > MAX_SAMPLES:
        raise ConfigError(f"{source}: [optimizer] n_samples must be <= {MAX_SAMPLES} and "
                          f"n_samples * dense_factor <= {MAX_SAMPLES * 10}, got "
                          f"{opt.n_samples} x {opt.dense_factor}")


def _validate_vehicle(config: Config, source: str) -> None:
    """[vehicle]: the steering and the limit model."""
    if not 0.0 <= config.vehicle.steer_reserve < config.vehicle.delta_max:
        raise ConfigError(f"{source}: [vehicle] steer_reserve must be in [0, delta_max) rad, "
                          f"got {config.vehicle.steer_reserve}")
    if config.vehicle.delta_max >= math.pi / 2:
        raise ConfigError(f"{source}: [vehicle] delta_max must be below pi/2 rad, got {config.vehicle.delta_max}")
    if config.vehicle.limits not in ("box", "ellipse"):
        raise ConfigError(f"{source}: [vehicle] limits must be 'box' or 'ellipse', got {config.vehicle.limits!r}")


def _validate_vehicle_adapt(config: Config, source: str) -> None:
    """[vehicle] and [adapt]: choices and the ranges the feedback needs."""
    _validate_vehicle(config, source)
    ad = config.adapt
    if ad.error_form not in ("margin", "paper", "ramp"):
        raise ConfigError(f"{source}: [adapt] error_form must be 'margin', 'paper' or 'ramp', got {ad.error_form!r}")
    if not (ad.e_max > ad.e_th if ad.error_form == "ramp" else ad.e_max >= ad.e_th):
        raise ConfigError(f"{source}: [adapt] e_max must be >= e_th (> for 'ramp'), got {ad.e_max}, {ad.e_th}")
    if ad.limits not in ("ellipse", "box", "vehicle"):
        raise ConfigError(f"{source}: [adapt] limits must be 'ellipse', 'box' or 'vehicle', got {ad.limits!r}")
    if not 0.0 < ad.failure_backoff <= 1.0:
        raise ConfigError(f"{source}: [adapt] failure_backoff must be in (0, 1], got {ad.failure_backoff}")
    if ad.error_point not in ("rear", "footprint"):
        raise ConfigError(f"{source}: [adapt] error_point must be 'rear' or 'footprint', got {ad.error_point!r}")
    if not 0.0 < ad.cap_share <= 1.0:
        raise ConfigError(f"{source}: [adapt] cap_share must be in (0, 1], got {ad.cap_share!r}")
    if not 0.0 < ad.par_share <= 1.0:
        raise ConfigError(f"{source}: [adapt] par_share must be in (0, 1], got {ad.par_share!r}")
    if not 0.0 <= ad.read_floor <= 1.0:
        raise ConfigError(f"{source}: [adapt] read_floor must be in [0, 1], got {ad.read_floor!r}")
    if not 0.0 <= ad.floor_spare <= 5.0:
        raise ConfigError(f"{source}: [adapt] floor_spare must be in [0, 5] s, got {ad.floor_spare!r}")
    if ad.start_on not in ("first", "clean"):
        raise ConfigError(f"{source}: [adapt] start_on must be 'first' or 'clean', got {ad.start_on!r}")
    if not 0.0 <= ad.steer_reserve < config.vehicle.delta_max:
        raise ConfigError(f"{source}: [adapt] steer_reserve must be in [0, [vehicle] delta_max) "
                          f"rad, got {ad.steer_reserve}")
    if not (0.0 <= ad.a_par < math.inf):
        raise ConfigError(f"{source}: [adapt] a_par must be a finite acceleration >= 0 m/s^2 "
                          f"(0: [vehicle] a_par), got {ad.a_par!r}")
    floor = 1.0 / config.sim.lap_budget ** 2   # the paced lap must fit the simulator's budget
    if not floor < ad.sighting_pace <= 1.0:
        raise ConfigError(f"{source}: [adapt] sighting_pace must be in (1 / [sim] lap_budget^2 = "
                          f"{floor:.3g}, 1], got {ad.sighting_pace!r}")
    if not 0.0 <= ad.patch_radius <= 10.0:
        raise ConfigError(f"{source}: [adapt] patch_radius must be in [0, 10] m, got {ad.patch_radius!r}")
    if not 0.0 <= ad.warning_grip_share <= 1.0:
        raise ConfigError(f"{source}: [adapt] warning_grip_share must be in [0, 1], got {ad.warning_grip_share!r}")
    if not 0.0 <= ad.warning_clearance <= 5.0:
        raise ConfigError(f"{source}: [adapt] warning_clearance must be in [0, 5] m, got {ad.warning_clearance!r}")
    if not 0.0 <= ad.crash_cut <= 5.0:
        raise ConfigError(f"{source}: [adapt] crash_cut must be in [0, 5] s, got {ad.crash_cut!r}")
    if not 0.0 <= ad.friction_start <= 1.0:
        raise ConfigError(f"{source}: [adapt] friction_start must be in [0, 1], got {ad.friction_start!r}")
    if not 0.0 <= ad.local_friction < 1.0:
        raise ConfigError(f"{source}: [adapt] local_friction must be in [0, 1), got {ad.local_friction!r}")
    if ad.limit_map not in ("single", "split"):
        raise ConfigError(f"{source}: [adapt] limit_map must be 'single' or 'split', got {ad.limit_map!r}")
    if ad.conservative not in ("slide", "grip"):
        raise ConfigError(f"{source}: [adapt] conservative must be 'slide' or 'grip', got {ad.conservative!r}")
    for key in ("grip_safety", "grip_min_cut", "repeat_drop", "ramp_share", "extend_below"):
        if not 0.0 <= getattr(ad, key) < 1.0:
            raise ConfigError(f"{source}: [adapt] {key} must be in [0, 1), got {getattr(ad, key)}")
    if ad.extend_below > 0 and not ad.gate_by_utilisation:
        raise ConfigError(f"{source}: [adapt] extend_below needs gate_by_utilisation (the shares it reads)")
    if ad.spread not in ("corridor", "radius"):
        raise ConfigError(f"{source}: [adapt] spread must be 'corridor' or 'radius', got {ad.spread!r}")
    if ad.w_minus >= 0:
        raise ConfigError(f"{source}: [adapt] w_minus must be negative (it lowers the limits), got {ad.w_minus}")
    if not ad.M_min < ad.M_max:
        raise ConfigError(f"{source}: [adapt] M_min must be below M_max, got {ad.M_min} >= {ad.M_max}")
    if ad.map_resolution < MIN_MAP_RESOLUTION:
        raise ConfigError(f"{source}: [adapt] map_resolution must be >= {MIN_MAP_RESOLUTION} m, "
                          f"got {ad.map_resolution}")


def _validate_sim(config: Config, source: str) -> None:
    """[sim]: the plant, the car's geometry and the controller's ranges."""
    sim = config.sim
    if sim.plant not in PLANTS:
        raise ConfigError(f"{source}: [sim] plant must be one of {', '.join(map(repr, PLANTS))}, "
                          f"got {sim.plant!r}")
    if not sim.lr < config.vehicle.wheelbase:
        raise ConfigError(f"{source}: [sim] lr must be below [vehicle] wheelbase "
                          f"{config.vehicle.wheelbase}, got {sim.lr}")
    if sim.reference_clock not in CLOCKS:
        raise ConfigError(f"{source}: [sim] reference_clock must be one of "
                          f"{', '.join(map(repr, CLOCKS))}, got {sim.reference_clock!r}")
    if sim.mpc_model not in MPC_MODELS:
        raise ConfigError(f"{source}: [sim] mpc_model must be one of "
                          f"{', '.join(map(repr, MPC_MODELS))}, got {sim.mpc_model!r}")
    if sim.mpc_model == "dst" and (sim.plant == "kinematic" or sim.mpc_slip_mu <= 0
                                   or sim.disturbance_gain > 0):
        raise ConfigError(f"{source}: [sim] mpc_model 'dst' needs a dynamic plant, mpc_slip_mu > 0 "
                          f"(its tyres' stiffness) and disturbance_gain 0, got plant {sim.plant!r}, "
                          f"mpc_slip_mu {sim.mpc_slip_mu}, disturbance_gain {sim.disturbance_gain} "
                          f"(set [sim] mpc_model = 'ks' for those)")
    if not sim.tyre_E <= 1.0:
        raise ConfigError(f"{source}: [sim] tyre_E must be <= 1 (the Magic Formula), got {sim.tyre_E}")
    for key in ("disturbance_gain", "disturbance_lateral", "disturbance_yaw", "mpc_slip_heading",
                "mpc_load_transfer"):
        if not getattr(sim, key) <= 1.0:
            raise ConfigError(f"{source}: [sim] {key} must be in [0, 1], got {getattr(sim, key)}")
    if sim.delay_steps > 20:
        raise ConfigError(f"{source}: [sim] delay_steps must be <= 20, got {sim.delay_steps}")
    if not sim.speed_min < sim.speed_max:
        raise ConfigError(f"{source}: [sim] speed_min must be below speed_max")


def from_dict(data: dict, source: str = "config", base: Config | None = None) -> Config:
    """Build a Config from nested ``{section: {key: value}}``, on top of ``base`` (default: Config()).

    Unknown sections or keys and values of the wrong type raise ConfigError.
    """
    base = base or Config()
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a table of sections, got {type(data).__name__}")
    new = {}
    for section, values in data.items():
        if section not in _SECTIONS:
            raise ConfigError(f"{source}: unknown section [{section}] (known: {', '.join(_SECTIONS)})")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{section}] must be a table of key = value")
        types = _field_types(_SECTIONS[section])
        changes = {}
        for key, value in values.items():
            if key not in types:
                raise ConfigError(f"{source}: unknown key '{key}' in [{section}] "
                                  f"(known: {', '.join(types)})")
            changes[key] = _coerce(section, key, value, types[key], source)
        new[section] = dataclasses.replace(getattr(base, section), **changes)
    return validate(dataclasses.replace(base, **new), source)


def load(path: str | Path | None, overrides: dict | None = None) -> Config:
    """Read a TOML (.toml) or YAML (.yaml/.yml) config, then apply ``overrides`` ({section: {key: v}})."""
    config = Config()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as err:
            raise ConfigError(f"{path}: config file is not UTF-8 text ({err.reason} at byte "
                              f"{err.start})") from None
        except OSError as err:
            raise ConfigError(f"{path}: cannot read config file: {err.strerror}") from None
        try:
            if path.suffix.lower() in (".yaml", ".yml"):
                import yaml
                data = yaml.safe_load(text) or {}
            else:
                data = tomllib.loads(text)
        except Exception as err:  # parse errors of either format
            raise ConfigError(f"{path}: cannot parse config: {err}") from None
        config = from_dict(data, str(path))
    if overrides:
        config = from_dict(overrides, "command line", base=config)
    return validate(config)


def to_dict(config: Config) -> dict:
    """Nested plain dict {section: {key: value}}."""
    return {name: dataclasses.asdict(getattr(config, name)) for name in _SECTIONS}


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def dumps(config: Config) -> str:
    """The config as TOML text that ``load`` reads back to an equal Config."""
    lines = ["# jaxrace run configuration (read back with --config)"]
    for section, values in to_dict(config).items():
        lines.append(f"\n[{section}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in values.items()]
    return "\n".join(lines) + "\n"


def save(config: Config, path: str | Path) -> None:
    """Write ``config`` as TOML."""
    Path(path).write_text(dumps(config))


def parse_overrides(items, overrides: dict | None = None) -> dict:
    """``["SECTION.KEY=VALUE", ...]`` -> nested overrides for ``load`` (VALUE read as TOML,
    else kept as a bare string). Raises ConfigError on a malformed item."""
    import tomllib

    overrides = {} if overrides is None else overrides
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            parsed = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value  # a bare string
        overrides.setdefault(section, {})[name] = parsed
    return overrides
