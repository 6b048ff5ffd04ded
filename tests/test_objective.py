"""Penalised objective: penalties against independent numpy/scipy values, batching, robustness."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BSpline, RegularGridInterpolator

from jaxrace import nurbs, objective, timing
from jaxrace.constraint_map import ConstraintMap
from jaxrace.objective import BAD_COST, ObjectiveParams, make_objective, objective_terms

R, HALF_WIDTH, RES = 5.0, 1.0, 0.05
SPEC = nurbs.NurbsSpec(16, 3)
S = 400


def annulus_sdf():
    """Signed distance to the walls of a ring corridor r in [R - w, R + w] (positive inside)."""
    origin = np.array([-7.0, -7.0])
    xs = origin[0] + RES * np.arange(281)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    return HALF_WIDTH - np.abs(np.hypot(X, Y) - R), origin, xs


def circle_theta(radius, n=200):
    a = 2 * np.pi * np.arange(n) / n
    return nurbs.fit_to_centerline(np.c_[radius * np.cos(a), radius * np.sin(a)], SPEC)


def reference_terms(theta, sdf, xs, cmap, params):
    """Independent numpy/scipy evaluation of cost, T, Phi_dist, Phi_curv."""
    arr = nurbs.to_arrays(theta, SPEC)
    H = np.c_[arr["P"] * arr["W"][:, None], arr["W"]]
    spl = BSpline(arr["U"], H, arr["p"])
    u = np.arange(S) / S
    h0, h1, h2 = spl(u), spl.derivative(1)(u), spl.derivative(2)(u)
    c = h0[:, :2] / h0[:, 2:]
    d1 = (h1[:, :2] - h1[:, 2:] * c) / h0[:, 2:]
    d2 = (h2[:, :2] - 2 * h1[:, 2:] * d1 - h2[:, 2:] * c) / h0[:, 2:]
    dist = RegularGridInterpolator((xs, xs), sdf)(c)
    phi_dist = np.mean(np.maximum(0, float(params.margin) - dist) ** 2)
    sp = np.linalg.norm(d1, axis=1)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    phi_curv = np.mean(np.maximum(0, np.abs(cross / sp ** 3) - float(params.kappa_max)) ** 2)
    xn, yn = cmap.node_xy()
    M = RegularGridInterpolator((xn, yn), np.asarray(cmap.M))(c)
    t2 = np.maximum.reduce([(sp / float(params.v_max)) ** 2,
                            np.abs(np.sum(d1 * d2, 1) / sp) / (M * float(cmap.a_par_nominal)),
                            np.abs(cross / sp) / (M * float(cmap.a_perp_nominal))])
    T = np.sqrt(t2.max())
    cost = T + float(params.lambda_dist) * phi_dist + float(params.lambda_curv) * phi_curv
    return cost, T, phi_dist, phi_curv


def test_params_from_physical_values():
    p = ObjectiveParams.create(v_max=15.0, wheelbase=0.325, delta_max=0.4189)
    np.testing.assert_allclose(float(p.kappa_max), 1.37, atol=5e-3)  # NOTES.md section 2
    np.testing.assert_allclose(float(p.kappa_max), math.tan(0.4189) / 0.325, rtol=1e-12)
    with pytest.raises(ValueError, match="delta_max"):
        ObjectiveParams.create(delta_max=2.0)


def test_terms_equal_independent_evaluation():
    sdf, origin, xs = annulus_sdf()
    rng = np.random.default_rng(0)
    cmap = ConstraintMap.create((-6, -6, 6, 6), resolution=0.5, a_par_nominal=4.0, a_perp_nominal=6.0)
    cmap = cmap._replace(M=jnp.asarray(rng.uniform(0.5, 1.5, cmap.M.shape)))
    params = ObjectiveParams.create(v_max=6.0, wheelbase=0.33, delta_max=0.4, margin=0.3,
                                    lambda_dist=1e3, lambda_curv=10.0)
    f = make_objective(SPEC, S)
    base = np.asarray(circle_theta(R))
    thetas = np.stack([base, np.asarray(circle_theta(R + 0.85)), np.asarray(circle_theta(0.55)),
                       base + 0.3 * rng.normal(size=base.shape)])
    out = f(jnp.asarray(thetas), jnp.asarray(sdf), jnp.asarray(origin), RES, cmap, params)
    for k in range(len(thetas)):
        ref = reference_terms(thetas[k], sdf, xs, cmap, params)
        got = (out.cost[k], out.T[k], out.phi_dist[k], out.phi_curv[k])
        np.testing.assert_allclose(np.asarray(got, dtype=float), ref, rtol=1e-10, atol=1e-14)
    # the centred circle is inside with its margin; radius R + 0.85 leaves it by 0.15 m
    assert float(out.phi_dist[0]) == 0.0
    np.testing.assert_allclose(float(out.phi_dist[1]), 0.15 ** 2, rtol=2e-2)
    # radius 0.55 m is tighter than kappa_max = tan(0.4)/0.33 = 1.28 1/m allows
    np.testing.assert_allclose(float(out.phi_curv[2]), (1 / 0.55 - math.tan(0.4) / 0.33) ** 2, rtol=2e-2)
    assert float(out.phi_curv[0]) == 0.0


def test_distance_penalty_is_monotone_in_the_violation():
    sdf, origin, _ = annulus_sdf()
    cmap = ConstraintMap.create((-7, -7, 7, 7))
    params = ObjectiveParams.create(margin=0.3)
    f = make_objective(SPEC, S)
    radii = [R + d for d in (0.5, 0.65, 0.75, 0.8, 0.9, 1.0, 1.2, 1.5, 1.9)]
    thetas = jnp.stack([circle_theta(r) for r in radii])
    pd = np.asarray(f(thetas, jnp.asarray(sdf), jnp.asarray(origin), RES, cmap, params).phi_dist)
    assert pd[0] == 0.0 and pd[1] == 0.0
    assert np.all(np.diff(pd[1:]) > 0)
    # ~ (violation)^2 with violation = d - (w - margin)
    np.testing.assert_allclose(pd[4:], (np.array(radii[4:]) - R - 0.7) ** 2, rtol=3e-2)


def test_batched_equals_single_and_float32_close():
    sdf, origin, _ = annulus_sdf()
    cmap = ConstraintMap.create((-7, -7, 7, 7))
    params = ObjectiveParams.create()
    rng = np.random.default_rng(1)
    thetas = np.asarray(circle_theta(R)) + 0.1 * rng.normal(size=(5, SPEC.size))
    f = make_objective(SPEC, S)
    out = f(jnp.asarray(thetas), jnp.asarray(sdf), jnp.asarray(origin), RES, cmap, params)
    # chunked population loop (5 = one chunk of 4 + a remainder), other span picks
    for chunk, method in ((4, "onehot"), (2, "select"), (4, "gather")):
        g = make_objective(SPEC, S, chunk=chunk, method=method)
        other = g(jnp.asarray(thetas), jnp.asarray(sdf), jnp.asarray(origin), RES, cmap, params)
        for a, b in zip(other, out):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    for k in (0, 3):
        one = objective_terms(jnp.asarray(thetas[k]), SPEC, S, jnp.asarray(sdf), jnp.asarray(origin),
                              RES, cmap, params)
        for a, b in zip(one, out):
            np.testing.assert_allclose(float(a), float(b[k]), rtol=1e-12)
    f32 = f(jnp.asarray(thetas, jnp.float32), sdf, origin, RES, cmap, params)
    assert f32.cost.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(f32.T), np.asarray(out.T), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(f32.cost), np.asarray(out.cost), rtol=1e-3)


def test_bad_candidates_get_a_large_finite_cost():
    sdf, origin, _ = annulus_sdf()
    cmap = ConstraintMap.create((-7, -7, 7, 7))
    params = ObjectiveParams.create()
    base = np.asarray(circle_theta(R))
    n = SPEC.n_control
    degenerate = base.copy()
    degenerate[:2 * n] = 1.0  # all control points equal: |c'| = 0 everywhere
    nan = base.copy()
    nan[3] = np.nan
    rng = np.random.default_rng(2)
    thetas = np.stack([base, degenerate, nan, 1e6 * rng.normal(size=base.shape),
                       1e30 * rng.normal(size=base.shape), np.full(base.shape, np.inf)])
    f = make_objective(SPEC, S)
    for dtype in (jnp.float64, jnp.float32):
        out = f(jnp.asarray(thetas, dtype), sdf, origin, RES, cmap, params)
        for field in out:
            assert np.all(np.isfinite(np.asarray(field)))
        cost = np.asarray(out.cost)
        assert np.all(cost[1:] > 100 * cost[0])
        assert cost[2] == np.float32(BAD_COST)


def test_changing_arrays_recompiles_nothing():
    sdf, origin, _ = annulus_sdf()
    cmap = ConstraintMap.create((-7, -7, 7, 7))
    params = ObjectiveParams.create()
    f = make_objective(SPEC, S)
    thetas = jnp.stack([circle_theta(R + 0.9)] * 3)
    costs = []
    for k in range(3):
        out = f(thetas, jnp.asarray(sdf) - 0.05 * k, jnp.asarray(origin), RES,
                cmap._replace(M=cmap.M * (1.0 + k)), params._replace(lambda_dist=params.lambda_dist * (k + 1)))
        costs.append(float(out.cost[0]))
    assert f._cache_size() == 1
    assert len(set(costs)) == 3


def test_objective_terms_match_timing_module():
    sdf, origin, _ = annulus_sdf()
    cmap = ConstraintMap.create((-7, -7, 7, 7))
    params = ObjectiveParams.create(v_max=8.0)
    theta = jnp.asarray(circle_theta(R))
    t = objective_terms(theta, SPEC, S, jnp.asarray(sdf), jnp.asarray(origin), RES, cmap, params)
    T = timing.lap_time_from_theta(theta, SPEC, S, cmap, 8.0)
    np.testing.assert_allclose(float(t.T), float(T), rtol=1e-13)
    curve = nurbs.evaluate(theta, SPEC, S)
    via_curve = objective.terms_of_curve(curve, jnp.asarray(sdf), jnp.asarray(origin), RES, cmap, params)
    for a, b in zip(t, via_curve):
        np.testing.assert_allclose(float(a), float(b), rtol=1e-13)
    pd, pc = objective.penalties(curve, jnp.asarray(sdf), jnp.asarray(origin), RES, params)
    np.testing.assert_allclose([float(pd), float(pc)], [float(t.phi_dist), float(t.phi_curv)], rtol=1e-13)
    # gradients exist (the lead's gradient polish differentiates the penalties)
    g = jax.grad(lambda th: objective.penalties(nurbs.evaluate(th, SPEC, S), jnp.asarray(sdf),
                                                jnp.asarray(origin), RES, params)[0])(
        jnp.asarray(circle_theta(R + 0.9)))
    assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)).max() > 0


def test_sharded_population_equals_one_device():
    """shard_population over 2 CPU devices (a fresh process: the device count is fixed when
    JAX starts) gives the costs of the one-device objective, also for an odd population."""
    import os
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    code = textwrap.dedent("""
        import jax
        jax.config.update("jax_num_cpu_devices", 2)
        jax.config.update("jax_enable_x64", True)
        import numpy as np, jax.numpy as jnp
        from jaxrace import nurbs
        from jaxrace.constraint_map import ConstraintMap
        from jaxrace.objective import ObjectiveParams, make_objective, shard_population
        from jaxrace.track import Track
        assert len(jax.devices()) == 2
        tr = Track.builtin("oval")
        spec = nurbs.NurbsSpec(10, 3)
        theta0 = np.asarray(nurbs.fit_to_centerline(np.asarray(tr.xy), spec))
        cmap = ConstraintMap.create(tr)
        cmap = cmap._replace(M=jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, cmap.M.shape)))
        f = make_objective(spec, 300)
        sharded = shard_population(f)
        args = (tr.sdf, tr.sdf_origin, tr.sdf_resolution, cmap, ObjectiveParams.create())
        for lam in (8, 7):
            th = theta0 + 0.05 * np.random.default_rng(lam).normal(size=(lam, theta0.size))
            a, b = f(jnp.asarray(th), *args), sharded(jnp.asarray(th), *args)
            assert b.cost.shape == (lam,), b.cost.shape
            for x, y in zip(a, b):
                np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-12, atol=0)
        assert shard_population(f, jax.devices()[:1]) is f
        print("OK")
    """)
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], cwd=repo, env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]
