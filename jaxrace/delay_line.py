"""The input delay line of the simulated car: commands reach the plant a number of controller
steps late (``[sim] delay_steps``; f1tenth_gym and real cars have about one 50 ms step).

Pure functions on a ``DelayLine`` pytree, jittable and vmappable; ``jaxrace.plant`` re-exports them.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class DelayLine(NamedTuple):
    """Input delay buffer (pytree; batch dims in front when vmapped).

    Attributes:
      buffer: (N, 2) the last N inputs pushed, oldest first (N static).
      steps: () int32 delay in pushes, 0 <= steps <= N.
    """

    buffer: jnp.ndarray
    steps: jnp.ndarray


def delay_init(u0, steps, length: int | None = None) -> DelayLine:
    """A delay line of ``steps`` pushes, pre-filled with u0 (2,).

    ``length`` (static) is the buffer size; by default ``steps``, which must then be a
    concrete number. With a fixed ``length``, ``steps`` may be traced (e.g.
    ``p.delay_steps`` inside jit, no recompilation); it is rounded and clipped to
    [0, length].
    """
    u0 = jnp.asarray(u0)
    if length is None:
        length = int(round(float(steps)))
    length = max(int(length), 0)
    steps = jnp.clip(jnp.round(jnp.asarray(steps)), 0, length).astype(jnp.int32)
    return DelayLine(jnp.tile(u0[None], (length, 1)), steps)


def delay_push(line: DelayLine, u):
    """Push u (2,); returns (u_applied (2,), line): the input pushed ``steps`` pushes ago.

    Before that many pushes the initial u0 comes out; steps = 0 returns u itself.
    """
    u = jnp.asarray(u, line.buffer.dtype)
    hist = jnp.concatenate([line.buffer, u[None]], axis=0)        # (N + 1, 2), u last
    n = line.buffer.shape[0]
    applied = jax.lax.dynamic_index_in_dim(hist, n - line.steps, axis=0, keepdims=False)
    return applied, line._replace(buffer=hist[1:])


def delay_pending(line: DelayLine):
    """The inputs already commanded that the plant has not applied yet, in the order it will:
    ``(buffer (N, 2), pending (N,) bool)``; the last ``steps`` entries are pending."""
    n = line.buffer.shape[0]
    return line.buffer, jnp.arange(n) >= n - line.steps
