"""The static time-optimal raceline: first curve, CMA-ES, gradient polish, dense re-check.

``optimize(problem)`` is the library entry point behind ``jaxrace optimize``:

1. the first curve: a NURBS fitted to the minimum-curvature path (or the centerline)
   at its time-optimal parameters (``problem.first_curve``);
2. CMA-ES (``jaxrace.cmaes.run``) on ``T + lambda_dist Phi_dist + lambda_curv Phi_curv``,
   the population vmapped through one compiled objective;
3. an optax polish (``polish``) on a soft-max version of the time scaling: the hard
   max has a gradient at one sample only, the soft max at every sample near the
   binding limit;
4. the IPOPT polish (``jaxrace.optimize_nlp``, ``optimizer.nlp_refine``): the time scaling
   as hard constraints on a refined curve with more control points;
5. the dense re-check at ``dense_factor`` times the samples (``dense_check``).

Nothing here prints or writes files: progress goes to a callback, files to
``jaxrace.export``.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import math
import time
import warnings
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxrace import cmaes, nurbs, timing
from jaxrace.constraint_map import ConstraintMap
# the dense re-check lives in its own module; its names stay importable from here
from jaxrace.dense_check import (CLEARANCE_TOL, CURVATURE_TOL, DENSE_SPACING,  # noqa: F401
                                 DenseCheck, DenseProfiles, dense_check, dense_samples)
from jaxrace.min_curvature import mincurv
from jaxrace.objective import ObjectiveParams, objective_terms, penalties
from jaxrace.optimize_nlp import basis_pattern, build_nlp, nlp_factor, nlp_polish
from jaxrace.program_cache import cached_jit
from jaxrace.problem import (CURVATURE_BUFFER, MARGIN_BUFFER, RacelineProblem, first_curve,
                             map_limits, speed_limits, wide_dtype)


class RacelineResult(NamedTuple):
    """Result of ``optimize``.

    Attributes:
      theta: (4n,) NURBS parameters of the best raceline; spec: its NurbsSpec.
      lap_time: dense-checked lap time [s]; check: DenseCheck.
      cost, phi_dist, phi_curv: objective terms at the optimiser's samples.
      initial_lap_time: lap time of the first curve [s]; cma_lap_time: after CMA-ES [s].
      history: (G,) best cost per generation; evaluations, generations: CMA-ES counts.
      wall_time: seconds; stop_reason: CMA-ES stop reason; cma_state: final CMAState (warm starts).
      constraint_map: the map it was optimised on; config: the Config.
      nlp: the IPOPT polish's ``optimize_nlp.NlpPolishResult`` (None when it is off); the
        result's ``spec`` is then the refined one (``theta`` has its 4 n' entries), while
        ``cma_state`` stays at the CMA-ES dimension.
    """

    theta: np.ndarray
    spec: nurbs.NurbsSpec
    lap_time: float
    check: DenseCheck
    cost: float
    phi_dist: float
    phi_curv: float
    initial_lap_time: float
    cma_lap_time: float
    history: np.ndarray
    evaluations: int
    generations: int
    wall_time: float
    stop_reason: str
    cma_state: Any
    constraint_map: ConstraintMap
    config: Any
    nlp: Any = None


# ----------------------------------------------------------------------------- first curve

def initial_path(problem: RacelineProblem) -> np.ndarray:
    """The path the first curve follows (N, 2): the minimum-curvature line, else the centerline."""
    track, config = problem.track, problem.config
    if config.optimizer.init == "mincurv":
        try:
            return np.asarray(mincurv(track, speed_limits(config), margin=config.vehicle.margin).xy)
        except Exception as err:  # a failure of the first path must not stop the optimiser
            warnings.warn(f"minimum-curvature initial path failed ({err}); using the centerline")
    return np.asarray(track.xy)


def initial_theta(problem: RacelineProblem, cmap: ConstraintMap | None = None,
                  path: np.ndarray | None = None) -> np.ndarray:
    """Initial parameters (4n,): the first curve fitted to ``path`` (default ``initial_path``)."""
    return first_curve(problem, initial_path(problem) if path is None else path, cmap)


# ----------------------------------------------------------------------------- CMA-ES

def cma_options(problem: RacelineProblem, generations: int, seed: int) -> dict:
    """Keyword arguments of ``cmaes.run`` for this problem (the one place they are chosen)."""
    o = problem.config.optimizer
    return dict(stds=np.asarray(problem.stds), popsize=problem.popsize, generations=generations,
                block=o.block, seed=seed, elitist_x0=True, objective_dtype=problem.dtype)


def optimize(problem: RacelineProblem, cmap: ConstraintMap | None = None, *, theta0=None,
             callback: Callable | None = None, checkpoint=None, resume: bool = False,
             generations: int | None = None) -> RacelineResult:
    """Optimise the static time-optimal raceline of ``problem`` on ``cmap`` (default: nominal).

    Args:
      theta0: initial parameters (4n,) (default ``initial_theta``).
      callback: called with each ``cmaes.Progress`` (after every compiled block); a
        truthy return stops CMA-ES (the polish and the check still run).
      checkpoint: path of a CMA-ES checkpoint written after every block.
      resume: continue from ``checkpoint`` if it exists (bit-identical to an uninterrupted run).
      generations: overrides ``config.optimizer.generations``.

    Returns:
      RacelineResult (lap time from the dense re-check; a violation there sets
      ``check.feasible = False`` and issues a warning).
    """
    config = problem.config
    o = config.optimizer
    cmap = problem.cmap if cmap is None else cmap
    gens = o.generations if generations is None else int(generations)
    t_start = time.perf_counter()
    theta0 = np.asarray(initial_theta(problem, cmap) if theta0 is None else theta0, np.float64)
    # lap times at the optimiser's samples from the dense check's program, which the run
    # compiles anyway (its own program for these two calls cost a cold run 0.9 s of compile)
    initial_T = dense_check(problem, theta0, cmap).lap_time_opt
    resume_from = checkpoint if (resume and checkpoint and _is_file(checkpoint)) else None
    with _nlp_beside(problem) as ipopt:
        res = cmaes.run(problem.cost_fn(), theta0, o.sigma0,
                        objective_args=problem.objective_args(cmap), callback=callback,
                        checkpoint=checkpoint, resume_from=resume_from,
                        **cma_options(problem, gens, o.seed))
        theta = np.asarray(res.best_x, dtype=np.float64)
        cma_T = dense_check(problem, theta, cmap).lap_time_opt
        if o.polish_steps > 0:
            theta = polish_to_dense_check(problem, polish(problem, theta, cmap), cmap)
        nlp = None
        if o.nlp_refine > 0:
            nlp = nlp_polish(problem, theta, cmap, factor=nlp_factor(problem),
                             per_span=o.nlp_per_span, rounds=o.nlp_rounds, nlp=ipopt.result())
            theta, problem = nlp.theta, dataclasses.replace(problem, spec=nlp.spec)
    check = dense_check(problem, theta, cmap) if nlp is None else nlp.check
    t = check.terms
    if not check.feasible:
        warnings.warn(f"raceline of {problem.track.name} violates the dense check: "
                      + "; ".join(check.violations))
    return RacelineResult(theta=theta, spec=problem.spec, lap_time=check.lap_time, check=check,
                          cost=t["cost"], phi_dist=t["phi_dist"], phi_curv=t["phi_curv"],
                          initial_lap_time=initial_T, cma_lap_time=cma_T,
                          history=np.asarray(res.history), evaluations=int(res.evaluations),
                          generations=int(res.generations),
                          wall_time=time.perf_counter() - t_start, stop_reason=res.stop_reason,
                          cma_state=res.state, constraint_map=cmap, config=config, nlp=nlp)


@contextlib.contextmanager
def _nlp_beside(problem: RacelineProblem):
    """The IPOPT polish's solver built in a thread while CMA-ES and the optax polish run (its
    derivatives take about a second of casadi, which needs only the refined layout); yields
    a future (its result None when the polish is off)."""
    o = problem.config.optimizer
    if o.nlp_refine <= 0 or o.nlp_rounds <= 0:
        done = concurrent.futures.Future()
        done.set_result(None)
        yield done
        return
    n = nlp_factor(problem) * problem.spec.n_control
    cols = basis_pattern(n, o.nlp_per_span, problem.spec.degree)
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="jaxrace-nlp") as pool:
        yield pool.submit(build_nlp, cols, n, bool(problem.combined))


def _is_file(path) -> bool:
    from pathlib import Path
    return Path(path).is_file()


# ----------------------------------------------------------------------------- gradient polish

def smooth_cost(theta, spec: nurbs.NurbsSpec, n_samples: int, sdf, cmap: ConstraintMap,
                params: ObjectiveParams, sharpness, combined: bool = False):
    """Differentiable surrogate of the cost: the max over samples of the time scaling
    replaced by a log-sum-exp of the squared local times (``sharpness`` [1/s^2]).

    The hard max has a gradient at one sample only; the soft max spreads it over all
    samples near the binding limit, which is what a gradient step needs.
    """
    curve = nurbs.evaluate(theta, spec, n_samples)
    a_par, a_perp = map_limits(cmap, curve.c)
    t2 = jnp.max(timing.local_times(curve.d1, curve.d2, a_par, a_perp, params.v_max, combined) ** 2,
                 axis=-1)
    t2_soft = jax.nn.logsumexp(sharpness * t2) / sharpness
    phi_dist, phi_curv = penalties(curve, sdf.values, sdf.origin, sdf.resolution, params)
    return jnp.sqrt(t2_soft) + params.lambda_dist * phi_dist + params.lambda_curv * phi_curv


#: Stages of the gradient polish: (learning rate, sharpness of the soft max relative to T^2).
#: The soft max starts smooth (gradient from many samples) and ends close to the hard max.
POLISH_SCHEDULE = ((3e-3, 30.0), (3e-3, 100.0), (1e-3, 300.0), (1e-3, 1000.0), (3e-4, 3000.0))


def polish_stages(problem: RacelineProblem, theta, cmap: ConstraintMap, per_stage: int,
                  schedule=POLISH_SCHEDULE):
    """optax Adam on ``smooth_cost``, ``per_stage`` steps per stage of ``schedule``
    ((learning rate, sharpness * T^2) pairs; a fresh Adam each stage); returns the
    parameters (4n,) with the lowest hard cost among the start and each stage's end.
    Pure and jittable (``schedule`` static; ``per_stage`` an int or a traced int32 ());
    runs in ``theta``'s dtype."""
    dt = theta.dtype
    cast = lambda a: jnp.asarray(a, dt)  # noqa: E731
    sdf = jax.tree_util.tree_map(cast, problem.sdf)
    cmap = jax.tree_util.tree_map(cast, cmap)
    params = jax.tree_util.tree_map(cast, problem.params)
    spec, S, combined = problem.spec, problem.n_samples, problem.combined

    def hard(th):
        return objective_terms(th, spec, S, sdf.values, sdf.origin, sdf.resolution, cmap, params,
                               combined=combined)

    grad = jax.grad(smooth_cost)

    def stage(carry, schedule):
        current, best, best_cost = carry
        lr, sharpness = schedule
        opt = optax.adam(lr)
        sharp = sharpness / hard(current).T ** 2

        def adam_step(c, _):
            th, state = c
            g = grad(th, spec, S, sdf, cmap, params, sharp, combined)
            upd, state = opt.update(jnp.where(jnp.isfinite(g), g, 0.0), state, th)
            return (optax.apply_updates(th, upd), state), None

        # a loop, not a scan of ``length``: a traced count serves every count with one program
        current, _ = jax.lax.fori_loop(0, per_stage, lambda _, c: adam_step(c, None)[0],
                                       (current, opt.init(current)))
        cost = hard(current).cost
        better = cost < best_cost
        return (current, jnp.where(better, current, best), jnp.where(better, cost, best_cost)), None

    stages = (cast([lr for lr, _ in schedule]), cast([s for _, s in schedule]))
    (_, best, _), _ = jax.lax.scan(stage, (theta, theta, hard(theta).cost), stages)
    return best


#: compiled once per layout (any step count); with the program cache on, traced once per
#: layout and machine
_polish_jit = cached_jit(polish_stages, static_argnums=(4,))


def polish_compiled(problem: RacelineProblem, theta, cmap: ConstraintMap, steps: int,
                    schedule=POLISH_SCHEDULE):
    """``polish_stages`` of ``steps`` Adam steps in all as one compiled program per layout,
    whatever ``steps`` and the problem's lap budget (the static polish and the closed loop's
    replan between laps share it). ``theta`` (4n,) a JAX array; returns one."""
    per_stage = jnp.asarray(polish_per_stage(steps, schedule), jnp.int32)
    # polish_stages casts the map to theta's dtype: cast here, and one program serves a map
    # of either dtype
    cmap = jax.tree_util.tree_map(lambda a: jnp.asarray(a, theta.dtype), cmap)
    return _polish_jit(problem.without_lap_budget(), theta, cmap, per_stage,
                       tuple(tuple(float(v) for v in st) for st in schedule))


#: ``polish_to_dense_check``: the re-polish's share of ``optimizer.polish_steps``.
REPOLISH_SHARE = 0.2


def polish_to_dense_check(problem: RacelineProblem, theta, cmap: ConstraintMap) -> np.ndarray:
    """``theta`` (4n,), or where its dense check fails on curvature or clearance (a hairpin's
    peak or a bulge between the samples, past ``CURVATURE_BUFFER`` / ``MARGIN_BUFFER``), a
    short polish from it with the limit tightened by the overshoot, if that one passes. Why:
    what happens between samples depends on the corner; with a 0.04 rad steering reserve
    JFR_racingv5's line planned at 1.200 1/m peaked at 1.211 against 1.206, and f1_aut's kept
    0.299 m against the 0.3 m margin."""
    check = dense_check(problem, theta, cmap)
    v = problem.config.vehicle
    if check.feasible or not math.isfinite(check.lap_time):
        return theta
    p = problem.params
    over = check.max_curvature / v.kappa_max           # > 1: the peak past the limit
    short = v.margin - check.min_clearance             # > 0: the bulge past the margin
    tight = dataclasses.replace(problem, params=p._replace(
        kappa_max=p.kappa_max / over * (1.0 - CURVATURE_BUFFER) if over > 1.0 else p.kappa_max,
        margin=p.margin + short + MARGIN_BUFFER if short > 0.0 else p.margin))
    steps = max(int(REPOLISH_SHARE * problem.config.optimizer.polish_steps), 1)
    again = polish(tight, theta, cmap, steps=steps)
    return again if dense_check(problem, again, cmap).feasible else theta


def polish_per_stage(steps: int, schedule=POLISH_SCHEDULE) -> int:
    """Adam steps per stage of ``schedule`` for a total of ``steps``."""
    return max(int(steps) // len(schedule), 1)


def polish(problem: RacelineProblem, theta, cmap: ConstraintMap | None = None,
           steps: int | None = None, schedule=POLISH_SCHEDULE) -> np.ndarray:
    """The gradient polish on the host: ``polish_stages`` compiled once per layout.

    Args:
      theta: (4n,) start; cmap: the map (default: the problem's nominal map);
      steps: total Adam steps (default ``optimizer.polish_steps``), split evenly over the
        stages of ``schedule`` (default ``POLISH_SCHEDULE``).
    """
    steps = problem.config.optimizer.polish_steps if steps is None else int(steps)
    theta = np.asarray(theta, dtype=np.float64)
    if steps <= 0:
        return theta
    cmap = problem.cmap if cmap is None else cmap
    out = polish_compiled(problem, jnp.asarray(theta, wide_dtype()), cmap, steps, schedule)
    return np.asarray(out, dtype=np.float64)
