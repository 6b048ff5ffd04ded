"""The CMA-ES host loop: compiled ``lax.scan`` blocks, callback, checkpoints, restarts, batches.

Everything numeric is in :mod:`jaxrace.cmaes.strategy`; this module only decides
how many generations run per compiled call, what is saved between calls and
when to restart. :func:`run` (one run with IPOP restarts) is here; the pieces it
shares with :func:`run_batch` are in :mod:`jaxrace.cmaes.host`, ``run_batch`` in
:mod:`jaxrace.cmaes.batch` (both re-exported here).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.cmaes.batch import BatchResult, run_batch  # noqa: F401  (re-exported)
from jaxrace.cmaes.host import (Progress, _block_fn, _check_objective_args,  # noqa: F401
                                _compiled_block, _load_checkpoint, _save_checkpoint,
                                _stop_overrides, _to_numpy)
from jaxrace.cmaes.strategy import (STOP_REASONS, RESTART_REASONS, CMAState, StopOptions,
                                    _check_init_args, default_params, default_popsize,
                                    default_stop, init)
from jaxrace.cmaes.strategy import (_should_stop, batch_init, float_dtype,  # noqa: F401
                                    generation_step)

__all__ = ["BatchResult", "CMAResult", "Progress", "run", "run_batch"]


class CMAResult(NamedTuple):
    """Result of :func:`run`.

    Attributes:
      best_x: (n,) best candidate over all restarts; best_f: its fitness.
      state: final CMAState of the last restart.
      history: (G,) best fitness of each generation (all restarts concatenated).
      sigma_history: (G,) step size after each generation.
      restart_history: (G,) restart index of each generation.
      evaluations: total objective evaluations; generations: total generations.
      restarts: restarts done; popsize: lambda of the last restart.
      stop_code / stop_reason: why the last restart stopped (:data:`STOP_REASONS`).
    """

    best_x: np.ndarray
    best_f: float
    state: CMAState
    history: np.ndarray
    sigma_history: np.ndarray
    restart_history: np.ndarray
    evaluations: int
    generations: int
    restarts: int
    popsize: int
    stop_code: int
    stop_reason: str


# --------------------------------------------------------------------------------------
# run: one run with IPOP restarts
# --------------------------------------------------------------------------------------
@dataclass
class _RunRecord:
    """What :func:`run` carries across blocks and restarts (host side, numpy)."""

    best_x: np.ndarray
    lam: int
    best_f: float = np.inf
    restart: int = 0
    evals_before: int = 0
    gens_before: int = 0
    hist: list = field(default_factory=list)
    sig_hist: list = field(default_factory=list)
    rst_hist: list = field(default_factory=list)

    def add_block(self, state: CMAState, rec, done: int) -> None:
        """Append the ``done`` generations of a block; keep the best solution."""
        f_rec, s_rec = np.asarray(rec[0])[:done], np.asarray(rec[1])[:done]
        self.hist.append(f_rec), self.sig_hist.append(s_rec)
        self.rst_hist.append(np.full(done, self.restart))
        if float(state.best_f) < self.best_f:
            self.best_f, self.best_x = float(state.best_f), np.array(state.best_x)
        h, sh, rh = (np.concatenate(self.hist), np.concatenate(self.sig_hist),
                     np.concatenate(self.rst_hist))
        self.hist, self.sig_hist, self.rst_hist = [h], [sh], [rh]

    def meta(self, seed: int) -> dict:
        """The checkpoint's metadata (after ``add_block``)."""
        return dict(seed=seed, restart=self.restart, popsize=self.lam,
                    evals_before=self.evals_before, gens_before=self.gens_before,
                    best_x=self.best_x, best_f=self.best_f, history=self.hist[0],
                    sigma_history=self.sig_hist[0], restart_history=self.rst_hist[0], batch=False)

    def progress(self, state: CMAState) -> Progress:
        return Progress(self.restart, self.lam, _to_numpy(state), self.hist[0], self.best_x.copy(),
                        self.best_f, self.evals_before + int(state.evaluations))

    def result(self, state: CMAState, code: int) -> CMAResult:
        return CMAResult(best_x=self.best_x, best_f=self.best_f, state=state, history=self.hist[0],
                         sigma_history=self.sig_hist[0], restart_history=self.rst_hist[0],
                         evaluations=self.evals_before, generations=self.gens_before,
                         restarts=self.restart, popsize=self.lam, stop_code=code,
                         stop_reason=STOP_REASONS[code])


def _resume_run(record: _RunRecord, resume_from, n: int, seed: int) -> CMAState:
    """Load a :func:`run` checkpoint into ``record``; returns its state."""
    state, meta = _load_checkpoint(resume_from)
    from jaxrace.checkpoint import CheckpointError
    if state.mean.shape != (n,):
        raise CheckpointError(f"resume_from: checkpoint has n = {state.mean.shape}, x0 has n = {n}")
    if int(meta["seed"]) != seed:
        raise CheckpointError(f"resume_from: checkpoint was written with seed "
                              f"{int(meta['seed'])}, run was called with seed {seed}")
    if "batch" in meta and bool(meta["batch"]):
        raise ValueError("resume_from: checkpoint is from run_batch; use run_batch")
    record.restart, record.lam = int(meta["restart"]), int(meta["popsize"])
    record.evals_before, record.gens_before = int(meta["evals_before"]), int(meta["gens_before"])
    record.best_x, record.best_f = np.array(meta["best_x"]), float(meta["best_f"])
    record.hist, record.sig_hist = [meta["history"]], [meta["sigma_history"]]
    record.rst_hist = [meta["restart_history"]]
    return state


def _starting_state(record: _RunRecord, resume_from, initial_state, n: int, seed: int):
    """The state to start from: a checkpoint's, ``initial_state`` or None (``init``)."""
    if resume_from is not None:
        return _resume_run(record, resume_from, n, seed)
    if initial_state is not None:
        state = jax.tree_util.tree_map(jnp.asarray, initial_state)
        if state.mean.shape != (n,):
            raise ValueError(f"initial_state: state has n = {state.mean.shape}, x0 has n = {n}")
        return state
    return None


def _restart_options(record: _RunRecord, n: int, scale: float, generations, max_evaluations,
                     stop_over: dict) -> StopOptions:
    """The stopping rules of the next (re)start: the evaluations left of the total budget."""
    budget = None if max_evaluations is None else max_evaluations - record.evals_before
    return default_stop(n, record.lam, scale, **{"max_generations": generations,
                                                 "max_evaluations": budget, **stop_over})


def _run_blocks(fn, state, params, options, key, args, record: _RunRecord, seed: int,
                checkpoint, callback) -> tuple[CMAState, int]:
    """Compiled blocks of one (re)start until a rule or the callback stops it: (state, code)."""
    while True:
        g_start = int(state.generation)
        state, rec, stop_flag, code = fn(state, params, options, key, args, ())
        done = int(state.generation) - g_start
        record.add_block(state, rec, done)
        code = int(code)
        if checkpoint is not None:
            _save_checkpoint(checkpoint, state, record.meta(seed))
        if callback is not None and callback(record.progress(state)):
            return state, STOP_REASONS.index("callback")
        if bool(stop_flag) or done == 0:
            return state, code


def _restart_due(record: _RunRecord, state: CMAState, code: int, restarts: int,
                 popsize_factor: int, max_evaluations: Optional[int]) -> bool:
    """Close a (re)start in ``record``; True (and the next lambda set) if IPOP restarts."""
    record.evals_before += int(state.evaluations)
    record.gens_before += int(state.generation)
    budget_left = max_evaluations is None or record.evals_before < max_evaluations
    if STOP_REASONS[code] in RESTART_REASONS and record.restart < restarts and budget_left:
        record.restart += 1
        record.lam *= int(popsize_factor)
        return True
    return False


def run(objective: Callable, x0, sigma0, *, objective_args=(), stds=None,
        popsize: Optional[int] = None, generations: Optional[int] = 1000,
        max_evaluations: Optional[int] = None, ftarget: Optional[float] = None,
        stop: Optional[dict] = None, block: int = 50, seed: int = 0,
        callback: Optional[Callable[[Progress], Any]] = None, checkpoint=None, resume_from=None,
        restarts: int = 0, popsize_factor: int = 2, active: bool = True,
        elitist_x0: bool = False, params_overrides: Optional[dict] = None,
        objective_dtype=None, fun_history: Optional[int] = None,
        initial_state: Optional[CMAState] = None) -> CMAResult:
    """Minimise ``objective`` with CMA-ES, many generations per compiled block.

    Args:
      objective: JAX-traceable batched function ``f(x, *objective_args) -> (lambda,)`` for
        x of shape (lambda, n). Pass data (maps, tracks) in objective_args, not by closure:
        changed values then do not recompile. Keep the same function object across calls
        to reuse the compiled block.
      x0: (n,) initial mean; sigma0: initial step size; stds: (n,) per-coordinate
        multipliers (initial std of x_i = sigma0 * stds[i]).
      popsize: lambda of the first run (default 4 + floor(3 ln n)).
      generations: max generations of each (re)start (None: no limit).
      max_evaluations: total evaluation budget over all restarts (None: no limit).
      ftarget: stop when best f <= ftarget.
      stop: dict of :class:`StopOptions` overrides (tolfun, tolx, ...; see default_stop).
      block: generations per compiled ``lax.scan`` block (callback/checkpoint period).
      seed: generation g of restart r samples with fold_in(fold_in(PRNGKey(seed), r), g).
      callback: called with a :class:`Progress` after each block; a truthy return stops.
      checkpoint: path; the full state is saved there (np.savez) after each block.
      resume_from: path of a checkpoint to continue from (same objective, x0 and
        options give a result bit-identical to an uninterrupted run).
      restarts: IPOP restarts: after a local-convergence stop (:data:`RESTART_REASONS`)
        restart from x0 with lambda multiplied by popsize_factor, up to this many times.
      active, elitist_x0, params_overrides: passed to :func:`default_params`.
      objective_dtype: cast the population to this dtype before the objective (e.g.
        float32 objective with a float64 optimiser state).
      fun_history: length of the tolfun history (see :func:`init`).
      initial_state: start from this state instead of ``init`` (e.g. :func:`warm_start` of
        a previous run's final state when the objective changed); its population size
        must equal ``popsize``.

    Returns:
      CMAResult.
    """
    _check_objective_args(objective, block)
    x0, sigma0, stds = _check_init_args(x0, sigma0, stds, where="run")
    n = x0.size
    overrides, stop_over = dict(params_overrides or {}), _stop_overrides(stop, ftarget)
    record = _RunRecord(best_x=x0.copy(), lam=default_popsize(n) if popsize is None else int(popsize))
    scale = sigma0 * float(np.max(stds))
    args = tuple(objective_args)
    fn = _compiled_block(objective, objective_dtype, int(block), False)
    state = _starting_state(record, resume_from, initial_state, n, seed)
    while True:
        params = default_params(n, record.lam, active=active, elitist_x0=elitist_x0, **overrides)
        if state is None:
            state = init(x0, sigma0, params, stds, fun_history)
        options = _restart_options(record, n, scale, generations, max_evaluations, stop_over)
        key = jax.random.fold_in(jax.random.PRNGKey(seed), record.restart)
        state, code = _run_blocks(fn, state, params, options, key, args, record, seed,
                                  checkpoint, callback)
        if not _restart_due(record, state, code, restarts, popsize_factor, max_evaluations):
            return record.result(state, code)
        state = None
