"""ForzaETH speed sectors: where the learnt constraint map departs from 1 along the raceline
(``speed_scaling_sectors``), written as ``speed_scaling.yaml`` (``write_speed_scaling_yaml``).

The ROS 2 parameter file of ForzaETH's ``sector_tuner`` (``stack_master/maps/glc_ot_ez/
speed_scaling.yaml``)::

    /**/sector_tuner:
      ros__parameters:
        global_limit: 1.0
        n_sectors: 2
        Sector0: {start: 0, end: 100, scaling: 1.0, only_FTG: false, no_FTG: false}
        ...

``start``/``end`` are inclusive waypoint indices of ``global_traj_wpnts_iqp``; the stack
multiplies each waypoint's ``vx_mps`` by its sector's ``scaling`` (clipped to
``global_limit``, ``vel_scaler_node.py``). See ``speed_scaling_sectors`` for how jaxrace
derives sectors from the learnt constraint map.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxrace.formats_common import RacelineFormatError, _write_text


class Sector(NamedTuple):
    """One speed-scaling sector: waypoints ``start..end`` (inclusive indices).

    Attributes: start, end: indices; scaling: the ``scaling`` written; m_min, m_mean:
    the constraint map along the sector; s_start, s_end [m]: its arc-length range.
    """

    start: int
    end: int
    scaling: float
    m_min: float
    m_mean: float
    s_start: float
    s_end: float


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs [i, j] (inclusive) of True in a 1-D bool array (not wrapped)."""
    runs, i, n = [], 0, len(mask)
    while i < n:
        if mask[i]:
            j = i
            while j + 1 < n and mask[j + 1]:
                j += 1
            runs.append((i, j))
            i = j + 1
        else:
            i += 1
    return runs


def speed_scaling_sectors(m_along, s, *, tol: float = 0.05, min_length: float = 1.0,
                          scaling: str = "planned") -> list[Sector]:
    """Sectors of a lap where the constraint map along the raceline departs from 1.

    A waypoint departs where ``|M - 1| > tol``; departures shorter than ``min_length``
    [m] are dropped and gaps between departures shorter than ``min_length`` are closed.
    The lap is cut at the ends of the remaining departures, so sectors alternate between
    "nominal" and "departed" and cover every waypoint from 0 to N-1 (ForzaETH's sectors
    are numbered from the start line and do not wrap).

    Args:
      m_along: (N,) M at the raceline's waypoints; s: (N,) their arc length [m].
      tol: departure threshold on |M - 1|.
      min_length: shortest departure / gap kept [m].
      scaling: what each sector's ``scaling`` says:
        "planned" (default): 1.0 everywhere. For a raceline whose ``vx_mps`` was planned
        on this very map (a closed-loop run's raceline) the map is already in the speeds;
        the sectors only mark where it differs, for tuning in the stack.
        "map": ``sqrt(min M)`` of the sector (speeds limited by lateral grip scale with the
        square root of the acceleration limit): for waypoints planned at the nominal limits.

    Returns:
      list of Sector (at least one).
    """
    if scaling not in ("planned", "map"):
        raise ValueError(f"scaling must be 'planned' or 'map', got {scaling!r}")
    m = np.asarray(m_along, np.float64).reshape(-1)
    s = np.asarray(s, np.float64).reshape(-1)
    n = len(m)
    if n == 0 or s.shape != (n,):
        raise ValueError(f"m_along and s must be (N,) with N > 0, got {m.shape} and {s.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("m_along contains non-finite values")
    ds = float(np.median(np.diff(s))) if n > 1 else 1.0
    k_min = max(int(math.ceil(min_length / max(ds, 1e-12))), 1)
    dep = np.abs(m - 1.0) > tol
    # close short gaps, then drop short departures
    for i, j in _runs(~dep):
        if 0 < i and j < n - 1 and (j - i + 1) < k_min:
            dep[i:j + 1] = True
    for i, j in _runs(dep):
        if (j - i + 1) < k_min:
            dep[i:j + 1] = False
    cuts = [0]
    for i in range(1, n):
        if dep[i] != dep[i - 1]:
            cuts.append(i)
    cuts.append(n)
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        seg = m[a:b]
        value = 1.0 if scaling == "planned" else float(math.sqrt(max(float(seg.min()), 0.0)))
        out.append(Sector(start=int(a), end=int(b - 1), scaling=value, m_min=float(seg.min()),
                          m_mean=float(seg.mean()), s_start=float(s[a]), s_end=float(s[b - 1])))
    return out


def write_speed_scaling_yaml(path, sectors: list[Sector], global_limit: float | None = None,
                             comment: str = "") -> Path:
    """Write ForzaETH's ROS 2 ``speed_scaling.yaml`` (``/**/sector_tuner: ros__parameters``).

    Args:
      sectors: from ``speed_scaling_sectors``; global_limit: default the largest scaling
        (at least 1.0 is not implied: the stack clips every sector to it);
      comment: text written as ``#`` lines above the parameters (plus one line per sector
        with its M statistics).
    """
    import yaml

    if not sectors:
        raise ValueError("write_speed_scaling_yaml: no sectors")
    limit = max(s.scaling for s in sectors) if global_limit is None else float(global_limit)
    params = {"global_limit": float(limit), "n_sectors": len(sectors)}
    for i, sec in enumerate(sectors):
        params[f"Sector{i}"] = {"start": int(sec.start), "end": int(sec.end),
                                "scaling": float(sec.scaling), "only_FTG": False, "no_FTG": False}
    lines = [f"# {line}" if line else "#" for line in str(comment).splitlines()]
    lines += [f"# Sector{i}: waypoints {sec.start}-{sec.end}, s {sec.s_start:.2f}-{sec.s_end:.2f} m, "
              f"M min {sec.m_min:.3f} mean {sec.m_mean:.3f}" for i, sec in enumerate(sectors)]
    body = yaml.safe_dump({"/**/sector_tuner": {"ros__parameters": params}}, sort_keys=False)
    return _write_text(path, "\n".join(lines + [body.rstrip("\n")]) + "\n")


def read_speed_scaling_yaml(path) -> tuple[float, list[tuple[int, int, float]]]:
    """(global_limit, [(start, end, scaling), ...]) of a ForzaETH speed_scaling.yaml
    (ROS 2 ``sector_tuner: ros__parameters`` or the flat ROS 1 layout)."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise RacelineFormatError(f"{path}: cannot read speed_scaling YAML ({exc})") from None
    if isinstance(doc, dict) and len(doc) == 1 and "n_sectors" not in doc:
        doc = next(iter(doc.values()))
        if isinstance(doc, dict) and "ros__parameters" in doc:
            doc = doc["ros__parameters"]
    try:
        n = int(doc["n_sectors"])
        out = [(int(doc[f"Sector{i}"]["start"]), int(doc[f"Sector{i}"]["end"]),
                float(doc[f"Sector{i}"]["scaling"])) for i in range(n)]
        return float(doc["global_limit"]), out
    except (KeyError, TypeError, ValueError) as exc:
        raise RacelineFormatError(f"{path}: expected global_limit, n_sectors and SectorI "
                                  f"{{start, end, scaling}} ({exc})") from None
