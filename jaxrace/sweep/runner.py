"""Running a sweep into an output folder: ``run_sweep`` (local, or one Ray task per track).

The driver (this module) owns the output folder: every file goes through the
``outputs.RunDir`` (atomic, listed in ``manifest.json``); the compute
(``engine.track_events``) runs in this process or in Ray workers and only sends events.
Per lap of a group the driver writes the group's checkpoint (the batched ``LoopState`` and
every record so far, ``jaxrace.checkpoint`` with the group's identity: track, cells, their
configs and friction fields) and rewrites ``laps.csv``, then calls ``on_lap``. So a sweep
stopped anywhere (``StopRequest``, ``on_lap`` returning True or raising, a killed process
or worker) resumes with ``resume=True``: finished tracks are kept, every group continues
after its last finished lap and gives the numbers an uninterrupted run gives.

Folder layout::

    DIR/laps.csv  summary.csv  summary.md  lap_times.png  gains.png  maps.png
    DIR/config.toml  sweep.toml  identity.json  manifest.json
    DIR/cells/<track>/<scenario>/seed<k>[/<setting>]/   raceline.csv nurbs.json summary.json
        config.toml track.csv constraint_map.npz laps.csv  (the cell's final raceline)
    DIR/cells/<track>/complete.json                      (the track's exports are written)
    DIR/static/<track>/seed<k>.npz                       (static phases)
    DIR/checkpoints/<track>/group<g>.npz                 (batched loop state + records)
    DIR/oracle/<track>/<scenario>.json                   (minimum-time OCP, cached)
"""
from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from jaxrace import checkpoint
from jaxrace import config as config_mod
from jaxrace.sweep import engine, executors, report
from jaxrace.sweep.oracle import describe as describe_oracle, solve as oracle_solve
from jaxrace.sweep.plan import group_identity, plan_sweep, static_identity, sweep_identity
from jaxrace.sweep.resume import ResumeMixin
from jaxrace.sweep.spec import SweepError, SweepSpec, dumps_sweep, scenario_label

EXECUTORS = ("local", "ray")


class SweepProgress(NamedTuple):
    """One finished lap of a group (what ``on_lap`` gets).

    Attributes:
      track; group, groups: this group and the track's group count; lap, laps;
      cells: cells in the group; done, total: cell-laps finished in the sweep / in all;
      best_gain_pct, best_cell: the best gain so far (static -> best lap) in the group and
      its Cell; crashes: crashes of this lap in the group; seconds: wall time of the lap
      (the first includes its compile); elapsed: since the sweep started [s].
    """

    track: str
    group: int
    groups: int
    lap: int
    laps: int
    cells: int
    done: int
    total: int
    best_gain_pct: float
    best_cell: object
    crashes: int
    seconds: float
    elapsed: float


def progress_line(p: SweepProgress) -> str:
    """The one-line progress report of a lap of a group."""
    grp = f", group {p.group + 1}/{p.groups}" if p.groups > 1 else ""
    best = "-" if p.best_cell is None or not math.isfinite(p.best_gain_pct) else \
        f"{p.best_gain_pct:+.1f} % ({p.best_cell.scenario} seed{p.best_cell.seed}" + \
        (f" {p.best_cell.setting}" if p.best_cell.setting != "default" else "") + ")"
    crash = f", {p.crashes} crash{'es' if p.crashes != 1 else ''}" if p.crashes else ""
    return (f"sweep [{p.done:5d}/{p.total} cell-laps] {p.track} lap {p.lap:2d}/{p.laps} "
            f"({p.cells} cells{grp}): best gain {best}{crash}; {p.seconds:.1f} s")


class SweepResult(NamedTuple):
    """What ``run_sweep`` did.

    Attributes:
      out: the folder; cells: every Cell; laps: the rows of laps.csv; summary: the rows of
      summary.csv; oracles: {(track, scenario): lap time or None}; complete: every cell
      drove every lap and its exports are written; stopped: a stop request ended it;
      failures: messages of tracks that failed (Ray); warnings: of the output folder.
    """

    out: Path
    cells: list
    laps: list
    summary: list
    oracles: dict
    complete: bool
    stopped: bool
    failures: list
    warnings: list


# ----------------------------------------------------------------------------- the driver

class _Driver(ResumeMixin):
    """State of one run_sweep session (see the module docstring)."""

    def __init__(self, spec: SweepSpec, plans: list, run, on_lap, stop, plots: bool):
        self.spec, self.plans, self.run = spec, plans, run
        self.laps = spec.n_laps
        self.on_lap, self.stop, self.plots = on_lap, stop, plots
        self.with_setting = bool(spec.grid)
        self.cells = [c for p in plans for c in p.cells]
        self.records: dict = {}      # (t, g) -> {"fields": {f: [(B,)]}, "history": [(B, G)]}
        self.statics: dict = {}      # (t, label) -> arrays
        self.oracles: dict = {}      # (track, scenario) -> lap time or None
        self.finals: dict = {}       # (t, g) -> [CellFinal]
        self.done_tracks: set = set()
        self.payloads = [{"statics": {}, "groups": {}} for _ in plans]
        self.failures: list = []
        self.stopped = False
        self.t0 = time.perf_counter()

    # -- stop

    def stopping(self) -> bool:
        s = self.stop
        if s is None:
            return False
        return bool(s()) if callable(s) else bool(s)

    def solve_oracles_here(self, t: int) -> None:
        # oracle_solve is looked up here, in this module (tests patch it)
        for scenario, args in self.oracle_jobs(t):
            self.oracle_done(t, scenario, oracle_solve(*args))

    # -- tables

    def cell_laps(self) -> dict:
        """{cell.id: [lap dict]} of every lap recorded so far."""
        out = {}
        for t, plan in enumerate(self.plans):
            for g, idx in enumerate(plan.groups):
                rec = self.records.get((t, g))
                if rec is None:
                    continue
                f = rec["fields"]
                for j, i in enumerate(idx):
                    out[plan.cells[i].id] = [{k: f[k][l][j] for k in engine.RECORD_FIELDS}
                                             for l in range(len(f["lap"]))]
        return out

    def static_times(self) -> dict:
        out = {}
        for t, plan in enumerate(self.plans):
            for i, c in enumerate(plan.cells):
                arrays = self.statics.get((t, plan.static_label(i)))
                if arrays is not None:
                    out[c.id] = float(arrays["lap_time"])
        return out

    def write_laps(self) -> None:
        rows = report.lap_rows(self.cells, self.cell_laps(), self.oracles)
        self.run.write_text("laps.csv", report.csv_text(rows, report.LAP_COLUMNS))

    def summary_rows(self) -> list:
        return report.summary_rows(self.cells, self.cell_laps(), self.static_times(), self.oracles)

    def write_summary(self) -> list:
        rows = self.summary_rows()
        self.run.write_text("summary.csv", report.csv_text(rows, report.SUMMARY_COLUMNS))
        walls = describe_oracle(self.spec.config, self.spec.oracle_margin, self.spec.oracle_walls)
        self.run.write_text("summary.md", report.summary_markdown(rows, oracle_walls=walls))
        return rows

    # -- events

    def save_checkpoint(self, rel: str, arrays: dict, ident: dict) -> None:
        """``RunDir.save_checkpoint`` with the parent folders created."""
        self.run.file(rel).parent.mkdir(parents=True, exist_ok=True)
        self.run.save_checkpoint(rel, arrays, ident)

    def handle(self, event) -> bool:
        """Write what an event brings; True if the sweep should stop now."""
        t = next(i for i, p in enumerate(self.plans) if p.name == event.track)
        plan = self.plans[t]
        if isinstance(event, engine.StaticDone):
            self.statics[(t, event.label)] = event.arrays
            self.payloads[t]["statics"][event.label] = event.arrays
            self.save_checkpoint(f"static/{plan.name}/{event.label}.npz", event.arrays,
                                     static_identity(plan, event.label))
            return self.stopping()
        if isinstance(event, engine.LapDone):
            return self._lap(t, event)
        if isinstance(event, engine.GroupDone):
            self.finals[(t, event.group)] = event.finals
            if all((t, g) in self.finals for g in range(len(plan.groups))):
                self._track_done(t)
            return self.stopping()
        raise TypeError(f"unknown sweep event {type(event).__name__}")

    def _lap(self, t: int, ev) -> bool:
        plan = self.plans[t]
        rec = self.records.setdefault((t, ev.group), {"fields": {k: [] for k in engine.RECORD_FIELDS},
                                                       "history": []})
        n = len(rec["history"])
        if ev.lap <= n:  # a retried worker repeats laps that are written already
            return self.stopping()
        for k in engine.RECORD_FIELDS:
            rec["fields"][k].append(np.asarray(ev.records[k]))
        rec["history"].append(np.asarray(ev.records["history"]))
        arrays = dict(ev.state)
        for k in engine.RECORD_FIELDS:
            arrays[f"rec_{k}"] = np.stack(rec["fields"][k])
        arrays["rec_history"] = np.stack(rec["history"])
        self.save_checkpoint(f"checkpoints/{plan.name}/group{ev.group}.npz", arrays,
                                 group_identity(plan, ev.group))
        self.payloads[t]["groups"][ev.group] = arrays
        self.write_laps()
        stop = False
        if self.on_lap is not None:
            stop = bool(self.on_lap(self._progress(t, ev)))
        return stop or self.stopping()

    def _progress(self, t: int, ev) -> SweepProgress:
        plan = self.plans[t]
        idx = plan.groups[ev.group]
        f = self.records[(t, ev.group)]["fields"]
        best, best_cell = -math.inf, None
        for j, i in enumerate(idx):
            static = float(self.statics[(t, plan.static_label(i))]["lap_time"])
            ex = [float(a[j]) for a in f["executed_lap_time"] if math.isfinite(float(a[j]))]
            if ex:
                gain = 100.0 * (static - min(ex)) / static
                if gain > best:
                    best, best_cell = gain, plan.cells[i]
        done = sum(len(r["history"]) * len(self.plans[tt].groups[g])
                   for (tt, g), r in self.records.items())
        return SweepProgress(plan.name, ev.group, len(plan.groups), ev.lap, self.laps, len(idx), done,
                             len(self.cells) * self.laps, best, best_cell,
                             int(np.sum(np.asarray(ev.records["crashed"]))), float(ev.seconds),
                             time.perf_counter() - self.t0)

    def _track_done(self, t: int) -> None:
        """Every group of track ``t`` is done: write each cell's exports, then the marker."""
        from jaxrace import export

        plan = self.plans[t]
        for g, idx in enumerate(plan.groups):
            rec = self.records[(t, g)]
            for j, i in enumerate(idx):
                final = self.finals[(t, g)][j]
                laps = engine.cell_laps(rec["fields"], rec["history"], j)
                rel = plan.cells[i].folder(self.with_setting)

                def write(tmp, final=final, laps=laps):
                    paths = export.write_raceline(final.raceline, plan.track, tmp, summary=final.summary)
                    paths.append(export.write_constraint_map(final.cmap, tmp))
                    paths.append(export.write_laps_csv(laps, Path(tmp) / "laps.csv"))
                    return paths

                self._staged(rel, write)
        self.run.write_json(f"cells/{plan.name}/complete.json",
                            {"laps": self.laps, "cells": [c.id for c in plan.cells]})
        self.done_tracks.add(t)
        for g in range(len(plan.groups)):
            self.finals.pop((t, g), None)
        self.write_summary()

    def _staged(self, rel: str, writer: Callable) -> None:
        """Run a writer that writes files into a folder, then move each file into ``rel``
        through the RunDir (atomic, recorded)."""
        from jaxrace.outputs import _TMP_MARK

        with tempfile.TemporaryDirectory(dir=self.run.path, prefix=f".stage{_TMP_MARK}") as tmp:
            for path in writer(tmp):
                with self.run.atomic(f"{rel}/{Path(path).name}") as dst:
                    os.replace(path, dst)

    # -- the end

    def maps(self) -> dict:
        """Final maps of seed 0 of the first setting per (track, scenario), read back from
        the cells' constraint_map.npz."""
        from jaxrace.constraint_map import ConstraintMap

        out, first = {}, {}
        for plan in self.plans:
            if self.plans.index(plan) not in self.done_tracks:
                continue
            cfg = plan.configs[0].vehicle
            for c in plan.cells:
                key = (c.track, c.scenario)
                if key in first or c.seed != 0:
                    continue
                first[key] = True
                path = self.run.file(f"{c.folder(self.with_setting)}/constraint_map.npz")
                with np.load(path, allow_pickle=False) as z:
                    lateral = {k: z[k] for k in ("M_perp", "V_perp") if k in z.files}
                    out[key] = ConstraintMap(z["M"], z["V"], z["origin"], z["resolution"],
                                             np.asarray(cfg.a_par), np.asarray(cfg.a_perp),
                                             **lateral)
        return out

    def figures(self, rows: list) -> None:
        from jaxrace.plots import _pyplot

        plt = _pyplot()
        tracks = [p.name for p in self.plans]
        figs = [("lap_times.png", report.plot_lap_times(self.cells, self.cell_laps(), self.oracles, tracks)),
                ("gains.png", report.plot_gains(rows, tracks)),
                ("maps.png", report.plot_maps(self.maps(), {p.name: p.track for p in self.plans},
                                              [scenario_label(s) for s in self.spec.scenarios]))]
        for name, fig in figs:
            try:
                self.run.save_figure(name, fig)
            finally:
                plt.close(fig)

    def result(self, complete: bool) -> SweepResult:
        return SweepResult(self.run.path, self.cells,
                           report.lap_rows(self.cells, self.cell_laps(), self.oracles),
                           self.summary_rows(), dict(self.oracles), complete, self.stopped,
                           list(self.failures), list(self.run.warnings))

def _write_identity(run, spec: SweepSpec, ident: dict) -> None:
    """Refuse to resume a folder holding another sweep; write identity, config and sweep file."""
    checkpoint.write_run_identity(run, ident, there="sweep", other="sweep",
                                  hint=" (use another --out, or --overwrite)")
    run.write_text("config.toml", config_mod.dumps(spec.config))
    run.write_text("sweep.toml", dumps_sweep(spec))


def _finish(driver: "_Driver", run, plans: list, own: bool, plots: bool) -> SweepResult:
    """Tables always; figures and the finished manifest only for a complete sweep, else the
    folder is closed as stopped or failed (resumable)."""
    complete = len(driver.done_tracks) == len(plans) and not driver.stopped
    if driver.records:
        driver.write_laps()
    rows = driver.write_summary()
    result = driver.result(complete and not any(f.startswith("track ") for f in driver.failures))
    if result.complete:
        if plots:
            driver.figures(rows)
        if own:
            gains = [r["gain_pct"] for r in rows if math.isfinite(r["gain_pct"])]
            run.finish({"cells": len(driver.cells), "laps": driver.laps,
                        "best_gain_pct": max(gains) if gains else None,
                        "crashes": int(sum(r["crashes"] for r in rows))})
    elif own:
        run.close("stopped" if driver.stopped else "failed",
                  error="; ".join(driver.failures) or None)
    return result


def run_sweep(spec: SweepSpec, out, *, resume: bool = False, overwrite: bool = False,
              executor: str = "local", ray_address: str | None = None, ray_retries: int = 1,
              on_lap: Callable | None = None, stop=None, plots: bool = True,
              plans: list | None = None) -> SweepResult:
    """Run a sweep into ``out`` (a folder, or an open ``outputs.RunDir`` of kind "sweep").

    Args:
      spec: the SweepSpec; resume / overwrite: as ``outputs.prepare_out_dir``.
      executor: "local" (tracks one after the other in this process) or "ray" (a Ray task
        per track; ``ray_address``: join that cluster, else start a local Ray unless one is
        initialised; a lost worker is resubmitted from its last finished lap
        ``ray_retries`` times).
      on_lap: called with a SweepProgress after every lap of a group, once that lap is
        written; a truthy return stops the sweep (resume it later).
      stop: a flag polled between laps (``outputs.StopRequest`` or any callable).
      plots: write the figures at the end.
      plans: the TrackPlans (default ``plan_sweep(spec)``).

    Returns:
      SweepResult. A stopped or failed sweep leaves its folder resumable.
    """
    from jaxrace.outputs import RunDir, prepare_out_dir

    if executor not in EXECUTORS:
        raise SweepError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if executor == "ray":
        executors.require_ray()  # before the folder is touched
    plans = plan_sweep(spec) if plans is None else plans
    ident = sweep_identity(spec, plans)
    own = not isinstance(out, RunDir)
    run = prepare_out_dir(out, resume=resume, overwrite=overwrite, kind="sweep") if own else out
    try:
        _write_identity(run, spec, ident)
        driver = _Driver(spec, plans, run, on_lap, stop, plots)
        if run.resumed:
            driver.load_resume()
        if executor == "ray":
            executors.run_ray(driver, ray_address, ray_retries)
        else:
            executors.run_local(driver)
        result = _finish(driver, run, plans, own, plots)
        return result._replace(warnings=list(run.warnings))
    except BaseException as exc:
        if own and not run.closed:
            run.close("stopped" if isinstance(exc, KeyboardInterrupt) else "failed",
                      error=f"{type(exc).__name__}: {exc}")
        raise
