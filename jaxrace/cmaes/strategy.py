"""CMA-ES as pure JAX functions, after Hansen's tutorial (arXiv:1604.00772).

"The CMA Evolution Strategy: A Tutorial" is cited below as "eq. N". The pieces:

* :func:`default_params` -> :class:`CMAParams`, the strategy constants (eq. 48-58),
  each overridable (:mod:`jaxrace.cmaes.params`). The population size lambda is
  ``params.weights.shape[-1]``: a shape, so ``jit`` sees it as static, while every
  constant is an array leaf (a batch of runs may ``vmap`` over them).
* :func:`init`, :func:`ask`, :func:`tell`, :func:`should_stop`: pure and jit-compiled,
  on a :class:`CMAState` pytree. ``batch_init`` / ``batch_ask`` / ``batch_tell`` are the
  same functions vmapped over a leading axis of states. ``ask`` / ``tell`` (eq. 38-47)
  are here; the state and ``init`` in :mod:`jaxrace.cmaes.state`, the stopping rules in
  :mod:`jaxrace.cmaes.stopping` (all re-exported here).
* :func:`run` / :func:`run_batch` (:mod:`jaxrace.cmaes.runner`): the host loop. Many
  generations per compiled ``lax.scan`` block, a callback, checkpoints, resume, IPOP restarts.

Example::

    def cost(x, track_xy):                      # (lambda, n) -> (lambda,), JAX-traceable
        ...
    res = run(cost, x0, 1.0, stds=stds, objective_args=(track_xy,), popsize=45,
              elitist_x0=True, generations=4000, checkpoint="opt.npz",
              callback=lambda p: print(p.state.generation, p.best_f))
    res.best_x, res.best_f, res.history

    # the same by hand (pure functions, e.g. inside your own jit/scan)
    params = default_params(n, 45)
    state = init(x0, 1.0, params, stds)
    x = ask(key, state, params)
    state = tell(state, params, x, cost(x, track_xy))
    stop, code = should_stop(state, params, default_stop(n, 45))

Conventions:

* Initial distribution ``N(x0, sigma0^2 diag(stds^2))``: ``state.sigma = sigma0`` and
  ``state.C = diag(stds^2)`` exactly, without normalisation (CMA-ES is invariant
  under ``(sigma, C) -> (a sigma, C / a^2)``, so only the product matters).
* ``state.generation`` counts the completed ``tell`` calls (0 before the first). The
  h_sigma rule uses ``1 - (1 - c_sigma)^(2 (g + 1))`` with this g, as in the tutorial;
  the PyPI ``cmaes`` package increments its counter first and so uses g + 1 there.
* Dtypes. The state uses the widest float JAX can make: float64 when
  ``jax_enable_x64`` is on, float32 otherwise. The library never flips that global
  flag. For a float64 covariance with a float32 objective, enable x64 and pass
  ``objective_dtype=jnp.float32`` to :func:`run` (the population is cast before the
  objective is called, the fitness cast back). In float32 the eigenvalues of C are
  clipped to ``[eps32 * max, 1e20]``, so the condition number of C is capped at
  ``1 / eps32 ~ 8e6``: the state stays finite, and the ``conditioncov`` rule stops
  at ``min(tolconditioncov, 0.5 / eps)`` (1e14 in float64, ~4e6 in float32), so an
  ill-conditioned problem in float32 ends with "conditioncov" instead of stalling.
* Non-finite fitness (NaN, +-inf) or a non-finite candidate ranks last, its step is
  zeroed, and it never enters the best solution or the tolfun history.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

# the constants, the stopping rules and the state live in their own modules; re-exported here
from jaxrace.cmaes.params import CMAParams, default_params, default_popsize, float_dtype
from jaxrace.cmaes.state import (EIG_MAX, CMAState, _check_init_args, _decompose,  # noqa: F401
                                 _init, _is_traced, batch_init, init, warm_start)
from jaxrace.cmaes.stopping import (RESTART_REASONS, STOP_REASONS, StopOptions, _should_stop,
                                    default_fun_history, default_stop, should_stop,
                                    stop_reason_name)

__all__ = ["EIG_MAX", "RESTART_REASONS", "SIGMA_MAX", "STOP_REASONS", "CMAParams", "CMAState",
           "StopOptions", "ask", "batch_ask", "batch_init", "batch_should_stop", "batch_tell",
           "default_fun_history", "default_params", "default_popsize", "default_stop",
           "float_dtype", "generation_step", "init", "run_generations", "should_stop",
           "stop_reason_name", "tell", "warm_start"]

Array = jax.Array

SIGMA_MAX = 1e32          # cap on the step size (as the PyPI cmaes package)
_W_EPS = 1e-8             # guards n / ||C^-1/2 y||^2 in eq. 46 (same guard as cmaes)


# --------------------------------------------------------------------------------------
# ask / tell
# --------------------------------------------------------------------------------------
def _ask(key, state: CMAState, params: CMAParams):
    lam, n = params.popsize, state.mean.shape[0]
    dt = state.mean.dtype
    z = jax.random.normal(key, (lam, n), dt)                # (eq. 38) z_k ~ N(0, I)
    y = (z * state.D) @ state.B.T                           # (eq. 39) y_k = B D z_k ~ N(0, C)
    x = state.mean + state.sigma * y                        # (eq. 40) x_k = m + sigma y_k
    # initial-point elitism: the first generation evaluates x0 itself as its last candidate
    first = jnp.logical_and(params.elitist_x0, state.generation == 0)
    return x.at[-1].set(jnp.where(first, state.mean, x[-1]))


ask = jax.jit(_ask)
ask.__doc__ = """Sample a population.

Args:
  key: PRNG key.
  state: CMAState; params: CMAParams.

Returns:
  x: (lambda, n) candidates x_k = m + sigma B D z_k (eq. 38-40). With
  ``params.elitist_x0`` the last candidate of generation 0 is x0 itself.
"""


class _Ranked(NamedTuple):
    """One evaluated generation, prepared for the update (best first)."""

    y: Array          # (lambda, n) steps (x_{i:lambda} - m) / sigma, injected x0 clipped
    mahal2: Array     # (lambda,) ||C^-1/2 y_i:lambda||^2
    f_best: Array     # () best finite fitness of the generation
    f_worst: Array    # () worst finite fitness of the generation
    x_best: Array     # (n,) its candidate
    f0: Array         # () f(x0) once evaluated (elitism)


def _rank(state: CMAState, params: CMAParams, x, f) -> _Ranked:
    """Sort the candidates (non-finite last, zero step), with initial-point elitism."""
    n = state.mean.shape[0]
    dt = state.mean.dtype
    g = state.generation
    inf = jnp.asarray(jnp.inf, dt)
    ok = jnp.isfinite(f) & jnp.all(jnp.isfinite(x), axis=1)
    f = jnp.where(ok, f, inf)                               # non-finite ranks last
    x = jnp.where(ok[:, None], x, state.mean)               # and its step is zero
    f_gen_best = jnp.min(f)
    f_gen_worst = jnp.max(jnp.where(ok, f, -inf))
    x_gen_best = x[jnp.argmin(f)]

    # initial-point elitism (pycma's CMA_elitist='initial'): while no candidate of a
    # generation beats f(x0), x0 replaces the worst candidate (ranking it first), its
    # Mahalanobis step length clipped to sqrt(n) + 2n/(n+2) (Hansen 2011, injection).
    is_elit = params.elitist_x0
    f0 = jnp.where(is_elit & (g == 0), f[-1], state.f0)
    inject = is_elit & (g >= 1) & (f_gen_best > state.f0)
    i_worst = jnp.argmax(f)
    x = x.at[i_worst].set(jnp.where(inject, state.x0, x[i_worst]))
    f = f.at[i_worst].set(jnp.where(inject, state.f0, f[i_worst]))

    order = jnp.argsort(f, stable=True)
    # divisions by a scalar are written as products with its reciprocal: XLA rewrites
    # x / broadcast(s) that way in vmapped programs only, so the batch would differ by ulps
    inv_sigma, inv_D = 1.0 / state.sigma, 1.0 / state.D
    y = (x[order] - state.mean) * inv_sigma                 # y_{i:lambda}, best first
    mahal2 = jnp.sum(((y @ state.B) * inv_D) ** 2, axis=1)  # ||C^-1/2 y_i:lambda||^2
    c_y = math.sqrt(n) + 2 * n / (n + 2)
    scale = jnp.where(inject & (order == i_worst),
                      jnp.minimum(1.0, c_y / jnp.sqrt(mahal2 + _W_EPS)), 1.0)
    return _Ranked(y * scale[:, None], mahal2 * scale ** 2, f_gen_best, f_gen_worst,
                   x_gen_best, f0)


def _update_mean(state: CMAState, params: CMAParams, y):
    """(eq. 41-42): the weighted step <y>_w and the new mean."""
    y_w = jnp.maximum(params.weights, 0.0) @ y              # (eq. 41) <y>_w, positive weights
    return y_w, state.mean + params.c_m * state.sigma * y_w  # (eq. 42) mean update


def _update_step_size(state: CMAState, params: CMAParams, y_w):
    """(eq. 43-44): conjugate evolution path p_sigma and step size sigma."""
    cs = params.c_sigma
    cinv_yw = state.B @ ((state.B.T @ y_w) * (1.0 / state.D))  # C^-1/2 <y>_w = B D^-1 B^T <y>_w
    p_sigma = (1 - cs) * state.p_sigma + jnp.sqrt(cs * (2 - cs) * params.mu_eff) * cinv_yw  # (eq. 43)
    norm_ps = jnp.linalg.norm(p_sigma)
    inv_chi = 1.0 / params.chi_n
    sigma = state.sigma * jnp.exp((cs / params.d_sigma) * (norm_ps * inv_chi - 1))  # (eq. 44)
    return p_sigma, norm_ps, jnp.minimum(sigma, SIGMA_MAX)


def _update_covariance(state: CMAState, params: CMAParams, ranked: _Ranked, y_w, norm_ps):
    """(eq. 45-47): evolution path p_c (stalled by h_sigma) and the covariance C."""
    n = state.mean.shape[0]
    cs, cc = params.c_sigma, params.c_c
    # h_sigma (Heaviside in eq. 45 and 47): stall p_c when ||p_sigma|| is large
    h_sigma = (norm_ps / jnp.sqrt(1 - (1 - cs) ** (2 * (state.generation + 1)))
               < (1.4 + 2 / (n + 1)) * params.chi_n).astype(state.mean.dtype)
    p_c = (1 - cc) * state.p_c + h_sigma * jnp.sqrt(cc * (2 - cc) * params.mu_eff) * y_w  # (eq. 45)
    w, y = params.weights, ranked.y
    w_circ = jnp.where(w >= 0, w, w * n / (ranked.mahal2 + _W_EPS))  # (eq. 46) w_i^o
    delta_h = (1 - h_sigma) * cc * (2 - cc)                 # delta(h_sigma) of eq. 47
    c1, cmu = params.c1, params.c_mu
    C = ((1 + c1 * delta_h - c1 - cmu * jnp.sum(w)) * state.C   # (eq. 47) decay
         + c1 * jnp.outer(p_c, p_c)                             # (eq. 47) rank-one
         + cmu * (y.T * w_circ) @ y)                            # (eq. 47) rank-mu
    return p_c, C


def _tell(state: CMAState, params: CMAParams, x, fitness):
    lam, n = params.popsize, state.mean.shape[0]
    dt = state.mean.dtype
    x = jnp.asarray(x, dt)
    f = jnp.asarray(fitness, dt)
    if x.shape != (lam, n):
        raise ValueError(f"tell: x must have shape ({lam}, {n}), got {x.shape}")
    if f.shape != (lam,):
        raise ValueError(f"tell: fitness must have shape ({lam},), got {f.shape}")
    ranked = _rank(state, params, x, f)
    y_w, mean = _update_mean(state, params, ranked.y)
    p_sigma, norm_ps, sigma = _update_step_size(state, params, y_w)
    p_c, C = _update_covariance(state, params, ranked, y_w, norm_ps)
    C, B, D, eigen_age = _lazy_decompose(state, params, C)

    # never poison the state: keep the old distribution if anything became non-finite
    finite = (jnp.all(jnp.isfinite(mean)) & jnp.isfinite(sigma) & jnp.all(jnp.isfinite(C))
              & jnp.all(jnp.isfinite(B)) & jnp.all(jnp.isfinite(D)) & (sigma > 0)
              & jnp.all(jnp.isfinite(p_sigma)) & jnp.all(jnp.isfinite(p_c)))
    keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
    g = state.generation
    improved = ranked.f_best < state.best_f
    return CMAState(
        mean=keep(mean, state.mean), sigma=keep(sigma, state.sigma), C=keep(C, state.C),
        B=keep(B, state.B), D=keep(D, state.D), p_sigma=keep(p_sigma, state.p_sigma),
        p_c=keep(p_c, state.p_c), generation=g + 1, evaluations=state.evaluations + lam,
        best_x=jnp.where(improved, ranked.x_best, state.best_x),
        best_f=jnp.where(improved, ranked.f_best, state.best_f),
        stall=jnp.where(improved, 0, state.stall + 1).astype(jnp.int32),
        f_hist=state.f_hist.at[g % state.f_hist.shape[0]].set(
            jnp.stack([ranked.f_best, ranked.f_worst])),
        x0=state.x0, f0=ranked.f0, eigen_age=keep(eigen_age, state.eigen_age))


def _lazy_decompose(state: CMAState, params: CMAParams, C):
    """(tutorial, Appendix B) the O(n^2) lazy update: B and D from C only once
    ``params.eigen_gap`` evaluations have passed since the last decomposition; until
    then sampling and C^-1/2 use the older B, D (C itself is updated every tell).
    Returns (C, B, D, eigen_age); ``lax.cond`` skips the eigh when not due (a batch of
    runs under ``vmap`` computes it anyway and selects)."""
    age = state.eigen_age + params.popsize
    due = age > params.eigen_gap

    def fresh(C):
        C, B, D = _decompose(C)
        return C, B, D, jnp.zeros_like(age)

    def stale(C):
        return 0.5 * (C + C.T), state.B, state.D, age

    return jax.lax.cond(due, fresh, stale, C)


tell = jax.jit(_tell)
tell.__doc__ = """Update the distribution from one evaluated population.

Args:
  state: CMAState; params: CMAParams.
  x: (lambda, n) the candidates (normally from :func:`ask`; any points are accepted,
    their steps are recomputed as (x - m) / sigma).
  fitness: (lambda,) values to minimise; NaN/inf rank last and are ignored otherwise.

Returns:
  the new CMAState (eq. 41-47, then the eigen-decomposition of C when the lazy
  update's ``params.eigen_gap`` says it is due).
"""


# batched versions: the same functions vmapped over a leading axis of states
batch_ask = jax.jit(jax.vmap(_ask, in_axes=(0, 0, None)))
batch_ask.__doc__ = "(keys (B,), states (B,...), params) -> x (B, lambda, n): vmapped ask."
batch_tell = jax.jit(jax.vmap(_tell, in_axes=(0, None, 0, 0)))
batch_tell.__doc__ = "(states, params, x (B, lambda, n), f (B, lambda)) -> states: vmapped tell."
batch_should_stop = jax.jit(jax.vmap(_should_stop, in_axes=(0, None, None)))
batch_should_stop.__doc__ = "(states, params, options) -> (stop (B,), reason (B,)): vmapped."


def generation_step(objective, objective_dtype, state, params, options, key, args):
    """One guarded generation: ask, evaluate, tell; a frozen no-op once a rule stops it.

    Args:
      objective: ``f(x (lambda, n), *args) -> (lambda,)``, JAX-traceable.
      objective_dtype: cast the population to it before ``objective`` (None: no cast).
      state, params, options: CMAState, CMAParams, StopOptions.
      key: the run's PRNG key; generation g samples with ``fold_in(key, g)``.

    Returns:
      (new state, (best finite fitness of the generation, new sigma)); NaNs when frozen.
    """
    stop, _ = _should_stop(state, params, options)
    dt = state.mean.dtype
    nan = jnp.asarray(jnp.nan, dt)

    def advance(s):
        x = _ask(jax.random.fold_in(key, s.generation), s, params)
        xe = x if objective_dtype is None else x.astype(objective_dtype)
        f = jnp.asarray(objective(xe, *args))
        if f.shape != (params.popsize,):
            raise ValueError(f"run: objective must map ({params.popsize}, {x.shape[1]}) to "
                             f"({params.popsize},), it returned shape {f.shape}")
        f = f.astype(dt)
        new = _tell(s, params, x, f)
        return new, (jnp.min(jnp.where(jnp.isfinite(f), f, jnp.inf)), new.sigma)

    def frozen(s):
        return s, (nan, nan)

    return lax.cond(stop, frozen, advance, state)


def run_generations(objective, state: CMAState, params: CMAParams, options, key, args=(),
                    length: int = 1, objective_dtype=None):
    """``length`` guarded generations in one ``lax.scan`` (pure: jit/vmap it as you like).

    Returns:
      (final state, (best fitness (length,), sigma (length,)) per generation, NaN once stopped).
    """
    def step(s, _):
        return generation_step(objective, objective_dtype, s, params, options, key, tuple(args))
    return lax.scan(step, state, None, length=length)
