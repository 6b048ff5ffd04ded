"""The two job runners of the app, ``run_optimize`` and ``run_adapt``: ``jaxrace optimize`` /
``jaxrace adapt`` in a thread, with the same checks, calls and files in the job's folder,
and progress as events (``jaxrace.app.publishers``); plus the run-folder helpers they share.
"""
from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxrace.app.publishers import CmaPublisher, lap_json, map_grid_json
from jaxrace.app.studio import Curve, curve_view, finite

if TYPE_CHECKING:  # annotations only: jobs imports this module
    from jaxrace.app.jobs import Job, JobManager


# ----------------------------------------------------------------------------- run folders

def open_run(folder: Path, kind: str, ident: dict, resume: bool):
    """The job's output folder, checked and locked (``outputs.prepare_out_dir``), with its
    ``identity.json``; on resume the folder's run must be the same problem (as the CLI)."""
    from jaxrace import checkpoint

    return checkpoint.open_run_dir(folder, kind, ident, resume=resume, flag="resume")


_FIGURES = threading.Lock()


def save_figures(draw) -> list:
    """Call ``draw()`` (matplotlib on Agg) with the figure lock held: pyplot is not thread-safe."""
    import matplotlib
    with _FIGURES:
        if matplotlib.get_backend().lower() != "agg":
            matplotlib.use("Agg")
        return draw()


def result_json(info: dict) -> dict:
    keep = ("lap_time_s", "lap_time_optimizer_samples_s", "initial_lap_time_s", "cma_lap_time_s",
            "max_limit_ratio_at_optimizer_time", "min_clearance_m", "margin_m",
            "max_curvature_1pm", "kappa_max_1pm", "feasible", "violations", "generations",
            "evaluations", "stop_reason", "wall_time_s", "best_executed_lap_time_s",
            "first_lap_executed_s", "last_lap_executed_s", "crashes", "static_planned_lap_time_s")
    return {k: info[k] for k in keep if k in info}


# ----------------------------------------------------------------------------- optimise

def _adopt_curve(job: Job, theta, spec) -> None:
    """The job's final raceline becomes the editor's curve of its track (same track only)."""
    slot = job.slot
    with slot.lock:
        if slot.track is job.track:
            slot.curve = Curve(np.asarray(theta, dtype=np.float64), spec, job.id, job.config)


def run_optimize(job: Job, manager: JobManager) -> None:
    """``jaxrace optimize`` in a thread: the same checks, calls and files, progress as events."""
    from jaxrace import checkpoint, optimize

    config, track, out = job.config, job.track, job.folder
    ident = checkpoint.identity("optimize", track=track, config=config)
    with open_run(out, "optimize", ident, job.resume) as run:
        manager.set_phase(job, "compiling", "building the problem and compiling the CMA-ES block "
                          "(the first run of a layout takes a while)")
        problem = job.slot.problem(config)
        o = config.optimizer
        publisher = CmaPublisher(manager, job, problem, o.generations, "cma", job.history)
        job.history.clear()
        result = optimize.optimize(problem, theta0=job.theta0, callback=publisher,
                                   checkpoint=out / "checkpoint.npz", resume=run.resumed)
        run.record("checkpoint.npz")
        job.curve = curve_view(problem, result.theta, result.spec)
        _adopt_curve(job, result.theta, result.spec)
        stopped = job.stop_event.is_set()
        if not stopped:
            _write_optimize(job, manager, run, result)
    # only once the folder is closed: its manifest says "stopped" from then on, and a client
    # that sees the job's status may read it at once
    if stopped:
        _stopped_optimize(job, result)


def _stopped_optimize(job: Job, result) -> None:
    """The job's state after a Stop: the best curve so far, resumable from the checkpoint."""
    job.status = "stopped"
    job.message = (f"stopped after generation {result.generations}: best lap "
                   f"{result.lap_time:.3f} s (dense check); Resume continues from the "
                   f"checkpoint")
    job.result = {"lap_time_s": finite(result.lap_time), "feasible": bool(result.check.feasible),
                  "violations": list(result.check.violations),
                  "generations": result.generations, "stopped": True}


def _write_optimize(job: Job, manager: JobManager, run, result) -> None:
    """The output folder of a finished optimisation, as ``jaxrace optimize`` writes it."""
    from jaxrace import export, plots

    track, out = job.track, job.folder
    manager.set_phase(job, "writing", "writing the output folder")
    info = export.raceline_summary(result, track)
    info["wall_time_s"] = run.wall_time_s
    paths = export.write_raceline(result, track, out, summary=info)
    paths += save_figures(lambda: plots.save_raceline_figures(result, track, out))
    for path in paths:
        run.record(path.name)
    run.finish({k: info[k] for k in ("lap_time_s", "feasible")})
    job.result = result_json(info)
    job.files = list(run.files) + ["manifest.json"]
    status = "feasible" if info["feasible"] else "INFEASIBLE: " + "; ".join(info["violations"])
    job.message = (f"done: lap time {info['lap_time_s']:.3f} s (dense check), {status}; "
                   f"{info['generations']} generations, {info['wall_time_s']:.1f} s")


# ----------------------------------------------------------------------------- adapt

def run_adapt(job: Job, manager: JobManager) -> None:
    """``jaxrace adapt`` in a thread: static phase, then ``loop.adapt`` lap by lap."""
    from jaxrace import checkpoint
    from jaxrace.app.studio import scenario_toml
    from jaxrace.scenarios import parse_scenario

    config, track, out, friction = job.config, job.track, job.folder, job.friction
    ident = checkpoint.identity("adapt", track=track, config=config,
                                friction_fingerprint=checkpoint.grid_fingerprint(friction))
    with open_run(out, "adapt", ident, False) as run:
        run.write_text("scenario.toml", scenario_toml(parse_scenario(job.scenario, "scenario")))
        problem, static = _adapt_static(job, manager, run)
        in_static = job.stop_event.is_set()
        if not in_static:
            result = _drive_laps(job, manager, problem, static, ident)
            if result.laps:
                _write_adapt(job, manager, run, result)
    if in_static:    # once the folder's manifest says so (as ``run_optimize``)
        job.status = "stopped"
        job.message = "stopped in the static phase (no lap driven)"


def _adapt_static(job: Job, manager: JobManager, run):
    """The closed loop's static phase (CMA-ES with progress events): (problem, result)."""
    from jaxrace import optimize

    config, out = job.config, job.folder
    manager.set_phase(job, "compiling", "static phase: building the problem and compiling "
                      "the CMA-ES block")
    problem = job.slot.problem(config)
    publisher = CmaPublisher(manager, job, problem, config.optimizer.generations, "static",
                             job.static_history)
    static = optimize.optimize(problem, theta0=job.theta0, callback=publisher,
                               checkpoint=out / "checkpoint.npz")
    run.record("checkpoint.npz")
    job.curve = curve_view(problem, static.theta)
    return problem, static


def _drive_laps(job: Job, manager: JobManager, problem, static, ident: dict):
    """``loop.adapt`` from the static raceline, a ``lap`` event and a checkpoint per lap."""
    from jaxrace import loop
    from jaxrace.run_callbacks import LoopCheckpoint

    laps = job.config.adapt.laps
    job.map_grid = map_grid_json(problem)
    job.progress = {"phase": "laps", "static_lap_time": finite(static.lap_time), "lap": 0,
                    "laps": laps}
    manager.set_phase(job, "laps", f"static raceline {static.lap_time:.3f} s; driving lap 1 of "
                      f"{laps} (the first lap compiles the simulator, the MPC and the map "
                      f"update: ~30 s)")
    saver = LoopCheckpoint(job.folder / "adapt_checkpoint.npz", ident, static.lap_time,
                           static.history, [])
    return loop.adapt(problem, job.friction, laps=laps, static=static,
                      callbacks=[_lap_publisher(job, manager, problem, laps), saver])


def _lap_publisher(job: Job, manager: JobManager, problem, laps: int):
    """Loop callback: the lap joins the job's state and goes to the page as a ``lap`` event
    (the first one with the map's grid); returns the job's stop flag."""
    def on_lap(state, lap) -> bool:
        entry = lap_json(lap, state, problem)
        job.laps.append(entry)
        job.history.extend(entry["history"])
        job.progress = {**job.progress, "lap": int(lap.lap)}
        more = int(lap.lap) < laps and not job.stop_event.is_set()
        job.message = (f"lap {lap.lap}/{laps}: executed {lap.executed_lap_time:.3f} s"
                       f"{', CRASH' if lap.crashed else ''}"
                       + (f"; driving lap {lap.lap + 1}" if more else ""))
        extra = {"map_grid": job.map_grid} if len(job.laps) == 1 else {}
        manager.publish(job, "lap", {"lap": entry, "state": job.brief(), **extra})
        return job.stop_event.is_set()

    return on_lap


def _write_adapt(job: Job, manager: JobManager, run, result) -> None:
    """The output folder of a closed loop, as ``jaxrace adapt`` writes it."""
    from jaxrace import export, loop, plots

    track, out, friction, laps = job.track, job.folder, job.friction, job.config.adapt.laps
    manager.set_phase(job, "writing", "writing the output folder")
    final = loop.final_raceline(result)
    _adopt_curve(job, final.theta, final.spec)
    info = export.raceline_summary(final, track)
    info.update(loop.summary(result.laps, result.static_lap_time, result.feedback_start))
    info["wall_time_s"] = run.wall_time_s
    info["evaluations"] = int(final.evaluations)
    info["laps_requested"] = laps
    paths = export.write_raceline(final, track, out, summary=info)
    paths += [export.write_laps_csv(result.laps, out / "laps.csv"),
              export.write_constraint_map(result.constraint_map, out)]
    paths += save_figures(lambda: plots.save_raceline_figures(final, track, out)
                          + plots.save_adapt_figures(result, track, out, friction=friction))
    for path in paths + [out / "adapt_checkpoint.npz"]:
        run.record(path.name)
    run.finish({"last_lap_executed_s": info["last_lap_executed_s"], "crashes": info["crashes"]})
    job.result = result_json(info)
    job.files = list(run.files) + ["manifest.json"]
    stopped = " (stopped early)" if len(result.laps) < laps else ""
    job.message = (f"done{stopped}: {len(result.laps)} laps, last executed "
                   f"{_fmt(info['last_lap_executed_s'])} s, best {_fmt(info['best_executed_lap_time_s'])} s, "
                   f"{info['crashes']} crash(es)")


def _fmt(x) -> str:
    return "-" if x is None or not math.isfinite(float(x)) else f"{float(x):.3f}"
