"""Background jobs of the app: the event bus, the job manager, the optimise and adapt runners.

A job is one run in its own thread, writing its own output folder in the workspace
(``<kind>-<track>-<NNN>``) exactly as ``jaxrace optimize`` / ``jaxrace adapt`` write
``--out``: ``identity.json``, ``manifest.json``, the checkpoint, ``raceline.csv``,
``nurbs.json``, ``summary.json``, ``config.toml``, ``track.csv``, the figures (and for the
closed loop ``laps.csv``, ``constraint_map.npz``, ``adapt_checkpoint.npz``, plus the
``scenario.toml`` it drove on). One job per track runs at a time (:class:`JobBusy`).

Progress reaches the page as events on the :class:`EventBus` (served as server-sent
events): ``progress`` after every CMA-ES block (``optimize.optimize``'s callback, which
also returns the stop flag), ``lap`` after every closed-loop lap (a ``loop.adapt``
callback), ``job`` when a job changes state, and a heartbeat ``job`` event twice a second
while a job is busy without a block ending (compiling, polishing, the dense check, a lap).
The app picks ``optimizer.block`` (unless the page sets it) so that a block takes about a
quarter of a second: updates arrive at least twice a second.

The runners themselves are ``jaxrace.app.runners`` and their events
``jaxrace.app.publishers``; this module holds the bus, the jobs and the manager, and
re-exports the names of both.
"""
from __future__ import annotations

import collections
import json
import math
import threading
import time
import traceback
from pathlib import Path

import numpy as np  # noqa: F401  (importable from here, as before the split)

from jaxrace.app.studio import (AppError, Curve, curve_view, finite, limits_json,  # noqa: F401
                                rounded, thin)

# re-exported: the runners and their helpers live in ``runners`` and ``publishers``
from jaxrace.app.publishers import CURVE_PERIOD_S, CmaPublisher, lap_json, map_grid_json  # noqa: F401
from jaxrace.app.runners import (_FIGURES, _adopt_curve, _fmt, open_run, result_json,  # noqa: F401
                                 run_adapt, run_optimize, save_figures)

#: Seconds without an event after which a busy job gets a heartbeat event.
HEARTBEAT_S = 0.5
#: Objective sample evaluations per second the automatic block size assumes: a busy 2-core
#: machine does 1e6-6e6 (24 control points, 1000 samples, population 17: 60-350 gen/s).
SAMPLE_RATE = 1.0e6
#: Target duration of one CMA-ES block [s].
BLOCK_TARGET_S = 0.25


class JobBusy(AppError):
    """Another job runs on the same track (HTTP 409)."""

    def __init__(self, message: str):
        super().__init__(message, status=409)


def auto_block(popsize: int, n_samples: int, limit: int) -> int:
    """Generations per CMA-ES block so that one block takes about ``BLOCK_TARGET_S``."""
    per_generation = popsize * n_samples / SAMPLE_RATE
    return int(max(1, min(limit, math.floor(BLOCK_TARGET_S / max(per_generation, 1e-9)))))


# ----------------------------------------------------------------------------- events

class EventBus:
    """Numbered events (JSON text) in a buffer bounded by count and bytes; readers poll
    ``since(seq)`` (a reader that fell behind the buffer reloads the state instead)."""

    def __init__(self, maxlen: int = 4000, maxbytes: int = 32 * 2 ** 20):
        self._events: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._seq = 0
        self._bytes = 0
        self.maxlen, self.maxbytes = int(maxlen), int(maxbytes)

    @property
    def seq(self) -> int:
        """Number of the last event published."""
        return self._seq

    def publish(self, kind: str, data: dict) -> int:
        from jaxrace.export import strict_json

        text = json.dumps({"type": kind, **strict_json(data)}, allow_nan=False)
        with self._lock:
            self._seq += 1
            self._events.append((self._seq, text))
            self._bytes += len(text)
            while len(self._events) > 1 and (len(self._events) > self.maxlen
                                             or self._bytes > self.maxbytes):
                self._bytes -= len(self._events.popleft()[1])
            return self._seq

    def since(self, seq: int):
        """Events after ``seq`` as [(seq, text)], or None if some were dropped already."""
        with self._lock:
            if not self._events:
                return []
            first = self._events[0][0]
            if seq < first - 1:
                return None
            return [(s, t) for s, t in self._events if s > seq]


# ----------------------------------------------------------------------------- jobs

class Job:
    """One run: its settings, live state and results (read by the handlers, written by its thread).

    Attributes:
      id, kind ("optimize" | "adapt"), slot_id, folder; config: the Config it runs;
      track: the Track it runs on; theta0: start parameters (an edited curve) or None;
      scenario: the validated scenario table (adapt); friction: its Grid (adapt);
      status: "running", "stopping", "complete", "stopped", "failed"; phase, message;
      progress: the latest CMA-ES figures; history: best cost per generation;
      laps: per-lap dicts (adapt); result: the summary of the finished run; files:
      the files of its folder listed in its manifest; error: the message of a failure;
      updates: progress events published so far.
    """

    def __init__(self, job_id, kind, slot, folder, config, *, theta0=None, spec=None,
                 scenario=None, friction=None, settings=None):
        self.id, self.kind, self.slot_id, self.folder = job_id, kind, slot.id, Path(folder)
        self.slot = slot
        self.track = slot.track
        self.config = config
        self.theta0, self.spec0 = theta0, spec
        self.scenario, self.friction = scenario, friction
        self.settings = dict(settings or {})
        self.status, self.phase, self.message = "running", "starting", "starting"
        self.started = time.time()
        self.t0 = time.monotonic()
        self.finished: float | None = None
        self.last_event = time.monotonic()
        self.stop_event = threading.Event()
        self.resume = False
        self.progress: dict = {}
        self.curve: dict | None = None
        self.history: list = []
        self.static_history: list = []
        self.laps: list = []
        self.map_grid: dict | None = None
        self.result: dict | None = None
        self.files: list = []
        self.error: str | None = None
        self.updates = 0
        self.thread: threading.Thread | None = None

    @property
    def busy(self) -> bool:
        return self.status in ("running", "stopping")

    def elapsed(self) -> float:
        end = self.finished if self.finished is not None else time.monotonic()
        return end - self.t0

    def brief(self) -> dict:
        """The job's state without its per-lap arrays and history (what ``job`` events carry)."""
        return {"id": self.id, "kind": self.kind, "track": self.slot_id,
                "track_name": self.track.name, "status": self.status, "phase": self.phase,
                "message": self.message, "started": self.started,
                "elapsed": round(self.elapsed(), 2), "settings": self.settings,
                "progress": self.progress, "result": self.result, "files": self.files,
                "error": self.error, "updates": self.updates, "laps_done": len(self.laps),
                "limits": limits_json(self.config), "can_resume": self.can_resume()}

    def can_resume(self) -> bool:
        return (self.kind == "optimize" and self.status in ("stopped", "failed")
                and (self.folder / "checkpoint.npz").is_file())

    def snapshot(self) -> dict:
        """Everything the page needs to redraw the job after a reload."""
        out = self.brief()
        out.update(history=self.history, static_history=self.static_history, laps=self.laps,
                   curve=self.curve, map_grid=self.map_grid, scenario=self.scenario_view())
        return out

    def scenario_view(self):
        if self.scenario is None:
            return None
        from jaxrace.app.studio import resolved_patches
        from jaxrace.scenarios import parse_scenario
        sc = parse_scenario(self.scenario, "scenario")
        return {"data": self.scenario, "patches": resolved_patches(sc, self.track)}


class JobManager:
    """Starts jobs in threads (one per track at a time), stops them, publishes their events."""

    def __init__(self, workspace, bus: EventBus):
        self.workspace, self.bus = workspace, bus
        self.jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._ticker = threading.Thread(target=self._tick, name="jaxrace-app-heartbeat", daemon=True)
        self._ticker.start()

    # -- lookup
    def get(self, job_id: str) -> Job:
        job = self.jobs.get(str(job_id))
        if job is None:
            raise AppError(f"no job {str(job_id)[:80]!r}", status=404)
        return job

    def running_on(self, slot_id: str) -> Job | None:
        for job in self.jobs.values():
            if job.slot_id == slot_id and job.busy:
                return job
        return None

    def check_idle(self, slot_id: str, what: str) -> None:
        """JobBusy naming the running job if one runs on ``slot_id``."""
        job = self.running_on(slot_id)
        if job is not None:
            raise JobBusy(f"{what}: job {job.id} is {job.status} on this track "
                          f"({job.message}); stop it or wait until it ends")

    def list(self) -> list[dict]:
        return [j.brief() for j in sorted(self.jobs.values(), key=lambda j: j.started)]

    # -- lifecycle
    def start(self, job: Job, runner, resume: bool = False) -> Job:
        """Run ``runner(job, manager)`` in a new thread; JobBusy if the track has a job."""
        with self._lock:
            other = self.running_on(job.slot_id)
            if other is not None and other is not job:
                raise JobBusy(f"job {other.id} is already {other.status} on track "
                              f"{other.track.name} ({other.message}); one job per track at a "
                              f"time: stop it or wait until it ends")
            job.resume = resume
            job.status, job.phase, job.error = "running", "starting", None
            job.message = "resuming from the checkpoint" if resume else "starting"
            job.finished = None
            job.t0 = time.monotonic()
            job.stop_event.clear()
            self.jobs[job.id] = job
            job.thread = threading.Thread(target=self._guarded, args=(job, runner),
                                          name=f"jaxrace-app-{job.id}", daemon=True)
            job.thread.start()
        self.publish_job(job)
        return job

    def _guarded(self, job: Job, runner) -> None:
        from jaxrace.user_errors import USER_ERRORS

        try:
            runner(job, self)
            if job.status in ("running", "stopping"):
                job.status = "stopped" if job.stop_event.is_set() else "complete"
        except tuple(USER_ERRORS) + (AppError,) as err:
            job.status, job.error = "failed", str(err)
            job.message = f"failed: {err}"
        except Exception as err:  # shown in the page; the traceback goes to the server's log
            traceback.print_exc()
            job.status, job.error = "failed", f"{type(err).__name__}: {err}"
            job.message = f"failed: {type(err).__name__}: {err}"
        finally:
            job.finished = time.monotonic()
            job.phase = "done"
            self.publish_job(job)

    def stop(self, job_id: str) -> Job:
        job = self.get(job_id)
        if job.busy:
            job.stop_event.set()
            job.status = "stopping"
            job.message = ("stopping after the current CMA-ES block" if job.phase != "laps"
                           else "stopping after the current lap")
            self.publish_job(job)
        return job

    def close(self, timeout: float = 30.0) -> None:
        """Stop every job and wait for their threads (server shutdown)."""
        self._closing.set()
        for job in list(self.jobs.values()):
            if job.busy:
                job.stop_event.set()
        for job in list(self.jobs.values()):
            if job.thread is not None:
                job.thread.join(timeout)

    # -- events
    def publish(self, job: Job, kind: str, data: dict) -> None:
        job.last_event = time.monotonic()
        self.bus.publish(kind, {"job": job.id, "track": job.slot_id, **data})

    def publish_job(self, job: Job) -> None:
        self.publish(job, "job", {"state": job.brief()})

    def set_phase(self, job: Job, phase: str, message: str) -> None:
        job.phase, job.message = phase, message
        self.publish_job(job)

    def _tick(self) -> None:
        while not self._closing.wait(HEARTBEAT_S / 2):
            now = time.monotonic()
            for job in list(self.jobs.values()):
                if job.busy and now - job.last_event >= HEARTBEAT_S:
                    self.publish_job(job)
