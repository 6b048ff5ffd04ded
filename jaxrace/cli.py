"""Command line: ``jaxrace <command> ...``.

Each command group registers itself with ``add_<group>_commands(subparsers)`` and sets
``func`` (args -> exit code) on its parsers; add new groups to ``COMMAND_GROUPS``. Errors
of the types in ``USER_ERRORS`` are printed as one line ``jaxrace: error: ...`` and exit
with code 2 (no traceback); append further error types there.

The groups live in their own modules: ``cli_track`` (track info|plot), ``cli_optimize``
(optimize, and the run-folder helpers), ``cli_adapt`` (adapt), ``cli_export`` (export,
evaluate), ``cli_app`` (app, gui) and ``cli_sweep`` (sweep); ``cli_args`` holds the
arguments they share. Every name they define is importable from here too.
"""
from __future__ import annotations

import argparse
import json  # noqa: F401  (importable from here, as before the split)
import sys
import time  # noqa: F401

import numpy as np  # noqa: F401

from jaxrace.checkpoint import CheckpointError  # noqa: F401
from jaxrace.config import ConfigError  # noqa: F401
from jaxrace.io import FileFormatError  # noqa: F401
from jaxrace.outputs import OutputError  # noqa: F401
from jaxrace.track import DEFAULT_TRACK, Track, TrackError, builtin_names  # noqa: F401
from jaxrace.user_errors import USER_ERRORS

try:  # re-exported as before (jaxrace.user_errors appends it to USER_ERRORS)
    from jaxrace.scenarios import ScenarioError  # noqa: F401
except ImportError:  # pragma: no cover
    pass

# re-exported: the command groups and the helpers they share
from jaxrace.cli_adapt import _adapt_in, _empty_cma, add_adapt_commands, cmd_adapt  # noqa: F401
from jaxrace.cli_app import add_app_commands, add_gui_commands, cmd_app  # noqa: F401
from jaxrace.cli_args import (FLAG_KEYS, _STRICT, _add_config_args, _add_out_args,  # noqa: F401
                              _add_track_source, _finite_nonnegative, _n_control, _positive_int,
                              _print_written, config_from_args, load_track)
from jaxrace.cli_optimize import (_open_run, _optimize_in, _static_phase, _stopped,  # noqa: F401
                                  add_optimize_commands, cmd_optimize)
from jaxrace.cli_sweep import _sweep_spec, add_sweep_commands, cmd_sweep  # noqa: F401
from jaxrace.cli_track import add_track_commands, cmd_track_info, cmd_track_plot  # noqa: F401
from jaxrace.run_callbacks import LapPrinter, LoopCheckpoint, ProgressPrinter  # noqa: F401
from jaxrace.run_options import enable_compile_cache, parse_start  # noqa: F401
from jaxrace.run_options import resolve_auto as _resolve_auto  # noqa: F401


def add_export_commands(sub) -> None:
    """``jaxrace export`` and ``jaxrace evaluate`` (``jaxrace.cli_export``)."""
    from jaxrace.cli_export import add_commands
    add_commands(sub)


COMMAND_GROUPS = [add_track_commands, add_optimize_commands, add_adapt_commands,
                  add_export_commands, add_app_commands, add_sweep_commands]


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxrace`` argument parser with every registered command group."""
    parser = argparse.ArgumentParser(prog="jaxrace", description="Closed-loop raceline optimisation for F1TENTH cars.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in COMMAND_GROUPS:
        add(sub)
    return parser


def main(argv=None) -> int:
    """Entry point: parse ``argv`` (default ``sys.argv[1:]``), run, return the exit code."""
    import warnings

    args = build_parser().parse_args(argv)
    args.argv = None if argv is None else list(argv)
    _STRICT[0] = bool(getattr(args, "strict", False))
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning  # one line, no source excerpt
        try:
            return int(args.func(args) or 0)
        except tuple(USER_ERRORS) as exc:
            print(f"jaxrace: error: {exc}", file=sys.stderr)
            return 2


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"jaxrace: warning: {message}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
