"""CMA-ES stopping rules (tutorial Appendix B.3 / pycma values): options, check, names.

:func:`default_stop` -> :class:`StopOptions` (array leaves); :func:`should_stop` is pure
and jit-compiled on a ``CMAState``. Re-exported by :mod:`jaxrace.cmaes.strategy` and
:mod:`jaxrace.cmaes`.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.cmaes.params import CMAParams, float_dtype

if TYPE_CHECKING:
    from jaxrace.cmaes.strategy import CMAState

Array = jax.Array

STOP_REASONS = ("none", "max_generations", "max_evaluations", "ftarget", "tolfun", "tolx",
                "conditioncov", "noeffectcoord", "stagnation", "tolxup", "callback")
"""Names of the stop codes returned by :func:`should_stop` (index = code)."""
RESTART_REASONS = ("tolfun", "tolx", "conditioncov", "noeffectcoord", "stagnation", "tolxup")
"""Stop reasons that count as local convergence and trigger an IPOP restart."""


def default_fun_history(n: int, popsize: int) -> int:
    """Length H of the tolfun history: 10 + ceil(30 n / lambda) generations (as pycma/cmaes)."""
    return 10 + int(math.ceil(30 * n / popsize))


class StopOptions(NamedTuple):
    """Stopping rules (array leaves). See :func:`should_stop`; build with :func:`default_stop`.

    Attributes:
      max_generations: stop after this many generations.
      max_evaluations: stop once this many evaluations are done.
      ftarget: stop when best_f <= ftarget.
      tolfun: stop when the best and worst finite fitness of the last H generations
        (``state.f_hist``) span less than tolfun.
      tolx: stop when sigma * max(sqrt(C_ii), |p_c,i|) < tolx for every i.
      tolconditioncov: stop when cond(C) = (max D / min D)^2 exceeds it (or exceeds
        0.5 / eps of the state dtype, where eigenvalue clipping starts).
      tolstagnation: stop when best_f has not improved for this many generations.
      tolxup: stop when sigma * max(D) exceeds it (divergence).
      noeffectcoord: 1 to stop when adding 0.2 sigma sqrt(C_ii) leaves some mean_i unchanged.
    """

    max_generations: Array
    max_evaluations: Array
    ftarget: Array
    tolfun: Array
    tolx: Array
    tolconditioncov: Array
    tolstagnation: Array
    tolxup: Array
    noeffectcoord: Array


def default_stop(n: int, popsize: int, scale: float = 1.0, **overrides) -> StopOptions:
    """Default stopping rules (tutorial Appendix B.3 / pycma values).

    Args:
      n, popsize: dimension and lambda.
      scale: initial search scale sigma0 * max(stds) [units of x]; tolx = 1e-12 scale
        and tolxup = 1e4 scale.
      **overrides: any StopOptions field; None disables the rule.

    Defaults: no generation/evaluation limit, ftarget -inf, tolfun 1e-12,
    tolconditioncov 1e14, tolstagnation 100 + 100 n^1.5 / lambda, noeffectcoord on.
    """
    unknown = set(overrides) - set(StopOptions._fields)
    if unknown:
        raise TypeError(f"default_stop: unknown option(s) {sorted(unknown)}; "
                        f"allowed: {list(StopOptions._fields)}")
    d = dict(max_generations=np.inf, max_evaluations=np.inf, ftarget=-np.inf, tolfun=1e-12,
             tolx=1e-12 * scale, tolconditioncov=1e14,
             tolstagnation=float(int(100 + 100 * n ** 1.5 / popsize)), tolxup=1e4 * scale,
             noeffectcoord=1.0)
    off = dict(ftarget=-np.inf, tolfun=0.0, tolx=0.0, noeffectcoord=0.0)  # others: inf
    for k, v in overrides.items():
        d[k] = off.get(k, np.inf) if v is None else float(v)
    dt = float_dtype()
    return StopOptions(**{k: jnp.asarray(v, dt) for k, v in d.items()})


def _should_stop(state: CMAState, params: CMAParams, options: StopOptions):
    del params
    dt = state.mean.dtype
    o = jax.tree_util.tree_map(lambda v: jnp.asarray(v, dt), options)
    g = state.generation.astype(dt)
    H = state.f_hist.shape[0]
    diag_std = state.sigma * jnp.sqrt(jnp.diagonal(state.C))
    conds = jnp.stack([
        g >= o.max_generations,                                                  # max_generations
        state.evaluations.astype(dt) >= o.max_evaluations,                       # max_evaluations
        state.best_f <= o.ftarget,                                               # ftarget
        (state.generation >= H)
        & (jnp.max(state.f_hist) - jnp.min(state.f_hist) < o.tolfun),            # tolfun
        jnp.all(jnp.maximum(diag_std, state.sigma * jnp.abs(state.p_c)) < o.tolx),  # tolx
        (jnp.max(state.D) / jnp.min(state.D)) ** 2                               # conditioncov
        > jnp.minimum(o.tolconditioncov, 0.5 / jnp.finfo(dt).eps),
        (o.noeffectcoord > 0) & jnp.any(state.mean == state.mean + 0.2 * diag_std),  # noeffectcoord
        state.stall.astype(dt) >= o.tolstagnation,                               # stagnation
        state.sigma * jnp.max(state.D) > o.tolxup,                               # tolxup
    ])
    stop = jnp.any(conds)
    return stop, jnp.where(stop, jnp.argmax(conds) + 1, 0).astype(jnp.int32)


should_stop = jax.jit(_should_stop)
should_stop.__doc__ = """Check the stopping rules.

Returns:
  (stop () bool, reason () int32): the first rule that holds, in the order of
  :data:`STOP_REASONS` (0 = none). Codes 1-9 are these rules; 10 ("callback") is
  only set by :func:`run`.
"""


def stop_reason_name(code) -> str:
    """Name of a stop code from :func:`should_stop` / :func:`run`."""
    return STOP_REASONS[int(code)]
