"""The dense re-check of a raceline: its limits, clearance and curvature at many more samples
than the optimiser used (``dense_factor`` times, at least every ``DENSE_SPACING`` metres), its
honest lap time there, and the dense samples themselves (``DenseProfiles``, what the figures
and the exported table are made of). Re-exported by ``jaxrace.optimize``."""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import nurbs, timing
from jaxrace.constraint_map import ConstraintMap, scale_at
from jaxrace.grid import bilinear
from jaxrace.objective import ObjectiveParams, objective_terms
from jaxrace.program_cache import cached_jit
from jaxrace.problem import RacelineProblem, map_limits, wide_dtype

#: Tolerances of the dense re-check: clearance below ``margin - CLEARANCE_TOL`` [m] or a
#: curvature above ``kappa_max * (1 + CURVATURE_TOL)`` is reported as a violation.
CLEARANCE_TOL = 0.001
CURVATURE_TOL = 1e-3


class DenseCheck(NamedTuple):
    """The raceline re-checked at many more samples than the optimiser used.

    Attributes:
      n_samples: samples of the check.
      lap_time: minimum feasible lap time at these samples [s] (the honest one).
      lap_time_opt: lap time the optimiser saw (its own samples) [s].
      max_ratio_at_opt: largest limit ratio at ``lap_time_opt`` (> 1: limits exceeded between samples).
      min_clearance: smallest signed distance of the raceline to the walls [m].
      margin: required clearance [m].
      max_curvature: largest |kappa| [1/m]; kappa_max: its limit [1/m].
      feasible: clearance and curvature hold (lap_time is feasible by construction).
      violations: human-readable list of what failed.
      limits: what the lap time was checked against: {"model": "box" | "ellipse",
        "a_par", "a_perp", "v_max" (nominal, m/s^2 and m/s), "map_min", "map_max" (range of
        the scale M along the raceline: 1 and 1 on the nominal map)}.
      nominal_ratios: largest v / v_max, |a_par| / a_par, |a_perp| / a_perp against the
        *nominal* limits at ``lap_time`` (above 1 where a learnt map allowed more), each
        with its arc length ``s_m``.
      worst: where the clearance and the curvature are worst: {"clearance_s_m",
        "curvature_s_m"} [m along the raceline].
      terms: the objective's terms at the optimiser's samples: {"T", "phi_dist", "phi_curv",
        "cost"} (``problem.terms``, computed in the check's program).
      profiles: the dense samples themselves (``DenseProfiles``, numpy), what the figures
        draw, so that no run compiles a second program for them.
    """

    n_samples: int
    lap_time: float
    lap_time_opt: float
    max_ratio_at_opt: float
    min_clearance: float
    margin: float
    max_curvature: float
    kappa_max: float
    feasible: bool
    violations: list
    limits: dict
    nominal_ratios: dict
    worst: dict
    terms: dict | None = None
    profiles: "DenseProfiles | None" = None


class DenseProfiles(NamedTuple):
    """The dense check's samples (uniform in u), each (N,) and float64 unless said.

    Attributes:
      s: arc length from u = 0 [m] (trapezoid on |c'|); length: the lap's [m], the same way;
      c: (N, 2) raceline points [m] (the track's frame);
      v [m/s], a_par, a_perp [m/s^2] (signed): the profiles at the check's lap time;
      a_par_max, a_perp_max: the limits there [m/s^2] (nominal times the map).
    """

    s: np.ndarray
    length: float
    c: np.ndarray
    v: np.ndarray
    a_par: np.ndarray
    a_perp: np.ndarray
    a_par_max: np.ndarray
    a_perp_max: np.ndarray


#: The dense check samples at least every DENSE_SPACING metres (and ``dense_factor`` times the
#: optimiser's samples): with very few optimiser samples a curvature peak between them would
#: otherwise go unseen.
DENSE_SPACING = 0.02


def dense_samples(problem: RacelineProblem) -> int:
    """Samples of the dense check: max(dense_factor * S, lap length / DENSE_SPACING)."""
    o = problem.config.optimizer
    return int(max(o.n_samples * o.dense_factor, math.ceil(float(problem.track.length) / DENSE_SPACING)))


def _dense_arrays(theta, spec: nurbs.NurbsSpec, n_opt: int, n_dense: int, combined: bool,
                  v_max, cmap: ConstraintMap, sdf_values, sdf_origin, sdf_resolution,
                  objective_sdf, params: ObjectiveParams) -> dict:
    """The array work of ``dense_check`` (one compiled program per layout, not one per op):
    the objective's terms and lap time at the optimiser's samples, the lap time at the dense
    samples and the dense profiles there."""
    opt = objective_terms(theta, spec, n_opt, objective_sdf.values, objective_sdf.origin,
                          objective_sdf.resolution, cmap, params, combined=combined)
    T_opt = opt.T      # the lap time the optimiser saw
    dense = nurbs.evaluate(theta, spec, n_dense)
    a_par, a_perp = map_limits(cmap, dense.c)
    T_dense = timing.lap_time(dense.d1, dense.d2, a_par, a_perp, v_max, combined)
    prof = timing.profiles(dense.d1, dense.d2, a_par, a_perp, v_max, T=T_opt, combined=combined)
    at_T = timing.profiles(dense.d1, dense.d2, a_par, a_perp, v_max, T=T_dense, combined=combined)
    return {"T_opt": T_opt, "T_dense": T_dense, "max_ratio_at_opt": jnp.max(prof.ratios),
            "terms": opt._asdict(),
            "c": dense.c, "speed1": jnp.linalg.norm(dense.d1, axis=1),
            "sdf": bilinear(sdf_values, sdf_origin, sdf_resolution, dense.c),
            "kappa": jnp.abs(nurbs.curvature(dense.d1, dense.d2)), "m": scale_at(cmap, dense.c),
            "v": at_T.v, "a_par": at_T.a_par, "a_perp": at_T.a_perp,
            "a_par_max": a_par, "a_perp_max": a_perp}


_dense_arrays_jit = cached_jit(_dense_arrays, static_argnums=(1, 2, 3, 4))


def dense_check(problem: RacelineProblem, theta, cmap: ConstraintMap | None = None) -> DenseCheck:
    """Re-check limits, clearance and curvature at ``dense_samples(problem)`` samples."""
    cmap = problem.cmap if cmap is None else cmap
    spec, config = problem.spec, problem.config
    v = config.vehicle
    dt = wide_dtype()
    track = problem.track
    n_dense = dense_samples(problem)
    cast = lambda tree: jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt), tree)  # noqa: E731
    arr = _dense_arrays_jit(jnp.asarray(theta, dt), spec, config.optimizer.n_samples, n_dense,
                            bool(v.combined), jnp.asarray(v.v_max, dt), cast(cmap),
                            jnp.asarray(track.sdf, dt), jnp.asarray(track.sdf_origin, dt),
                            jnp.asarray(track.sdf_resolution, dt), cast(problem.sdf),
                            cast(problem.params))
    objective = {k: float(a) for k, a in arr.pop("terms").items()}
    arr = {k: np.asarray(a) for k, a in arr.items()}
    T_opt, T_dense = float(arr["T_opt"]), float(arr["T_dense"])
    speed1 = arr["speed1"].astype(np.float64)   # the arc length summed in float64
    s_of = np.concatenate([[0.0], np.cumsum(0.5 * (speed1[1:] + speed1[:-1]) / n_dense)])
    sdf, kappa = arr["sdf"], arr["kappa"]
    min_clear, max_kappa = float(sdf.min()), float(kappa.max())
    i_clear, i_kappa = int(np.argmin(sdf)), int(np.argmax(kappa))
    violations = []
    if min_clear < v.margin - CLEARANCE_TOL:
        xy = arr["c"][i_clear]
        violations.append(f"clearance {min_clear:.3f} m < margin {v.margin:.3f} m at "
                          f"({xy[0]:.2f}, {xy[1]:.2f}), s = {s_of[i_clear]:.2f} m")
    if max_kappa > v.kappa_max * (1 + CURVATURE_TOL):
        violations.append(f"curvature {max_kappa:.3f} 1/m > kappa_max {v.kappa_max:.3f} 1/m at "
                          f"s = {s_of[i_kappa]:.2f} m")
    if not math.isfinite(T_dense):
        violations.append("lap time is not finite")
    nominal = {}
    for name, limit in (("v", v.v_max), ("a_par", v.a_par), ("a_perp", v.a_perp)):
        k = int(np.argmax(np.abs(arr[name])))
        nominal[name] = {"ratio": float(abs(arr[name][k]) / limit), "s_m": float(s_of[k])}
    limits = {"model": v.limits, "a_par": v.a_par, "a_perp": v.a_perp, "v_max": v.v_max,
              "map_min": float(arr["m"].min()), "map_max": float(arr["m"].max())}
    return DenseCheck(n_dense, T_dense, T_opt, float(arr["max_ratio_at_opt"]), min_clear, v.margin,
                      max_kappa, v.kappa_max, not violations, violations, limits, nominal,
                      {"clearance_s_m": float(s_of[i_clear]), "curvature_s_m": float(s_of[i_kappa])},
                      objective, DenseProfiles(s_of, s_of[-1] + 0.5 * (speed1[-1] + speed1[0]) / n_dense,
                                               arr["c"], *(arr[k] for k in (
                          "v", "a_par", "a_perp", "a_par_max", "a_perp_max"))))
