"""What a run leaves behind: the raceline table, the NURBS, the summary, the config, the track.

Every writer here is I/O at the edge of the data flow; the arrays come from
``jaxrace.optimize`` and ``jaxrace.loop``. Outputs of a run folder:

- ``raceline.csv``: ``s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2`` every ~0.05 m
  in the TUM / f1tenth_racetracks layout exactly (three comment lines, ``"; "``, ``psi = 0``
  pointing north, world coordinates), so ``skip_rows=3`` readers load it as it is;
- ``nurbs.json``: the curve (``P, W, U, p, T``);
- ``summary.json``: strict JSON (no NaN: ``null``) with the lap time, the checks, the budget;
- ``config.toml``: the configuration that ran (``--config`` reads it back);
- ``track.csv``: the centerline and widths the run used (``jaxrace export`` reads it);
- ``constraint_map.npz`` (closed loop): ``M, V, origin, resolution`` of the learnt map
  (and ``M_perp, V_perp``, its lateral channel, where ``adapt.limit_map = "split"``).
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxrace import nurbs, timing
from jaxrace.formats import RacelineSamples
from jaxrace.outputs import strict_json


def resample_raceline(theta, spec: nurbs.NurbsSpec, T: float, step: float = 0.05,
                      n_dense: int = 20000, arc_length=None) -> RacelineSamples:
    """Sample the raceline every ~``step`` metres of arc length with its speed and acceleration at T.

    Args:
      theta: (4n,) parameters; spec: NurbsSpec; T: lap time [s].
      step: target spacing [m] (the lap length is divided into an integer number of steps).
      n_dense: samples of u used to invert the arc length.
      arc_length: (s (N,), length) [m] of this curve at u = k / N already (the dense check's
        ``DenseProfiles``), used instead of the n_dense samples.
    """
    if arc_length is None:
        dense = nurbs.curve_from_theta(jnp.asarray(theta), spec, n_dense)
        arc_length = (dense["s"], dense["length"])
    s_table, length = np.asarray(arc_length[0], dtype=np.float64), float(arc_length[1])
    u_dense = np.append(np.arange(len(s_table)) / len(s_table), 1.0)
    s_dense = np.append(s_table, length)
    m = max(int(round(length / step)), 8)
    s = np.arange(m) * length / m
    u = np.interp(s, s_dense, u_dense)
    cs = nurbs.evaluate_at_jit(jnp.asarray(theta), spec, jnp.asarray(u), "auto")
    c, d1, d2 = (np.asarray(a, dtype=np.float64) for a in cs)
    # timing.unit_profiles in numpy: |c'| floored, a_par1 = c'.c'' / |c'|
    v1 = np.sqrt(np.maximum(np.sum(d1 * d1, axis=1), timing.SPEED_FLOOR ** 2))
    ap1 = np.sum(d1 * d2, axis=1) / v1
    return RacelineSamples(s=s, x=c[:, 0], y=c[:, 1], psi=np.arctan2(d1[:, 1], d1[:, 0]),
                           kappa=nurbs.curvature_np(d1, d2), vx=v1 / T, ax=ap1 / T ** 2)


def lap_time_of_samples(s, vx, length: float) -> float:
    """Lap time [s] of a closed raceline table: sum of ds / mean speed over its segments."""
    s = np.asarray(s, dtype=float)
    vx = np.asarray(vx, dtype=float)
    ds = np.diff(np.append(s, length))
    v_seg = 0.5 * (vx + np.roll(vx, -1))
    return float(np.sum(ds / v_seg))


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def write_json(path, obj) -> None:
    """Strict JSON (``allow_nan=False`` after ``strict_json``), written atomically."""
    _atomic_write(Path(path), (json.dumps(strict_json(obj), indent=2, allow_nan=False) + "\n").encode())


def raceline_summary(result, track) -> dict:
    """Plain-dict summary of an ``optimize.RacelineResult`` (what ``summary.json`` holds)."""
    c = result.check
    return {
        "track": track.name,
        "lap_time_s": c.lap_time,
        "lap_time_optimizer_samples_s": c.lap_time_opt,
        "initial_lap_time_s": result.initial_lap_time,
        "cma_lap_time_s": result.cma_lap_time,
        "max_limit_ratio_at_optimizer_time": c.max_ratio_at_opt,
        "min_clearance_m": c.min_clearance,
        "margin_m": c.margin,
        "max_curvature_1pm": c.max_curvature,
        "kappa_max_1pm": c.kappa_max,
        "feasible": bool(c.feasible),
        "violations": list(c.violations),
        "checked_against": c.limits,
        "nominal_limit_ratios": c.nominal_ratios,
        "worst_places": c.worst,
        "clearance_reference": ("the map's pixel edges (signed distance)"
                                if str(getattr(track, "source", "")).lower().endswith((".yaml", ".yml"))
                                else "the corridor's boundary polylines (signed distance)"),
        "dense_samples": c.n_samples,
        "cost": result.cost,
        "phi_dist": result.phi_dist,
        "phi_curv": result.phi_curv,
        "evaluations": result.evaluations,
        "generations": result.generations,
        "stop_reason": result.stop_reason,
        "wall_time_s": result.wall_time,
        "n_control": int(result.spec.n_control),
        "ipopt_polish": None if getattr(result, "nlp", None) is None else {
            "start_lap_time_s": result.nlp.start_lap_time, "lap_time_s": result.nlp.lap_time,
            "n_control": int(result.nlp.spec.n_control), "rounds": result.nlp.rounds,
            "wall_time_s": result.nlp.wall_time},
    }


def write_raceline(result, track, out_dir, *, summary: dict | None = None) -> list[Path]:
    """Write raceline.csv, nurbs.json, summary.json, config.toml and track.csv to out_dir.

    Args:
      result: an ``optimize.RacelineResult``; track: its Track.
      summary: the summary to write (default ``raceline_summary(result, track)``).
    Returns:
      the written paths.
    """
    from jaxrace import config as config_mod
    from jaxrace import formats

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    profiles = result.check.profiles   # the dense check's arc length: no second curve program
    samples = resample_raceline(result.theta, result.spec, result.lap_time, arc_length=None
                                if profiles is None else (profiles.s, profiles.length))
    to_world = getattr(track, "to_world", lambda a: a)
    xy = to_world(np.stack([samples.x, samples.y], 1))
    samples = samples._replace(x=xy[:, 0], y=xy[:, 1])
    paths = [out / "raceline.csv", out / "nurbs.json", out / "summary.json", out / "config.toml",
             out / "track.csv"]
    v = result.config.vehicle
    formats.write_tum_csv(paths[0], samples, f"jaxrace raceline of {track.name}, lap time "
                          f"{result.lap_time:.4f} s",
                          f"ggv: {v.limits} a_par={v.a_par} a_perp={v.a_perp} v_max={v.v_max}"
                          + (" x constraint map" if _learnt(result) else ""))
    nurbs.to_json(paths[1], result.theta, result.spec, result.lap_time)
    write_json(paths[2], raceline_summary(result, track) if summary is None else summary)
    _atomic_write(paths[3], config_mod.dumps(result.config).encode())
    track.to_csv(paths[4])
    return paths


def _learnt(result) -> bool:
    cmap = result.constraint_map
    if cmap is None:
        return False
    channels = [cmap.M] + ([cmap.M_perp] if cmap.split else [])
    return not all(np.allclose(np.asarray(m), 1.0) for m in channels)


def write_constraint_map(cmap, out_dir) -> Path:
    """``constraint_map.npz`` (M, V (NX, NY), origin (2,) [m], resolution () [m]; a split
    map adds its lateral channel M_perp, V_perp) in out_dir."""
    path = Path(out_dir) / "constraint_map.npz"
    tmp = path.with_name(path.name + ".tmp.npz")
    lateral = {}
    if cmap.split:
        lateral = {"M_perp": np.asarray(cmap.M_perp), "V_perp": np.asarray(cmap.V_perp)}
    np.savez(tmp, M=np.asarray(cmap.M), V=np.asarray(cmap.V), origin=np.asarray(cmap.origin),
             resolution=np.asarray(cmap.resolution), **lateral)
    os.replace(tmp, path)
    return path


def write_laps_csv(records, path) -> Path:
    """The per-lap table (one row per ``loop.LapRecord``) as CSV."""
    path = Path(path)
    fields = ["lap", "planned_lap_time", "executed_lap_time", "max_e_hat", "mean_e_hat", "crashed",
              "map_min", "map_max", "cells_updated", "generations", "mpc_slip_mu", "sighting"]
    lines = [",".join(fields)]
    for r in records:
        lines.append(",".join(_csv_value(getattr(r, f)) for f in fields))
    _atomic_write(path, ("\n".join(lines) + "\n").encode())
    return path


def _csv_value(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v)).lower()
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    return f"{v:.6f}" if math.isfinite(v) else ("inf" if v > 0 else "nan")
