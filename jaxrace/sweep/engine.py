"""The compute of a sweep, one track at a time, without files: ``track_events``.

``plan_track`` turns a track of a ``SweepSpec`` into a ``TrackPlan`` (picklable: what a Ray
worker gets): its cells, their configs, their friction fields on one grid, the *groups*
(cells whose configs agree on every key a trace reads, ``problem.trace_config``: one
``RacelineProblem`` and one compiled ``loop.batch_step`` each) and the *static variants*
(cells that share the static phase: the same ``[optimizer]`` and ``[vehicle]``, i.e. the
same seed; the static phase plans on the nominal map, so it depends on neither the
scenario nor the ``[adapt]`` gains).

``track_events(plan, laps, resume)`` is a generator of events, the same in-process and in
a Ray task: ``StaticDone`` per static variant, ``LapDone`` per lap of a group (every cell of
the group advanced one lap by one ``loop.batch_step`` call; the records and the batched
``LoopState`` as plain arrays for the checkpoint), ``GroupDone`` with each cell's final
raceline (``loop.final_raceline``) once a group has driven all laps. ``resume`` carries the
static results and group checkpoints of an earlier session: a group continues after its
last finished lap, exactly as if it had not stopped (the state's arrays are restored with
their dtypes).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import time
from typing import Callable, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import config as config_mod
from jaxrace import devices
from jaxrace.grid import Grid
from jaxrace.sweep.spec import Cell, Setting, SweepSpec, cell_config, scenario_label

def _record_fields() -> tuple:
    from jaxrace.loop import LapRecord

    return tuple(f for f in LapRecord._fields if f not in _BULKY)


#: LapRecord fields a sweep does not keep (per-sample arrays; ``history`` is kept apart).
_BULKY = ("path", "valid", "reference", "history")
#: LapRecord fields kept per lap and cell (the scalars: lap times, errors, flags, map range).
RECORD_FIELDS = _record_fields()
_INT_FIELDS = ("lap", "cells_updated", "generations")
_BOOL_FIELDS = ("crashed", "spun", "failed", "sighting")


class TrackPlan(NamedTuple):
    """One track of a sweep, ready to run (picklable).

    Attributes:
      name: the track's name (its folder); track: the Track.
      cells: its cells, in sweep order; configs: each cell's Config (``cell_config``).
      frictions: ``{scenario label: Grid}`` on the track's common grid (numpy arrays).
      groups: per group, the indices (into ``cells``) it batches.
      statics: per static variant, ``(label, indices of the cells it starts)``.
    """

    name: str
    track: object
    cells: tuple
    configs: tuple
    frictions: dict
    groups: tuple
    statics: tuple

    def static_label(self, i: int) -> str:
        """The static variant of cell ``i``."""
        for label, idx in self.statics:
            if i in idx:
                return label
        raise KeyError(i)

    def group_of(self, i: int) -> tuple[int, int]:
        """(group, position in the group) of cell ``i``."""
        for g, idx in enumerate(self.groups):
            if i in idx:
                return g, idx.index(i)
        raise KeyError(i)


def _static_key(cfg) -> str:
    d = config_mod.to_dict(cfg)
    return json.dumps({"optimizer": d["optimizer"], "vehicle": d["vehicle"]}, sort_keys=True)


def plan_track(spec: SweepSpec, track, frictions: dict, settings: list[Setting]) -> TrackPlan:
    """The cells of ``track`` (scenario, seed, setting order) with configs, groups and
    static variants; ``frictions``: ``{scenario label: Grid}`` on one grid."""
    from jaxrace.problem import trace_config

    cells, configs = [], []
    for scenario in spec.scenarios:
        label = scenario_label(scenario)
        for k in range(spec.seeds):
            for setting in settings:
                cells.append(Cell(track.name, label, k, setting.label))
                configs.append(cell_config(spec, track, setting, k, label))
    groups: dict = {}
    for i, cfg in enumerate(configs):
        groups.setdefault(trace_config(cfg), []).append(i)
    statics: dict = {}
    for i, cfg in enumerate(configs):
        statics.setdefault(_static_key(cfg), []).append(i)
    per_seed: dict = {}
    for idx in statics.values():
        per_seed.setdefault(cells[idx[0]].seed, []).append(idx)
    labelled = []
    for idx in statics.values():
        c = cells[idx[0]]
        label = f"seed{c.seed}" if len(per_seed[c.seed]) == 1 else f"seed{c.seed}_{c.setting}"
        labelled.append((label, tuple(idx)))
    host = {k: Grid(*(np.asarray(a) for a in f)) for k, f in frictions.items()}
    return TrackPlan(track.name, track, tuple(cells), tuple(configs), host,
                     tuple(tuple(v) for v in groups.values()), tuple(labelled))


# ----------------------------------------------------------------------------- events

class StaticDone(NamedTuple):
    """The static phase of one variant finished: ``arrays`` (``static_arrays``)."""

    track: str
    label: str
    arrays: dict


class LapDone(NamedTuple):
    """One lap of every cell of a group: ``records`` {field: (B,)} of this lap (with
    ``history`` (B, G)), the batched state after it (``state_to_arrays``); ``seconds`` of
    the ``batch_step`` call (the first includes its compile)."""

    track: str
    group: int
    lap: int
    records: dict
    state: dict
    seconds: float


class CellFinal(NamedTuple):
    """A cell's end: the final raceline (``optimize.RacelineResult``, host arrays), its
    summary dict (``export.raceline_summary`` + ``loop.summary``) and the learnt map."""

    raceline: object
    summary: dict
    cmap: object


class GroupDone(NamedTuple):
    """A group drove all laps: one CellFinal per cell of the group (group order)."""

    track: str
    group: int
    finals: list


# ----------------------------------------------------------------------------- pieces

def apply_jax_options(options: dict | None) -> None:
    """Set JAX options a worker must share with the driver (x64: the same numbers)."""
    for key, value in (options or {}).items():
        if value is not None and getattr(jax.config, key, None) != value:
            jax.config.update(key, value)


def jax_options() -> dict:
    """The JAX options of this process that ``apply_jax_options`` carries to workers."""
    return {"jax_enable_x64": bool(jax.config.jax_enable_x64),
            "jax_compilation_cache_dir": jax.config.jax_compilation_cache_dir}


def group_problem(plan: TrackPlan, g: int):
    """The RacelineProblem of group ``g`` (built from its first cell's config)."""
    from jaxrace.problem import RacelineProblem

    return RacelineProblem.create(plan.configs[plan.groups[g][0]], plan.track)


def cell_problem(problem, cfg):
    """``problem`` with a cell's config (same arrays and jit key: the cells of a group differ
    only in trace-free keys)."""
    return dataclasses.replace(problem, config=cfg)


def static_arrays(result) -> dict:
    """An ``optimize.RacelineResult`` as the arrays the loop starts from."""
    arrays = {"theta": np.asarray(result.theta), "lap_time": np.asarray(float(result.lap_time)),
              "history": np.asarray(result.history), "generations": np.asarray(int(result.generations))}
    for name, leaf in result.cma_state._asdict().items():
        arrays[f"cma_{name}"] = np.asarray(leaf)
    return arrays


def static_cma(arrays: dict):
    """The CMAState of ``static_arrays`` (dtypes kept)."""
    from jaxrace.cmaes import CMAState

    # arrays from before the lazy eigen update lack eigen_age; their B, D are fresh
    return CMAState(*[jnp.asarray(arrays.get(f"cma_{k}", np.zeros((), np.int32)))
                      if k == "eigen_age" else jnp.asarray(arrays[f"cma_{k}"])
                      for k in CMAState._fields])


def stack(trees: list):
    """Stack pytrees of one layout along a new leading axis."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


def initial_state(problem, configs: list, statics: list):
    """The batched LoopState of a group after the static phase: per cell
    ``loop.init_state`` with its seed and gains, stacked."""
    from jaxrace import loop

    states = [loop.init_state(problem, s["theta"], static_cma(s), seed=cfg.optimizer.seed,
                              gains=loop.loop_gains(cfg), generations=int(s["generations"]))
              for cfg, s in zip(configs, statics)]
    return stack(states)


def batch_frictions(plan: TrackPlan, idx) -> Grid:
    """The friction fields of cells ``idx``, stacked (one grid per track: one shape)."""
    return stack([Grid(*(jnp.asarray(a) for a in plan.frictions[plan.cells[i].scenario])) for i in idx])


def state_to_arrays(state) -> dict:
    """A (batched) LoopState as ``{"state_000": array, ...}`` (dtypes kept)."""
    return {f"state_{i:03d}": np.asarray(a) for i, a in enumerate(jax.tree_util.tree_leaves(state))}


def state_from_arrays(template, arrays: dict):
    """Inverse of ``state_to_arrays`` on ``template``'s layout; the stored dtypes are kept, so
    a resumed loop computes exactly what an uninterrupted one does. ValueError on a mismatch."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    out = []
    for i, leaf in enumerate(leaves):
        a = arrays.get(f"state_{i:03d}")
        if a is None or np.shape(a) != np.shape(leaf):
            raise ValueError(f"state_{i:03d}: checkpoint has {None if a is None else np.shape(a)}, "
                             f"this run needs {np.shape(leaf)}")
        out.append(jnp.asarray(a))
    return jax.tree_util.tree_unflatten(treedef, out)


def host_records(record) -> tuple[dict, np.ndarray]:
    """A batched LapRecord -> ({field: (B,)}, history (B, G)) as numpy."""
    recs = {k: np.asarray(getattr(record, k)) for k in RECORD_FIELDS}
    return recs, np.asarray(record.history)


def cell_laps(records: dict, history: np.ndarray, j: int) -> list:
    """The ``loop.Lap`` list of member ``j`` from accumulated records {field: (L, B)} and
    history (L, B, G) (no paths: a sweep keeps the numbers only)."""
    from jaxrace.loop import Lap

    out = []
    n = 0 if not records else len(records["lap"])
    for l in range(n):
        h = np.asarray(history[l][j])
        v = {"path": np.zeros((0, 2)), "reference": np.zeros((0, 2)), "history": h[np.isfinite(h)]}
        for k in RECORD_FIELDS:
            x = np.asarray(records[k][l][j])
            v[k] = int(x) if k in _INT_FIELDS else bool(x) if k in _BOOL_FIELDS else float(x)
        out.append(Lap(**{k: v[k] for k in Lap._fields}))
    return out


def _host_tree(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def cell_final(problem, cfg, state, laps: list, static: dict) -> CellFinal:
    """Final raceline, summary and map of one cell (``loop.final_raceline``)."""
    from jaxrace import export, loop

    p = cell_problem(problem, cfg)
    result = loop.AdaptResult(laps, state, p, float(static["lap_time"]), np.asarray(static["history"]))
    final = loop.final_raceline(result)
    info = export.raceline_summary(final, p.track)
    info.update(loop.summary(laps, result.static_lap_time, result.feedback_start))
    info["evaluations"] = int(final.evaluations)
    cmap = _host_tree(result.constraint_map)
    final = final._replace(constraint_map=cmap, history=np.asarray(final.history))
    return CellFinal(final, info, cmap)


def static_phase(problem, should_stop: Callable | None = None):
    """``optimize.optimize`` on the nominal map (the static phase of one seed); None if
    ``should_stop()`` ended it early (the partial result is not a static phase)."""
    from jaxrace import optimize

    stopper = None if should_stop is None else (lambda progress: bool(should_stop()))
    result = optimize.optimize(problem, callback=stopper)
    if should_stop is not None and should_stop():
        return None
    return result


# ----------------------------------------------------------------------------- the track

def track_events(plan: TrackPlan, laps: int, resume: dict | None = None,
                 options: dict | None = None, should_stop: Callable | None = None) -> Iterator:
    """Run one track: static phases, then each group's laps (one ``loop.batch_step`` per lap),
    yielding StaticDone / LapDone / GroupDone (see the module docstring).

    Args:
      plan: TrackPlan; laps: laps per cell.
      resume: ``{"statics": {label: arrays}, "groups": {g: checkpoint arrays}}`` of an earlier
        session (groups continue after their last lap; finished ones only report GroupDone).
      options: JAX options (``jax_options``) to apply first (a worker process).
      should_stop: polled by the static phase's CMA-ES; a stopped static phase ends the
        generator without reporting it.
    """
    from jaxrace import loop

    apply_jax_options(options)
    resume = resume or {}
    statics = dict(resume.get("statics", {}))
    checkpoints = dict(resume.get("groups", {}))
    problems = [group_problem(plan, g) for g in range(len(plan.groups))]
    for label, idx in plan.statics:
        if label in statics:
            continue
        g, _ = plan.group_of(idx[0])
        result = static_phase(cell_problem(problems[g], plan.configs[idx[0]]), should_stop)
        if result is None:
            return
        statics[label] = static_arrays(result)
        yield StaticDone(plan.name, label, statics[label])
    for g, idx in enumerate(plan.groups):
        problem = problems[g]
        configs = [plan.configs[i] for i in idx]
        cell_statics = [statics[plan.static_label(i)] for i in idx]
        budget = problem.with_lap_budget(max(float(s["lap_time"]) for s in cell_statics))
        state = initial_state(problem, configs, cell_statics)
        records: dict = {k: [] for k in RECORD_FIELDS}
        history: list = []
        if g in checkpoints:
            ck = checkpoints[g]
            state = state_from_arrays(state, ck)
            n = int(np.asarray(ck["rec_lap"]).shape[0]) if "rec_lap" in ck else 0
            records = {k: [np.asarray(ck[f"rec_{k}"][l]) for l in range(n)] for k in RECORD_FIELDS}
            history = [np.asarray(ck["rec_history"][l]) for l in range(n)]
        friction = batch_frictions(plan, idx)
        for _ in range(int(np.asarray(state.lap)[0]), int(laps)):
            t0 = time.perf_counter()
            state, record = batch_step_per_device()(budget, state, friction)
            recs, hist = host_records(record)
            seconds = time.perf_counter() - t0
            for k in RECORD_FIELDS:
                records[k].append(recs[k])
            history.append(hist)
            yield LapDone(plan.name, g, int(recs["lap"][0]), {**recs, "history": hist},
                          state_to_arrays(state), seconds)
        state = jax.device_get(state)        # gathered from the devices, for one cell at a time
        finals = [cell_final(budget, configs[j], loop.unbatch(state, j),
                             cell_laps(records, history, j), cell_statics[j])
                  for j in range(len(idx))]
        yield GroupDone(plan.name, g, finals)


@functools.cache
def batch_step_per_device():
    """``loop.batch_step`` with the cells split across the CPU devices (``jaxrace.devices``;
    the cells never talk to each other); on one device it is ``loop.batch_step`` itself."""
    from jaxrace import loop

    return devices.per_device(loop.batch_step, batch_argnums=(1, 2))


def ray_track_task(plan: TrackPlan, laps: int, resume: dict | None, options: dict | None):
    """The body of a Ray task: ``track_events`` (the executor wraps it in ``ray.remote``)."""
    yield from track_events(plan, laps, resume, options)


def oracle_task(track, friction, config, step: float, walls: str, margin: str = "planner") -> dict:
    """``oracle.solve`` as a Ray task body."""
    from jaxrace.sweep.oracle import solve

    return solve(track, friction, config, step, walls, margin)
