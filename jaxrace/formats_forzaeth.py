"""ForzaETH race_stack ``global_waypoints.json`` (``write_forzaeth_json``, ``read_forzaeth_json``).

The layout of ``planner/global_planner/.../readwrite_global_waypoints.py``
(``write_global_waypoints``): a JSON object with keys ``map_info_str`` ({data: str}),
``est_lap_time`` ({data: float}), ``centerline_markers``, ``centerline_waypoints``,
``global_traj_markers_iqp``, ``global_traj_wpnts_iqp``, ``global_traj_markers_sp``,
``global_traj_wpnts_sp``, ``trackbounds_markers``; each ``*_wpnts*``/``*_waypoints`` is a
``WpntArray`` as ``rosidl_runtime_py.message_to_ordereddict`` writes it (``{header:
{stamp: {sec, nanosec}, frame_id}, wpnts: [...]}``), each waypoint the ``f110_msgs/Wpnt``
fields ``id, s_m, d_m, x_m, y_m, d_right, d_left, psi_rad, kappa_radpm, vx_mps,
ax_mps2``; each ``*_markers`` a ``MarkerArray`` of points (fields as in the published
``stack_master/maps/*/global_waypoints.json``). The stack's reader requires every key, so
all are written; jaxrace has one raceline, which goes under both the ``_iqp`` (the line
the stack races) and the ``_sp`` keys.

psi convention: ForzaETH stores **the heading from +x** (REP 103), i.e. TUM's psi +
pi/2: its global planner converts the TUM optimiser's output with ``conv_psi(psi) = psi +
pi/2`` (wrapped to (-pi, pi], ``global_planner_utils.py``), and the published
``glc_ot_ez/global_waypoints.json`` agrees (waypoint 202 -> 203 moves towards heading
-1.40 rad, listed psi -1.43 and -1.38). So ``psi_rad`` here is ``RacelineSamples.psi``
wrapped to [-pi, pi). ``d_right``/``d_left`` are distances from each waypoint to the
right/left walls (ForzaETH: the shortest distance to each bound polyline; jaxrace writes
the same, see ``jaxrace.evaluate``). ``d_m``: ForzaETH's planner leaves it 0 (its Frenet
frame is the raceline itself); jaxrace writes the signed lateral offset from the
centerline (positive left), which nothing in the stack's waypoint loading reads.
``est_lap_time``: ForzaETH stores its shortest-path estimate there; jaxrace its lap time.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxrace.formats_common import RacelineFormatError, _write_text, wrap_angle

WPNT_FIELDS = ("id", "s_m", "d_m", "x_m", "y_m", "d_right", "d_left", "psi_rad", "kappa_radpm",
               "vx_mps", "ax_mps2")
FORZAETH_KEYS = ("map_info_str", "est_lap_time", "centerline_markers", "centerline_waypoints",
                 "global_traj_markers_iqp", "global_traj_wpnts_iqp", "global_traj_markers_sp",
                 "global_traj_wpnts_sp", "trackbounds_markers")
#: Marker types of visualization_msgs/Marker used in the ForzaETH file.
MARKER_CYLINDER = 3
MARKER_SPHERE = 2
_RIGHT_COLOR = {"r": 0.5, "g": 0.0, "b": 0.5, "a": 1.0}
_LEFT_COLOR = {"r": 0.5, "g": 1.0, "b": 0.0, "a": 1.0}


class Waypoints(NamedTuple):
    """ForzaETH ``f110_msgs/Wpnt`` fields as (N,) arrays (``id`` int, the rest float64).

    ``psi_rad`` is the heading from +x; ``d_right``/``d_left`` [m] wall distances;
    ``d_m`` [m] lateral offset; see the module docstring.
    """

    id: np.ndarray
    s_m: np.ndarray
    d_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    d_right: np.ndarray
    d_left: np.ndarray
    psi_rad: np.ndarray
    kappa_radpm: np.ndarray
    vx_mps: np.ndarray
    ax_mps2: np.ndarray

    @classmethod
    def build(cls, x, y, *, s=None, psi=None, kappa=None, vx=None, ax=None, d_m=None,
              d_right=None, d_left=None) -> "Waypoints":
        """Waypoints from (N,) arrays; fields left out are 0 (as ForzaETH's own centerline)."""
        x = np.asarray(x, np.float64).reshape(-1)
        n = x.shape[0]

        def col(a):
            if a is None:
                return np.zeros(n)
            a = np.asarray(a, np.float64)
            if a.ndim == 0:
                return np.full(n, float(a))
            a = a.reshape(-1)
            if a.shape != (n,):
                raise ValueError(f"Waypoints.build: a column has {a.shape[0]} values, x has {n}")
            return a.copy()

        return cls(id=np.arange(n), s_m=col(s), d_m=col(d_m), x_m=x, y_m=col(y),
                   d_right=col(d_right), d_left=col(d_left), psi_rad=col(psi),
                   kappa_radpm=col(kappa), vx_mps=col(vx), ax_mps2=col(ax))

    @classmethod
    def from_samples(cls, samples, *, d_m=None, d_right=None, d_left=None) -> "Waypoints":
        """Waypoints of a ``RacelineSamples`` (psi is already the heading from +x)."""
        return cls.build(samples.x, samples.y, s=samples.s, psi=wrap_angle(samples.psi),
                         kappa=samples.kappa, vx=samples.vx, ax=samples.ax, d_m=d_m,
                         d_right=d_right, d_left=d_left)


class ForzaethData(NamedTuple):
    """What ``read_forzaeth_json`` returns.

    Attributes:
      raceline: Waypoints of ``global_traj_wpnts_iqp``; shortest_path: of
        ``global_traj_wpnts_sp`` (None if absent); centerline: of ``centerline_waypoints``
        (None if absent); bound_right, bound_left: (K, 2) track-bound points of
        ``trackbounds_markers`` (None if absent); est_lap_time [s] (None if absent);
        map_info: the ``map_info_str`` text ("" if absent).
    """

    raceline: Waypoints
    shortest_path: Waypoints | None
    centerline: Waypoints | None
    bound_right: np.ndarray | None
    bound_left: np.ndarray | None
    est_lap_time: float | None
    map_info: str


# ----------------------------------------------------------------------------- writing

def _header(frame_id: str) -> dict:
    return {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": frame_id}


def _wpnt_array(w: Waypoints, frame_id: str) -> dict:
    n = len(w.x_m)
    rows = []
    for i in range(n):
        row = {"id": int(w.id[i])}
        for f in WPNT_FIELDS[1:]:
            v = float(getattr(w, f)[i])
            if not math.isfinite(v):
                raise ValueError(f"waypoint {i}: {f} is not finite ({v})")
            row[f] = v
        rows.append(row)
    return {"header": _header(frame_id), "wpnts": rows}


def _marker(i: int, x: float, y: float, *, frame_id: str, mtype: int, scale, color: dict,
            z: float = 0.0) -> dict:
    return {"header": _header(frame_id), "ns": "", "id": int(i), "type": int(mtype), "action": 0,
            "pose": {"position": {"x": float(x), "y": float(y), "z": float(z)},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "scale": {"x": float(scale[0]), "y": float(scale[1]), "z": float(scale[2])},
            "color": dict(color), "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False,
            "points": [], "colors": [], "text": "", "mesh_resource": "",
            "mesh_use_embedded_materials": False}


def _trajectory_markers(w: Waypoints, frame_id: str, second: bool = False) -> dict:
    vmax = float(np.max(w.vx_mps)) if len(w.vx_mps) else 0.0
    vmax = vmax if vmax > 0 else 1.0
    color = {"r": 1.0, "g": 1.0 if second else 0.0, "b": 0.0, "a": 1.0}
    return {"markers": [
        _marker(i, w.x_m[i], w.y_m[i], frame_id=frame_id, mtype=MARKER_CYLINDER,
                scale=(0.1, 0.1, w.vx_mps[i] / vmax), color=color, z=0.5 * w.vx_mps[i] / vmax)
        for i in range(len(w.x_m))]}


def _point_markers(xy, frame_id: str, color: dict, start: int = 0) -> list:
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return [_marker(start + i, p[0], p[1], frame_id=frame_id, mtype=MARKER_SPHERE,
                    scale=(0.05, 0.05, 0.05), color=color) for i, p in enumerate(xy)]


def write_forzaeth_json(path, raceline: Waypoints, centerline: Waypoints, bound_right,
                        bound_left, est_lap_time: float, map_info: str = "", *,
                        shortest_path: Waypoints | None = None, frame_id: str = "map") -> Path:
    """Write ForzaETH's ``global_waypoints.json`` (all nine keys, see the module docstring).

    Args:
      path: output file (``global_waypoints.json`` in the stack's map folder).
      raceline: Waypoints of the raceline (``global_traj_wpnts_iqp``), world frame [m].
      centerline: Waypoints of the centerline (``centerline_waypoints``).
      bound_right, bound_left: (K, 2) wall polylines [m] (``trackbounds_markers``: the
        right bound's points first, then the left's, told apart by colour as ForzaETH does).
      est_lap_time: lap time [s] (``est_lap_time``).
      map_info: ``map_info_str`` text.
      shortest_path: Waypoints for the ``_sp`` keys (default: the raceline).
      frame_id: header frame of every message ("map").

    Returns the path. Raises ValueError on non-finite values.
    """
    sp = raceline if shortest_path is None else shortest_path
    lap = float(est_lap_time)
    if not math.isfinite(lap):
        raise ValueError(f"est_lap_time must be finite, got {lap}")
    bounds = _point_markers(bound_right, frame_id, _RIGHT_COLOR)
    bounds += _point_markers(bound_left, frame_id, _LEFT_COLOR, start=len(bounds))
    doc = {
        "map_info_str": {"data": str(map_info)},
        "est_lap_time": {"data": lap},
        "centerline_markers": {"markers": _point_markers(
            np.column_stack([centerline.x_m, centerline.y_m]), frame_id,
            {"r": 0.0, "g": 0.0, "b": 1.0, "a": 1.0})},
        "centerline_waypoints": _wpnt_array(centerline, frame_id),
        "global_traj_markers_iqp": _trajectory_markers(raceline, frame_id),
        "global_traj_wpnts_iqp": _wpnt_array(raceline, frame_id),
        "global_traj_markers_sp": _trajectory_markers(sp, frame_id, second=True),
        "global_traj_wpnts_sp": _wpnt_array(sp, frame_id),
        "trackbounds_markers": {"markers": bounds},
    }
    return _write_text(path, json.dumps(doc, allow_nan=False))


# ----------------------------------------------------------------------------- reading

def _wpnts_from_json(obj, where: str) -> Waypoints:
    if isinstance(obj, dict):
        obj = obj.get("wpnts")
    if not isinstance(obj, list):
        raise RacelineFormatError(f"{where}: expected a WpntArray ({{header, wpnts: [...]}})")
    n = len(obj)
    cols = {f: np.zeros(n) for f in WPNT_FIELDS}
    for i, w in enumerate(obj):
        if not isinstance(w, dict) or "x_m" not in w or "y_m" not in w:
            raise RacelineFormatError(f"{where}: waypoint {i} is not an object with x_m and y_m "
                                      f"(Wpnt fields: {', '.join(WPNT_FIELDS)})")
        for f in WPNT_FIELDS:
            if f in w:
                v = w[f]
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise RacelineFormatError(f"{where}: waypoint {i}: {f} is not a number ({v!r})")
                cols[f][i] = float(v)
    if n and not np.all(np.isfinite(np.column_stack(list(cols.values())))):
        bad = int(np.flatnonzero(~np.all(np.isfinite(np.column_stack(list(cols.values()))), axis=1))[0])
        raise RacelineFormatError(f"{where}: waypoint {bad} has a non-finite value")
    cols["id"] = cols["id"].astype(int)
    return Waypoints(**cols)


def _bounds_from_markers(obj):
    if not isinstance(obj, dict) or not isinstance(obj.get("markers"), list):
        return None, None
    right, left = [], []
    for m in obj["markers"]:
        try:
            p = m["pose"]["position"]
            c = m.get("color", {})
            xy = (float(p["x"]), float(p["y"]))
        except (KeyError, TypeError, ValueError):
            continue
        (left if float(c.get("g", 0.0)) > 0.75 else right).append(xy)
    return (np.asarray(right, np.float64).reshape(-1, 2),
            np.asarray(left, np.float64).reshape(-1, 2))


def _load_json(path):
    path = Path(path)
    if not path.is_file():
        raise RacelineFormatError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise RacelineFormatError(f"{path}: cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise RacelineFormatError(f"{path}: not valid JSON ({exc})") from None


def read_forzaeth_json(path) -> ForzaethData:
    """Read a ForzaETH ``global_waypoints.json`` (as the stack writes it, or as jaxrace does).

    Only ``global_traj_wpnts_iqp`` is required; the other keys are returned when present.
    Raises ``RacelineFormatError`` naming the file and the keys expected.
    """
    doc = _load_json(path)
    if not isinstance(doc, dict) or "global_traj_wpnts_iqp" not in doc:
        raise RacelineFormatError(f"{path}: not a ForzaETH global_waypoints.json: expected the key "
                                  f"global_traj_wpnts_iqp (keys: {', '.join(FORZAETH_KEYS)})")
    race = _wpnts_from_json(doc["global_traj_wpnts_iqp"], f"{path}: global_traj_wpnts_iqp")
    sp = (_wpnts_from_json(doc["global_traj_wpnts_sp"], f"{path}: global_traj_wpnts_sp")
          if "global_traj_wpnts_sp" in doc else None)
    cl = (_wpnts_from_json(doc["centerline_waypoints"], f"{path}: centerline_waypoints")
          if "centerline_waypoints" in doc else None)
    br, bl = _bounds_from_markers(doc.get("trackbounds_markers"))
    lap = doc.get("est_lap_time", {})
    lap = lap.get("data") if isinstance(lap, dict) else None
    lap = float(lap) if isinstance(lap, (int, float)) and not isinstance(lap, bool) else None
    info = doc.get("map_info_str", {})
    info = info.get("data", "") if isinstance(info, dict) else ""
    return ForzaethData(raceline=race, shortest_path=sp, centerline=cl, bound_right=br,
                        bound_left=bl, est_lap_time=lap, map_info=str(info))

