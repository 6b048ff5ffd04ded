"""``jaxrace app``: the raceline studio in the browser.

A local web server (Starlette on uvicorn) and one page of plain HTML, CSS and JavaScript
that ship in this package (``static/``; no CDN, no build step, nothing fetched at run time).
The page loads a track (a built-in name, an uploaded map YAML + PNG/PGM or centerline CSV),
runs the optimiser and the closed loop as background jobs and watches them live through
server-sent events, edits the raceline's control points, draws friction patches and offers
every file a run writes for download.

Modules:
  ``studio``: the workspace (uploads, job folders), loaded tracks, the editor's curve;
    ``scenario_io``: friction scenarios from the page; plain data in, JSON-ready dicts out.
  ``jobs``: the event bus and the job manager (a thread per job, one job per track);
    ``runners``: ``run_optimize`` (``optimize.optimize`` with a publishing callback) and
    ``run_adapt`` (``loop.adapt`` with a lap publisher), writing the same output folder as
    ``jaxrace optimize`` / ``jaxrace adapt``; ``publishers``: what they send to the page.
  ``server``: the route table (``create_app``) and ``serve`` (``jaxrace app``); the handlers
    are ``routes_page``, ``routes_tracks``, ``routes_scenarios``, ``routes_jobs`` (one class
    each, bound to the ``state.Studio``); ``payloads`` reads requests, ``guard`` is the
    middleware that refuses state changes without the page's header and sets the CSP.

Nothing from a request is executed or evaluated: numbers and names are validated, files
are parsed by the same readers as the CLI (``Track.from_csv`` / ``Track.from_map``,
``scenarios.parse_scenario``), uploaded names are reduced to a plain file name inside a
folder the server names.
"""
from __future__ import annotations

__all__ = ["create_app", "serve"]


def create_app(*args, **kwargs):
    """``jaxrace.app.server.create_app`` (imported lazily: Starlette loads only when used)."""
    from jaxrace.app.server import create_app as _create
    return _create(*args, **kwargs)


def serve(*args, **kwargs):
    """``jaxrace.app.server.serve``."""
    from jaxrace.app.server import serve as _serve
    return _serve(*args, **kwargs)
