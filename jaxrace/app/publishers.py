"""What a running job tells the page: a ``progress`` event after every CMA-ES block
(:class:`CmaPublisher`, the optimiser's callback) and, for the closed loop, each lap and the
constraint map's grid as JSON (``lap_json``, ``map_grid_json``)."""
from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from jaxrace.app.studio import curve_view, finite, rounded, thin

if TYPE_CHECKING:  # annotations only: jobs imports this module
    from jaxrace.app.jobs import Job, JobManager

#: A new raceline drawing goes with a progress event at most this often [s] (and always
#: with the last one of a phase).
CURVE_PERIOD_S = 0.2


class CmaPublisher:
    """CMA-ES callback: publishes a ``progress`` event after every block (with the current
    best raceline at most every ``CURVE_PERIOD_S``); returns the job's stop flag."""

    def __init__(self, manager: JobManager, job: Job, problem, total: int, phase: str,
                 history: list):
        self.manager, self.job, self.problem, self.total = manager, job, problem, int(total)
        self.phase, self.history = phase, history
        self.t0 = time.perf_counter()
        self.g0: int | None = None
        self.last_curve = -math.inf
        self.best_x = None

    def __call__(self, progress) -> bool:
        from jaxrace.problem import terms

        job = self.job
        g = int(np.asarray(progress.state.generation))
        if self.g0 is None:  # the first block includes compiling it: rates count from here
            self.g0, self.t0 = g, time.perf_counter()
        hist = np.asarray(progress.history, dtype=np.float64).reshape(-1)
        start = len(self.history)
        tail = hist[start:].tolist()
        self.history.extend(tail)
        self.best_x = np.asarray(progress.best_x, dtype=np.float64)
        t = terms(self.problem, self.best_x)
        now = time.perf_counter()
        rate = (g - self.g0) / (now - self.t0) if now - self.t0 > 1e-3 else 0.0
        job.progress = {"phase": self.phase, "generation": g, "total": self.total,
                        "lap_time": finite(t["T"]), "cost": finite(t["cost"]),
                        "penalty": finite(t["cost"] - t["T"]), "rate": round(rate, 1),
                        "evaluations": int(np.asarray(progress.evaluations))}
        data = {"progress": job.progress, "history_start": start, "history": tail,
                "phase": self.phase}
        last = g >= self.total or job.stop_event.is_set()
        if last or now - self.last_curve >= CURVE_PERIOD_S:
            job.curve = curve_view(self.problem, self.best_x)
            data["curve"] = job.curve
            self.last_curve = now
        job.updates += 1
        data["updates"] = job.updates
        job.phase = self.phase
        job.message = (f"{'static phase: ' if self.phase == 'static' else ''}CMA-ES generation "
                       f"{g}/{self.total}, lap {t['T']:.3f} s")
        if last:
            job.message += "; then the polish and the dense check (no intermediate results)"
        self.manager.publish(job, "progress", data)
        return job.stop_event.is_set()


def lap_json(lap, state, problem) -> dict:
    """One closed-loop lap for the page: the table row, the executed path and the reference,
    the crash point, and the learnt map M after the lap (its values at the corridor's nodes,
    ``map_grid_json``'s mask, in row-major order)."""
    crash = None
    if lap.crashed and len(lap.path):
        crash = rounded(lap.path[-1])
    return {"lap": int(lap.lap), "planned_lap_time": finite(lap.planned_lap_time),
            "executed_lap_time": finite(lap.executed_lap_time), "max_e_hat": finite(lap.max_e_hat),
            "mean_e_hat": finite(lap.mean_e_hat), "crashed": bool(lap.crashed),
            "failed": bool(lap.failed), "map_min": finite(lap.map_min), "map_max": finite(lap.map_max),
            "cells_updated": int(lap.cells_updated), "generations": int(lap.generations),
            "path": rounded(thin(lap.path), 3), "reference": rounded(thin(lap.reference), 3),
            "crash": crash,
            "M": rounded(np.asarray(state.M)[np.asarray(problem.geometry.node_in_corridor)], 3),
            "history": [finite(h) for h in np.asarray(lap.history).tolist()]}


def map_grid_json(problem) -> dict:
    """The constraint map's grid (origin, resolution, shape) and which nodes the corridor uses."""
    cmap = problem.cmap
    return {"origin": rounded(np.asarray(cmap.origin)), "resolution": float(cmap.resolution),
            "shape": list(np.shape(cmap.M)),
            "mask": np.asarray(problem.geometry.node_in_corridor).astype(int).tolist()}
