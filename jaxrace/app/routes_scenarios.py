"""Routes of the friction scenarios of a track:

  GET  /api/tracks/{id}/scenarios        built-in scenarios for the track
  GET  /api/tracks/{id}/scenarios/{n}    one of them, its patches resolved on the track
  POST /api/tracks/{id}/scenario         {"data": table}: validate a scenario from the page
  POST /api/tracks/{id}/scenario/upload  multipart: a scenario TOML/YAML
  POST /api/tracks/{id}/scenario/toml    {"data": table}: the scenario as a TOML download
"""
from __future__ import annotations

import re

from starlette.concurrency import run_in_threadpool
from starlette.responses import JSONResponse, Response

from jaxrace.app import studio as st
from jaxrace.app.payloads import _files, read_form, read_json
from jaxrace.app.studio import AppError


class ScenarioRoutes:
    """The handlers of the scenario editor (on one Studio)."""

    def __init__(self, studio):
        self.studio = studio

    async def scenario_list(self, request):
        slot = self.studio.slot(request.path_params["sid"])
        return JSONResponse({"scenarios": st.scenario_choices(slot.track.name)})

    async def scenario_builtin(self, request):
        slot = self.studio.slot(request.path_params["sid"])
        data = st.builtin_scenario_data(request.path_params["name"], slot.track)
        return JSONResponse(await run_in_threadpool(st.scenario_json, data, slot.track,
                                                    f"scenario {data.get('name')}"))

    async def scenario_check(self, request):
        slot = self.studio.slot(request.path_params["sid"])
        data = (await read_json(request)).get("data")
        return JSONResponse(await run_in_threadpool(st.scenario_json, data, slot.track,
                                                    "scenario from the page"))

    async def scenario_upload(self, request):
        studio = self.studio
        slot = studio.slot(request.path_params["sid"])
        form = await read_form(request, studio.max_upload, max_files=1)
        try:
            files = _files(form)
            if len(files) != 1:
                raise AppError("upload one scenario file (.toml, .yaml or .yml)")
            name = st.safe_name(files[0].filename, st.SCENARIO_SUFFIXES)
            raw = await files[0].read()
        finally:
            await form.close()
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise AppError(f"{name}: not UTF-8 text") from None
        data = st.parse_scenario_text(text, name)
        return JSONResponse(await run_in_threadpool(st.scenario_json, data, slot.track, name))

    async def scenario_toml(self, request):
        from jaxrace.scenarios import parse_scenario

        slot = self.studio.slot(request.path_params["sid"])
        data = (await read_json(request)).get("data")
        await run_in_threadpool(st.checked_scenario, data, slot.track, "scenario from the page")
        scenario = parse_scenario(data, "scenario from the page")
        name = re.sub(r"[^A-Za-z0-9_-]", "_", scenario.name)[:60] or "scenario"
        return Response(st.scenario_toml(scenario), media_type="application/toml",
                        headers={"Content-Disposition": f'attachment; filename="{name}.toml"'})
