"""The closed loop of the paper: drive a lap, learn the constraint map, re-optimise, drive again.

A thin host loop over pure pieces:

1. static phase: ``optimize.optimize_raceline`` on the nominal map (M = 1);
2. per lap: the best raceline becomes a ``Reference`` (uniform in u = t/T), the
   simulator drives it with the MPC on the friction field the planner never sees,
   ``feedback.blame`` + ``feedback.map_update`` turn the tracking errors into a
   new map, and CMA-ES continues *warm* (same mean, covariance and step size,
   best re-evaluated on the new map) followed by the gradient polish;
3. after every lap the whole loop state is checkpointed, so a stopped run resumes
   where it was.
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import cmaes, feedback, nurbs, optimize, timing
from jaxrace.config import Config
from jaxrace.constraint_map import ConstraintMap
from jaxrace.grid import Grid, bilinear
from jaxrace.reference import Reference, reference_from_derivatives


class LapRecord(NamedTuple):
    """One row of the per-lap table.

    Attributes:
      lap: lap number (1 = first lap driven, on the static raceline).
      planned_lap_time: lap time of the driven raceline on the map it was planned on [s].
      executed_lap_time: simulated lap time [s] (inf if the lap was not completed).
      max_e_hat: largest tracking error of the lap [m]; mean_e_hat: its mean [m].
      crashed: the car left the corridor.
      map_min, map_max: range of M after the update; cells_updated: cells the update touched.
      generations: total CMA-ES generations when the raceline was planned.
    """

    lap: int
    planned_lap_time: float
    executed_lap_time: float
    max_e_hat: float
    mean_e_hat: float
    crashed: bool
    map_min: float
    map_max: float
    cells_updated: int
    generations: int


class AdaptResult(NamedTuple):
    """Result of ``adapt``.

    Attributes:
      laps: list of LapRecord; theta: final raceline parameters (4n,); spec: NurbsSpec.
      constraint_map: the learned map; history: (G,) best cost per generation over the run;
      feedback_start: generation at which the feedback started (end of the static phase);
      static_lap_time: planned lap time of the static raceline [s];
      paths: executed paths per lap, list of (J_i, 2) arrays;
      references: planned raceline points per lap, list of (K, 2) arrays.
    """

    laps: list
    theta: np.ndarray
    spec: nurbs.NurbsSpec
    constraint_map: ConstraintMap
    history: np.ndarray
    feedback_start: int
    static_lap_time: float
    paths: list
    references: list


def loop_config(config: Config) -> Config:
    """The config the closed loop plans with: ``vehicle.limits`` set from ``adapt.limits``
    (unless that is "vehicle"). ``adapt`` and ``final_raceline`` apply it themselves."""
    lim = config.adapt.limits
    if lim == "vehicle" or lim == config.vehicle.limits:
        return config
    return dataclasses.replace(config, vehicle=dataclasses.replace(config.vehicle, limits=lim))


def feedback_params(config: Config) -> feedback.FeedbackParams:
    """FeedbackParams from the [adapt] section."""
    a = config.adapt
    return feedback.FeedbackParams(e_th=a.e_th, w_plus=a.w_plus, w_minus=a.w_minus, R=a.R, Q=a.Q,
                                   M_min=a.M_min, M_max=a.M_max, e_max=a.e_max,
                                   relative=a.relative_progress)


def reference_of(theta, spec: nurbs.NurbsSpec, cmap: ConstraintMap, v_max: float,
                 n_samples: int, combined: bool = False) -> Reference:
    """The raceline as a ``Reference``: K = n_samples samples c(k/K) with exact derivatives,
    timed by the time scaling on ``cmap`` (``combined``: elliptic limits)."""
    theta = jnp.asarray(theta)
    cs = nurbs.evaluate(theta, spec, n_samples)
    a_par, a_perp = optimize.cmap_limits(cmap, cs.c)
    T = timing.lap_time(cs.d1, cs.d2, a_par, a_perp, v_max, combined)
    return reference_from_derivatives(cs.c, cs.d1, cs.d2, T)


def planning_map(cmap: ConstraintMap, explore: float) -> ConstraintMap:
    """The map the planner optimises on: ``M + explore * sqrt(V)`` (optimism where unsure)."""
    if explore <= 0:
        return cmap
    return cmap._replace(M=cmap.M + explore * jnp.sqrt(cmap.V))


def sim_config_for(lap_time: float, base=None):
    """Simulator settings with room for a lap of up to 1.5 ``lap_time`` [s].

    The step count is rounded up to a multiple of 100 so that the compiled simulator
    is reused while the planned lap time changes from lap to lap.
    """
    from jaxrace import sim as sim_mod

    base = base or sim_mod.SimConfig()
    n = int(math.ceil(1.5 * lap_time / (base.dt * base.substeps) / 100.0)) * 100
    return base._replace(n_steps=n)


def drive_lap(ref: Reference, friction: Grid, track, config: Config, seeds: int = 1,
              sim_config=None):
    """Simulate ``seeds`` laps of ``ref`` in one batch (start offsets of a few cm apart).

    Args:
      sim_config: SimConfig (default ``sim_config_for(ref.T)``).

    Returns:
      LapResult with a leading batch axis (numpy leaves).
    """
    from jaxrace import sim as sim_mod

    scfg = sim_config or sim_config_for(float(ref.T))
    x0 = np.asarray(sim_mod.start_state(ref), dtype=np.float64)
    offsets = np.zeros((seeds, 5))
    if seeds > 1:
        rng = np.random.default_rng(0)
        offsets[1:, :2] = rng.normal(0.0, 0.02, (seeds - 1, 2))
    dtype = ref.xy.dtype
    x0s = jnp.asarray(x0[None] + offsets, dtype)
    refs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (seeds,) + a.shape), ref)
    fr = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a, dtype),
                                                           (seeds,) + jnp.shape(a)), friction)
    sdf = Grid(jnp.asarray(track.sdf, dtype), jnp.asarray(track.sdf_origin, dtype),
               jnp.asarray(track.sdf_resolution, dtype))
    res = sim_mod.simulate_batch(refs, fr, sdf, x0s, config=scfg)
    return jax.tree_util.tree_map(np.asarray, res)


def corridor_geometry(track, cmap: ConstraintMap):
    """Per map node: arc length [m] of its nearest centerline point (NX, NY), and whether
    the node can hold limits of the lap (NX, NY) bool: within one map cell of the corridor
    (the bilinear lookup of points near a wall reads nodes just outside it)."""
    nodes = np.stack(np.meshgrid(*cmap.node_xy(), indexing="ij"), axis=-1)
    node_s = arc_length_of(track, nodes.reshape(-1, 2)).reshape(nodes.shape[:2])
    sdf = np.asarray(bilinear(jnp.asarray(track.sdf), jnp.asarray(track.sdf_origin),
                              float(track.sdf_resolution), jnp.asarray(nodes)))
    return node_s, sdf > -1.5 * float(cmap.resolution)


def arc_length_of(track, xy) -> np.ndarray:
    """(K,) arc length [m] of the nearest centerline point of each point (K, 2)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(np.asarray(track.xy)).query(np.asarray(xy, dtype=np.float64))
    return np.asarray(track.s)[idx]


def learn_from_lap(cmap: ConstraintMap, ref: Reference, lap, config: Config, track=None,
                   geometry=None, progress_scale: float = 1.0):
    """Blame regions + Kalman map update from one executed lap (numpy LapResult without batch axis).

    Args:
      track: the Track; needed for ``config.adapt.spread == "corridor"`` (without it the
        update falls back to the paper's disc).
      geometry: ``corridor_geometry(track, cmap)`` if already computed (it depends only on
        the track and the map grid).
      progress_scale: multiplies ``w_plus`` (``adapt`` lowers it after failures,
        ``config.adapt.failure_backoff``).

    Returns:
      (new ConstraintMap, cells updated, failed): ``failed`` is True where any executed
      sample got a conservative (negative) modulated error, i.e. it reached ``e_th`` or
      ended the lap in a crash (``feedback.blame``'s rule, the trigger of the back-off).
    """
    a = config.adapt
    params = feedback_params(config)
    params = params._replace(w_plus=params.w_plus * float(progress_scale))
    k = ref.xy.shape[0]
    lap_len = float(np.sum(np.linalg.norm(np.diff(np.asarray(ref.xy), axis=0, append=np.asarray(ref.xy)[:1]), axis=1)))
    max_region = max(int(round(a.max_region / lap_len * k)), 1)
    dtype = ref.xy.dtype
    a_par_max, a_perp_max = optimize.cmap_limits(cmap, jnp.asarray(ref.xy))
    util = feedback.limit_utilisation(jnp.asarray(ref.speed), jnp.asarray(ref.curvature),
                                      jnp.asarray(ref.a_par), a_par_max, a_perp_max,
                                      config.vehicle.combined)
    blamed = feedback.blame(jnp.asarray(ref.a_par), jnp.asarray(lap.e_hat, dtype),
                            jnp.asarray(lap.i_min), jnp.asarray(lap.valid), params, max_region,
                            crashed=bool(lap.crashed), form=a.error_form,
                            utilisation=util if a.gate_by_utilisation else None)
    extra = None
    if a.spread == "corridor" and track is not None:
        node_s, in_corridor = geometry if geometry is not None else corridor_geometry(track, cmap)
        extra = feedback.corridor_errors(blamed.error, blamed.measured,
                                         jnp.asarray(arc_length_of(track, ref.xy), dtype),
                                         jnp.asarray(node_s, dtype), jnp.asarray(in_corridor),
                                         float(track.length), a.radius)
    M, V, upd, _ = feedback.map_update(jnp.asarray(cmap.M, dtype), jnp.asarray(cmap.V, dtype),
                                       jnp.asarray(cmap.origin, dtype), float(cmap.resolution),
                                       jnp.asarray(ref.xy), blamed.error, blamed.measured,
                                       a.radius, params,
                                       feedback.window_halfwidth(a.radius, float(cmap.resolution)),
                                       extra_negative=extra)
    new = cmap._replace(M=jnp.asarray(M, cmap.M.dtype), V=jnp.asarray(V, cmap.V.dtype))
    failed = bool(np.any(np.asarray(blamed.modulated)[np.asarray(lap.valid)] < 0))
    return new, int(np.sum(np.asarray(upd))), failed


def _observed(cmap: ConstraintMap, V0: float, reduce) -> float:
    """``reduce`` of M over the cells an update has touched (their V left V0), else of all M."""
    M, V = np.asarray(cmap.M), np.asarray(cmap.V)
    seen = ~np.isclose(V, V0, rtol=1e-6, atol=0.0)
    return float(reduce(M[seen])) if seen.any() else float(reduce(M))


def _save_checkpoint(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **{k: np.asarray(v) for k, v in state.items()})
    tmp.replace(path)


def adapt(track, friction: Grid, config: Config | None = None, *, laps: int | None = None,
          out_dir=None, resume: bool = False, progress: bool = True, explore: float = 0.0,
          static: optimize.RacelineResult | None = None, stream=None) -> AdaptResult:
    """Run the closed loop: static raceline, then ``laps`` rounds of drive -> learn -> re-optimise.

    Args:
      track: Track; friction: Grid of mu (the truth the planner never sees).
      config: Config (its [adapt] section holds the feedback gains).
      laps: laps after the static phase (default config.adapt.laps).
      out_dir: folder for ``adapt_checkpoint.npz`` (written after every lap) and the
        static phase's CMA-ES checkpoint; None: no checkpoints.
      resume: continue from the checkpoint in out_dir if present.
      progress: print one line per lap (and the static phase's progress bar).
      explore: plan on ``M + explore * sqrt(V)`` (0: off).
      static: a finished static phase (``optimize_raceline`` on the nominal map) to start
        from instead of running one (sweeps share it).

    Returns:
      AdaptResult.
    """
    config = loop_config(config or Config())
    stream = stream or sys.stderr
    a = config.adapt
    if static is not None and static.config is not None \
            and static.config.vehicle.limits != config.vehicle.limits:
        raise ValueError(f"adapt: the static raceline was planned with {static.config.vehicle.limits!r} "
                         f"limits, the loop plans with {config.vehicle.limits!r} (adapt.limits); "
                         "optimise it with adapt.loop_config(config)")
    laps = a.laps if laps is None else int(laps)
    spec = optimize.spec_of(config)
    out = Path(out_dir) if out_dir is not None else None
    ckpt = out / "adapt_checkpoint.npz" if out is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    cmap = optimize.default_map(track, config)
    progress_scale = 1.0
    records, paths, refs = [], [], []
    start_lap = 1
    if resume and ckpt is not None and ckpt.is_file():
        z = np.load(ckpt, allow_pickle=False)
        theta = z["theta"]
        cmap = cmap._replace(M=jnp.asarray(z["M"]), V=jnp.asarray(z["V"]))
        if "progress_scale" in z.files:
            progress_scale = float(z["progress_scale"])
        history = z["history"]
        feedback_start = int(z["feedback_start"])
        static_T = float(z["static_T"])
        records = [LapRecord(*row) for row in json.loads(str(z["records"]))]
        records = [r._replace(lap=int(r.lap), crashed=bool(r.crashed), cells_updated=int(r.cells_updated),
                              generations=int(r.generations)) for r in records]
        paths = [z[f"path_{i}"] for i in range(len(records))]
        refs = [z[f"ref_{i}"] for i in range(len(records))]
        cma_state = cmaes.CMAState(*[z[f"cma_{f}"] for f in cmaes.CMAState._fields])
        start_lap = len(records) + 1
        if progress:
            print(f"adapt: resumed after lap {len(records)}", file=stream)
    else:
        if static is None:
            static = optimize.optimize_raceline(
                track, config, cmap, progress=progress,
                checkpoint=(out / "static_checkpoint.npz") if out is not None else None,
                resume=resume)
        theta, history, cma_state = static.theta, static.history, static.cma_state
        feedback_start = int(static.generations)
        static_T = float(static.lap_time)
        if progress:
            print(f"adapt: static raceline {static_T:.3f} s after {feedback_start} generations",
                  file=stream)
    cost = optimize.population_cost(spec, config.optimizer.n_samples, config.vehicle.combined)
    dtype = jnp.float64 if (config.optimizer.dtype == "float64" and jax.config.jax_enable_x64) else jnp.float32
    scfg = sim_config_for(static_T)
    geometry = corridor_geometry(track, cmap) if a.spread == "corridor" else None
    for lap_no in range(start_lap, laps + 1):
        t0 = time.perf_counter()
        plan_map = planning_map(cmap, explore)
        ref = reference_of(theta, spec, plan_map, config.vehicle.v_max, config.optimizer.n_samples,
                           config.vehicle.combined)
        # room for 1.5x the planned lap: a plan slowed by the map must still be able to finish
        # (the step count only grows, in steps of 100, so the simulator rarely recompiles)
        need = sim_config_for(float(ref.T))
        if need.n_steps > scfg.n_steps:
            scfg = need
        lapres = drive_lap(ref, friction, track, config, seeds=a.sim_seeds, sim_config=scfg)
        first = jax.tree_util.tree_map(lambda x: x[0], lapres)
        valid = np.asarray(first.valid)
        cmap, n_upd, failed = learn_from_lap(cmap, ref, first, config, track, geometry,
                                             progress_scale)
        if failed:  # anywhere on the lap: the grip is nearer than the progressive steps assumed
            progress_scale *= a.failure_backoff
        # continue CMA-ES warm on the new map, then polish on it
        plan_map = planning_map(cmap, explore)
        args = optimize.objective_args(track, plan_map, config, dtype)
        res = cmaes.run(cost, theta, config.optimizer.sigma0, objective_args=args,
                        stds=optimize.initial_stds(config), generations=a.generations_per_lap,
                        block=config.optimizer.block, seed=config.optimizer.seed + lap_no,
                        initial_state=cmaes.warm_start(cma_state, theta), elitist_x0=True, objective_dtype=dtype)
        cma_state = res.state
        theta = optimize.polish(np.asarray(res.best_x), track, plan_map, config, steps=a.polish_steps)
        history = np.concatenate([history, np.asarray(res.history)])
        e = np.asarray(first.e_hat)[valid]
        rec = LapRecord(lap=lap_no, planned_lap_time=float(ref.T),
                        executed_lap_time=float(first.lap_time) if bool(first.lap_completed) else math.inf,
                        max_e_hat=float(e.max()) if e.size else math.nan,
                        mean_e_hat=float(e.mean()) if e.size else math.nan,
                        crashed=bool(first.crashed), map_min=_observed(cmap, a.V0, np.min),
                        map_max=_observed(cmap, a.V0, np.max), cells_updated=n_upd,
                        generations=len(history))
        records.append(rec)
        paths.append(np.asarray(first.states)[valid, :2])
        refs.append(np.asarray(ref.xy))
        if progress:
            print(f"lap {lap_no:2d}: planned {rec.planned_lap_time:6.3f} s, executed "
                  f"{rec.executed_lap_time:6.3f} s, max e_hat {rec.max_e_hat:.3f} m"
                  f"{', CRASH' if rec.crashed else ''}; map {rec.map_min:.2f}-{rec.map_max:.2f} "
                  f"({n_upd} cells); {time.perf_counter() - t0:.1f} s", file=stream, flush=True)
        if ckpt is not None:
            state = {"theta": theta, "M": cmap.M, "V": cmap.V,
                     "progress_scale": progress_scale, "history": history,
                     "feedback_start": feedback_start, "static_T": static_T,
                     "records": json.dumps([list(r) for r in records])}
            state.update({f"cma_{f}": getattr(cma_state, f) for f in cmaes.CMAState._fields})
            state.update({f"path_{i}": p for i, p in enumerate(paths)})
            state.update({f"ref_{i}": r for i, r in enumerate(refs)})
            _save_checkpoint(ckpt, state)
    return AdaptResult(laps=records, theta=np.asarray(theta), spec=spec, constraint_map=cmap,
                       history=np.asarray(history), feedback_start=feedback_start,
                       static_lap_time=static_T, paths=paths, references=refs)


def final_raceline(result: AdaptResult, track, config: Config) -> optimize.RacelineResult:
    """The final adapted raceline as an ``optimize.RacelineResult`` (dense-checked on the learned map),
    ready for ``optimize.write_outputs``. ``config`` as given to ``adapt`` (``loop_config``
    is applied here too)."""
    config = loop_config(config)
    cmap = result.constraint_map
    check = optimize.dense_check(result.theta, track, cmap, config)
    terms = optimize.terms_of(result.theta, track, cmap, config)
    return optimize.RacelineResult(
        theta=np.asarray(result.theta), spec=result.spec, lap_time=check.lap_time, check=check,
        cost=terms["cost"], phi_dist=terms["phi_dist"], phi_curv=terms["phi_curv"],
        initial_lap_time=result.static_lap_time, history=np.asarray(result.history),
        evaluations=0, generations=int(len(result.history)), wall_time=math.nan,
        stop_reason="adapt", cma_state=None, constraint_map=cmap, config=config)


def summary(result: AdaptResult) -> dict:
    """Per-lap table and headline figures of an adaptive run (plain dict for JSON)."""
    laps = [dict(r._asdict()) for r in result.laps]
    done = [r for r in result.laps if math.isfinite(r.executed_lap_time)]
    first = result.laps[0].executed_lap_time if result.laps else math.nan
    best = min((r.executed_lap_time for r in done), default=math.nan)
    return {"static_planned_lap_time_s": result.static_lap_time,
            "first_lap_executed_s": first, "best_executed_lap_time_s": best,
            "last_lap_executed_s": result.laps[-1].executed_lap_time if result.laps else math.nan,
            "crashes": int(sum(r.crashed for r in result.laps)),
            "feedback_start_generation": result.feedback_start, "laps": laps}
