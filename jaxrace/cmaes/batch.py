"""``run_batch``: B independent CMA-ES runs in one compiled step (vmapped over a leading axis).

Member b is the same run as :func:`jaxrace.cmaes.runner.run` would make of it (no
restarts). Re-exported by :mod:`jaxrace.cmaes.runner` and :mod:`jaxrace.cmaes`.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.cmaes.host import (Progress, _check_objective_args, _compiled_block, _load_checkpoint,
                                _save_checkpoint, _stop_overrides, _to_numpy)
from jaxrace.cmaes.strategy import (STOP_REASONS, CMAState, StopOptions, batch_init,
                                    default_params, default_popsize, default_stop)


class BatchResult(NamedTuple):
    """Result of :func:`run_batch` (B independent runs).

    Attributes:
      best_x: (B, n); best_f: (B,); state: batched CMAState.
      history: (G, B) best fitness per generation (NaN once a member stopped).
      sigma_history: (G, B).
      evaluations: (B,); generations: (B,); stop_code: (B,); stop_reason: list of B names.
    """

    best_x: np.ndarray
    best_f: np.ndarray
    state: CMAState
    history: np.ndarray
    sigma_history: np.ndarray
    evaluations: np.ndarray
    generations: np.ndarray
    stop_code: np.ndarray
    stop_reason: list


def _batch_x0_seeds(x0, seeds) -> tuple[np.ndarray, np.ndarray]:
    """Validated x0 (B, n) and seeds (B,) of :func:`run_batch`."""
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.ndim == 1:
        if seeds is None:
            raise ValueError("run_batch: give x0 of shape (B, n) or seeds of length B")
        x0 = np.broadcast_to(x0, (len(seeds), x0.size))
    if x0.ndim != 2:
        raise ValueError(f"run_batch: x0 must have shape (B, n), got {x0.shape}")
    Bn = x0.shape[0]
    seeds = np.arange(Bn) if seeds is None else np.asarray(seeds)
    if seeds.shape != (Bn,):
        raise ValueError(f"run_batch: seeds must have shape ({Bn},), got {seeds.shape}")
    return x0, seeds


def _batch_args(objective_args, Bn: int) -> tuple:
    """The per-member objective arguments as arrays with leading axis B."""
    args = tuple(jnp.asarray(a) for a in objective_args)
    for i, a in enumerate(args):
        if a.ndim == 0 or a.shape[0] != Bn:
            raise ValueError(f"run_batch: objective_args[{i}] must have leading axis {Bn}, "
                             f"got shape {a.shape} (put unbatched arrays in shared_args)")
    return args


def _batch_options(n: int, lam: int, s0, st, generations, max_evaluations, stop_over) -> StopOptions:
    """Per-member stopping rules (stacked), each exactly what run() would use for that member."""
    member_opts = [default_stop(n, lam, float(s0[b] * st[b].max()),
                                **{"max_generations": generations,
                                   "max_evaluations": max_evaluations, **stop_over})
                   for b in range(len(s0))]
    return jax.tree_util.tree_map(lambda *v: jnp.stack(v), *member_opts)


def _batch_start(resume_from, x0, s0, st, seeds, params, fun_history):
    """(state, history, sigma history) to start from: a checkpoint's or ``batch_init``."""
    Bn, n = x0.shape
    if resume_from is None:
        return batch_init(x0, s0, params, st, fun_history), np.zeros((0, Bn)), np.zeros((0, Bn))
    state, meta = _load_checkpoint(resume_from)
    if state.mean.shape != (Bn, n):
        raise ValueError(f"resume_from: checkpoint has shape {state.mean.shape}, "
                         f"x0 has {(Bn, n)}")
    if not np.array_equal(meta["seeds"], seeds):
        raise ValueError("resume_from: checkpoint was written with other seeds")
    return state, meta["history"], meta["sigma_history"]


def _batch_blocks(fn, state, params, options, keys, args, shared_args, hist, sig_hist, *,
                  lam, seeds, checkpoint, callback):
    """Compiled blocks until every member stopped (or the callback stops them)."""
    while True:
        g_start = np.asarray(state.generation)
        state, rec, stop_flag, code = fn(state, params, options, keys, args, tuple(shared_args))
        done = int((np.asarray(state.generation) - g_start).max())
        hist = np.concatenate([hist, np.asarray(rec[0])[:done]])
        sig_hist = np.concatenate([sig_hist, np.asarray(rec[1])[:done]])
        code = np.asarray(code).copy()
        if checkpoint is not None:
            _save_checkpoint(checkpoint, state, dict(seeds=seeds, history=hist,
                                                     sigma_history=sig_hist, batch=True))
        if callback is not None:
            prog = Progress(0, lam, _to_numpy(state), hist, np.asarray(state.best_x),
                            np.asarray(state.best_f), np.asarray(state.evaluations))
            if callback(prog):
                code[~np.asarray(stop_flag)] = STOP_REASONS.index("callback")
                return state, hist, sig_hist, code
        if bool(np.all(np.asarray(stop_flag))) or done == 0:
            return state, hist, sig_hist, code


def run_batch(objective: Callable, x0, sigma0, *, objective_args=(), shared_args=(),
              seeds=None, stds=None, popsize: Optional[int] = None,
              generations: Optional[int] = 1000, max_evaluations: Optional[int] = None,
              ftarget: Optional[float] = None, stop: Optional[dict] = None, block: int = 50,
              callback: Optional[Callable[[Progress], Any]] = None, checkpoint=None,
              resume_from=None, active: bool = True, elitist_x0: bool = False,
              params_overrides: Optional[dict] = None, objective_dtype=None,
              fun_history: Optional[int] = None) -> BatchResult:
    """B independent CMA-ES runs in one compiled step (vmapped over a leading axis).

    Member b is the same run as ``run(objective, x0[b], sigma0[b], seed=seeds[b],
    objective_args=[a[b] for a in objective_args] + shared_args, ...)`` (no restarts).

    Args:
      objective: ``f(x, *objective_args_b, *shared_args) -> (lambda,)``, x (lambda, n).
      x0: (B, n) initial means (or (n,) with ``seeds`` giving B).
      sigma0: () or (B,); stds: None, (n,) or (B, n).
      objective_args: arrays with a leading axis B (per-member tracks/scenarios).
      shared_args: arrays shared by all members (not batched).
      seeds: (B,) ints, default 0..B-1.
      Other arguments as in :func:`run`. Members stop individually (frozen in place);
      the loop ends when all have stopped.

    Returns:
      BatchResult.
    """
    _check_objective_args(objective, block)
    x0, seeds = _batch_x0_seeds(x0, seeds)
    Bn, n = x0.shape
    args = _batch_args(objective_args, Bn)
    lam = default_popsize(n) if popsize is None else int(popsize)
    params = default_params(n, lam, active=active, elitist_x0=elitist_x0,
                            **dict(params_overrides or {}))
    s0 = np.broadcast_to(np.asarray(sigma0, np.float64), (Bn,))
    st = np.broadcast_to(np.ones(n) if stds is None else np.asarray(stds, np.float64), (Bn, n))
    options = _batch_options(n, lam, s0, st, generations, max_evaluations,
                             _stop_overrides(stop, ftarget))
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), 0))(jnp.asarray(seeds))
    fn = _compiled_block(objective, objective_dtype, int(block), True)
    state, hist, sig_hist = _batch_start(resume_from, x0, s0, st, seeds, params, fun_history)
    state, hist, sig_hist, code = _batch_blocks(
        fn, state, params, options, keys, args, shared_args, hist, sig_hist, lam=lam,
        seeds=seeds, checkpoint=checkpoint, callback=callback)
    return BatchResult(best_x=np.asarray(state.best_x), best_f=np.asarray(state.best_f),
                       state=state, history=hist, sigma_history=sig_hist,
                       evaluations=np.asarray(state.evaluations),
                       generations=np.asarray(state.generation), stop_code=code,
                       stop_reason=[STOP_REASONS[c] for c in code])
