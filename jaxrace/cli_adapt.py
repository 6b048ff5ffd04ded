"""``jaxrace adapt TRACK --scenario S --laps N``: the closed loop on a friction scenario."""
from __future__ import annotations

import sys

import numpy as np

from jaxrace.cli_args import (_add_config_args, _add_out_args, _add_track_source,
                              _finite_nonnegative, _positive_int, _print_written,
                              config_from_args, load_track)
from jaxrace.cli_optimize import _open_run, _static_phase, _stopped
from jaxrace.run_callbacks import LapPrinter, LoopCheckpoint
from jaxrace.run_options import enable_compile_cache, preload_plotting, resolve_auto


def cmd_adapt(args) -> int:
    """Closed-loop adaptation on a friction scenario: per-lap table, raceline exports, figures."""
    from pathlib import Path

    from jaxrace import checkpoint, scenarios
    from jaxrace.outputs import StopRequest
    from jaxrace.problem import loop_config

    config = config_from_args(args)
    enable_compile_cache(args)   # before the track: its signed distance is cached too
    track = load_track(args.path, args.reverse, args.start)
    config = loop_config(resolve_auto(config, args, track))
    friction = scenarios.load_scenario(config.adapt.scenario, track)
    ident = checkpoint.identity("adapt", track=track, config=config,
                                friction_fingerprint=checkpoint.grid_fingerprint(friction))
    with _open_run(args, "adapt", ident) as run, StopRequest() as stop:
        return _adapt_in(args, config, track, friction, Path(args.out), run, stop, ident)


def _adapt_in(args, config, track, friction, out, run, stop, ident) -> int:
    from jaxrace import loop
    from jaxrace.problem import RacelineProblem

    laps = config.adapt.laps
    print(f"jaxrace adapt: {track.name}, scenario {config.adapt.scenario}, {laps} laps -> {out}",
          file=sys.stderr)
    problem = RacelineProblem.create(config, track)
    preload_plotting(args)
    ckpt = out / "adapt_checkpoint.npz"
    start = _adapt_start(problem, out, run, stop, ident, ckpt)
    if start is None:
        return _stopped(stop, args)
    state, done, static_T, static_hist = start
    problem = problem.with_lap_budget(static_T)
    saver = LoopCheckpoint(ckpt, ident, static_T, static_hist, done)
    state, new = loop.run(problem, state, friction, laps,
                          [LapPrinter(), saver, lambda state, lap: stop.requested])
    if stop.requested and int(state.lap) < laps:
        return _stopped(stop, args)
    result = loop.AdaptResult(done + new, state, problem, static_T, static_hist)
    _write_adapt(args, result, track, friction, out, run, ckpt, static_T)
    return 0


def _adapt_start(problem, out, run, stop, ident, ckpt):
    """The loop's first state: from the checkpoint on ``--resume``, else after the static
    phase. Returns (state, laps done, static lap time, static history), or None if stopped."""
    from jaxrace import checkpoint, loop

    if run.resumed and checkpoint.exists(ckpt):
        arrays, _ = checkpoint.load(ckpt, expect=ident)
        static_T, static_hist = float(arrays["static_lap_time"]), arrays["static_history"]
        template = loop.init_state(problem, problem.stds * 0 + np.zeros(problem.spec.size),
                                   _empty_cma(problem))
        state, done = loop.state_from_arrays(template, arrays)
        print(f"adapt: resumed after lap {len(done)}", file=sys.stderr)
        return state, done, static_T, static_hist
    static = _static_phase(problem, out, run.resumed, "adapt static", stop)
    if stop.requested:
        return None
    run.record("checkpoint.npz")
    static_T, static_hist = float(static.lap_time), np.asarray(static.history)
    print(f"adapt: static raceline {static_T:.3f} s after {static.generations} generations",
          file=sys.stderr)
    state = loop.init_state(problem, static.theta, static.cma_state,
                            generations=static.generations)
    return state, [], static_T, static_hist


def _write_adapt(args, result, track, friction, out, run, ckpt, static_T) -> None:
    """The run's files (raceline exports, laps.csv, the map, figures), then the lap table."""
    from jaxrace import export, loop

    final = loop.final_raceline(result)
    info = export.raceline_summary(final, track)
    info.update(loop.summary(result.laps, static_T, result.feedback_start))
    info["wall_time_s"] = run.wall_time_s
    info["evaluations"] = int(final.evaluations)
    paths = export.write_raceline(final, track, out, summary=info)
    paths += [export.write_laps_csv(result.laps, out / "laps.csv"),
              export.write_constraint_map(result.constraint_map, out)]
    if not args.no_plots:
        from jaxrace import plots
        paths += plots.save_raceline_figures(final, track, out)
        paths += plots.save_adapt_figures(result, track, out, friction=friction)
    for path in paths + [ckpt]:
        run.record(path.name)
    run.finish({"last_lap_executed_s": info["last_lap_executed_s"], "crashes": info["crashes"]})
    print(f"{'lap':>4} {'planned [s]':>12} {'executed [s]':>13} {'max e_hat [m]':>14} crash")
    for r in result.laps:
        print(f"{r.lap:4d} {r.planned_lap_time:12.3f} {r.executed_lap_time:13.3f} "
              f"{r.max_e_hat:14.3f} {'yes' if r.crashed else 'no'}")
    _print_written(out, [run.file(f) for f in run.files])
    for w in run.warnings:
        print(f"jaxrace: warning: {w}", file=sys.stderr)


def _empty_cma(problem):
    """A CMA-ES state of the problem's layout (the template a checkpoint is read into)."""
    from jaxrace import cmaes

    params = cmaes.default_params(problem.spec.size, problem.popsize)
    return cmaes.init(np.zeros(problem.spec.size), 1.0, params)


def add_adapt_commands(sub) -> None:
    """``jaxrace adapt TRACK --scenario S --laps N``."""
    p = sub.add_parser("adapt", help="closed-loop adaptation of the raceline on a friction scenario")
    _add_track_source(p)
    _add_config_args(p)
    p.add_argument("--scenario", default=None,
                   help="friction scenario: a name (low, medium, high, two_patches, ...) or a TOML/YAML file")
    p.add_argument("--laps", type=_positive_int, default=None, help="laps after the static phase")
    p.add_argument("--explore", type=_finite_nonnegative, default=None,
                   help="plan on M + EXPLORE * sqrt(V) (optimism where the map is unsure)")
    _add_out_args(p, "out/adapt")
    p.set_defaults(func=cmd_adapt)
