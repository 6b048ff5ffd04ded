"""What a sweep runs: ``SweepSpec`` (tracks x scenarios x seeds x settings), its TOML file,
the cells it expands to and how they are grouped into compiled batches.

A sweep file (``jaxrace sweep --sweep FILE``; every key optional, CLI flags override)::

    tracks = ["kidney", "/work/shared/tracks/f1_aut.yaml"]   # or {path = "...", reverse = true}
    scenarios = ["high", "medium", "low", "two_patches"]      # names or scenario files
    seeds = 3                   # seed k runs with optimizer.seed + k
    laps = 10                   # default: adapt.laps
    config = "base.toml"        # base config (relative to this file)
    n_control = "auto"          # or an integer (default "auto", see build_spec)
    oracle = true               # minimum-time OCP per (track, scenario)
    oracle_step = 0.2           # its node spacing [m]
    oracle_walls = "widths"     # or "sdf"
    oracle_margin = "planner"   # or "plant": half the car's width (a strict lower bound)

    [set]                       # overrides of every cell, as --set
    "optimizer.generations" = 100

    [grid]                      # one axis per key: the cells are the product of all axes
    "adapt.e_th" = [0.08, 0.10, 0.12]

Cells are ordered track, scenario, seed, setting (the rows of ``laps.csv``).
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import math
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

from jaxrace.checkpoint import flatten
from jaxrace import config as config_mod
from jaxrace.config import Config, ConfigError
from jaxrace.sweep.oracle import ORACLE_MARGINS

DEFAULT_SETTING = "default"
ORACLE_WALLS = ("widths", "sdf")
_FILE_KEYS = {"tracks", "scenarios", "seeds", "laps", "config", "n_control", "oracle",
              "oracle_step", "oracle_walls", "oracle_margin", "set", "grid"}


class SweepError(ConfigError):
    """A sweep file or value is invalid; the message names the source and the key."""


class Setting(NamedTuple):
    """One point of the settings grid: ``label`` (folder name) and config ``overrides``
    ({section: {key: value}})."""

    label: str
    overrides: dict


class Cell(NamedTuple):
    """One closed loop of a sweep: track name, scenario label, seed index, setting label."""

    track: str
    scenario: str
    seed: int
    setting: str

    @property
    def id(self) -> str:
        """``track/scenario/seed<k>/setting``."""
        return f"{self.track}/{self.scenario}/seed{self.seed}/{self.setting}"

    def folder(self, with_setting: bool) -> str:
        """Relative folder of the cell's exports: ``cells/<track>/<scenario>/seed<k>[/<setting>]``."""
        base = f"cells/{self.track}/{self.scenario}/seed{self.seed}"
        return f"{base}/{self.setting}" if with_setting else base


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A sweep: every (track, scenario, seed, setting) cell runs ``laps`` laps.

    Attributes:
      tracks: track sources (a path, a built-in name, a ``{path, reverse, start}`` dict) or
        already loaded ``Track`` objects (in-process runs share their compiled programs).
      scenarios: friction scenarios (built-in names or files).
      seeds: seeds per cell; seed k runs with ``config.optimizer.seed + k``.
      laps: laps per cell (None: ``config.adapt.laps``).
      config: the base Config (overrides already applied).
      grid: ``(("section.key", (v1, v2, ...)), ...)``: the settings are the product of the axes.
      n_control_auto: ``problem.with_resolution`` per track (``--n-control auto``).
      oracle: solve the minimum-time OCP per (track, scenario); oracle_step: its node
        spacing [m]; oracle_walls: "widths" or "sdf" (``baselines.mintime``);
        oracle_margin: "planner" (``vehicle.margin``) or "plant" (``sim.width / 2``: the OCP is
        then a lower bound of the simulated car on a friction-limited plant).
    """

    tracks: tuple = ("kidney",)
    scenarios: tuple = ("high",)
    seeds: int = 1
    laps: int | None = None
    config: Config = dataclasses.field(default_factory=Config)
    grid: tuple = ()
    n_control_auto: bool = False
    oracle: bool = True
    oracle_step: float = 0.2
    oracle_walls: str = "widths"
    oracle_margin: str = "planner"

    @property
    def n_laps(self) -> int:
        return int(self.config.adapt.laps if self.laps is None else self.laps)

    def validate(self, source: str = "sweep") -> "SweepSpec":
        """Check the values (SweepError naming the key); returns self."""
        if not self.tracks:
            raise SweepError(f"{source}: no tracks")
        if not self.scenarios:
            raise SweepError(f"{source}: no scenarios")
        for name, value in (("seeds", self.seeds), ("laps", self.n_laps)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SweepError(f"{source}: {name} must be a positive integer, got {value!r}")
        if self.oracle_walls not in ORACLE_WALLS:
            raise SweepError(f"{source}: oracle_walls must be one of {ORACLE_WALLS}, got {self.oracle_walls!r}")
        if self.oracle_margin not in ORACLE_MARGINS:
            raise SweepError(f"{source}: oracle_margin must be one of {ORACLE_MARGINS}, "
                             f"got {self.oracle_margin!r}")
        if not (isinstance(self.oracle_step, (int, float)) and self.oracle_step > 0):
            raise SweepError(f"{source}: oracle_step must be > 0 [m], got {self.oracle_step!r}")
        labels = [scenario_label(s) for s in self.scenarios]
        dup = sorted({x for x in labels if labels.count(x) > 1})
        if dup:
            raise SweepError(f"{source}: scenario(s) {', '.join(dup)} given twice")
        keys = [k for k, _ in self.grid]
        for key, values in self.grid:
            _split_key(key, source)
            if not isinstance(values, (list, tuple)) or not values:
                raise SweepError(f"{source}: grid axis {key!r} must be a non-empty list of values")
        if len(set(keys)) != len(keys):
            raise SweepError(f"{source}: a grid axis is given twice ({keys})")
        settings(self)  # every setting must give a valid config
        return self


def scenario_label(scenario) -> str:
    """Folder/CSV label of a scenario: its built-in name or its file's stem."""
    s = str(scenario)
    return Path(s).stem if s.lower().endswith((".toml", ".yaml", ".yml")) else s


def _split_key(key: str, source: str) -> tuple[str, str]:
    section, dot, name = str(key).partition(".")
    if not dot or section not in config_mod.to_dict(Config()) or \
            name not in config_mod.to_dict(Config())[section]:
        raise SweepError(f"{source}: {key!r} is not a config key (SECTION.KEY, e.g. adapt.e_th)")
    return section, name


def _value_label(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v).replace("/", "-").replace(" ", "")


def settings(spec: SweepSpec) -> list[Setting]:
    """The settings of the grid (product of the axes, first axis slowest); without a grid
    one setting ``default``. Labels: ``e_th=0.08`` (``w_plus=0.5_e_th=0.08`` for several
    axes; the full ``section.key`` where a key name is in two sections)."""
    if not spec.grid:
        return [Setting(DEFAULT_SETTING, {})]
    names = [k.partition(".")[2] for k, _ in spec.grid]
    short = [n if names.count(n) == 1 else k for n, (k, _) in zip(names, spec.grid)]
    out = []
    for combo in itertools.product(*[tuple(v) for _, v in spec.grid]):
        overrides: dict = {}
        for (key, _), value in zip(spec.grid, combo):
            section, name = _split_key(key, "sweep grid")
            overrides.setdefault(section, {})[name] = value
        label = "_".join(f"{s}={_value_label(v)}" for s, v in zip(short, combo))
        try:
            config_mod.from_dict(overrides, f"sweep setting {label}", base=spec.config)
        except ConfigError as exc:
            raise SweepError(str(exc)) from None
        out.append(Setting(label, overrides))
    labels = [s.label for s in out]
    if len(set(labels)) != len(labels):
        raise SweepError(f"sweep grid: two settings get the same label ({labels})")
    return out


def cell_config(spec: SweepSpec, track, setting: Setting, seed_index: int, scenario: str) -> Config:
    """The config of one cell: base, ``n_control auto`` for the track, the setting's
    overrides, ``optimizer.seed + k``, ``adapt.scenario``/``laps``, then ``loop_config``."""
    from jaxrace.problem import loop_config, with_resolution

    cfg = spec.config
    if spec.n_control_auto:
        cfg = with_resolution(cfg, track)
    if setting.overrides:
        cfg = config_mod.from_dict(setting.overrides, f"sweep setting {setting.label}", base=cfg)
    cfg = dataclasses.replace(
        cfg, optimizer=dataclasses.replace(cfg.optimizer, seed=cfg.optimizer.seed + int(seed_index)),
        adapt=dataclasses.replace(cfg.adapt, scenario=str(scenario), laps=spec.n_laps))
    return loop_config(config_mod.validate(cfg))


# ----------------------------------------------------------------------------- the file

def _nest(flat: dict, source: str) -> dict:
    out: dict = {}
    for key, value in flat.items():
        section, name = _split_key(key, source)
        out.setdefault(section, {})[name] = value
    return out


def read_sweep_file(path) -> dict:
    """The sweep file's table, checked for unknown keys; paths in it made absolute."""
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"{path}: sweep file not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SweepError(f"{path}: cannot read the sweep file ({exc})") from None
    unknown = set(data) - _FILE_KEYS
    if unknown:
        raise SweepError(f"{path}: unknown key(s) {sorted(unknown)} (known: {sorted(_FILE_KEYS)})")
    base = path.resolve().parent

    def local(p):
        q = Path(str(p)).expanduser()
        return str(q if q.is_absolute() or not (base / q).exists() else base / q)

    if "config" in data:
        data["config"] = str(base / data["config"]) if not Path(data["config"]).is_absolute() else data["config"]
    if "tracks" in data:
        if not isinstance(data["tracks"], list):
            raise SweepError(f"{path}: tracks must be a list")
        data["tracks"] = [dict(t, path=local(t.get("path", ""))) if isinstance(t, dict) else local(t)
                          for t in data["tracks"]]
    if "scenarios" in data:
        if not isinstance(data["scenarios"], list):
            raise SweepError(f"{path}: scenarios must be a list")
        data["scenarios"] = [local(s) if str(s).lower().endswith((".toml", ".yaml", ".yml")) else s
                             for s in data["scenarios"]]
    for table in ("set", "grid"):
        if table in data and not isinstance(data[table], dict):
            raise SweepError(f"{path}: [{table}] must be a table of SECTION.KEY = value")
        data[table] = flatten(data.get(table, {}))
    data["source"] = str(path)
    return data


#: ``[set]`` / ``--set`` / grid keys that fix the resolution (a sweep is then not ``n_control``
#: auto: an axis over n_control would otherwise keep the auto count's samples).
RESOLUTION_KEYS = frozenset({"optimizer.n_control", "optimizer.n_samples"})


def build_spec(file_data: dict | None = None, *, tracks=None, scenarios=None, seeds=None,
               laps=None, config_path=None, set_items=(), grid_items=(), n_control=None,
               oracle=None, oracle_margin=None, source: str = "sweep") -> SweepSpec:
    """SweepSpec from a sweep file's table (``read_sweep_file``) and CLI-style overrides
    (``set_items``: ``["SECTION.KEY=VALUE"]`` after the file's [set]; ``grid_items``:
    ``["SECTION.KEY=V1,V2"]`` replacing the file's axis of that key).

    ``n_control`` is "auto" (``problem.suggest_resolution`` per track) unless it is given
    (here or in the file), a base config is, or ``RESOLUTION_KEYS`` are set or gridded."""
    data = dict(file_data or {})
    source = data.get("source", source)
    flat = dict(data.get("set", {}))
    for key, value in flatten(config_mod.parse_overrides(list(set_items))).items():
        flat[key] = value
    n_control = data.get("n_control") if n_control is None else n_control
    cfg_path = config_path if config_path is not None else data.get("config")
    axes = set(data.get("grid", {})) | {str(item).partition("=")[0] for item in grid_items}
    if n_control is None and cfg_path is None and not RESOLUTION_KEYS & (set(flat) | axes):
        # each track at its own resolution: the config's 24 points on the shared maps left
        # the loop 0.1-5.7 points further from the OCP in 17 of 20 rows (JFR_racingv5 at
        # high grip +3.5 % at 24 points, -0.6 % at its 57; benchmarks/README.md)
        n_control = "auto"
    auto = n_control == "auto"
    if n_control is not None and not auto:
        try:
            flat["optimizer.n_control"] = int(n_control)
        except (TypeError, ValueError):
            raise SweepError(f"{source}: n_control must be an integer or 'auto', got {n_control!r}") from None
    try:
        config = config_mod.load(cfg_path, _nest(flat, source) if flat else None)
    except SweepError:
        raise
    grid = {k: tuple(v) if isinstance(v, (list, tuple)) else (v,) for k, v in data.get("grid", {}).items()}
    for item in grid_items:
        key, sep, values = str(item).partition("=")
        if not sep:
            raise SweepError(f"--grid {item!r}: expected SECTION.KEY=V1,V2,...")
        parsed = config_mod.parse_overrides([f"{key}=[{values}]"])
        section, name = _split_key(key, "--grid")
        value = parsed[section][name]
        grid[key] = tuple(value) if isinstance(value, list) else tuple(str(values).split(","))
    spec = SweepSpec(
        tracks=tuple(tracks if tracks else data.get("tracks", ())) or ("kidney",),
        scenarios=tuple(scenarios if scenarios else data.get("scenarios", ())) or ("high",),
        seeds=int(seeds if seeds is not None else data.get("seeds", 1)),
        laps=laps if laps is not None else data.get("laps"),
        config=config, grid=tuple(grid.items()), n_control_auto=auto,
        oracle=bool(data.get("oracle", True) if oracle is None else oracle),
        oracle_step=float(data.get("oracle_step", 0.2)),
        oracle_walls=str(data.get("oracle_walls", "widths")),
        oracle_margin=str(oracle_margin or data.get("oracle_margin", "planner")))
    return spec.validate(source)


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            raise SweepError(f"cannot write {value!r} to TOML")
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items() if v is not None) + "}"
    return json.dumps(str(value))


def _absolute_if_file(p) -> str:
    return str(Path(p).resolve()) if Path(str(p)).is_file() else str(p)


def track_entry(track) -> Any:
    """A sweep file's entry for a track source or a loaded Track (its source: a path or
    ``builtin:<name>``)."""
    if isinstance(track, (str, Path)):
        return _absolute_if_file(track)
    if isinstance(track, dict):
        return {k: (_absolute_if_file(v) if k == "path" else v) for k, v in track.items()
                if v is not None}
    src = str(getattr(track, "source", "") or getattr(track, "name", "track"))
    return src[len("builtin:"):] if src.startswith("builtin:") else src


def dumps_sweep(spec: SweepSpec, config_file: str = "config.toml") -> str:
    """The sweep as a sweep file (its base config in ``config_file`` next to it)."""
    lines = ["# jaxrace sweep (read back with: jaxrace sweep --sweep sweep.toml, or --resume)",
             f"tracks = {_toml([track_entry(t) for t in spec.tracks])}",
             f"scenarios = {_toml([_absolute_if_file(s) for s in spec.scenarios])}",
             f"seeds = {spec.seeds}", f"laps = {spec.n_laps}", f"config = {_toml(config_file)}",
             f"oracle = {_toml(spec.oracle)}", f"oracle_step = {_toml(float(spec.oracle_step))}",
             f"oracle_walls = {_toml(spec.oracle_walls)}",
             f"oracle_margin = {_toml(spec.oracle_margin)}"]
    if spec.n_control_auto:
        lines.append('n_control = "auto"')
    lines.append("\n[grid]")
    lines += [f"{json.dumps(k)} = {_toml(list(v))}" for k, v in spec.grid]
    return "\n".join(lines) + "\n"
