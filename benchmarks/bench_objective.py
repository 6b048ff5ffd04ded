"""Benchmark of the population objective: candidates per second, JAX against plain NumPy.

For populations 45, 64, 256 and S = 250, 1000 samples, in float32 and float64, on the
built-in ``kidney`` track with n = 16 control points (the authors' 15-16), this times the
jitted ``jaxrace.objective.make_objective`` (compile time apart, ``block_until_ready``
after a warm-up) against a plain NumPy implementation of the same math run in the same
process: per candidate in a Python loop (as the authors' reference implementation
evaluates its population) and vectorised over the whole population. The NumPy
implementation is also the cross-check: its costs must equal the JAX costs.

The float32 rows also time ``jaxrace.objective.shard_population``, the population split
over one CPU device per core (XLA:CPU runs one program on one core; the script asks JAX
for ``os.cpu_count()`` CPU devices before first use, ``--cpu-devices`` overrides).

The machine is a shared VM: while both cores are busy the hypervisor may run other
guests on them ("steal" time in /proc/stat). The script records the steal share of the
timing phase, since it slows every variant, the NumPy loop included.

Run: ``python benchmarks/bench_objective.py [--quick]``; prints a table and writes
``benchmarks/results/bench_objective.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # benchmark script, not library code: float64 runs too


def _cpu_devices_from_argv(argv) -> int:
    for i, a in enumerate(argv):
        if a == "--cpu-devices" and i + 1 < len(argv):
            return int(argv[i + 1])
        if a.startswith("--cpu-devices="):
            return int(a.split("=", 1)[1])
    return os.cpu_count() or 1


# must run before JAX creates its CPU client (script edge, never in the library)
jax.config.update("jax_num_cpu_devices", max(1, _cpu_devices_from_argv(sys.argv[1:])))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from jaxrace import nurbs  # noqa: E402
from jaxrace.constraint_map import ConstraintMap  # noqa: E402
from jaxrace.objective import BAD_COST, ObjectiveParams, make_objective, shard_population  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "bench_objective.json"


# ----------------------------------------------------------------------------- NumPy reference

def np_bilinear(values, origin, resolution, xy):
    """Bilinear lookup with border clamping (the jaxrace.grid convention), NumPy."""
    nx, ny = values.shape
    g = (xy - origin) / resolution
    gx = np.clip(g[..., 0], 0.0, nx - 1.0)
    gy = np.clip(g[..., 1], 0.0, ny - 1.0)
    ix = np.clip(np.floor(gx).astype(np.int64), 0, nx - 2)
    iy = np.clip(np.floor(gy).astype(np.int64), 0, ny - 2)
    fx, fy = gx - ix, gy - iy
    return ((1 - fx) * (1 - fy) * values[ix, iy] + fx * (1 - fy) * values[ix + 1, iy]
            + (1 - fx) * fy * values[ix, iy + 1] + fx * fy * values[ix + 1, iy + 1])


def np_curve(theta, n, p, u, min_spacing):
    """c, c', c'' (..., S, 2) of parameter vectors theta (..., 4n): Cox-de Boor per sample.

    Broadcasts over leading axes (one candidate or a whole population).
    """
    P = theta[..., :2 * n].reshape(theta.shape[:-1] + (n, 2))
    zw = theta[..., 2 * n:3 * n]
    zd = theta[..., 3 * n:]
    W = np.exp(zw - zw.max(axis=-1, keepdims=True))
    e = np.exp(zd - zd.max(axis=-1, keepdims=True))
    d = (min_spacing + (1 - min_spacing) * n * e / e.sum(axis=-1, keepdims=True)) / n
    lead = theta.shape[:-1]
    t = np.concatenate([np.zeros(lead + (1,)), np.cumsum(d[..., :-1], axis=-1), np.ones(lead + (1,))], -1)
    U = np.concatenate([t[..., n - p:n] - 1, t[..., :n], t[..., :p + 1] + 1], axis=-1)
    span = (u[..., None, :] >= t[..., 1:n, None]).sum(axis=-2)  # (..., S)
    kn = [np.take_along_axis(U, span + 1 + m, axis=-1) for m in range(2 * p)]
    tau = lambda i: kn[i + p - 1]  # noqa: E731
    zero = np.zeros_like(kn[0])
    D = [[np.ones_like(zero)], [zero], [zero]]
    for k in range(1, p + 1):
        inv = [1.0 / (tau(1 + m) - tau(1 - k + m)) for m in range(k)]
        q = [[zero] + [D[o][m] * inv[m] for m in range(k)] + [zero] for o in range(3)]
        vals = []
        for r in range(k + 1):
            v = 0.0
            if r > 0:
                v = v + (u - tau(r - k)) * q[0][r]
            if r < k:
                v = v + (tau(r + 1) - u) * q[0][r + 1]
            vals.append(v)
        D = [vals] + [[k * (q[o - 1][r] - q[o - 1][r + 1]) for r in range(k + 1)] for o in (1, 2)]
    H = np.concatenate([P * W[..., None], W[..., None]], axis=-1)
    H = np.concatenate([H, H[..., :p, :]], axis=-2)
    A = [0.0, 0.0, 0.0]
    for r in range(p + 1):
        Hr = np.take_along_axis(H, (span + r)[..., None], axis=-2)  # (..., S, 3)
        for o in range(3):
            A[o] = A[o] + D[o][r][..., None] * Hr
    w0 = np.maximum(A[0][..., 2:], 1e-30)
    c = A[0][..., :2] / w0
    d1 = (A[1][..., :2] - A[1][..., 2:] * c) / w0
    d2 = (A[2][..., :2] - 2 * A[1][..., 2:] * d1 - A[2][..., 2:] * c) / w0
    return c, d1, d2


def np_objective(theta, n, p, S, sdf, sdf_origin, sdf_res, M, m_origin, m_res, a_par_nom,
                 a_perp_nom, v_max, kappa_max, margin, lam_d, lam_c, min_spacing):
    """Cost (...,) of theta (..., 4n): the same math as jaxrace.objective, in NumPy."""
    u = np.arange(S) / S
    with np.errstate(all="ignore"):
        c, d1, d2 = np_curve(theta, n, p, u, min_spacing)
        sp = np.sqrt(np.maximum(np.sum(d1 * d1, -1), 1e-18))
        dot = np.sum(d1 * d2, -1) / sp
        cross = (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]) / sp
        m = np_bilinear(M, m_origin, m_res, c)
        t2 = np.maximum.reduce([(sp / v_max) ** 2, np.abs(dot) / np.maximum(m * a_par_nom, 1e-9),
                                np.abs(cross) / np.maximum(m * a_perp_nom, 1e-9)])
        T = np.sqrt(t2.max(-1))
        viol = np.maximum(0, margin - np_bilinear(sdf, sdf_origin, sdf_res, c))
        kappa = cross / sp ** 2
        ex = np.maximum(0, np.abs(kappa) - kappa_max)
        cost = T + lam_d * np.mean(viol ** 2, -1) + lam_c * np.mean(ex ** 2, -1)
    return np.where(np.isfinite(cost), cost, BAD_COST)


# ----------------------------------------------------------------------------- timing helpers

def burst_median(fn, reps):
    """Median wall seconds of ``reps`` back-to-back calls of fn()."""
    walls = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
    return float(np.median(walls))


def interleaved(fns: dict, rounds: int, reps: int) -> dict:
    """Time every fn in short bursts, round-robin, so a load spike on the shared machine hits
    every variant alike. Returns {key: (best burst median, median of burst medians)} [s]."""
    meds = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            meds[k].append(burst_median(fn, reps))
    return {k: (min(v), float(np.median(v))) for k, v in meds.items()}


def cpu_ticks() -> np.ndarray | None:
    """Aggregate /proc/stat CPU ticks (user, nice, system, idle, iowait, irq, softirq, steal)."""
    try:
        with open("/proc/stat") as fh:
            return np.array([int(v) for v in fh.readline().split()[1:9]], dtype=np.int64)
    except (OSError, ValueError):
        return None


def steal_share(t0, t1) -> float | None:
    """Share of all CPU ticks between two ``cpu_ticks`` readings taken by the hypervisor."""
    if t0 is None or t1 is None or (t1 - t0).sum() <= 0:
        return None
    d = t1 - t0
    return float(d[7] / d.sum())


def load_track():
    """The kidney demo track, else an analytic ring corridor (if jaxrace.track is unavailable)."""
    try:
        from jaxrace.track import Track
        tr = Track.builtin("kidney")
        return tr.name, np.asarray(tr.xy), np.asarray(tr.sdf), np.asarray(tr.sdf_origin), \
            float(tr.sdf_resolution), tr
    except Exception as err:  # noqa: BLE001 -- benchmark still runs on the analytic ring
        print(f"(Track unavailable: {err}; using an analytic ring)")
        R, w, res = 8.0, 1.2, 0.05
        origin = np.array([-10.0, -10.0])
        xs = origin[0] + res * np.arange(401)
        X, Y = np.meshgrid(xs, xs, indexing="ij")
        a = 2 * np.pi * np.arange(400) / 400
        return "ring", np.c_[R * np.cos(a), R * np.sin(a)], w - np.abs(np.hypot(X, Y) - R), origin, \
            res, np.c_[R * np.cos(a), R * np.sin(a)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--n-control", type=int, default=16)
    ap.add_argument("--cpu-devices", type=int, default=os.cpu_count() or 1,
                    help="CPU devices for the sharded rows (read before JAX starts)")
    args = ap.parse_args(argv)
    reps, rounds = (5, 3) if args.quick else (9, 12)

    name, xy, sdf, sdf_origin, sdf_res, track = load_track()
    spec = nurbs.NurbsSpec(args.n_control, 3)
    cmap = ConstraintMap.create(track, resolution=0.25)
    params = ObjectiveParams.create()
    theta0 = np.asarray(nurbs.fit_to_centerline(xy, spec), dtype=np.float64)
    rng = np.random.default_rng(0)
    stds = np.concatenate([np.full(2 * spec.n_control, 0.15), np.full(2 * spec.n_control, 0.05)])
    np_args = dict(n=spec.n_control, p=spec.degree, sdf=sdf, sdf_origin=sdf_origin, sdf_res=sdf_res,
                   M=np.asarray(cmap.M), m_origin=np.asarray(cmap.origin), m_res=float(cmap.resolution),
                   a_par_nom=float(cmap.a_par_nominal), a_perp_nom=float(cmap.a_perp_nominal),
                   v_max=float(params.v_max), kappa_max=float(params.kappa_max),
                   margin=float(params.margin), lam_d=float(params.lambda_dist),
                   lam_c=float(params.lambda_curv), min_spacing=spec.min_spacing)

    rows = []
    load_start = os.getloadavg()
    devices = jax.devices()
    print(f"track {name}, n = {spec.n_control}, D = {spec.size}, {os.cpu_count()} CPUs, "
          f"{len(devices)} JAX devices, load {load_start[0]:.1f}, jax {jax.__version__} "
          f"{jax.default_backend()}")
    print("cand/s: best round / median round, each round a burst of calls per variant")
    print(f"{'S':>5} {'pop':>4} {'dtype':>8} {'compile s':>9} {'jax best':>9} {'jax med':>8} "
          f"{'np loop':>8} {'np batch':>8} {'x loop':>7} {'x batch':>7} {'max |dcost|':>11} "
          f"{'steal':>6}")
    for S in (250, 1000):
        fns, meta = {}, {}
        thetas = {pop: theta0 + stds * rng.normal(size=(pop, spec.size)) for pop in (45, 64, 256)}
        for pop, thetas64 in thetas.items():
            ref = np_objective(thetas64, S=S, **np_args)
            variants = [(jnp.float32, 1), (jnp.float64, 1)]
            if len(devices) > 1:
                variants.insert(1, (jnp.float32, len(devices)))
            for dtype, n_dev in variants:
                f = make_objective(spec, S)
                if n_dev > 1:
                    f = shard_population(f, devices[:n_dev])
                cast = lambda a, dt=dtype: jnp.asarray(a, dt)  # noqa: E731
                jargs = (cast(thetas64), cast(sdf), cast(sdf_origin), cast(sdf_res),
                         jax.tree_util.tree_map(cast, cmap), jax.tree_util.tree_map(cast, params))
                if n_dev > 1:  # shared arguments live on every device, as in a sharded run
                    mesh = jax.sharding.Mesh(np.asarray(devices[:n_dev]), ("population",))
                    jargs = jargs[:1] + jax.device_put(
                        jargs[1:], jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
                t0 = time.perf_counter()
                compiled = f.lower(*jargs).compile()
                t_compile = time.perf_counter() - t0
                cost = np.asarray(compiled(*jargs).cost, dtype=np.float64)
                err = float(np.max(np.abs(cost - ref) / np.maximum(1.0, np.abs(ref))))
                name_dt = np.dtype(dtype).name
                tol = 1e-9 if name_dt == "float64" else 2e-3
                if not err < tol:
                    raise SystemExit(f"JAX and NumPy costs disagree: {err:.3e} ({name_dt}, S {S})")
                key = (pop, name_dt, n_dev)
                fns[key] = (lambda c=compiled, a=jargs: jax.block_until_ready(c(*a).cost))
                meta[key] = (t_compile, err)
        for fn in fns.values():  # warm-up
            fn()
        k = 16  # the NumPy per-candidate loop: candidates per burst call
        t64 = thetas[64]
        fns[("np", "loop")] = lambda: [np_objective(th, S=S, **np_args) for th in t64[:k]]
        fns[("np", "batch")] = lambda: np_objective(t64, S=S, **np_args)
        ticks0 = cpu_ticks()
        times = interleaved(fns, rounds=rounds, reps=reps)
        steal = steal_share(ticks0, cpu_ticks())
        np_loop = k / times[("np", "loop")][0]
        np_batch = 64 / times[("np", "batch")][0]
        for (pop, name_dt, n_dev), (t_compile, err) in meta.items():
            best, med = times[(pop, name_dt, n_dev)]
            row = dict(S=S, population=pop, dtype=name_dt, devices=n_dev, compile_s=t_compile,
                       jax_cand_per_s_best_round=pop / best, jax_cand_per_s_median_round=pop / med,
                       numpy_loop_cand_per_s=np_loop, numpy_batch_cand_per_s=np_batch,
                       speedup_vs_loop=(pop / best) / np_loop, speedup_vs_batch=(pop / best) / np_batch,
                       max_rel_cost_diff_vs_numpy=err, steal_share_of_timing=steal)
            rows.append(row)
            label = name_dt if n_dev == 1 else f"{name_dt[5:]}x{n_dev}dev"
            steal_txt = "n/a" if steal is None else f"{100 * steal:5.1f}%"
            print(f"{S:5d} {pop:4d} {label:>8} {t_compile:9.2f} {pop / best:9.0f} {pop / med:8.0f} "
                  f"{np_loop:8.0f} {np_batch:8.0f} {row['speedup_vs_loop']:7.1f} "
                  f"{row['speedup_vs_batch']:7.1f} {err:11.2e} {steal_txt:>6}", flush=True)
    info = dict(track=name, n_control=spec.n_control, D=spec.size, cpus=os.cpu_count(),
                loadavg_start=load_start, loadavg_end=os.getloadavg(), platform=platform.platform(),
                jax=jax.__version__, backend=jax.default_backend(), jax_devices=len(devices),
                reps_per_burst=reps,
                rounds=rounds,
                note="each round times a burst of calls of every variant in turn; best_round: the "
                     "round with the lowest median call time, median_round: the median round. The "
                     "machine is shared with other work, so the load average is recorded.")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(dict(info=info, rows=rows), indent=1))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
