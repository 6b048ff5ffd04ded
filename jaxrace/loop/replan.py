"""The replan between laps: warm CMA-ES on the updated map, then the gradient polish (step 3
of ``jaxrace.loop``'s lap). ``replan`` is one pure function; what runs each piece is a
``ReplanPrograms``: traced into the caller (``step``), or the static phase's compiled
programs (``loop.host_step``), so both run the same arithmetic."""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from jaxrace import cmaes
from jaxrace.constraint_map import ConstraintMap
from jaxrace.optimize import polish_per_stage, polish_stages
from jaxrace.problem import RacelineProblem


def replan_settings(problem: RacelineProblem):
    """(CMAParams, StopOptions) of the warm CMA-ES between laps."""
    o, a = problem.config.optimizer, problem.config.adapt
    n, lam = problem.spec.size, problem.popsize
    params = cmaes.default_params(n, lam, elitist_x0=True)
    options = cmaes.default_stop(n, lam, o.sigma0 * max(o.std_control, o.std_weight, o.std_knot),
                                 max_generations=a.generations_per_lap, max_evaluations=None)
    return params, options


class ReplanPrograms(NamedTuple):
    """What ``replan`` runs, each a callable: ``warm_start(cma, theta)``,
    ``generations(state, params, options, key, args) -> (state, (best, sigma))`` and
    ``polish(problem, theta, plan, steps)``. ``inline_programs`` traces them into the caller's
    program; ``loop.host_step`` passes the static phase's compiled ones."""

    warm_start: Callable
    generations: Callable
    polish: Callable


def inline_programs(problem: RacelineProblem) -> ReplanPrograms:
    """``replan``'s pieces as plain functions (traced into ``step``)."""
    def generations(state, params, options, key, args):
        return cmaes.run_generations(problem.cost_fn(), state, params, options, key, args,
                                     length=max(problem.config.adapt.generations_per_lap, 1),
                                     objective_dtype=problem.dtype)

    def polish(problem, theta, plan, steps):
        return polish_stages(problem, theta, plan, polish_per_stage(steps))

    return ReplanPrograms(cmaes.warm_start, generations, polish)


def replan(problem: RacelineProblem, theta, cma_state: cmaes.CMAState, plan: ConstraintMap, key,
           programs: ReplanPrograms | None = None):
    """Warm CMA-ES (``adapt.generations_per_lap`` generations) then the polish on ``plan``
    (``programs``: how each piece runs, default ``inline_programs``).

    Returns:
      (theta (4n,), CMAState, history (G,) best cost per generation).
    """
    a = problem.config.adapt
    run = inline_programs(problem) if programs is None else programs
    params, options = replan_settings(problem)
    state, (history, _) = run.generations(run.warm_start(cma_state, theta), params, options, key,
                                          problem.objective_args(plan))
    best = jnp.where(state.best_f < jnp.inf, state.best_x, theta)
    if a.polish_steps > 0:
        best = run.polish(problem, best, plan, a.polish_steps)
    return best, state, history
