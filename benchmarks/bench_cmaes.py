"""Optimiser overhead per generation: jaxrace.cmaes against pycma and the PyPI `cmaes` package.

Trivial objective (sphere), so the time is the optimiser's own: sampling, ranking, the
update and the eigen-decomposition. All three run in this process on the same machine,
in float64. Stopping rules are off so every run does the same number of generations.

    python benchmarks/bench_cmaes.py [--quick]

Prints the figures and writes benchmarks/results/bench_cmaes.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

# One BLAS thread for everybody (numpy/pycma/cmaes and the LAPACK eigh behind JAX): on
# this shared 2-core machine threaded OpenBLAS is up to 50x slower on small matrices.
# Set before numpy loads; export OPENBLAS_NUM_THREADS yourself to override.
BLAS_THREADS = os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # a script, not the library: float64 optimiser state

import cma  # noqa: E402
import cmaes as cmaes_pkg  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxrace import cmaes as C  # noqa: E402

OFF = dict(tolfun=None, tolx=None, tolstagnation=None, noeffectcoord=None, tolxup=None,
           tolconditioncov=None)


def sphere(x):
    return jnp.sum(x ** 2, axis=1)


def interleaved(contenders, rounds):
    """Min wall time per contender over `rounds`, the contenders alternating in each round.

    The machine is shared with other jobs: alternating keeps the load comparable for all
    contenders, and the minimum is the closest to the unloaded cost.
    """
    best = {k: np.inf for k in contenders}
    for _ in range(rounds):
        for k, fn in contenders.items():
            t = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t)
    return best


def jaxrace_run(n, lam, gens, block, **overrides):
    x0 = np.ones(n)
    return lambda: C.run(sphere, x0, 0.3, popsize=lam, generations=gens, block=block, stop=OFF,
                         params_overrides=overrides or None)


def lazy_update_rows(reps: int, quick: bool) -> list:
    """The update at the dimensions of long tracks (175 and 300 control points: n = 700,
    1200) with the tutorial's lazy eigen-decomposition against one every generation
    (``eigen_gap = 0``), and pycma (which has the same lazy rule) in the same process."""
    rows = []
    for n in ((700,) if quick else (700, 1200)):
        lam, g, g_ref = 64, 20, 10
        gap = float(C.default_params(n, lam).eigen_gap)
        compile_time(jaxrace_run(n, lam, g, g))
        compile_time(jaxrace_run(n, lam, g, g, eigen_gap=0.0))
        best = interleaved(dict(lazy=jaxrace_run(n, lam, g, g),
                                every=jaxrace_run(n, lam, g, g, eigen_gap=0.0),
                                pycma=pycma_loop(n, lam, g_ref)), reps)
        row = dict(n=n, popsize=lam, eigen_gap_evaluations=gap,
                   decompose_every_generations=int(gap // lam) + 1,
                   lazy_ms_per_gen=best["lazy"] / g * 1e3, every_ms_per_gen=best["every"] / g * 1e3,
                   pycma_ms_per_gen=best["pycma"] / g_ref * 1e3)
        rows.append(row)
        print(f"n={n:5d} lambda={lam} | lazy update (eigh every {row['decompose_every_generations']} "
              f"generations) {row['lazy_ms_per_gen']:7.1f} ms/gen | eigh every generation "
              f"{row['every_ms_per_gen']:7.1f} ms/gen | pycma {row['pycma_ms_per_gen']:7.1f} ms/gen",
              flush=True)
    return rows


def jaxrace_ask_tell(n, lam, gens):
    """Host loop of jitted ask -> objective -> tell (dispatch overhead included)."""
    p = C.default_params(n, lam)
    f = jax.jit(sphere)
    key = jax.random.PRNGKey(0)

    def loop():
        st = C.init(np.ones(n), 0.3, p)
        for i in range(gens):
            x = C.ask(jax.random.fold_in(key, i), st, p)
            st = C.tell(st, p, x, f(x))
        jax.block_until_ready(st)
    return loop


def pycma_loop(n, lam, gens):
    def loop():
        es = cma.CMAEvolutionStrategy(np.ones(n), 0.3, {"popsize": lam, "verbose": -9, "seed": 1})
        for _ in range(gens):
            X = es.ask()
            es.tell(X, list(np.sum(np.asarray(X) ** 2, axis=1)))
    return loop


def cmaes_pkg_loop(n, lam, gens):
    def loop():
        o = cmaes_pkg.CMA(mean=np.ones(n), sigma=0.3, population_size=lam, seed=1)
        for _ in range(gens):
            X = np.array([o.ask() for _ in range(lam)])
            o.tell(list(zip(X, np.sum(X ** 2, axis=1))))
    return loop


def jaxrace_batch(n, lam, members, gens, block):
    x0 = np.ones((members, n))
    kw = dict(popsize=lam, block=block, stop=OFF, seeds=np.arange(members))
    return lambda: C.run_batch(sphere, x0, 0.3, generations=gens, **kw)


#: Timed runs of each raceline variant (the least is reported; the VM's speed drifts by up to
#: 20 % between back-to-back runs).
REPEATS = 3


def raceline_generations(generations: int = 1000, popsize: int = 64, n_samples: int = 1000):
    """The static optimiser's own loop on the demo track: ``generations`` CMA-ES generations
    of the raceline objective (kidney, 24 control points: dimension 96) at ``popsize`` x
    ``n_samples`` in one compiled ``run_generations`` scan, after a compile run; and the
    objective alone (``generations`` populations through ``problem.cost_fn()``) and the
    CMA-ES update alone (the sphere in its place), so the split is measured; each the least
    of ``REPEATS`` runs."""
    from jaxrace.config import load
    from jaxrace.optimize import initial_theta
    from jaxrace.problem import RacelineProblem
    from jaxrace.track import Track

    config = load(None, {"optimizer": {"popsize": popsize, "n_samples": n_samples}})
    problem = RacelineProblem.create(config, Track.load("kidney"))
    theta0 = np.asarray(initial_theta(problem), float)
    n = theta0.size
    params = C.default_params(n, popsize)
    stop = C.default_stop(n, popsize, 1.0, max_generations=None, max_evaluations=None)
    state0 = C.init(theta0, config.optimizer.sigma0, params, stds=np.asarray(problem.stds))
    args = problem.objective_args()
    key = jax.random.PRNGKey(0)

    # the track's arrays are arguments of the compiled program, as in ``cmaes.run`` (as
    # compile-time constants XLA:CPU runs some layouts faster than any real run sees)
    def scan(objective, objective_args):
        fn = jax.jit(lambda st, a: C.run_generations(objective, st, params, stop, key, a,
                                                      length=generations,
                                                      objective_dtype=problem.dtype)[0])
        t = time.perf_counter()
        jax.block_until_ready(fn(state0, objective_args))
        first = time.perf_counter() - t
        runs = []
        for _ in range(REPEATS):   # the least of a few runs: the closest to the unloaded cost
            t = time.perf_counter()
            jax.block_until_ready(fn(state0, objective_args))
            runs.append(time.perf_counter() - t)
        return first, min(runs)

    cost = problem.cost_fn()
    full_first, full = scan(cost, args)
    _, update_only = scan(lambda x: sphere(x - jnp.asarray(theta0, x.dtype)), ())
    X = jnp.asarray(np.asarray(C.ask(key, state0, params)), problem.dtype)
    many = jax.jit(lambda X, a: jax.lax.map(lambda i: cost(X + 1e-6 * i, *a).sum(),
                                            jnp.arange(generations, dtype=X.dtype)))
    jax.block_until_ready(many(X, args))
    runs = []
    for _ in range(REPEATS):
        t = time.perf_counter()
        jax.block_until_ready(many(X, args))
        runs.append(time.perf_counter() - t)
    objective_only = min(runs)
    # pycma's ask/tell at the same dimension and popsize (sphere), for scale
    g_ref = max(generations // 10, 20)
    pycma_s = min(interleaved(dict(pycma=pycma_loop(n, popsize, g_ref)), REPEATS).values())
    row = dict(track="kidney", dimension=n, popsize=popsize, n_samples=n_samples,
               generations=generations, compile_and_first_s=full_first, run_s=full,
               objective_only_s=objective_only, update_only_s=update_only,
               pycma_update_ms_per_gen=pycma_s / g_ref * 1e3)
    print(f"raceline: {generations} generations at popsize {popsize} x {n_samples} samples "
          f"(dimension {n}): {full:.2f} s after compile (objective alone {objective_only:.2f} s, "
          f"CMA-ES update alone {update_only:.2f} s; compile + first {full_first:.1f} s); "
          f"pycma's update alone at the same dimension {pycma_s / g_ref * 1e3:.2f} ms/gen "
          f"({pycma_s / g_ref * generations:.2f} s per {generations} generations)")
    return row


def compile_time(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer generations (smoke run)")
    args = ap.parse_args()
    scale = 0.2 if args.quick else 1.0
    reps = 2 if args.quick else 4
    block = 100
    out = dict(machine=dict(cpu_count=os.cpu_count(), platform=platform.platform(),
                            jax=jax.__version__, cma=cma.__version__,
                            cmaes=cmaes_pkg.__version__, backend=jax.default_backend(),
                            x64=True, openblas_threads=BLAS_THREADS,
                            loadavg=os.getloadavg()),
               settings=[])
    for n, lam in ((52, 45), (120, 64)):
        g = max(block, int(500 * scale) // block * block)     # jaxrace generations per timing
        g_ref = max(20, int(100 * scale))                    # pycma / cmaes generations
        g_b = block                                           # batch generations per timing
        t_compile = compile_time(jaxrace_run(n, lam, block, block))
        t_compile_b = compile_time(jaxrace_batch(n, lam, 16, block, block))
        jaxrace_ask_tell(n, lam, 2)()                         # compiles ask / tell
        best = interleaved(dict(run=jaxrace_run(n, lam, g, block),
                                ask_tell=jaxrace_ask_tell(n, lam, g_ref),
                                pycma=pycma_loop(n, lam, g_ref),
                                cmaes=cmaes_pkg_loop(n, lam, g_ref),
                                batch16=jaxrace_batch(n, lam, 16, g_b, block)), reps)
        t_run, t_at = best["run"] / g, best["ask_tell"] / g_ref
        t_pycma, t_cmaes = best["pycma"] / g_ref, best["cmaes"] / g_ref
        gps = g_b / best["batch16"]
        row = dict(n=n, popsize=lam, generations_timed=dict(run=g, reference=g_ref, batch=g_b),
                   jaxrace_run_ms_per_gen=t_run * 1e3, jaxrace_run_compile_s=t_compile,
                   jaxrace_ask_tell_loop_ms_per_gen=t_at * 1e3,
                   pycma_ms_per_gen=t_pycma * 1e3, cmaes_ms_per_gen=t_cmaes * 1e3,
                   speedup_vs_pycma=t_pycma / t_run, speedup_vs_cmaes=t_cmaes / t_run,
                   batch16_generations_per_s=gps, batch16_member_generations_per_s=16 * gps,
                   batch16_ms_per_member_gen=1e3 / (16 * gps), batch16_compile_s=t_compile_b)
        out["settings"].append(row)
        print(f"n={n:4d} lambda={lam:3d} | jaxrace run {t_run * 1e3:7.3f} ms/gen "
              f"(compile {t_compile:.1f} s) | ask/tell host loop {t_at * 1e3:6.3f} ms/gen | "
              f"pycma {t_pycma * 1e3:6.3f} ms/gen | cmaes {t_cmaes * 1e3:6.3f} ms/gen | "
              f"x{t_pycma / t_run:.1f} vs pycma | batch of 16: {gps:,.1f} gen/s "
              f"({16 * gps:,.0f} member-gen/s, compile {t_compile_b:.1f} s)", flush=True)
    out["lazy_update"] = lazy_update_rows(2 if args.quick else 3, args.quick)
    out["raceline"] = raceline_generations(200 if args.quick else 1000)
    out["machine"]["loadavg_end"] = os.getloadavg()
    path = Path(__file__).resolve().parent / "results" / "bench_cmaes.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"saved {path}")


if __name__ == "__main__":
    main()
