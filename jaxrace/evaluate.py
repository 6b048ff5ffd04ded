"""Score anyone's raceline on a track, and export a jaxrace run for other F1TENTH stacks.

``evaluate_raceline(xy, vx, track, config)`` (behind ``jaxrace evaluate``) takes a closed
path in world coordinates, with or without its own speed profile, and reports, under the
config's ``[vehicle]`` limits:

* the lap time of its own profile (``sum 2 ds / (v_i + v_{i+1})``, constant acceleration
  between points; ``ds`` the arc length of the chord-length periodic spline through the
  points, as ``jaxrace.baselines.speed_profile.closed_path``);
* the lap time of the time-optimal profile along the same path (forward-backward,
  ``speed_profile.speed_profile``, the config's ``vehicle.limits`` model: box by default);
* its own profile's limit use by finite differences along the closed path: ``a_par`` on
  each segment ``(v_{i+1}^2 - v_i^2) / (2 ds_i)``, ``a_perp = v^2 kappa`` at the points,
  and the max ratios to ``a_par``, ``a_perp``, ``v_max`` (and the elliptic combination);
* the minimum clearance to the walls (the track's signed distance, bilinear, in the
  track's local frame, along the spline at 4 samples per segment) against the margin, and
  the max |curvature| against ``kappa_max = tan(delta_max) / wheelbase``;
* optionally a simulated lap (``drive=True``, a friction scenario).

``export_run(run_dir, fmt, ds, out_dir)`` (behind ``jaxrace export``) resamples a run's
NURBS every ``ds`` metres and writes the files of ``jaxrace.formats``.

Modules: the scores are here; the exports live in ``jaxrace.export_run``, the frames,
sampling and distances both use in ``jaxrace.raceline_geometry``, the figure in
``jaxrace.evaluation_plot``. Every name of theirs is importable from here too.

Frames: tracks may carry a local frame (``track.to_local`` / ``track.to_world``, a shift
by ``track.origin_world``); raceline files and every export are in world coordinates,
the sdf, the boundaries and the centerline of a Track in its own frame. Both helpers
fall back to the identity for tracks without the methods.
"""
from __future__ import annotations

import hashlib  # noqa: F401  (importable from here, as before the split)
import json
import math
import uuid  # noqa: F401
from pathlib import Path
from typing import Any, Callable, NamedTuple  # noqa: F401

import numpy as np

from jaxrace.export import lap_time_of_samples  # noqa: F401  (re-exported)
from jaxrace.outputs import strict_json
from jaxrace import formats
from jaxrace.config import Config
from jaxrace.io import FileFormatError  # noqa: F401

from jaxrace import speed_profile as sp  # noqa: E402

# re-exported: the geometry, the exports and the figure
from jaxrace.raceline_geometry import (_limits, _nearest_segments, _nurbs_numpy,  # noqa: F401
                                       _sdf_at, lateral_offset, polyline_distance,
                                       sample_nurbs, to_local, to_world, wall_distances)
from jaxrace.export_run import (EXPORT_FORMATS, ExportError, ExportResult,  # noqa: F401
                                _centerline_waypoints, _curve_frame, _ggv,
                                _load_constraint_map, _read_json, export_run)
from jaxrace.evaluation_plot import plot_evaluation

#: Reported as violations: clearance below ``margin - CLEARANCE_TOL`` [m], curvature above
#: ``kappa_max (1 + CURVATURE_TOL)``, a limit ratio of the raceline's own profile above
#: ``1 + LIMIT_TOL``.
CLEARANCE_TOL = 0.001
CURVATURE_TOL = 1e-3
LIMIT_TOL = 0.01
#: Spline samples per segment of the clearance check.
CLEARANCE_SUBSAMPLES = 4


class Evaluation(NamedTuple):
    """Result of ``evaluate_raceline``; scalars are floats (NaN where not applicable).

    Attributes:
      n_points: N points of the path; length_m: lap length [m].
      lap_time_own_s: lap time of the raceline's own speeds [s] (NaN without speeds).
      lap_time_optimal_s: lap time of the time-optimal profile on the same path [s].
      limits: {"v_max", "a_par", "a_perp", "friction", "kappa_max", "margin"}.
      max_a_par_ratio, max_a_perp_ratio, max_v_ratio, max_combined_ratio: of the own
        profile (NaN without speeds); the combined one is ``sqrt((a_par/A)^2 + (a_perp/B)^2)``.
      min_clearance_m: smallest signed distance to the walls along the path [m] (negative:
        outside the corridor); min_clearance_s_m: where (arc length [m]).
      max_curvature_1pm: max |kappa| [1/m]; kappa_max_1pm: the steering limit [1/m].
      feasible: no violation; violations: list of messages.
      drive: dict of the simulated lap, or None.
      profiles: arrays for figures: s (N,), xy (N, 2) world, kappa (N,), v_opt (N,),
        v_own (N,) or None, a_par_own (N,) (point average of the segment values) or None,
        a_perp_own (N,) or None, s_dense / clearance_dense (M,).
    """

    n_points: int
    length_m: float
    lap_time_own_s: float
    lap_time_optimal_s: float
    limits: dict
    max_a_par_ratio: float
    max_a_perp_ratio: float
    max_v_ratio: float
    max_combined_ratio: float
    min_clearance_m: float
    min_clearance_s_m: float
    max_curvature_1pm: float
    kappa_max_1pm: float
    feasible: bool
    violations: list
    drive: dict | None
    profiles: dict

    def to_dict(self) -> dict:
        """The scalars as a plain dict, NaN/inf as None (strict JSON)."""
        d = {k: v for k, v in self._asdict().items() if k != "profiles"}
        return strict_json(d)


# ----------------------------------------------------------------------------- evaluation

def _check_path(xy, vx):
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < formats.MIN_RACELINE_POINTS:
        raise ValueError(f"evaluate_raceline: xy must be (N >= {formats.MIN_RACELINE_POINTS}, 2), "
                         f"got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("evaluate_raceline: xy contains non-finite values")
    if vx is not None:
        vx = np.asarray(vx, np.float64).reshape(-1)
        if vx.shape != (len(xy),) or not np.all(np.isfinite(vx)) or np.any(vx <= 0):
            raise ValueError(f"evaluate_raceline: vx must be ({len(xy)},) finite and > 0")
    return xy, vx


def evaluate_raceline(xy, vx, track, config: Config | None = None, *, drive: bool = False,
                      scenario: str | None = None, drive_fn: Callable | None = None,
                      n_reference: int = 1000) -> Evaluation:
    """Lap times, limit use, clearance and curvature of a closed raceline on a track.

    Args:
      xy: (N, 2) raceline in world coordinates [m], driving direction, no repeated closing
        point; vx: (N,) its speeds [m/s] or None.
      track: the Track (its sdf is looked up in its own frame: ``to_local``).
      config: limits (``[vehicle]``: v_max, a_par, a_perp, limits, margin, kappa_max).
      drive: also drive a lap in the simulator on ``scenario`` (a friction scenario name or
        file, default ``config.adapt.scenario``), following the raceline's own speeds
        (the time-optimal ones without).
      drive_fn: ``drive_fn(xy_local (N, 2), v (N,), track, config, scenario) -> dict``
        replaces the built-in ``drive_in_simulator`` (same arguments and keys).
      n_reference: samples of the simulator's reference.

    Returns:
      Evaluation.
    """
    config = config or Config()
    xy, vx = _check_path(xy, vx)
    limits = _limits(config)
    veh = config.vehicle
    kappa_max = float(math.tan(veh.delta_max) / veh.wheelbase)
    margin = float(veh.margin)
    path = sp.closed_path(xy)
    prof = sp.speed_profile(path.ds, path.kappa, limits)
    own = _own_profile(vx, path, limits)
    s_dense, clearance = _clearance(xy, path, track)
    k = int(np.argmin(clearance))
    max_kappa = float(np.max(np.abs(path.kappa)))
    violations = own.violations + _path_violations(path, s_dense, clearance, margin, kappa_max)
    drive_info = None
    if drive:
        drive_info = _drive(path, vx, prof, track, config, scenario, drive_fn, n_reference)
    profiles = dict(s=path.s, xy=path.xy, kappa=path.kappa, v_opt=prof.v, v_own=vx,
                    a_par_own=own.a_par, a_perp_own=own.a_perp, s_dense=s_dense,
                    clearance_dense=clearance)
    ratios = own.ratios
    return Evaluation(
        n_points=len(xy), length_m=float(path.length), lap_time_own_s=own.lap_time,
        lap_time_optimal_s=float(prof.lap_time),
        limits=dict(v_max=limits.v_max, a_par=limits.a_par_max, a_perp=limits.a_perp_max,
                    friction=limits.friction, kappa_max=kappa_max, margin=margin),
        max_a_par_ratio=ratios["a_par"], max_a_perp_ratio=ratios["a_perp"],
        max_v_ratio=ratios["v"], max_combined_ratio=ratios["combined"],
        min_clearance_m=float(clearance[k]), min_clearance_s_m=float(s_dense[k]),
        max_curvature_1pm=max_kappa, kappa_max_1pm=kappa_max, feasible=not violations,
        violations=violations, drive=drive_info, profiles=profiles)


class _OwnProfile(NamedTuple):
    """The raceline's own speeds on its path (NaN / None without speeds)."""

    lap_time: float
    a_par: np.ndarray | None   # (N,): point average of the segment values
    a_perp: np.ndarray | None  # (N,)
    ratios: dict               # max ratios to the limits: a_par, a_perp, v, combined
    violations: list


def _own_profile(vx, path, limits) -> _OwnProfile:
    """Lap time and limit use of the speeds ``vx`` along ``path`` (finite differences)."""
    ratios = dict(a_par=math.nan, a_perp=math.nan, v=math.nan, combined=math.nan)
    if vx is None:
        return _OwnProfile(math.nan, None, None, ratios, [])
    violations = []
    v_next = np.roll(vx, -1)
    lap_own = float(np.sum(2.0 * path.ds / (vx + v_next)))
    a_seg = (v_next ** 2 - vx ** 2) / (2.0 * path.ds)
    a_par_pt = 0.5 * (a_seg + np.roll(a_seg, 1))
    a_perp = vx ** 2 * path.kappa
    comb = np.sqrt((a_par_pt / limits.a_par_max) ** 2 + (a_perp / limits.a_perp_max) ** 2)
    ratios = dict(a_par=float(np.max(np.abs(a_seg)) / limits.a_par_max),
                  a_perp=float(np.max(np.abs(a_perp)) / limits.a_perp_max),
                  v=float(np.max(vx)) / limits.v_max, combined=float(np.max(comb)))
    names = {"a_par": "longitudinal acceleration", "a_perp": "lateral acceleration",
             "v": "speed"}
    for key, label in names.items():
        if ratios[key] > 1.0 + LIMIT_TOL:
            violations.append(f"its own {label} reaches {ratios[key]:.3f} x the limit")
    if limits.friction == "ellipse" and ratios["combined"] > 1.0 + LIMIT_TOL:
        violations.append(f"its own combined acceleration reaches {ratios['combined']:.3f} x "
                          f"the friction ellipse")
    return _OwnProfile(lap_own, a_par_pt, a_perp, ratios, violations)


def _clearance(xy, path, track):
    """The signed distance to the walls along the spline through ``xy``, in the track's
    frame, at ``CLEARANCE_SUBSAMPLES`` samples per segment: (s_dense, clearance)."""
    spline, u = sp.closed_spline(xy)
    ud = np.concatenate([np.linspace(u[i], u[i + 1], CLEARANCE_SUBSAMPLES, endpoint=False)
                         for i in range(len(xy))])
    dense_world = spline(ud)
    clearance = _sdf_at(track, to_local(track, dense_world))
    s_dense = np.interp(ud, u, np.append(path.s, path.length))
    return s_dense, clearance


def _path_violations(path, s_dense, clearance, margin: float, kappa_max: float) -> list:
    """The path's own violations: clearance below the margin, curvature above the limit."""
    violations = []
    k = int(np.argmin(clearance))
    min_clear = float(clearance[k])
    if min_clear < margin - CLEARANCE_TOL:
        violations.append(f"clearance {min_clear:.3f} m below the margin {margin:.3f} m at "
                          f"s = {s_dense[k]:.2f} m")
    max_kappa = float(np.max(np.abs(path.kappa)))
    if max_kappa > kappa_max * (1.0 + CURVATURE_TOL):
        i = int(np.argmax(np.abs(path.kappa)))
        violations.append(f"curvature {max_kappa:.3f} 1/m above the steering limit "
                          f"{kappa_max:.3f} 1/m at s = {path.s[i]:.2f} m")
    return violations


def _drive(path, vx, prof, track, config: Config, scenario, drive_fn, n_reference: int) -> dict:
    """The simulated lap of ``evaluate_raceline(drive=True)``: its own speeds, else the
    time-optimal ones, on ``scenario`` (default ``config.adapt.scenario``)."""
    scen = scenario if scenario is not None else config.adapt.scenario
    v_drive = vx if vx is not None else prof.v
    fn = drive_fn or drive_in_simulator
    drive_info = dict(fn(to_local(track, path.xy), v_drive, track, config, scen,
                         **({} if drive_fn else {"n_reference": n_reference})))
    drive_info.setdefault("scenario", str(scen))
    drive_info.setdefault("profile", "own" if vx is not None else "optimal")
    return drive_info


def drive_in_simulator(xy_local, v, track, config: Config, scenario: str,
                       n_reference: int = 1000) -> dict:
    """One simulated lap of a raceline with its speeds (the current simulator API).

    The path and speeds become a ``Reference`` uniform in time (constant acceleration
    between points, ``speed_profile.to_reference``); the MPC drives it from a flying start
    on the scenario's friction field (``jaxrace.scenarios.load_scenario``), with a lap
    budget of 1.5 x (``[sim] lap_budget`` x) the planned lap time.

    Args:
      xy_local: (N, 2) path in the track's frame [m]; v: (N,) speeds [m/s];
      track, config, scenario: as ``evaluate_raceline``.

    Returns:
      {"scenario", "planned_lap_time_s", "lap_completed", "lap_time_s" (None if not
      completed), "crashed", "max_tracking_error_m", "mean_tracking_error_m"}.
    """
    import jax.numpy as jnp

    from jaxrace import scenarios
    from jaxrace import sim as sim_mod
    from jaxrace.grid import Grid

    xy_local = np.asarray(xy_local, np.float64)
    v = np.asarray(v, np.float64)
    path = sp.closed_path(xy_local)
    dt = 2.0 * path.ds / (v + np.roll(v, -1))
    base = sp.BaselineResult(name="evaluate", xy=xy_local, v=v, s=path.s,
                             ax=(np.roll(v, -1) ** 2 - v ** 2) / (2.0 * path.ds),
                             lap_time=float(dt.sum()), info={})
    ref = sp.to_reference(base, n_samples=int(n_reference))
    T = float(ref.T)
    friction = scenarios.load_scenario(scenario, track)
    from jaxrace import problem

    settings = problem.sim_settings(config, problem.lap_steps(config, T))
    vehicle = problem.vehicle_params(config)
    weights = problem.mpc_weights(config)
    dtype = ref.xy.dtype
    sdf = Grid(jnp.asarray(track.sdf, dtype), jnp.asarray(track.sdf_origin, dtype),
               jnp.asarray(track.sdf_resolution, dtype))
    x0 = sim_mod.start_state(ref, vehicle)
    lap = sim_mod.simulate_jit(ref, friction, sdf, x0, vehicle, weights, config=settings,
                               plant_params=problem.plant_params(config))
    valid = np.asarray(lap.valid)
    e = np.asarray(lap.e_hat)[valid]
    done = bool(lap.lap_completed)
    return {"scenario": str(scenario), "planned_lap_time_s": T, "lap_completed": done,
            "lap_time_s": float(lap.lap_time) if done else None, "crashed": bool(lap.crashed),
            "spun": bool(lap.spun), "plant": config.sim.plant,
            "max_tracking_error_m": float(e.max()) if e.size else None,
            "mean_tracking_error_m": float(e.mean()) if e.size else None}


def write_evaluation(evaluation: Evaluation, track, out_dir, *, source: str | None = None,
                     layout: str | None = None, plots: bool = True) -> list[Path]:
    """Write ``evaluation.json`` (strict JSON: NaN/inf as null) and ``evaluation.png``.

    Returns the paths written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"raceline": source, "layout": layout, "track": getattr(track, "name", None)}
    doc.update(evaluation.to_dict())
    path = out / "evaluation.json"
    with formats.atomic_path(path) as tmp:
        tmp.write_text(json.dumps(strict_json(doc), indent=2, allow_nan=False))
    files = [path]
    if plots:
        files.append(plot_evaluation(evaluation, track, out / "evaluation.png"))
    return files
