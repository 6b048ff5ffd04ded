"""``jaxrace app [TRACK]`` (alias ``jaxrace gui``): the raceline studio in the browser, and
the matplotlib editor's command (``add_gui_commands``; ``--screenshot`` reaches it)."""
from __future__ import annotations

import argparse

from jaxrace.cli_args import _add_config_args, _add_track_source, config_from_args, load_track


def add_gui_commands(sub) -> None:
    """``jaxrace gui TRACK`` (the command itself is ``jaxrace.gui.cmd_gui``)."""
    def run(args) -> int:
        from jaxrace.gui import cmd_gui  # matplotlib/JAX only when the command runs
        return cmd_gui(args, config_from_args(args), load_track(args.path, args.reverse, args.start))

    p = sub.add_parser("gui", help="interactive raceline editor and optimiser (matplotlib window)")
    _add_track_source(p)
    _add_config_args(p)
    p.add_argument("--out", default="out/gui", help="folder the Save button writes to (default out/gui)")
    p.add_argument("--optimize", action="store_true", help="run the optimiser once before showing")
    p.add_argument("--screenshot", default=None, metavar="PNG",
                   help="headless: draw the window, save it to PNG and exit")
    p.set_defaults(func=run)


def cmd_app(args) -> int:
    """``jaxrace app [TRACK]`` (and ``jaxrace gui``): the raceline studio in the browser
    (``jaxrace.app``). ``--screenshot PNG`` still saves the matplotlib editor's picture."""
    if getattr(args, "screenshot", None):
        from jaxrace.gui import cmd_gui
        return cmd_gui(args, config_from_args(args), load_track(args.path, args.reverse, args.start))
    from jaxrace.app.server import main as app_main  # Starlette/uvicorn only when it runs
    return app_main(args, config_from_args(args))


def add_app_commands(sub) -> None:
    """``jaxrace app TRACK [--port 8765] [--host 127.0.0.1]``; ``jaxrace gui`` is an alias."""
    p = sub.add_parser("app", aliases=["gui"],
                       help="raceline studio in the browser: optimise, edit, friction, closed loop")
    _add_track_source(p)
    _add_config_args(p)
    p.add_argument("--port", type=int, default=8765, help="port to listen on (default 8765)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--out", default="out/app",
                   help="workspace: uploads and one output folder per job (default out/app)")
    p.add_argument("--screenshot", default=None, help=argparse.SUPPRESS)  # the old matplotlib GUI
    p.add_argument("--optimize", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_app)
