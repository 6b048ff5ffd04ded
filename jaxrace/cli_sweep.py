"""``jaxrace sweep``: many tracks x friction scenarios x seeds in batched closed loops."""
from __future__ import annotations

import sys

from jaxrace.cli_args import _add_config_args, _add_out_args, _positive_int
from jaxrace.cli_optimize import _stopped
from jaxrace.run_options import enable_compile_cache
from jaxrace.track import DEFAULT_TRACK


def _sweep_spec(args):
    """The SweepSpec of ``jaxrace sweep``: the sweep file (``--sweep``; on ``--resume`` with
    neither tracks nor a file, OUT/sweep.toml), then the flags."""
    from pathlib import Path

    from jaxrace import sweep

    path = args.sweep
    if path is None and args.resume and not args.tracks and (Path(args.out) / "sweep.toml").is_file():
        path = Path(args.out) / "sweep.toml"
    data = sweep.read_sweep_file(path) if path is not None else None
    items = list(args.set)
    if args.generations is not None:
        items.append(f"optimizer.generations={args.generations}")
    if args.seed is not None:
        items.append(f"optimizer.seed={args.seed}")
    scenarios = [s for s in (args.scenarios or "").split(",") if s] or None
    return sweep.build_spec(data, tracks=args.tracks or None, scenarios=scenarios,
                            seeds=args.seeds, laps=args.laps, config_path=args.config,
                            set_items=items, grid_items=args.grid, n_control=args.n_control,
                            oracle=False if args.no_oracle else None,
                            oracle_margin=args.oracle_margin)


def cmd_sweep(args) -> int:
    """Many tracks x scenarios x seeds (x settings) in batched closed loops: laps.csv,
    summary.csv/.md, figures, each cell's raceline exports; resumable; local or on Ray."""
    from jaxrace import devices, sweep
    from jaxrace.outputs import StopRequest

    cpu_devices = devices.request_cpu_devices()   # before JAX runs anything: cells across cores
    spec = _sweep_spec(args)
    if spec.config.optimizer.dtype == "float64":
        import jax
        jax.config.update("jax_enable_x64", True)
    enable_compile_cache(args)   # before the tracks: their signed distances are cached too
    plans = sweep.plan_sweep(spec)   # tracks and scenarios are checked before the folder is
    cells = sum(len(p.cells) for p in plans)
    groups = ", ".join(f"{p.name} {len(p.groups)}" for p in plans)
    print(f"jaxrace sweep: {len(plans)} track(s) x {len(spec.scenarios)} scenario(s) x "
          f"{spec.seeds} seed(s) x {len(sweep.settings(spec))} setting(s) = {cells} cells, "
          f"{spec.n_laps} laps; compiled batches per track: {groups}; executor {args.executor}, "
          f"{cpu_devices} device(s) -> {args.out}", file=sys.stderr)
    with StopRequest() as stop:
        result = sweep.run_sweep(
            spec, args.out, resume=args.resume, overwrite=args.overwrite, executor=args.executor,
            ray_address=args.ray_address, plots=not args.no_plots, plans=plans, stop=stop,
            on_lap=lambda p: print(sweep.progress_line(p), file=sys.stderr, flush=True))
    for f in result.failures:
        print(f"jaxrace: warning: {f}", file=sys.stderr)
    if result.stopped:
        return _stopped(stop, args)
    if not result.complete:
        from jaxrace.outputs import resume_command
        print(f"jaxrace: sweep incomplete; resume with: "
              f"{resume_command(sys.argv[1:] if args.argv is None else args.argv)}", file=sys.stderr)
        return 1
    print((result.out / "summary.md").read_text(), end="")
    print(f"wrote laps.csv, summary.csv, summary.md{'' if args.no_plots else ', figures'} and "
          f"{cells} cell folder(s) to {result.out}")
    for w in result.warnings:
        print(f"jaxrace: warning: {w}", file=sys.stderr)
    return 0


def add_sweep_commands(sub) -> None:
    """``jaxrace sweep TRACK... --scenarios a,b --seeds N --laps N [--grid K=V1,V2] [--executor ray]``."""
    p = sub.add_parser("sweep", help="closed loop over many tracks x friction scenarios x seeds, "
                                     "batched per track (local or on Ray)")
    p.add_argument("tracks", nargs="*", metavar="TRACK",
                   help="centerline CSVs, map YAMLs or built-in names (default: the sweep file's, "
                        f"else {DEFAULT_TRACK})")
    p.add_argument("--sweep", default=None, metavar="FILE",
                   help="sweep TOML (tracks, scenarios, seeds, laps, [set], [grid]; see jaxrace.sweep.spec)")
    p.add_argument("--scenarios", default=None, help="comma-separated scenarios (default high)")
    p.add_argument("--seeds", type=_positive_int, default=None, help="seeds per cell (default 1)")
    p.add_argument("--laps", type=_positive_int, default=None, help="laps per cell (default adapt.laps)")
    p.add_argument("--grid", action="append", default=[], metavar="SECTION.KEY=V1,V2",
                   help="a settings axis, e.g. --grid adapt.e_th=0.08,0.1,0.12 (repeatable: product)")
    _add_config_args(p)
    p.add_argument("--no-oracle", action="store_true",
                   help="skip the minimum-time OCP per (track, scenario) and the gaps to it")
    # sweep.oracle.ORACLE_MARGINS, written out: importing the sweep package here would load jax
    # for every `jaxrace --help` (tests/test_sweep.py checks that the two agree)
    p.add_argument("--oracle-margin", choices=("planner", "plant"), default=None,
                   help="the OCP's wall margin: the planner's vehicle.margin (default) or the "
                        "plant's half width, where the car crashes (a strict lower bound)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local (default) or ray: one Ray task per track")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="join this Ray cluster (default: start a local Ray)")
    _add_out_args(p, "out/sweep")
    p.set_defaults(func=cmd_sweep)
