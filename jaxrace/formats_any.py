"""A raceline in any layout jaxrace knows (``read_any_raceline``, for ``jaxrace evaluate``):
TUM / f1tenth_racetracks / jaxrace CSVs, ForzaETH JSON, a jaxrace ``nurbs.json`` or any
CSV with x and y columns.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from jaxrace.formats_common import MIN_RACELINE_POINTS, TUM_COLUMNS, TUM_HEADER, RacelineFormatError
from jaxrace.formats_forzaeth import _wpnts_from_json
from jaxrace.formats_table import (_V_NAMES, _X_NAMES, _Y_NAMES, _is_tum_names, _read_text,
                                   _read_text_table, _Table)


def _close_and_check(path, xy: np.ndarray, v: np.ndarray | None, layout: str):
    n = len(xy)
    if n >= 2:
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        tol = max(1e-9, 1e-3 * float(np.median(seg)))
        if np.linalg.norm(xy[-1] - xy[0]) <= tol:     # a repeated closing point
            xy = xy[:-1]
            v = None if v is None else v[:-1]
            n -= 1
    if n < MIN_RACELINE_POINTS:
        raise RacelineFormatError(f"{path}: {n} raceline points; a lap needs at least "
                                  f"{MIN_RACELINE_POINTS} ({layout} layout)")
    seg = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    dup = np.flatnonzero(seg <= 1e-9 * max(1.0, float(np.ptp(xy, axis=0).max())))
    if dup.size:
        raise RacelineFormatError(f"{path}: points {int(dup[0])} and {int((dup[0] + 1) % n)} "
                                  f"coincide (repeated points are not a path)")
    if v is not None and np.any(v <= 0):
        i = int(np.flatnonzero(v <= 0)[0])
        raise RacelineFormatError(f"{path}: speed must be > 0 at every point, point {i} has {v[i]}")
    return xy, v


def _raceline_from_table(path, t: _Table):
    if t.names:
        ix = next((t.names.index(n) for n in _X_NAMES if n in t.names), None)
        iy = next((t.names.index(n) for n in _Y_NAMES if n in t.names), None)
        iv = next((t.names.index(n) for n in _V_NAMES if n in t.names), None)
        if ix is None or iy is None:
            raise RacelineFormatError(
                f"{path}: columns {', '.join(t.names)}: expected x_m and y_m (TUM / "
                f"f1tenth_racetracks: '{TUM_HEADER[2:]}'; or 'x_m, y_m[, ...]')")
        tum = _is_tum_names(t.names)
    elif t.ncols == len(TUM_COLUMNS):
        ix, iy, iv, tum = 1, 2, 5, True
    elif t.ncols >= 2:
        ix, iy, iv, tum = 0, 1, None, False
    else:
        raise RacelineFormatError(f"{path}: {t.ncols} column(s); expected the TUM raceline columns "
                                  f"'{TUM_HEADER[2:]}' or at least 'x_m, y_m'")
    if tum and not t.header_line and t.n_comments == 3 and t.sep == ";":
        layout = "tum"
    elif tum and not t.header_line and t.n_comments == 1 and t.sep == ";":
        layout = "jaxrace"
    elif tum:
        layout = "f1tenth_racetracks"
    else:
        layout = "xy"
    xy = t.data[:, [ix, iy]].copy()
    v = t.data[:, iv].copy() if iv is not None else None
    xy, v = _close_and_check(path, xy, v, layout)
    return xy, v, layout


def _raceline_from_json(path, doc):
    if isinstance(doc, dict) and all(k in doc for k in ("P", "W", "U", "p", "T")):
        from jaxrace import nurbs

        try:
            theta, spec, T = nurbs.from_json(path)
        except nurbs.CurveFormatError as exc:
            raise RacelineFormatError(str(exc)) from None
        if not (math.isfinite(T) and T > 0):
            raise RacelineFormatError(f"{path}: lap time T must be > 0, got {T}")
        from jaxrace.evaluate import sample_nurbs

        smp = sample_nurbs(theta, spec, T, 0.05)
        xy, v = _close_and_check(path, np.column_stack([smp.x, smp.y]), smp.vx, "nurbs")
        return xy, v, "nurbs"
    wp = None
    if isinstance(doc, dict) and "global_traj_wpnts_iqp" in doc:
        wp = _wpnts_from_json(doc["global_traj_wpnts_iqp"], f"{path}: global_traj_wpnts_iqp")
        raw = doc["global_traj_wpnts_iqp"].get("wpnts", []) if isinstance(
            doc["global_traj_wpnts_iqp"], dict) else []
    elif isinstance(doc, dict) and "wpnts" in doc:
        wp = _wpnts_from_json(doc, f"{path}: wpnts")
        raw = doc["wpnts"]
    elif isinstance(doc, list):
        wp = _wpnts_from_json(doc, f"{path}")
        raw = doc
    if wp is None:
        keys = ", ".join(list(doc)[:8]) if isinstance(doc, dict) else type(doc).__name__
        raise RacelineFormatError(
            f"{path}: JSON ({keys}) is not a raceline: expected a ForzaETH global_waypoints.json "
            f"(global_traj_wpnts_iqp: {{wpnts: [{{x_m, y_m, vx_mps, ...}}]}}) or a jaxrace "
            f"nurbs.json (P, W, U, p, T)")
    has_v = bool(raw) and all(isinstance(w, dict) and "vx_mps" in w for w in raw)
    xy = np.column_stack([wp.x_m, wp.y_m])
    v = wp.vx_mps.copy() if has_v else None
    xy, v = _close_and_check(path, xy, v, "forzaeth")
    return xy, v, "forzaeth"


def read_any_raceline(path) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Read a raceline in any layout jaxrace knows, for ``jaxrace evaluate``.

    Layouts (returned as ``source_layout``):
      "tum": three ``#`` lines, the last ``# s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps;
        ax_mps2``, ``;`` separated (``write_tum_csv``);
      "jaxrace": the same columns under one ``#`` header line (``jaxrace.io.
        write_raceline_csv``; f1tenth_racetracks files with a single header line read the same);
      "f1tenth_racetracks": the TUM columns with other headers (a header line without ``#``,
        other comment counts, commas) or seven unnamed columns;
      "forzaeth": ForzaETH JSON (``global_traj_wpnts_iqp``, also a bare WpntArray or list of
        waypoints);
      "nurbs": a jaxrace ``nurbs.json`` (sampled every 0.05 m at its lap time T);
      "xy": any CSV with named columns ``x_m, y_m`` (or ``x, y``; speed from ``vx_mps``/
        ``v_mps``/``speed`` if present) or unnamed columns whose first two are x, y.

    A repeated closing point is dropped.

    Returns:
      (xy (N, 2) [m], vx (N,) [m/s] or None, source_layout).

    Raises:
      RacelineFormatError (a FileFormatError) naming the file and what was expected: for a
      missing/binary/empty file, invalid JSON, wrong columns, a non-finite value (with its
      line), fewer than ``MIN_RACELINE_POINTS`` points, repeated points or speeds <= 0.
    """
    path = Path(path)
    text = _read_text(path)
    head = text.lstrip()[:1]
    if path.suffix.lower() == ".json" or head in ("{", "["):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RacelineFormatError(f"{path}: not valid JSON ({exc}); expected a ForzaETH "
                                      f"global_waypoints.json or a jaxrace nurbs.json") from None
        return _raceline_from_json(path, doc)
    return _raceline_from_table(path, _read_text_table(path))
