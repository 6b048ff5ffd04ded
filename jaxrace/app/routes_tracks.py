"""Routes of the tracks and the editor's curve:

  POST /api/tracks                {"source": built-in name}: load a built-in track
  POST /api/tracks/upload         multipart: a centerline CSV, or a map YAML + PNG/PGM
  GET  /api/tracks/{id}           the track's geometry and the editor's curve
  POST /api/tracks/{id}/options   {"reverse": bool, "start": [x, y] | null}
  POST /api/tracks/{id}/curve     {"op": "first" | "move" | "insert" | "remove", ...}

Uploaded files land in a fresh ``uploads/u<N>`` folder under names ``studio.safe_name``
made; a map YAML is rewritten to name the image uploaded with it (``_point_yaml_at``).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from starlette.concurrency import run_in_threadpool
from starlette.responses import JSONResponse

from jaxrace.app import studio as st
from jaxrace.app.payloads import _files, _flag, _point, _scrub, read_form, read_json
from jaxrace.app.studio import AppError, TrackSlot


class TrackRoutes:
    """The handlers of the tracks and the curve editor (on one Studio)."""

    def __init__(self, studio):
        self.studio = studio

    # -- views
    def track_json(self, slot: TrackSlot) -> dict:
        """The slot for the page: the track, its running job, the curve and its scenarios."""
        out = slot.to_json()
        out["job"] = None
        job = self.studio.jobs.running_on(slot.id)
        if job is not None:
            out["job"] = job.id
        out["curve"] = self.curve_json(slot)
        out["scenarios"] = st.scenario_choices(slot.track.name)
        return out

    def curve_json(self, slot: TrackSlot):
        """The editor's curve as the page draws it (None without one)."""
        curve = slot.curve
        if curve is None:
            return None
        view = st.curve_view(slot.problem(curve.config), curve.theta, curve.spec)
        view["origin"] = curve.origin
        return view

    # -- loading
    async def load_track(self, request):
        data = await read_json(request)
        name = str(data.get("source", ""))
        slot = await run_in_threadpool(self.studio.add_builtin, name)
        return JSONResponse(await run_in_threadpool(self.track_json, slot))

    async def upload_track(self, request):
        studio = self.studio
        form = await read_form(request, studio.max_upload)
        sid, folder = studio.workspace.new_upload_dir()
        try:
            try:
                slot = await _store_upload(form, sid, folder)
                await run_in_threadpool(slot.load, _flag(form.get("reverse", "")), None)
            finally:
                await form.close()
        except Exception as err:
            shutil.rmtree(folder, ignore_errors=True)
            from jaxrace.user_errors import USER_ERRORS
            if isinstance(err, tuple(USER_ERRORS)):
                raise AppError(_scrub(str(err), folder, studio.workspace.root)) from None
            raise
        studio.slots[sid] = slot
        studio.notify_track(slot)
        return JSONResponse(await run_in_threadpool(self.track_json, slot))

    async def track_get(self, request):
        slot = self.studio.slot(request.path_params["sid"])
        return JSONResponse(await run_in_threadpool(self.track_json, slot))

    async def track_options(self, request):
        studio = self.studio
        slot = studio.slot(request.path_params["sid"])
        data = await read_json(request)
        studio.jobs.check_idle(slot.id, "change the track")
        reverse = bool(data.get("reverse", slot.reverse))
        start = _point(data["start"], "start") if "start" in data else "keep"
        await run_in_threadpool(slot.load, reverse, start)
        studio.notify_track(slot)
        return JSONResponse(await run_in_threadpool(self.track_json, slot))

    # -- the curve editor
    async def curve_edit(self, request):
        slot = self.studio.slot(request.path_params["sid"])
        data = await read_json(request)
        self.studio.jobs.check_idle(slot.id, "edit the raceline")
        return JSONResponse(await run_in_threadpool(self._apply_edit, slot, data))

    def _apply_edit(self, slot: TrackSlot, data: dict):
        """One edit of the slot's curve, under its lock; returns the new curve's view."""
        op = data.get("op")
        with slot.lock:
            if op == "first":
                slot.curve = self._first_curve(slot, data)
            else:
                slot.curve = _edited_curve(slot.curve, op, data)
            return self.curve_json(slot)

    def _first_curve(self, slot: TrackSlot, data: dict) -> st.Curve:
        """The optimiser's first curve with the page's settings."""
        from jaxrace import optimize

        config = self.studio.job_config(data.get("settings"), "optimize")
        theta = optimize.initial_theta(slot.problem(config))
        return st.Curve(np.asarray(theta), slot.problem(config).spec, "first curve", config)


def _edited_curve(curve, op, data: dict) -> st.Curve:
    """``curve`` with a control point moved, inserted or removed at ``data["xy"]``."""
    from jaxrace import edit

    if curve is None:
        raise AppError("no raceline to edit yet: optimise first, or start from the "
                       "first curve")
    xy = _point(data.get("xy"), "xy")
    if xy is None:
        raise AppError(f"{op}: give the point xy = [x, y] in metres")
    if op == "move":
        index = data.get("index")
        if isinstance(index, bool) or not isinstance(index, int):
            raise AppError("move: give the control point's integer index")
        try:
            theta, spec = edit.move_control_point(curve.theta, curve.spec, index, xy), curve.spec
        except ValueError as err:
            raise AppError(str(err)) from None
    elif op in ("insert", "remove"):
        try:
            fn = edit.insert_control_point if op == "insert" else edit.remove_control_point
            theta, spec = fn(curve.theta, curve.spec, xy)
        except ValueError as err:
            raise AppError(str(err)) from None
    else:
        raise AppError(f"unknown edit {str(op)[:40]!r} (first, move, insert, remove)")
    config = _with_n_control(curve.config, spec.n_control)
    return st.Curve(np.asarray(theta, np.float64), spec, "edited", config)


async def _store_upload(form, sid: str, folder: Path) -> TrackSlot:
    """Save the uploaded files in ``folder``; the slot of one CSV, or of one map YAML with
    its one image (AppError for anything else)."""
    files = _files(form)
    if not files:
        raise AppError("no file in the upload: choose a centerline CSV, or a map YAML and "
                       "its PNG/PGM image")
    saved = {}
    for f in files:
        name = st.safe_name(f.filename, st.TRACK_SUFFIXES)
        if name in saved:
            raise AppError(f"{name}: uploaded twice")
        data = await f.read()
        st.inside(folder, name).write_bytes(data)
        saved[name] = st.inside(folder, name)
    kinds = {n: Path(n).suffix.lower() for n in saved}
    csvs = [n for n, k in kinds.items() if k == ".csv"]
    yamls = [n for n, k in kinds.items() if k in (".yaml", ".yml")]
    images = [n for n, k in kinds.items() if k in (".png", ".pgm")]
    if csvs and not yamls and not images and len(csvs) == 1:
        return TrackSlot(id=sid, kind="csv", label=f"{csvs[0]} (upload)", path=saved[csvs[0]])
    if len(yamls) == 1 and len(images) == 1 and not csvs:
        _point_yaml_at(saved[yamls[0]], images[0])
        return TrackSlot(id=sid, kind="map", label=f"{yamls[0]} (upload)", path=saved[yamls[0]])
    raise AppError(f"uploaded {', '.join(saved)}: expected one centerline CSV, or one map "
                   f"YAML with its one PNG/PGM image")


def _with_n_control(config, n: int):
    import dataclasses
    return dataclasses.replace(config, optimizer=dataclasses.replace(config.optimizer, n_control=int(n)))


def _point_yaml_at(yaml_path: Path, image_name: str) -> None:
    """Rewrite an uploaded map YAML so that ``image`` is the image uploaded with it (a plain
    name beside it): whatever path the file named is never opened."""
    import yaml

    from jaxrace.track import TrackError

    try:
        data = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as err:
        raise TrackError(f"{yaml_path.name}: cannot parse the map YAML ({err})") from None
    if not isinstance(data, dict):
        raise TrackError(f"{yaml_path.name}: not a map_server YAML (expected 'key: value' lines "
                         f"with image, resolution and origin)")
    data["image"] = image_name
    yaml_path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
