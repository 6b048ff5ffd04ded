"""The app's HTTP server: Starlette routes on uvicorn, server-sent events for live progress.

``create_app(workspace, config)`` builds the ASGI app (the tests drive it with Starlette's
TestClient, or run it under uvicorn in a thread); ``serve`` / ``main`` are ``jaxrace app``.

Routes (JSON in and out; every error is ``{"error": message}`` with a 4xx status):

  GET  /                               the page (static/index.html)
  GET  /static/...                     its script and style sheet
  GET  /api/state                      tracks, jobs, defaults and the event number to follow from
  GET  /api/events?since=N             server-sent events after N (``EventSource``)
  POST /api/tracks                     {"source": built-in name}: load a built-in track
  POST /api/tracks/upload              multipart: a centerline CSV, or a map YAML + PNG/PGM
  GET  /api/tracks/{id}                the track's geometry and the editor's curve
  POST /api/tracks/{id}/options        {"reverse": bool, "start": [x, y] | null}
  POST /api/tracks/{id}/curve          {"op": "first" | "move" | "insert" | "remove", ...}
  GET  /api/tracks/{id}/scenarios      built-in scenarios for the track
  GET  /api/tracks/{id}/scenarios/{n}  one of them, its patches resolved on the track
  POST /api/tracks/{id}/scenario       {"data": table}: validate a scenario from the page
  POST /api/tracks/{id}/scenario/upload  multipart: a scenario TOML/YAML
  POST /api/tracks/{id}/scenario/toml  {"data": table}: the scenario as a TOML download
  POST /api/jobs                       {"track", "kind": "optimize" | "adapt", "settings", ...}
  GET  /api/jobs/{id}                  everything of a job (reloads)
  POST /api/jobs/{id}/stop | /resume
  GET  /api/jobs/{id}/files/{name}     a file of the job's output folder (its manifest's list)

Safety: every POST must carry the header ``X-Jaxrace: 1`` (the page's ``fetch`` sends it;
a cross-site form cannot, so another web page cannot drive the app), the Host header must
be the one the server listens on (no DNS rebinding), uploads are capped at
``studio.MAX_UPLOAD_BYTES`` while they stream in, and no request value becomes a path
except through ``studio.safe_name`` inside a folder the server named.

Modules: the handlers live in ``routes_page``, ``routes_tracks``, ``routes_scenarios`` and
``routes_jobs`` (one class each, bound to the app's :class:`Studio` of ``state``); reading
requests is ``payloads``, the header guard ``guard``. Their names are importable from here.
"""
from __future__ import annotations

import asyncio  # noqa: F401  (importable from here, as before the split)
import contextlib
import re
import shutil  # noqa: F401
import sys
from pathlib import Path

import numpy as np  # noqa: F401
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile  # noqa: F401
from starlette.formparsers import MultiPartException, MultiPartParser  # noqa: F401
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request  # noqa: F401
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse  # noqa: F401
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from jaxrace.app import studio as st
# run_optimize / run_adapt are looked up here when a job starts (routes_jobs._runner)
from jaxrace.app.jobs import EventBus, Job, JobManager, auto_block, run_adapt, run_optimize  # noqa: F401
from jaxrace.app.studio import AppError, TrackSlot  # noqa: F401

# re-exported: the parts of the server
from jaxrace.app.guard import CSRF_HEADER, GuardMiddleware  # noqa: F401
from jaxrace.app.payloads import (MAX_JSON_BYTES, UploadTooLarge, _files, _flag,  # noqa: F401
                                  _number, _point, _scrub, read_form, read_json)
from jaxrace.app.routes_jobs import FILE, JobRoutes, _strict  # noqa: F401
from jaxrace.app.routes_page import STATIC, PageRoutes
from jaxrace.app.routes_scenarios import ScenarioRoutes
from jaxrace.app.routes_tracks import TrackRoutes, _point_yaml_at, _with_n_control  # noqa: F401
from jaxrace.app.state import PAGE_SETTINGS, Studio  # noqa: F401

ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


# ----------------------------------------------------------------------------- the app

def create_app(workspace="out/app", config=None, *, tracks=(), max_upload: int = st.MAX_UPLOAD_BYTES,
               allowed_hosts=None) -> Starlette:
    """The ASGI app (``app.state.studio`` holds its Studio).

    Args:
      workspace: folder of uploads and job outputs; config: base Config of every job (the
        page changes only ``PAGE_SETTINGS``); tracks: built-in names to load at start;
      max_upload: upload limit [bytes]; allowed_hosts: Host headers accepted (default:
        127.0.0.1, localhost and [::1]; the TestClient's is ``testserver``).
    """
    studio = Studio(workspace, config, max_upload)
    for name in tracks:
        studio.add_builtin(name)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        yield
        await run_in_threadpool(studio.close)

    hosts = list(allowed_hosts) if allowed_hosts else ["127.0.0.1", "localhost", "[::1]"]
    app = Starlette(routes=routes(studio), exception_handlers=exception_handlers(studio),
                    lifespan=lifespan,
                    middleware=[Middleware(TrustedHostMiddleware, allowed_hosts=hosts),
                                Middleware(GuardMiddleware)])
    app.state.studio = studio
    return app


def routes(studio: Studio) -> list:
    """Every route of the app, its handlers bound to ``studio``."""
    page, tracks, scenarios, jobs = (PageRoutes(studio), TrackRoutes(studio),
                                     ScenarioRoutes(studio), JobRoutes(studio))
    return [
        Route("/", page.index),
        Route("/api/state", page.state),
        Route("/api/events", page.events),
        Route("/api/tracks", tracks.load_track, methods=["POST"]),
        Route("/api/tracks/upload", tracks.upload_track, methods=["POST"]),
        Route("/api/tracks/{sid}", tracks.track_get),
        Route("/api/tracks/{sid}/options", tracks.track_options, methods=["POST"]),
        Route("/api/tracks/{sid}/curve", tracks.curve_edit, methods=["POST"]),
        Route("/api/tracks/{sid}/scenarios", scenarios.scenario_list),
        Route("/api/tracks/{sid}/scenarios/{name}", scenarios.scenario_builtin),
        Route("/api/tracks/{sid}/scenario", scenarios.scenario_check, methods=["POST"]),
        Route("/api/tracks/{sid}/scenario/upload", scenarios.scenario_upload, methods=["POST"]),
        Route("/api/tracks/{sid}/scenario/toml", scenarios.scenario_toml, methods=["POST"]),
        Route("/api/jobs", jobs.job_start, methods=["POST"]),
        Route("/api/jobs/{jid}", jobs.job_get),
        Route("/api/jobs/{jid}/stop", jobs.job_stop, methods=["POST"]),
        Route("/api/jobs/{jid}/resume", jobs.job_resume, methods=["POST"]),
        Route("/api/jobs/{jid}/files/{name}", jobs.job_file),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]


def exception_handlers(studio: Studio) -> dict:
    """AppError answers with its status; the user errors (``USER_ERRORS``) with a 400 whose
    message names no folder of the workspace."""
    async def app_error(request, exc: AppError):
        return JSONResponse({"error": str(exc)}, status_code=exc.status)

    async def user_error(request, exc: Exception):
        return JSONResponse({"error": _scrub(str(exc), studio.workspace.root)}, status_code=400)

    from jaxrace.user_errors import USER_ERRORS

    handlers = {AppError: app_error}
    handlers.update({t: user_error for t in USER_ERRORS})
    return handlers


# ----------------------------------------------------------------------------- serving

def bind(host: str, port: int):
    """A listening socket on (host, port); OSError with the reason if that is taken."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host.strip("[]"), int(port)))
    except OSError:
        sock.close()
        raise
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def make_server(app, sock=None, host="127.0.0.1", port=8765, log_level="warning"):
    """A uvicorn Server for ``app`` (run it with ``server.run(sockets=[sock])``)."""
    import uvicorn

    config = uvicorn.Config(app, host=host, port=port, log_level=log_level, lifespan="on",
                            timeout_graceful_shutdown=2, access_log=False)
    return uvicorn.Server(config)


def serve(app, host: str = "127.0.0.1", port: int = 8765, log_level: str = "warning") -> int:
    """Run ``app`` until Ctrl-C; returns an exit code (2 if the address cannot be used)."""
    try:
        sock = bind(host, port)
    except OSError as err:
        print(f"jaxrace: error: cannot listen on {host}:{port} ({err.strerror or err}); "
              f"use --port", file=sys.stderr)
        return 2
    server = make_server(app, sock, host, port, log_level)
    server.run(sockets=[sock])
    return 0


LOOPBACK = ("127.0.0.1", "localhost", "::1", "[::1]")


def main(args, config) -> int:
    """``jaxrace app``: load the track named on the command line, serve the page."""
    from jaxrace.run_options import enable_compile_cache, resolve_auto

    enable_compile_cache(args)
    host, port = args.host, int(args.port)
    hosts = None
    if host not in LOOPBACK:
        print(f"jaxrace app: warning: listening on {host}: anyone who can reach this machine "
              f"can use the app (upload files, start jobs)", file=sys.stderr)
        hosts = ["*"]
    app = create_app(args.out, config, allowed_hosts=hosts)
    studio = app.state.studio
    _load_command_line_track(studio, args)
    if getattr(args, "n_control", None) == "auto":  # --n-control auto: from the first track
        studio.config = resolve_auto(studio.config, args, next(iter(studio.slots.values())).track)
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    print(f"jaxrace app: http://{shown}:{port}/  (workspace {studio.workspace.root}; "
          f"Ctrl-C stops)", file=sys.stderr, flush=True)
    return serve(app, host, port)


def _load_command_line_track(studio: Studio, args) -> None:
    """The track ``jaxrace app`` names (a built-in or a file), with ``--reverse``/``--start``."""
    from jaxrace.track import builtin_names

    if args.path in builtin_names() and not args.reverse and args.start is None:
        studio.add_builtin(args.path)
        return
    from jaxrace.run_options import parse_start
    from jaxrace.track import TrackError

    if args.path in builtin_names():
        slot = studio.add_builtin(args.path)
        start = parse_start(args.start)
        if isinstance(start, int):
            start = tuple(slot.track.xy[start % slot.track.n_points])
        slot.load(args.reverse, start)
    else:
        path = Path(args.path)
        if not path.is_file():
            raise TrackError(f"{path}: no such file and not a built-in track "
                             f"(built-ins: {', '.join(builtin_names())})")
        start = parse_start(args.start)
        if isinstance(start, int):
            raise TrackError("jaxrace app: --start takes 'x,y' [m] (or set it on the page)")
        studio.add_file(path, args.reverse, start)
