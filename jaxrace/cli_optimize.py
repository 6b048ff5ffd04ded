"""``jaxrace optimize TRACK``, and what the commands that write a run folder share: the
static phase with its progress line, the checked output folder and the stop message."""
from __future__ import annotations

import sys

from jaxrace.cli_args import (_add_config_args, _add_out_args, _add_track_source, _print_written,
                              config_from_args, load_track)
from jaxrace.run_callbacks import ProgressPrinter
from jaxrace.run_options import enable_compile_cache, preload_plotting, resolve_auto


def _static_phase(problem, out, resume: bool, prefix: str, stop=None, on_first_block=None):
    """Run ``optimize`` with a progress line and a checkpoint in ``out``; print its result.
    ``stop()`` true ends CMA-ES after the current block (its checkpoint is written);
    ``on_first_block()`` runs once, after the first block."""
    from jaxrace import optimize

    o = problem.config.optimizer
    printer = ProgressPrinter(problem, problem.cmap, o.generations, prefix=prefix)
    pending = [on_first_block] if on_first_block is not None else []

    def callback(progress):
        while pending:
            pending.pop()()
        return printer(progress) or bool(stop and stop())

    result = optimize.optimize(problem, callback=callback, checkpoint=out / "checkpoint.npz",
                               resume=resume)
    printer.close()
    if o.polish_steps > 0:   # the polished line's time: the IPOPT polish's start, or the result's
        polished = result.check.lap_time_opt if result.nlp is None else result.nlp.start_lap_time
        print(f"polish: {o.polish_steps} Adam steps, lap {result.cma_lap_time:.3f} s -> "
              f"{polished:.3f} s", file=sys.stderr)
    if result.nlp is not None:
        nlp = result.nlp
        print(f"IPOPT polish: {problem.spec.n_control} -> {nlp.spec.n_control} control points, "
              f"{sum(r['kept'] for r in nlp.rounds)} of {len(nlp.rounds)} rounds kept, lap (dense) "
              f"{nlp.start_lap_time:.3f} s -> {nlp.lap_time:.3f} s, {nlp.wall_time:.1f} s",
              file=sys.stderr)
    print(f"{prefix}: {result.generations} generations, {result.wall_time:.1f} s "
          f"(first block incl. compile {printer.first_block_s or 0.0:.1f} s)", file=sys.stderr)
    return result


def _open_run(args, kind: str, ident: dict):
    """The run's output folder, checked and locked before any work (``jaxrace.outputs``);
    on ``--resume`` the folder's run must be the same problem (``identity.json``)."""
    from jaxrace import checkpoint

    return checkpoint.open_run_dir(args.out, kind, ident, resume=args.resume,
                                   overwrite=args.overwrite,
                                   hint=" (use another --out, or --overwrite)")


def _stopped(stop, args) -> int:
    from jaxrace.outputs import STOP_EXIT_CODE, resume_command

    print(f"jaxrace: stopped by {stop.signal_name or 'request'}; the checkpoint is written; "
          f"resume with: {resume_command(sys.argv[1:] if args.argv is None else args.argv)}",
          file=sys.stderr)
    return STOP_EXIT_CODE


def cmd_optimize(args) -> int:
    """Optimise the static raceline of a track and write the result files."""
    from pathlib import Path

    from jaxrace import checkpoint
    from jaxrace.outputs import StopRequest

    config = config_from_args(args)
    enable_compile_cache(args)   # before the track: its signed distance is cached too
    track = load_track(args.path, args.reverse, args.start)
    config = resolve_auto(config, args, track)
    out = Path(args.out)
    with _open_run(args, "optimize", checkpoint.identity("optimize", track=track, config=config)) as run, \
            StopRequest() as stop:
        return _optimize_in(args, config, track, out, run, stop)


def _optimize_in(args, config, track, out, run, stop) -> int:
    from jaxrace import export
    from jaxrace.problem import RacelineProblem

    print(f"jaxrace optimize: {track.name}, {track.length:.1f} m, "
          f"{config.optimizer.n_control} control points, {config.optimizer.generations} generations "
          f"-> {out}", file=sys.stderr)
    problem = RacelineProblem.create(config, track)
    # pyplot's import starts once CMA-ES runs: the main thread then waits on XLA, whereas
    # beside the first curve (casadi, numpy) it slowed that by 0.3-0.45 s
    result = _static_phase(problem, out, run.resumed, "optimize", stop,
                           on_first_block=lambda: preload_plotting(args))
    run.record("checkpoint.npz")
    if stop.requested:
        return _stopped(stop, args)
    info = export.raceline_summary(result, track)
    info["wall_time_s"] = run.wall_time_s  # over every session of a resumed run
    paths = export.write_raceline(result, track, out, summary=info)
    if not args.no_plots:
        from jaxrace import plots
        paths += plots.save_raceline_figures(result, track, out)
    for path in paths:
        run.record(path.name)
    run.finish({k: info[k] for k in ("lap_time_s", "feasible")})
    status = "feasible" if info["feasible"] else "INFEASIBLE: " + "; ".join(info["violations"])
    print(f"lap time {info['lap_time_s']:.3f} s (initial {info['initial_lap_time_s']:.3f} s), "
          f"min clearance {info['min_clearance_m']:.3f} m, {status}; "
          f"{info['generations']} generations, {info['wall_time_s']:.1f} s")
    _print_written(out, [run.file(f) for f in run.files])
    for w in run.warnings:
        print(f"jaxrace: warning: {w}", file=sys.stderr)
    return 0


def add_optimize_commands(sub) -> None:
    """``jaxrace optimize TRACK``."""
    p = sub.add_parser("optimize", help="static time-optimal raceline of a track")
    _add_track_source(p)
    _add_config_args(p)
    _add_out_args(p, "out/optimize")
    p.set_defaults(func=cmd_optimize)
