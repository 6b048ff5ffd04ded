"""Friction scenarios of the app: the built-in ones a track offers, scenario files from the
page (TOML or YAML), their validation, the patches as the page draws them, and the table
back as TOML.

Part of the app's state outside the jobs (``jaxrace.app.studio`` re-exports every name);
errors are :class:`jaxrace.app.studio.AppError` or ``ScenarioError`` with the message the
page shows.
"""
from __future__ import annotations

import re
import tomllib
from pathlib import Path

import numpy as np


def scenario_choices(track_name: str) -> list[dict]:
    """Built-in scenarios for a track: generic ones and ``<track>_<name>`` files (short name)."""
    from jaxrace.scenarios import scenario_names
    from jaxrace.track import builtin_names

    names = scenario_names()
    prefixes = tuple(f"{b}_" for b in builtin_names())
    out = [{"name": n, "label": n} for n in names if not n.startswith(prefixes)]
    mine = f"{track_name}_"
    out += [{"name": n[len(mine):], "label": f"{n[len(mine):]} ({track_name})"}
            for n in names if n.startswith(mine)]
    return out


def builtin_scenario_data(name: str, track) -> dict:
    """The table of built-in scenario ``name`` for ``track`` (as read from its TOML)."""
    from jaxrace.app.studio import AppError
    from jaxrace.scenarios import ScenarioError, SCENARIO_DIR, find_scenario

    if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", str(name)):
        raise AppError(f"{str(name)[:80]!r}: not a scenario name")
    try:
        path = find_scenario(name, track.name)
    except ScenarioError as err:
        raise AppError(str(err)) from None
    if path.resolve().parent != SCENARIO_DIR.resolve():
        raise AppError(f"{name!r}: not a built-in scenario")
    data = tomllib.loads(path.read_text())
    data.setdefault("name", name)
    return data


def parse_scenario_text(text: str, filename: str) -> dict:
    """A scenario file's table (TOML, or YAML with ``yaml.safe_load``): ScenarioError if it
    does not parse; validated by ``checked_scenario``."""
    from jaxrace.scenarios import ScenarioError

    try:
        if filename.lower().endswith((".yaml", ".yml")):
            import yaml
            data = yaml.safe_load(text)
        else:
            data = tomllib.loads(text)
    except Exception as err:  # parse errors of either format
        raise ScenarioError(f"{filename}: cannot parse scenario: {err}") from None
    if isinstance(data, dict):
        data.setdefault("name", Path(filename).stem)
    return data


def checked_scenario(data, track, source: str = "scenario"):
    """Validate a scenario table (``scenarios.parse_scenario``) and build its friction field
    on ``track``: (Scenario, Grid). ScenarioError names ``source`` and the problem."""
    from jaxrace import scenarios

    scenario = scenarios.parse_scenario(data, source)
    return scenario, scenarios.friction_field(scenario, track)


def resolved_patches(scenario, track) -> list[dict]:
    """The patches as the page draws them: circles and polygons as given, a ``corner`` patch
    as a circle at the corner ``scenarios.friction_field`` puts it on."""
    from jaxrace import scenarios
    from jaxrace.app.studio import rounded

    corners = [p for p in scenario.patches if p.shape == "corner"]
    centres = {}
    if corners:
        idx = scenarios.tightest_corners(track.xy, track.curvature, max(p.rank for p in corners),
                                         max(p.min_separation for p in corners))
        centres = {p.rank: np.asarray(track.xy)[idx[p.rank - 1]] for p in corners}
    out = []
    for p in scenario.patches:
        d = {"shape": p.shape, "factor": p.factor, "edge": p.edge}
        if p.shape == "polygon":
            d["points"] = [list(q) for q in p.points]
        else:
            c = centres[p.rank] if p.shape == "corner" else p.center
            d.update(center=rounded(c), radius=p.radius)
            if p.shape == "corner":
                d["rank"] = p.rank
        out.append(d)
    return out


def scenario_json(data, track, source: str = "scenario") -> dict:
    """A validated scenario for the page: its table, the drawn patches and the mu range."""
    scenario, field = checked_scenario(data, track, source)
    mu = np.asarray(field.values)
    return {"data": scenario_table(scenario), "patches": resolved_patches(scenario, track),
            "mu": scenario.mu, "mu_min": float(mu.min()), "mu_max": float(mu.max()),
            "name": scenario.name, "description": scenario.description}


def scenario_table(scenario) -> dict:
    """A Scenario back as the table ``parse_scenario`` reads (what ``scenario_toml`` writes)."""
    out = {"name": scenario.name}
    if scenario.description:
        out["description"] = scenario.description
    out["mu"] = scenario.mu
    out["resolution"] = scenario.resolution
    patches = []
    for p in scenario.patches:
        d = {"shape": p.shape}
        if p.shape == "circle":
            d.update(center=list(p.center), radius=p.radius)
        elif p.shape == "polygon":
            d["points"] = [list(q) for q in p.points]
        else:
            d.update(rank=p.rank, radius=p.radius)
            if p.min_separation:
                d["min_separation"] = p.min_separation
        d["factor"] = p.factor
        if p.edge:
            d["edge"] = p.edge
        patches.append(d)
    if patches:
        out["patch"] = patches
    return out


def _toml(value) -> str:
    import json

    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(float(value))
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string (\uXXXX escapes are TOML too)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to a scenario TOML")


def scenario_toml(scenario) -> str:
    """The TOML text of a Scenario, in the format ``scenarios.read_scenario`` reads."""
    table = scenario_table(scenario)
    lines = ["# friction scenario written by jaxrace app (jaxrace adapt --scenario FILE reads it)"]
    for key in ("name", "description", "mu", "resolution"):
        if key in table:
            lines.append(f"{key} = {_toml(table[key])}")
    for patch in table.get("patch", []):
        lines += ["", "[[patch]]"] + [f"{k} = {_toml(v)}" for k, v in patch.items()]
    return "\n".join(lines) + "\n"
