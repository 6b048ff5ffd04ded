"""Closed-loop lap simulator throughput: laps per second for batches of laps, MPC time per step.

Laps with a budget of 20 s (at most 400 controller steps at 20 Hz, 2000 RK4 plant
steps; the simulator stops at the lap's end, a batch when its last lap ends, so
``steps_driven`` records the controller steps the batch ran) on the built-in hairpin track, raceline planned at 60 % of the grip, MPC with the
default budget (2 iLQR iterations, horizon 20 x 0.05 s), float32 (the
library's default). Compile time is reported apart; times are the best of a
few runs after a warm-up (``block_until_ready``). Every batch runs whole on one device and,
where the process has several CPU devices (one per core, ``$JAXRACE_CPU_DEVICES``), split
across them by ``jaxrace.devices.per_device`` in the same process. Also: the JAX MPC step alone
(batched, per lap), CasADi IPOPT and SQP per closed-loop step (single lap),
the peak memory of the 256-lap batch (process peak RSS and XLA's buffer
estimate), and one whole closed-loop lap, ``jaxrace.loop.step_jit`` (drive + blame
and map update + warm CMA-ES + polish) at the defaults of ``jaxrace adapt`` (kidney,
scenario ``high``, from the static raceline), alone and as ``loop.batch_step`` over
4 states (compile apart, ahead of time). Results: ``benchmarks/results/bench_sim.json``.

On the dynamic plants every batch runs with the KS and the dynamic single-track ("dst") MPC
(``laps_per_s_vs_ks``: the dst row's throughput over the KS row's, same process).

Run: ``python benchmarks/bench_sim.py [--batches 1 16 64 256] [--repeats 2] [--skip-casadi]
[--skip-step] [--step-batch 4] [--out FILE]``; ``--quick`` is a smoke run (batch 1, one repeat, no
CasADi, a small config for the lap step) that writes ``bench_sim_quick.json`` instead.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import devices
from jaxrace import mpc as M
from jaxrace.config import load as load_config
from jaxrace.grid import Grid
from jaxrace.mpc_casadi import CasadiMPC
from jaxrace.plant import PlantParams
from jaxrace.problem import vehicle_params
from jaxrace.reference import reference_from_path
from jaxrace.scenarios import friction_field, parse_scenario
from jaxrace.sim import SimSettings, simulate_batch, simulate_host, start_state
from jaxrace.track import Track
from jaxrace.vehicle import VehicleParams

OUT = Path(__file__).resolve().parent / "results" / "bench_sim.json"
LAP_S = 20.0


DYNAMIC_GRIP = 0.4


def setup(track_name="hairpin", dtype=jnp.float32, grip=0.6):
    track = Track.builtin(track_name)
    ref = reference_from_path(track.xy, grip * 9.81, grip * 9.81, 20.0, n_samples=1000)
    ref = jax.tree.map(lambda a: jnp.asarray(a, dtype), ref)
    sdf = Grid(jnp.asarray(track.sdf, dtype), jnp.asarray(track.sdf_origin, dtype),
               jnp.asarray(track.sdf_resolution, dtype))
    fr = friction_field(parse_scenario({"mu": 1.0, "resolution": 0.25, "patch": [
        {"shape": "corner", "rank": 1, "radius": 1.5, "factor": 0.7}]}), track, dtype)
    return track, ref, sdf, fr


def batch_inputs(ref, fr, b, seed=0):
    x0 = start_state(ref)
    rng = np.random.default_rng(seed)
    off = np.zeros((b, 5))
    off[:, :2] = rng.normal(0.0, 0.03, (b, 2))
    rep = lambda t: jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), t)  # noqa: E731
    return rep(ref), rep(fr), x0[None] + jnp.asarray(off, x0.dtype)


def timed(fn, *args, repeats=2):
    """(compile+first run [s], best run wall [s], best run process CPU [s])."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return first, min(walls), min(cpus)


def bench_batches(ref, sdf, fr, batches, repeats, gn_iters=2, plant="kinematic", mpc_model="ks"):
    """Laps/s of ``simulate_batch`` per batch size; ``plant``: "kinematic" or a dynamic ST plant
    (f1tenth_gym's PlantParams; its 1-step input delay on, observation noise off);
    ``mpc_model``: the MPC's prediction model ("dst": dynamic plants only)."""
    dynamic = plant != "kinematic"
    # the MPC as ``[sim]`` configures it for this plant (for the ST plants: the tyres' steady slip)
    car = vehicle_params(load_config(None, {"sim": {"plant": plant, "mpc_model": mpc_model}}))
    cfg = SimSettings(n_steps=int(LAP_S / 0.05), mpc=M.MPCConfig(gn_iters=gn_iters, model=mpc_model),
                      plant=plant, delay=1 if dynamic else 0)
    rows = []
    for b in batches:
        refs, frs, x0s = batch_inputs(ref, fr, b)
        fn = lambda r, f, x: simulate_batch(r, f, sdf, x, vehicle=car, config=cfg,  # noqa: E731
                                            plant_params=PlantParams())
        first, wall, cpu = timed(fn, refs, frs, x0s, repeats=repeats)
        out = fn(refs, frs, x0s)
        split, mesh = None, devices.batch_mesh(b)
        if mesh is not None:                       # the same batch, one partition per CPU device
            split_fn = devices.per_device(fn, batch_argnums=(0, 1, 2))
            s_first, s_wall, s_cpu = timed(split_fn, refs, frs, x0s, repeats=repeats)
            s_out = split_fn(refs, frs, x0s)
            split = dict(devices=mesh.devices.size, laps_per_s=b / s_wall,
                         run_wall_s=s_wall, run_cpu_s=s_cpu, compile_and_first_s=s_first,
                         speedup_vs_one_device=wall / s_wall,
                         crashed=int(np.sum(np.asarray(s_out.crashed))),
                         max_state_difference=float(np.max(np.abs(
                             np.asarray(s_out.states) - np.asarray(out.states)))))
        steps = int(np.max(np.sum(np.asarray(out.valid), axis=1)))
        row = dict(batch=b, plant=plant, mpc_model=mpc_model, gn_iters=gn_iters,
                   compile_and_first_s=first, run_wall_s=wall,
                   plant_steps_per_s=steps * cfg.substeps * b / wall,
                   run_cpu_s=cpu, laps_per_s=b / wall, compile_s_est=max(first - wall, 0.0),
                   laps_completed=int(np.sum(np.asarray(out.lap_completed))),
                   steps_driven=int(np.max(np.sum(np.asarray(out.valid), axis=1))),
                   crashed=int(np.sum(np.asarray(out.crashed))), per_device=split)
        if b == max(batches):
            ma = jax.jit(fn).lower(refs, frs, x0s).compile().memory_analysis()
            if ma is not None:
                row["xla_temp_bytes"] = int(ma.temp_size_in_bytes)
                row["xla_output_bytes"] = int(ma.output_size_in_bytes)
            row["result_bytes"] = int(sum(np.asarray(a).nbytes for a in out))
        rows.append(row)
        print(f"{plant:10s} {mpc_model:3s} batch {b:4d} gn={gn_iters}: {row['laps_per_s']:7.2f} laps/s (20 s budget), "
              f"{row['plant_steps_per_s']:8.0f} plant steps/s, {row['crashed']} crashed, run "
              f"{wall:6.2f} s wall / {cpu:6.2f} s CPU, compile+first {first:5.1f} s")
        if split:
            print(f"{'':10s}   per device x{split['devices']}: {split['laps_per_s']:7.2f} laps/s "
                  f"(x{split['speedup_vs_one_device']:.2f}), {split['crashed']} crashed, run "
                  f"{split['run_wall_s']:6.2f} s wall / {split['run_cpu_s']:6.2f} s CPU")
    return rows


def bench_mpc_step(ref, batches, repeats):
    """The JAX MPC step alone, vmapped over B laps: time per step and per lap-step."""
    cfg = M.MPCConfig()
    vp, w = VehicleParams(), M.MPCWeights()
    rows = []
    for b in batches:
        x0 = start_state(ref)
        xs = x0[None] + jnp.asarray(np.random.default_rng(1).normal(0, 0.02, (b, 5)), x0.dtype)
        st = M.init_state(x0, ref, 0.0, vp, cfg)
        sts = jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), st)
        fn = jax.jit(jax.vmap(lambda s, x: M.mpc_step(s, x, ref, 1.0, w, vp, cfg)[0]))
        first, wall, cpu = timed(fn, sts, xs, repeats=max(repeats, 5))
        rows.append(dict(batch=b, step_wall_ms=1e3 * wall, per_lap_step_us=1e6 * wall / b,
                         compile_and_first_s=first))
        print(f"JAX MPC step, batch {b:4d}: {1e3 * wall:7.3f} ms per step, {1e6 * wall / b:7.1f} us per lap")
    return rows


def bench_casadi(ref, sdf, fr, n_steps=60):
    rows = []
    for method in ("ipopt", "sqp"):
        mpc = CasadiMPC(method=method, tol=1e-6)
        times = []

        def policy(x, r, t, up):
            t0 = time.perf_counter()
            u = mpc(x, r, t, up)
            times.append(time.perf_counter() - t0)
            return u
        simulate_host(policy, ref, fr, sdf, start_state(ref), config=SimSettings(n_steps=n_steps))
        t = np.asarray(times[1:]) * 1e3                 # the first solve builds the warm start
        rows.append(dict(method=method, steps=len(t), median_ms=float(np.median(t)),
                         p95_ms=float(np.percentile(t, 95)), max_ms=float(t.max())))
        print(f"CasADi {method:5s}: {np.median(t):6.2f} ms median per step, p95 {np.percentile(t, 95):6.2f}, "
              f"max {t.max():6.2f} ms")
    return rows


#: ``--quick``: a small layout and budget for the lap-step rows (a smoke run, not a figure).
QUICK_STEP = {"optimizer": {"n_control": 16, "n_samples": 500, "generations": 20,
                            "polish_steps": 0},
              "adapt": {"generations_per_lap": 5, "polish_steps": 50}}


def aot(fn, *args, repeats=2):
    """(lower + compile [s], first run [s], best run wall [s], best run process CPU [s], output)
    of a jitted ``fn``, compiled ahead of time so the compile time is measured on its own."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return t_compile, first, min(walls), min(cpus), out


def bench_step(repeats, batch=4, overrides=None):
    """One closed-loop lap, ``loop.step_jit`` and ``loop.batch_step`` over ``batch`` states.

    The config is ``jaxrace adapt``'s default (``overrides`` applied), on kidney and the
    default scenario; the state is the one after the static phase (``optimize.optimize``,
    timed too), so the timed lap is lap 1 driven on the static raceline, at its own pace:
    ``adapt.sighting_pace`` is set to 1 here (a sighting lap is 1 / sqrt(pace) times longer in
    simulated time, 1.83x at the default 0.3, and would time that instead of a racing lap).
    The batch members differ in their CMA-ES seed; all drive the same friction field.
    """
    from jaxrace import loop, optimize
    from jaxrace.config import load
    from jaxrace.problem import RacelineProblem, loop_config
    from jaxrace.scenarios import load_scenario
    from jaxrace.track import DEFAULT_TRACK

    overrides = dict(overrides or {})
    overrides["adapt"] = {**overrides.get("adapt", {}), "sighting_pace": 1.0}
    config = loop_config(load(None, overrides))
    track = Track.builtin(DEFAULT_TRACK)
    friction = load_scenario(config.adapt.scenario, track)
    problem = RacelineProblem.create(config, track)
    t0 = time.perf_counter()
    static = optimize.optimize(problem)
    t_static = time.perf_counter() - t0
    state = loop.init_state(problem, static.theta, static.cma_state, generations=static.generations)
    problem = problem.with_lap_budget(static.lap_time)
    o, a = config.optimizer, config.adapt
    info = dict(track=track.name, scenario=config.adapt.scenario, limits=config.vehicle.limits,
                n_control=o.n_control, n_samples=o.n_samples, popsize=problem.popsize,
                generations_per_lap=a.generations_per_lap, polish_steps_per_lap=a.polish_steps,
                sim_steps=problem.sim_steps, static_generations=static.generations,
                static_lap_time_s=static.lap_time, static_wall_s=t_static,
                overrides=overrides or {})
    print(f"lap step: {track.name}, scenario {info['scenario']}, n = {o.n_control}, "
          f"S = {o.n_samples}, lambda = {problem.popsize}, {a.generations_per_lap} generations + "
          f"{a.polish_steps} polish steps per lap, {problem.sim_steps} sim steps budget; static "
          f"phase {static.lap_time:.3f} s in {t_static:.1f} s")

    t_comp, first, wall, cpu, (_, rec) = aot(loop.step_jit, problem, state, friction,
                                             repeats=repeats)
    lap = loop.to_host(rec)
    single = dict(batch=1, compile_s=t_comp, first_run_s=first, run_wall_s=wall, run_cpu_s=cpu,
                  laps_per_s=1.0 / wall, lap=lap.lap, planned_lap_time_s=lap.planned_lap_time,
                  executed_lap_time_s=lap.executed_lap_time, crashed=lap.crashed,
                  warm_generations=int(lap.generations - static.generations))
    print(f"loop.step_jit: {wall:6.2f} s per lap wall / {cpu:6.2f} s CPU, compile "
          f"{t_comp:5.1f} s (lap {lap.lap}: executed {lap.executed_lap_time:.3f} s)")

    states = jax.tree.map(lambda x: jnp.stack([x] * batch), state)
    states = states._replace(seed=state.seed + jnp.arange(batch, dtype=state.seed.dtype))
    frictions = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * batch), friction)
    t_comp_b, first_b, wall_b, cpu_b, (_, recs) = aot(loop.batch_step, problem, states,
                                                      frictions, repeats=repeats)
    executed = [loop.to_host(loop.unbatch(recs, i)).executed_lap_time for i in range(batch)]
    batched = dict(batch=batch, compile_s=t_comp_b, first_run_s=first_b, run_wall_s=wall_b,
                   run_cpu_s=cpu_b, laps_per_s=batch / wall_b,
                   speedup_vs_step_jit=batch * wall / wall_b, executed_lap_times_s=executed)
    print(f"loop.batch_step x{batch}: {wall_b:6.2f} s per call wall / {cpu_b:6.2f} s CPU "
          f"({batch / wall_b:.3f} laps/s, x{batch * wall / wall_b:.2f} vs {batch} step_jit "
          f"calls), compile {t_comp_b:5.1f} s")
    return dict(info, step_jit=single, batch_step=batched)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--plants", nargs="+", default=["kinematic", "st", "st_pacejka"],
                    help="plants of the batch rows (the MPC is kinematic for all)")
    ap.add_argument("--skip-casadi", action="store_true")
    ap.add_argument("--skip-step", action="store_true", help="no closed-loop lap-step rows")
    ap.add_argument("--step-batch", type=int, default=4, help="states of the loop.batch_step row")
    ap.add_argument("--out", default=None, help="result file (default results/bench_sim.json)")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: batch 1, one repeat, no CasADi, small lap-step config; "
                         "writes bench_sim_quick.json")
    args = ap.parse_args()
    if args.quick:
        args.batches, args.repeats, args.skip_casadi = [1], 1, True
    out_path = OUT.with_name("bench_sim_quick.json") if args.quick else OUT
    if args.out:
        out_path = Path(args.out)
    n_devices = devices.request_cpu_devices()   # before any JAX work ($JAXRACE_CPU_DEVICES)
    track, ref, sdf, fr = setup()
    print(f"jax {jax.__version__} on {n_devices} {jax.devices()[0].platform} device(s) "
          f"({os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}); track {track.name}, lap budget {LAP_S} s, "
          f"planned lap {float(ref.T):.2f} s")
    res = dict(device=str(jax.devices()[0]), devices=n_devices, platform=platform.platform(),
               cpus=os.cpu_count(),
               load_avg_start=os.getloadavg(), jax=jax.__version__, dtype="float32",
               lap_seconds=LAP_S, controller_hz=20, plant_dt=0.01, horizon=20, track=track.name,
               quick=bool(args.quick))
    res["batches"] = bench_batches(ref, sdf, fr, args.batches, args.repeats)
    # the dynamic plants on a reference at 40 % of the grip: at 60 % the kinematic MPC
    # loses the ST car in the hairpin within 2 s (every lap crashes), which times nothing
    _, ref_dyn, _, _ = setup(grip=DYNAMIC_GRIP)
    res["dynamic_reference_grip"] = DYNAMIC_GRIP
    res["batches_dynamic"] = [row for plant in args.plants if plant != "kinematic"
                              for model in ("ks", "dst")
                              for row in bench_batches(ref_dyn, sdf, fr, args.batches, args.repeats,
                                                       plant=plant, mpc_model=model)]
    if 64 in args.batches:
        res["batch64_one_iteration"] = bench_batches(ref, sdf, fr, [64], args.repeats, gn_iters=1)
    res["mpc_step"] = bench_mpc_step(ref, [1] if args.quick else [1, 64], args.repeats)
    if not args.skip_casadi:
        res["casadi"] = bench_casadi(ref, sdf, fr)
    res["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    if not args.skip_step:   # after the peak RSS figure: that one is the simulator batches'
        res["loop_step"] = bench_step(args.repeats, args.step_batch,
                                      QUICK_STEP if args.quick else None)
        res["loop_step"]["peak_rss_bytes_after"] = \
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    res["load_avg_end"] = os.getloadavg()
    for rows in (res["batches"], res["batches_dynamic"]):
        for row in rows:
            first = next(r for r in rows if (r["plant"], r["mpc_model"]) == (row["plant"], row["mpc_model"]))
            row["speedup_vs_batch1"] = row["laps_per_s"] / first["laps_per_s"]
            if row["mpc_model"] == "dst":   # against the KS MPC on the same plant and batch
                ks = next(r for r in rows if (r["plant"], r["batch"], r["mpc_model"]) ==
                          (row["plant"], row["batch"], "ks"))
                row["laps_per_s_vs_ks"] = row["laps_per_s"] / ks["laps_per_s"]
                row["compile_and_first_vs_ks"] = row["compile_and_first_s"] / ks["compile_and_first_s"]
    print(f"peak RSS {res['peak_rss_bytes'] / 2**30:.2f} GiB (whole process, incl. the largest batch)")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(res, indent=2))
    print(f"saved {out_path}")


if __name__ == "__main__":
    main()
