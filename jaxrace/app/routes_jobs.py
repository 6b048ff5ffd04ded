"""Routes of the jobs:

  POST /api/jobs                     {"track", "kind": "optimize" | "adapt", "settings", ...}
  GET  /api/jobs/{id}                everything of a job (reloads)
  POST /api/jobs/{id}/stop | /resume
  GET  /api/jobs/{id}/files/{name}   a file of the job's output folder (its manifest's list)

The runners are looked up in ``jaxrace.app.server`` when a job starts (``run_optimize``,
``run_adapt``: the names a test or a tool replaces there).
"""
from __future__ import annotations

import re
import shutil

import numpy as np
from starlette.concurrency import run_in_threadpool
from starlette.responses import FileResponse, JSONResponse

from jaxrace.app import studio as st
from jaxrace.app.jobs import Job
from jaxrace.app.payloads import read_json
from jaxrace.app.state import PAGE_SETTINGS
from jaxrace.app.studio import AppError, TrackSlot

FILE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
#: Media types of the files a job's folder offers (others download as octet-stream).
MEDIA = {".csv": "text/csv", ".json": "application/json", ".png": "image/png",
         ".toml": "application/toml"}


def _runner(kind: str):
    """The runner of a job kind, as ``jaxrace.app.server`` names it now."""
    from jaxrace.app import server

    return server.run_optimize if kind == "optimize" else server.run_adapt


class JobRoutes:
    """The handlers of the jobs (on one Studio)."""

    def __init__(self, studio):
        self.studio = studio

    async def job_start(self, request):
        studio = self.studio
        data = await read_json(request)
        slot = studio.slot(data.get("track", ""))
        kind = data.get("kind")
        if kind not in ("optimize", "adapt"):
            raise AppError(f"kind must be 'optimize' or 'adapt', got {str(kind)[:40]!r}")
        studio.jobs.check_idle(slot.id, f"start {kind}")
        job = await run_in_threadpool(self._new_job, slot, kind, data)
        try:
            studio.jobs.start(job, _runner(kind))
        except AppError:
            shutil.rmtree(job.folder, ignore_errors=True)
            raise
        return JSONResponse(job.brief())

    def _new_job(self, slot: TrackSlot, kind: str, data: dict) -> Job:
        """The Job the request asks for, with its folder made (nothing runs yet)."""
        studio = self.studio
        theta0 = spec = None
        from_curve = bool(data.get("from_curve"))
        curve = slot.curve
        if from_curve and curve is None:
            raise AppError("no raceline to start from: optimise first or start from the first curve")
        config = studio.job_config(data.get("settings"), kind,
                                   curve.spec.n_control if from_curve else None)
        if from_curve:
            theta0, spec = np.asarray(curve.theta, np.float64), curve.spec
        scenario = friction = None
        if kind == "adapt":
            scenario, friction = _job_scenario(data.get("scenario"), slot, config)
        job_id, folder = studio.workspace.new_job_dir(kind, slot.id)
        if kind == "adapt":
            from jaxrace import config as config_mod
            config = config_mod.from_dict({"adapt": {"scenario": str(folder / "scenario.toml")}},
                                          "the app", base=config)
        settings = _job_settings(config, kind, from_curve, scenario)
        return Job(job_id, kind, slot, folder, config, theta0=theta0, spec=spec,
                   scenario=scenario, friction=friction, settings=settings)

    async def job_get(self, request):
        job = self.studio.jobs.get(request.path_params["jid"])
        return JSONResponse(_strict(job.snapshot()))

    async def job_stop(self, request):
        job = self.studio.jobs.stop(request.path_params["jid"])
        return JSONResponse(_strict(job.brief()))

    async def job_resume(self, request):
        studio = self.studio
        job = studio.jobs.get(request.path_params["jid"])
        if not job.can_resume():
            raise AppError(f"job {job.id} cannot be resumed ({job.status}; only a stopped "
                           f"optimisation with a checkpoint can)", status=409)
        studio.jobs.check_idle(job.slot_id, "resume")
        if job.slot.track is not job.track:
            raise AppError(f"the track of job {job.id} has changed since (direction or start); "
                           f"start a new optimisation", status=409)
        studio.jobs.start(job, _runner("optimize"), resume=True)
        return JSONResponse(_strict(job.brief()))

    async def job_file(self, request):
        from jaxrace.outputs import read_manifest

        job = self.studio.jobs.get(request.path_params["jid"])
        name = request.path_params["name"]
        if not FILE.fullmatch(name):
            raise AppError(f"{name[:80]!r}: not a file name", status=404)
        manifest = await run_in_threadpool(read_manifest, job.folder)
        listed = set((manifest or {}).get("files", [])) | {"manifest.json"}
        path = st.inside(job.folder, name)
        if name not in listed or not path.is_file():
            raise AppError(f"job {job.id} has no file {name!r} (yet)", status=404)
        media = MEDIA.get(path.suffix.lower(), "application/octet-stream")
        inline = path.suffix.lower() == ".png" and request.query_params.get("inline") == "1"
        return FileResponse(path, media_type=media, filename=name,
                            content_disposition_type="inline" if inline else "attachment")


def _job_scenario(sc, slot: TrackSlot, config):
    """The validated scenario table of an adapt job and its friction Grid: the page's table
    (``{"data": table}``) or a built-in (``{"name": ...}``, default ``adapt.scenario``)."""
    sc = sc or {}
    if not isinstance(sc, dict):
        raise AppError("scenario must be {\"name\": built-in} or {\"data\": table}")
    if sc.get("data") is not None:
        table, source = sc["data"], "scenario from the page"
    else:
        name = sc.get("name") or config.adapt.scenario
        table, source = st.builtin_scenario_data(name, slot.track), f"scenario {name}"
    parsed, friction = st.checked_scenario(table, slot.track, source)
    return st.scenario_table(parsed), friction


def _job_settings(config, kind: str, from_curve: bool, scenario) -> dict:
    """The page settings a job runs with (shown beside it)."""
    settings = {"optimizer": {k: getattr(config.optimizer, k) for k in PAGE_SETTINGS["optimizer"]},
                "from_curve": from_curve}
    if kind == "adapt":
        settings["adapt"] = {k: getattr(config.adapt, k) for k in PAGE_SETTINGS["adapt"]}
        settings["scenario"] = scenario.get("name")
    return settings


def _strict(obj):
    from jaxrace.export import strict_json
    return strict_json(obj)
