"""Routes of the page itself: ``GET /`` (static/index.html), ``GET /api/state`` (tracks,
jobs, defaults and the event number to follow from) and ``GET /api/events`` (server-sent
events after ``since``/``Last-Event-ID``)."""
from __future__ import annotations

import asyncio
from pathlib import Path

from starlette.responses import FileResponse, JSONResponse, StreamingResponse

STATIC = Path(__file__).resolve().parent / "static"


class PageRoutes:
    """The handlers of the page, its state and its event stream (on one Studio)."""

    def __init__(self, studio):
        self.studio = studio

    def state_json(self) -> dict:
        """Everything the page loads at start (and after a resync)."""
        from jaxrace.track import builtin_names

        studio = self.studio
        return {"seq": studio.bus.seq, "builtins": builtin_names(),
                "tracks": [s.to_json(geometry=False) for s in studio.slots.values()],
                "jobs": studio.jobs.list(), "defaults": studio.defaults(),
                "max_upload_mb": studio.max_upload / 2 ** 20,
                "workspace": str(studio.workspace.root)}

    async def index(self, request):
        return FileResponse(STATIC / "index.html", media_type="text/html",
                            headers={"Cache-Control": "no-cache"})

    async def state(self, request):
        return JSONResponse(self.state_json())

    async def events(self, request):
        last = request.headers.get("last-event-id") or request.query_params.get("since") or ""
        last = int(last) if last.isdigit() else self.studio.bus.seq
        return StreamingResponse(self._stream(last), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    async def _stream(self, last: int):
        """The events after ``last`` as server-sent events, polled every 0.1 s until the
        server closes (a comment line every 15 s keeps proxies from timing out)."""
        studio = self.studio
        seq, idle = last, 0
        yield "retry: 1000\n\n"
        while not studio.closing:
            batch = studio.bus.since(seq)
            if batch is None:  # the reader fell behind the buffer: the page reloads its state
                seq = studio.bus.seq
                yield f"id: {seq}\nevent: resync\ndata: {{}}\n\n"
                continue
            if batch:
                idle = 0
                seq = batch[-1][0]
                yield "".join(f"id: {s}\ndata: {t}\n\n" for s, t in batch)
                continue
            idle += 1
            if idle % 150 == 0:
                yield ": keep-alive\n\n"
            await asyncio.sleep(0.1)
