"""Host-side pieces shared by :func:`~jaxrace.cmaes.runner.run` and ``run_batch``.

The compiled ``lax.scan`` block (cached per objective and shape class), the
:class:`Progress` a callback receives, checkpoint files and argument checks.
Re-exported by :mod:`jaxrace.cmaes.runner`.
"""
from __future__ import annotations

import functools
import os
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxrace.cmaes.strategy import CMAState, _should_stop, float_dtype, generation_step
from jaxrace.program_cache import cached_jit


class Progress(NamedTuple):
    """What the callback of :func:`run` / :func:`run_batch` receives after each block.

    Attributes:
      restart: restart index (0 = first run); popsize: its lambda.
      state: CMAState (numpy leaves; batched for run_batch).
      history: (G,) best fitness per generation so far ((G, B) for run_batch, NaN
        after a member stopped).
      best_x, best_f: best so far (over restarts; per member for run_batch).
      evaluations: total evaluations so far.
    """

    restart: int
    popsize: int
    state: CMAState
    history: np.ndarray
    best_x: np.ndarray
    best_f: Any
    evaluations: Any


@functools.lru_cache(maxsize=64)
def _block_fn(objective, objective_dtype, length, batched):
    """Compiled ``length``-generation scan block (cached per objective and shape class)."""
    def block(state, params, options, keys, args, shared):
        if batched:
            def step(s, _):
                return jax.vmap(   # options are per member (their tolx scale)
                    lambda sb, ob, kb, ab: generation_step(objective, objective_dtype, sb, params,
                                                           ob, kb, tuple(ab) + tuple(shared)),
                )(s, options, keys, args)
            state, rec = lax.scan(step, state, None, length=length)
            stop, reason = jax.vmap(_should_stop, in_axes=(0, None, 0))(state, params, options)
        else:
            def step(s, _):
                return generation_step(objective, objective_dtype, s, params, options, keys,
                                       tuple(args) + tuple(shared))
            state, rec = lax.scan(step, state, None, length=length)
            stop, reason = _should_stop(state, params, options)
        return state, rec, stop, reason

    # an objective that names its layout (``program_key``, e.g. the raceline cost's) lets the
    # traced block persist across processes (``jaxrace.program_cache``)
    key = getattr(objective, "program_key", None)
    if key is None:
        return jax.jit(block)
    return cached_jit(block, key=(key, str(objective_dtype), int(length), bool(batched)))


def compiled_generations(objective, objective_dtype, length: int):
    """``run_generations`` of ``length`` generations as the compiled block ``run`` uses, so
    a caller outside ``run`` (the closed loop's replan between laps) shares its program.

    Returns:
      ``f(state, params, options, key, args) -> (state, (best (length,), sigma (length,)))``.
    """
    fn = _compiled_block(objective, objective_dtype, int(length), False)

    def generations(state, params, options, key, args=()):
        state, rec, _, _ = fn(state, params, options, key, tuple(args), ())
        return state, rec

    return generations


def _to_numpy(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _save_checkpoint(path, state: CMAState, meta: dict):
    """Write the full run state with np.savez (atomic: temporary file then rename)."""
    path = os.fspath(path)
    tmp = path + ".tmp"
    arrays = {f"state_{k}": np.asarray(v) for k, v in state._asdict().items()}
    arrays.update({f"meta_{k}": np.asarray(v) for k, v in meta.items()})
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def _state_leaf(z, name):
    """``state_<name>`` of a checkpoint; a checkpoint from before the lazy eigen update
    has no ``eigen_age``, and its B, D are fresh (it decomposed every tell): age 0."""
    if name == "eigen_age" and "state_eigen_age" not in z.files:
        return np.zeros((), np.int32)
    return z[f"state_{name}"]


def _load_checkpoint(path):
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"resume_from: no checkpoint file at {path!r}")
    import zipfile

    from jaxrace.checkpoint import CheckpointError

    try:
        with np.load(path, allow_pickle=False) as z:
            try:
                state = CMAState(**{k: _state_leaf(z, k) for k in CMAState._fields})
            except KeyError as e:
                raise CheckpointError(f"resume_from: {path!r} is not a jaxrace.cmaes checkpoint "
                                      f"(missing {e})") from None
            meta = {k[5:]: z[k] for k in z.files if k.startswith("meta_")}
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as err:
        raise CheckpointError(f"{path}: damaged or not a checkpoint ({type(err).__name__}: "
                              f"{err}); start afresh with --overwrite") from None
    dt = float_dtype()
    state = CMAState(*[jnp.asarray(v, dt if np.issubdtype(v.dtype, np.floating) else v.dtype)
                       for v in state])
    return state, meta


def _check_objective_args(objective, block):
    if not callable(objective):
        raise TypeError(f"run: objective must be callable, got {type(objective).__name__}")
    if int(block) != block or block < 1:
        raise ValueError(f"run: block must be a positive integer, got {block!r}")


def _stop_overrides(stop: Optional[dict], ftarget: Optional[float]) -> dict:
    """The StopOptions overrides of a run: ``stop`` plus ``ftarget``."""
    stop_over = dict(stop or {})
    if ftarget is not None:
        stop_over["ftarget"] = ftarget
    return stop_over


def _compiled_block(objective, objective_dtype, block: int, batched: bool):
    """``_block_fn`` with the objective dtype normalised (None: no cast)."""
    return _block_fn(objective, None if objective_dtype is None else jnp.dtype(objective_dtype),
                     block, batched)
