"""Warnings the map should not act on: the tracker's, not the grip's.

A warning is a sample whose tracking error reached ``e_th`` without a crash; the blame
lowers the map upstream of it and across the corridor. Three kinds are held just below
``e_th`` instead (``feedback.hold_warnings``: the map there neither falls nor rises):
one in open space (``adapt.warning_clearance``), one far inside the friction circle the
tyres read (``adapt.warning_grip_share``) and one that comes back, no smaller, where the
map was lowered since the first one there (``adapt.repeat_drop``, ``hold_repeated``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrace import feedback, sim
from jaxrace.constraint_map import ConstraintMap, lateral_scale_at, scale_at
from jaxrace.grid import min_near, nearest_node
from jaxrace.plant import footprint_clearance
from jaxrace.problem import RacelineProblem, plant_params
from jaxrace.reference import Reference

#: A repeated warning whose error fell by more than this [m] since the first one near it
#: is the grip's (lowering helped): it is acted on, and remembered in its place.
IMPROVED = 0.01
#: ... and one whose error grew by more than this [m] is something new: acted on too.
WORSE = 0.03


class WarningMemory(NamedTuple):
    """The first warning acted on near each map node (NX, NY) (a pytree; batch in front).

    Attributes:
      M: the smaller map factor the plan had at that warning (inf: none yet).
      e: its tracking error [m].
    """

    M: jnp.ndarray
    e: jnp.ndarray


def empty_memory(shape, dtype) -> WarningMemory:
    """A WarningMemory of ``shape`` (NX, NY) that remembers no warning."""
    return WarningMemory(jnp.full(shape, jnp.inf, dtype), jnp.zeros(shape, dtype))


def planned_share(ref: Reference, lap: sim.LapResult, grip_mu, dtype):
    """(J,) share of the friction circle ``grip_mu`` (J,) (NaN: unknown) the plan asked for at
    each executed sample's closest reference point (``feedback.grip_demand``)."""
    i = lap.i_min
    return feedback.grip_demand(ref.speed[i], ref.curvature[i], ref.a_par[i], grip_mu.astype(dtype))


def executed_clearance(problem: RacelineProblem, lap: sim.LapResult, dtype) -> jnp.ndarray:
    """(J,) smallest distance [m] of the car's footprint to the walls at each executed
    sample (``plant.footprint_clearance`` of the pose; the rear-axle states of ``lap``)."""
    pp, lr = plant_params(problem.config), problem.config.sim.lr
    sdf = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), problem.sdf)

    def one(s5):
        cog = s5[:2] + lr * jnp.stack([jnp.cos(s5[2]), jnp.sin(s5[2])])
        zero = jnp.zeros((), dtype)
        return footprint_clearance(jnp.stack([cog[0], cog[1], zero, zero, s5[2], zero, zero]), sdf, pp)

    return jax.vmap(one)(jnp.asarray(lap.states, dtype))


def hold_repeated(memory: WarningMemory, cmap: ConstraintMap, pos, e_hat, m_planned, valid, e_th,
                  drop, radius: float, halfwidth: int, keep=None):
    """Hold the warnings that lowering the map did not shrink.

    A warning (``e_hat >= e_th``, ``valid``, not ``keep``) is held when the node nearest its
    position remembers a first warning at a factor at least ``1 / (1 - drop)`` times the
    plan's factor there now and the error is still within ``[e - IMPROVED, e + WORSE]`` of
    that one's: the map was lowered there by ``drop`` and the car erred as much, so the
    error is the tracker's and lowering further buys only lap time. Every other warning is
    acted on; the nodes within ``radius`` of it remember it if they remember none, or one
    at a lower factor (the map rose since), or one its error has left (smaller: the grip's;
    larger: something new).

    Args:
      memory: WarningMemory (NX, NY); cmap: ConstraintMap whose node grid it shares.
      pos: (J, 2) executed positions [m]; e_hat: (J,) tracking errors [m];
      m_planned: (J,) the plan's factor at each sample's closest reference point.
      valid: (J,) bool; e_th: () [m]; drop: () share of the factor [-].
      radius: reach of a warning in the memory [m]; halfwidth: its window in nodes (static).
      keep: (J,) bool samples never held (the crash).

    Returns:
      (e_hat (J,) with the held warnings just below ``e_th``, the new WarningMemory).
    """
    dt = e_hat.dtype
    ix, iy = nearest_node(pos, cmap.origin.astype(dt), jnp.asarray(cmap.resolution, dt), memory.M.shape)
    m_then, e_then = memory.M[ix, iy], memory.e[ix, iy]
    warning = valid & (e_hat >= e_th)
    if keep is not None:
        warning = warning & ~keep
    same = (e_hat >= e_then - IMPROVED) & (e_hat <= e_then + WORSE)
    held = warning & (m_planned <= (1.0 - drop) * m_then) & same
    anchor = warning & ~held & ((m_planned > m_then) | ~same)
    none = jnp.full(memory.M.shape, jnp.inf, dt)
    new_m = min_near(none, cmap.origin, cmap.resolution, pos, m_planned.astype(dt), anchor, radius,
                     halfwidth)
    new_e = -min_near(none, cmap.origin, cmap.resolution, pos, -e_hat, anchor, radius, halfwidth)
    touched = jnp.isfinite(new_m)
    memory = WarningMemory(jnp.where(touched, new_m, memory.M), jnp.where(touched, new_e, memory.e))
    return feedback.hold_warnings(e_hat, e_th, held, keep), memory


def held_errors(problem: RacelineProblem, cmap: ConstraintMap, ref: Reference, lap: sim.LapResult,
                e_hat, e_th, crash, grip_mu=None, memory: WarningMemory | None = None):
    """(e_hat (J,) with the tracker's warnings held below ``e_th``, the new memory or None).

    ``crash`` (J,) bool: the crash sample, never held; ``grip_mu`` (J,): the friction the
    tyres read (NaN: unknown) for ``adapt.warning_grip_share``; ``memory``: the run's
    WarningMemory for ``adapt.repeat_drop`` (None: not kept)."""
    a, dt = problem.config.adapt, e_hat.dtype
    if a.warning_clearance > 0:   # a warning in open space is the tracker's, not the grip's
        e_hat = feedback.open_space_warnings(e_hat, executed_clearance(problem, lap, dt), e_th,
                                             a.warning_clearance, keep=crash)
    i = lap.i_min
    if a.warning_grip_share > 0 and grip_mu is not None:   # far inside the tyres' grip: the tracker's
        e_hat = feedback.hold_warnings(e_hat, e_th, planned_share(ref, lap, grip_mu, dt)
                                       < a.warning_grip_share, keep=crash)   # NaN: not held
    if memory is not None and a.repeat_drop > 0:   # lowered since, and no smaller: the tracker's
        m_planned = jnp.minimum(scale_at(cmap, ref.xy), lateral_scale_at(cmap, ref.xy))[i]
        e_hat, memory = hold_repeated(memory, cmap, jnp.asarray(lap.states[:, :2], dt), e_hat,
                                      m_planned.astype(dt), lap.valid, e_th, a.repeat_drop, a.radius,
                                      feedback.window_halfwidth(a.radius, a.map_resolution), crash)
    return e_hat, memory


def ramp_errors(problem: RacelineProblem, ref: Reference, lap: sim.LapResult, e_hat, fb, crash,
                grip_mu):
    """(J,) conservative errors for ``blame(conservative=...)`` under ``adapt.error_form =
    "ramp"`` with ``adapt.ramp_share`` > 0: the ramp (``feedback.modulated_error``) for a
    warning where the plan asked for less than ``ramp_share`` of the friction circle the tyres
    read (``grip_mu`` (J,), NaN: unknown), the paper's ``w_minus min(e_hat, e_max)`` for the
    others and for the crash (``crash`` (J,) bool). Why: kidney's true warnings come at 0.6-0.7
    of the circle, and the ramp's small step there let the next lap cross the limit."""
    share = planned_share(ref, lap, grip_mu, e_hat.dtype)
    e_eff = jnp.maximum(e_hat, fb.e_th)
    paper, ramp = (feedback.modulated_error(e_eff, fb.e_th, fb.w_plus, fb.w_minus, form, fb.e_max)
                   for form in ("margin", "ramp"))
    return jnp.where(crash | ~(share < problem.config.adapt.ramp_share), paper, ramp)
