"""The thin host loop around ``step``: host records, callbacks, whole runs and checkpoints."""
from __future__ import annotations

import math
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import cmaes
from jaxrace.constraint_map import ConstraintMap
from jaxrace.grid import Grid
from jaxrace.loop.lap_step import LapRecord, LoopState, drive_and_learn, init_state, replanned, state_map
from jaxrace.loop.replan import ReplanPrograms, replan
from jaxrace.optimize import polish_compiled
from jaxrace.problem import RacelineProblem
from jaxrace.program_cache import cached_jit


# ----------------------------------------------------------------------------- host loop

class Lap(NamedTuple):
    """A LapRecord on the host (numpy / Python scalars), with the path cut to its valid samples."""

    lap: int
    planned_lap_time: float
    executed_lap_time: float
    max_e_hat: float
    mean_e_hat: float
    crashed: bool
    spun: bool
    failed: bool
    map_min: float
    map_max: float
    cells_updated: int
    generations: int
    path: np.ndarray
    reference: np.ndarray
    history: np.ndarray
    mpc_slip_mu: float = math.nan
    sighting: bool = False


def to_host(record: LapRecord) -> Lap:
    """One (unbatched) LapRecord as a host ``Lap``."""
    r = jax.tree_util.tree_map(np.asarray, record)
    hist = r.history[np.isfinite(r.history)] if r.history.size else r.history
    return Lap(lap=int(r.lap), planned_lap_time=float(r.planned_lap_time),
               executed_lap_time=float(r.executed_lap_time), max_e_hat=float(r.max_e_hat),
               mean_e_hat=float(r.mean_e_hat), crashed=bool(r.crashed), spun=bool(r.spun),
               failed=bool(r.failed),
               map_min=float(r.map_min), map_max=float(r.map_max),
               cells_updated=int(r.cells_updated), generations=int(r.generations),
               path=r.path[r.valid], reference=r.reference, history=hist,
               mpc_slip_mu=float(r.mpc_slip_mu),
               sighting=False if r.sighting is None else bool(r.sighting))


def unbatch(record, i: int):
    """Member ``i`` of a batched pytree."""
    return jax.tree_util.tree_map(lambda a: a[i], record)


_drive_and_learn_jit = cached_jit(drive_and_learn)
_warm_start_jit = jax.jit(cmaes.warm_start)


def host_step(problem: RacelineProblem, state: LoopState, friction: Grid):
    """``step`` as three compiled programs: drive and learn, then ``replan`` through the
    static phase's own CMA-ES block (``cmaes.compiled_generations``, shared when
    ``adapt.generations_per_lap`` equals ``optimizer.block``) and its polish
    (``optimize.polish_compiled``).

    Why: a first run compiles the replan once instead of twice, and three programs compile
    faster than their fusion (kidney, 2 cores: 8.3 + 5.5 s apart against 16.4 s fused).
    The same arithmetic as ``step``, fused differently, so equal to it up to rounding.
    Returns (new LoopState, LapRecord).
    """
    driven = _drive_and_learn_jit(problem, state, friction)
    generations = cmaes.compiled_generations(problem.cost_fn(), problem.dtype,
                                             max(problem.config.adapt.generations_per_lap, 1))
    programs = ReplanPrograms(_warm_start_jit, generations, polish_compiled)
    return replanned(driven, *replan(problem, driven.state.theta, driven.state.cma, driven.plan,
                                     driven.key, programs))


def run(problem: RacelineProblem, state: LoopState, friction: Grid, laps: int,
        callbacks: Sequence[Callable] = ()) -> tuple[LoopState, list[Lap]]:
    """The thin host loop: ``laps`` calls of ``step`` (as ``host_step``); after each, every callback gets
    ``(state, lap: Lap)`` and a truthy return stops the loop after that lap.

    Laps are counted from ``state.lap``: a resumed state continues where it was.
    """
    out = []
    for _ in range(int(state.lap), int(laps)):
        state, record = host_step(problem, state, friction)
        lap = to_host(record)
        out.append(lap)
        stop = [bool(cb(state, lap)) for cb in callbacks]
        if any(stop):
            break
    return state, out


def lap_line(lap: Lap, seconds: float | None = None) -> str:
    """The one-line progress report of a lap."""
    tail = f"; {seconds:.1f} s" if seconds is not None else ""
    tyres = f"; MPC tyres mu {lap.mpc_slip_mu:.2f}" if lap.mpc_slip_mu > 0 else ""
    return (f"lap {lap.lap:2d}: planned {lap.planned_lap_time:6.3f} s, executed "
            f"{lap.executed_lap_time:6.3f} s, max e_hat {lap.max_e_hat:.3f} m"
            f"{', CRASH' if lap.crashed else ''}{', SPIN' if lap.spun else ''}"
            f"{', sighting' if lap.sighting else ''}; map {lap.map_min:.2f}-{lap.map_max:.2f} "
            f"({lap.cells_updated} cells){tyres}{tail}")


def summary(laps: Sequence[Lap], static_lap_time: float, feedback_start: int) -> dict:
    """Headline figures and the per-lap table of a closed-loop run (plain dict for JSON)."""
    done = [r.executed_lap_time for r in laps if math.isfinite(r.executed_lap_time)]
    keep = ("lap", "planned_lap_time", "executed_lap_time", "max_e_hat", "mean_e_hat", "crashed",
            "spun", "failed", "map_min", "map_max", "cells_updated", "generations", "mpc_slip_mu",
            "sighting")
    return {"static_planned_lap_time_s": static_lap_time,
            "first_lap_executed_s": laps[0].executed_lap_time if laps else None,
            "best_executed_lap_time_s": min(done) if done else None,
            "last_lap_executed_s": laps[-1].executed_lap_time if laps else None,
            "crashes": int(sum(r.crashed for r in laps)),
            "feedback_start_generation": feedback_start,
            "laps": [{k: getattr(r, k) for k in keep} for r in laps]}


# ----------------------------------------------------------------------------- a whole run

class AdaptResult(NamedTuple):
    """A closed-loop run: the static phase, then the laps.

    Attributes:
      laps: list of Lap; state: the final LoopState; static_lap_time: planned lap time of
      the static raceline [s]; static_history: (G0,) its best cost per generation.
    """

    laps: list
    state: LoopState
    problem: RacelineProblem
    static_lap_time: float
    static_history: np.ndarray

    @property
    def theta(self) -> np.ndarray:
        """(4n,) the final raceline's parameters."""
        return np.asarray(self.state.theta, dtype=np.float64)

    @property
    def constraint_map(self) -> ConstraintMap:
        """The learnt map."""
        return state_map(self.problem, self.state)

    @property
    def feedback_start(self) -> int:
        """Generation at which the feedback started (end of the static phase)."""
        return int(len(self.static_history))

    @property
    def history(self) -> np.ndarray:
        """(G,) best cost per generation over the whole run (static, then each lap's)."""
        return np.concatenate([np.asarray(self.static_history)] + [r.history for r in self.laps])

    @property
    def paths(self) -> list:
        """Executed paths per lap, (J_i, 2) each."""
        return [r.path for r in self.laps]

    @property
    def references(self) -> list:
        """Planned raceline points per lap, (K, 2) each."""
        return [r.reference for r in self.laps]


def adapt(problem: RacelineProblem, friction: Grid, *, laps: int | None = None, static=None,
          callbacks: Sequence[Callable] = (), static_callback: Callable | None = None) -> AdaptResult:
    """A whole closed-loop run in memory: the static phase (``optimize.optimize`` on the
    nominal map, unless ``static`` gives a finished one), then ``laps`` (default
    ``adapt.laps``) calls of ``step``. For files, checkpoints and resume use ``jaxrace adapt``.

    Args:
      problem: a RacelineProblem of ``loop_config(config)``; friction: Grid of mu.
      callbacks: loop callbacks ``(state, lap) -> stop?``; static_callback: CMA-ES callback.
    """
    from jaxrace.optimize import optimize

    if static is None:
        static = optimize(problem, callback=static_callback)
    state = init_state(problem, static.theta, static.cma_state, generations=static.generations)
    problem = problem.with_lap_budget(static.lap_time)
    laps = problem.config.adapt.laps if laps is None else int(laps)
    state, out = run(problem, state, friction, laps, callbacks)
    return AdaptResult(out, state, problem, float(static.lap_time), np.asarray(static.history))


def final_raceline(result: AdaptResult):
    """The final adapted raceline as an ``optimize.RacelineResult``, dense-checked on the learnt map."""
    from jaxrace.optimize import RacelineResult, dense_check

    problem, cmap = result.problem, result.constraint_map
    check = dense_check(problem, result.theta, cmap)
    t = check.terms     # the objective's terms at the optimiser's samples
    return RacelineResult(
        theta=result.theta, spec=problem.spec, lap_time=check.lap_time, check=check,
        cost=t["cost"], phi_dist=t["phi_dist"], phi_curv=t["phi_curv"],
        initial_lap_time=result.static_lap_time, cma_lap_time=t["T"],
        history=result.history, evaluations=int(result.history.size * problem.popsize),
        generations=int(result.history.size), wall_time=math.nan, stop_reason="adapt",
        cma_state=None, constraint_map=cmap, config=problem.config)


# ----------------------------------------------------------------------------- checkpoints

#: LoopState's last fields, added after checkpoints of the earlier layout were written
#: (``started``, ``failure_nodes``, then ``warnings``'s two): a checkpoint without them loads with
#: the template's values.
ADDED_LEAVES = 4


def state_arrays(state: LoopState, laps: Sequence[Lap]) -> dict:
    """A LoopState and the laps so far as a flat dict of numpy arrays (for a checkpoint)."""
    leaves = jax.tree_util.tree_leaves(state)
    arrays = {f"state_{i:03d}": np.asarray(a) for i, a in enumerate(leaves)}
    for i, lap in enumerate(laps):
        for k, v in lap._asdict().items():
            arrays[f"lap{i:04d}_{k}"] = np.asarray(v)
    return arrays


def state_from_arrays(template: LoopState, arrays: dict) -> tuple[LoopState, list[Lap]]:
    """Inverse of ``state_arrays`` given a state of the same layout (e.g. ``init_state``).

    Raises ValueError naming the first leaf whose shape differs."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    new, first_added = [], len(leaves) - ADDED_LEAVES
    for i, leaf in enumerate(leaves):
        key = f"state_{i:03d}"
        if key not in arrays and i >= first_added and f"state_{first_added - 1:03d}" in arrays:
            new.append(jnp.asarray(leaf))       # a LoopState field added after this checkpoint
            continue
        if key not in arrays:
            raise ValueError(f"checkpoint has no {key} (a loop state of another layout)")
        a = np.asarray(arrays[key])
        if a.shape != np.shape(leaf):
            raise ValueError(f"checkpoint leaf {key} has shape {a.shape}, this run needs "
                             f"{np.shape(leaf)} (another track, map or control-point count)")
        new.append(jnp.asarray(a, jnp.asarray(leaf).dtype))
    laps, i = [], 0
    while f"lap{i:04d}_lap" in arrays:
        vals = {k: arrays[f"lap{i:04d}_{k}"] for k in Lap._fields if f"lap{i:04d}_{k}" in arrays}
        laps.append(Lap(**{k: (v.item() if v.ndim == 0 else v) for k, v in vals.items()}))
        i += 1
    return jax.tree_util.tree_unflatten(treedef, new), laps
