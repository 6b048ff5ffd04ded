"""CMA-ES state: the :class:`CMAState` pytree, its initialisation and warm start.

``C0 = diag(stds^2)`` and ``sigma0`` exactly (see the conventions of
:mod:`jaxrace.cmaes.strategy`); the eigen-decomposition with clipped eigenvalues
(``_decompose``) is shared with ``tell``. Re-exported by :mod:`jaxrace.cmaes.strategy`
and :mod:`jaxrace.cmaes`.
"""
from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.cmaes.params import CMAParams, float_dtype
from jaxrace.cmaes.stopping import default_fun_history

Array = jax.Array

EIG_MAX = 1e20            # upper clip of the eigenvalues of C


class CMAState(NamedTuple):
    """State of one CMA-ES run (a pytree; batch it with a leading axis).

    Attributes:
      mean: (n,) distribution mean m.
      sigma: () step size.
      C: (n, n) covariance matrix (symmetric, eigenvalues clipped).
      B: (n, n) eigenvectors of C (columns); D: (n,) square roots of its eigenvalues.
      p_sigma: (n,) conjugate evolution path; p_c: (n,) evolution path.
      generation: () int32, completed tell calls.
      evaluations: () int32, objective evaluations so far (lambda per tell).
      best_x: (n,) best candidate seen; best_f: () its fitness (+inf before any finite one).
      stall: () int32, generations since best_f last improved (the stagnation rule).
      f_hist: (H, 2) ring buffer of the best and worst finite fitness of the last H
        generations (the tolfun rule), row ``g % H`` written by the g-th tell.
      x0: (n,) initial point; f0: () its fitness once evaluated (elitism), else +inf.
      eigen_age: () int32, evaluations since B and D were last computed from C (the lazy
        update, ``params.eigen_gap``); B, D describe that older C until the next one.
    """

    mean: Array
    sigma: Array
    C: Array
    B: Array
    D: Array
    p_sigma: Array
    p_c: Array
    generation: Array
    evaluations: Array
    best_x: Array
    best_f: Array
    stall: Array
    f_hist: Array
    x0: Array
    f0: Array
    eigen_age: Array


def warm_start(state: CMAState, x0=None) -> CMAState:
    """Continue a run on a changed objective (e.g. an updated constraint map).

    Keeps step size, covariance (and its eigen-decomposition) and both evolution paths;
    centres the distribution on ``x0`` if given (else keeps the mean); resets the
    counters, the best solution and the stopping histories, because fitness values of
    the old objective mean nothing on the new one. ``x0`` also becomes the elitist point.
    """
    mean = state.mean if x0 is None else jnp.asarray(x0, state.mean.dtype)
    zero = jnp.zeros_like(state.generation)
    inf = jnp.full_like(state.best_f, jnp.inf)
    return state._replace(mean=mean, generation=zero, evaluations=jnp.zeros_like(state.evaluations),
                          best_x=mean, best_f=inf, stall=jnp.zeros_like(state.stall),
                          f_hist=jnp.full_like(state.f_hist, jnp.inf), x0=mean, f0=inf)


@jax.custom_batching.custom_vmap
def symmetric_eigh(C):
    """``jnp.linalg.eigh`` of the symmetric (n, n) C: eigenvalues (n,) ascending, vectors (n, n)."""
    d2, B = jnp.linalg.eigh(C, symmetrize_input=False)
    return d2, B


@symmetric_eigh.def_vmap
def _symmetric_eigh_vmap(axis_size, in_batched, C):
    # One matrix at a time (lax.map), not one batched LAPACK call: the batched kernel splits
    # its batch over XLA's intra-op thread pool and waits for it, and with a vmapped batch of
    # runs sharded over several CPU devices (jaxrace.devices) every pool thread ended up
    # waiting so (a deadlock of `jaxrace sweep` on 2 cores). The rule only runs with C batched.
    return jax.lax.map(symmetric_eigh, C), (True, True)


def _decompose(C):
    """Symmetrise C, eigen-decompose, clip eigenvalues to [eps*max, EIG_MAX].

    Returns (C, B, D): C rebuilt from the clipped spectrum only where clipping acted.
    """
    C = 0.5 * (C + C.T)
    d2, B = symmetric_eigh(C)                           # C is symmetric now
    hi = jnp.asarray(EIG_MAX, C.dtype)
    lo = jnp.minimum(jnp.max(d2), hi) * jnp.finfo(C.dtype).eps
    d2c = jnp.clip(d2, lo, hi)
    clipped = jnp.any(d2c != d2)
    C = jnp.where(clipped, (B * d2c) @ B.T, C)
    return C, B, jnp.sqrt(d2c)


@functools.partial(jax.jit, static_argnames=("fun_history",))
def _init(x0, sigma0, stds, fun_history):
    dt = float_dtype()
    x0 = jnp.asarray(x0, dt)
    n = x0.shape[0]
    C, B, D = _decompose(jnp.diag(jnp.asarray(stds, dt) ** 2))  # C0 = diag(stds^2)
    z = jnp.zeros(n, dt)
    i0 = jnp.zeros((), jnp.int32)
    inf = jnp.asarray(jnp.inf, dt)
    return CMAState(mean=x0, sigma=jnp.asarray(sigma0, dt), C=C, B=B, D=D, p_sigma=z, p_c=z,
                    generation=i0, evaluations=i0, best_x=x0, best_f=inf, stall=i0,
                    f_hist=jnp.full((fun_history, 2), jnp.inf, dt), x0=x0, f0=inf,
                    eigen_age=i0)


def _is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


def _check_init_args(x0, sigma0, stds, where="init"):
    """Validate concrete x0 (n,), sigma0 () and stds (() or (n,)); return numpy copies."""
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.ndim != 1 or x0.size == 0:
        raise ValueError(f"{where}: x0 must be a non-empty 1-D array, got shape {x0.shape}")
    if not np.all(np.isfinite(x0)):
        raise ValueError(f"{where}: x0 has non-finite entries")
    s = np.asarray(sigma0, dtype=np.float64)
    if s.ndim != 0 or not (np.isfinite(s) and s > 0):
        raise ValueError(f"{where}: sigma0 must be a positive finite scalar, got {sigma0!r}")
    st = np.ones(x0.shape) if stds is None else np.asarray(stds, np.float64)
    if st.shape not in ((), x0.shape) or not np.all(np.isfinite(st) & (st > 0)):
        raise ValueError(f"{where}: stds must be positive and finite, of shape () or {x0.shape}, "
                         f"got shape {st.shape}")
    return x0, float(s), np.array(np.broadcast_to(st, x0.shape))


def init(x0, sigma0, params: CMAParams, stds=None, fun_history: Optional[int] = None) -> CMAState:
    """Initial state: mean x0, step size sigma0, C = diag(stds^2).

    Args:
      x0: (n,) initial mean (the first generation samples around it).
      sigma0: () initial step size; the initial std of coordinate i is sigma0 * stds[i].
      params: strategy constants (for lambda).
      stds: (n,) or () per-coordinate std multipliers, default ones.
      fun_history: length H of the tolfun history, default 10 + ceil(30 n / lambda).

    Concrete arguments are validated (clear ValueError); traced ones (inside the
    caller's jit/vmap) only have their shapes checked.
    """
    if _is_traced(x0, sigma0, stds):
        x0 = jnp.asarray(x0)
        if x0.ndim != 1:
            raise ValueError(f"init: x0 must be 1-D, got shape {x0.shape}")
        stds = jnp.broadcast_to(jnp.ones(()) if stds is None else jnp.asarray(stds), x0.shape)
    else:
        x0, sigma0, stds = _check_init_args(x0, sigma0, stds)
    H = default_fun_history(x0.shape[0], params.popsize) if fun_history is None else int(fun_history)
    if H < 1:
        raise ValueError(f"init: fun_history must be >= 1, got {fun_history}")
    return _init(x0, sigma0, stds, fun_history=H)


def batch_init(x0, sigma0, params: CMAParams, stds=None, fun_history: Optional[int] = None) -> CMAState:
    """Initial states of a batch of runs.

    Args:
      x0: (B, n) initial means; sigma0: () or (B,); stds: None, (n,) or (B, n).
    Returns:
      CMAState with a leading axis B on every leaf.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.ndim != 2:
        raise ValueError(f"batch_init: x0 must have shape (B, n), got {x0.shape}")
    B, n = x0.shape
    s = np.broadcast_to(np.asarray(sigma0, np.float64), (B,))
    st = np.broadcast_to(np.ones(n) if stds is None else np.asarray(stds, np.float64), (B, n))
    for b in range(B):
        _check_init_args(x0[b], s[b], st[b], where=f"batch_init (member {b})")
    H = default_fun_history(n, params.popsize) if fun_history is None else int(fun_history)
    return jax.vmap(lambda a, b, c: _init(a, b, c, fun_history=H))(x0, s, st)
