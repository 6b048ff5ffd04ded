"""Spatial time scaling: analytic circle, exact binding, a slow region of the map, brute force."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator
from scipy.optimize import brentq

from jaxrace import nurbs, timing
from jaxrace.constraint_map import ConstraintMap, limits_at, split_map


def circle_derivs(R, S, center=(0.0, 0.0)):
    """Analytic c, c', c'' of c(u) = center + R (cos 2 pi u, sin 2 pi u) at u_k = k / S."""
    u = np.arange(S) / S
    a = 2 * np.pi * u
    w = 2 * np.pi
    c = np.c_[center[0] + R * np.cos(a), center[1] + R * np.sin(a)]
    d1 = w * R * np.c_[-np.sin(a), np.cos(a)]
    d2 = -w * w * R * np.c_[np.cos(a), np.sin(a)]
    return c, d1, d2


@pytest.mark.parametrize("R,v_max,a_perp", [(5.0, 100.0, 7.0), (5.0, 3.0, 7.0), (0.8, 20.0, 9.5)])
def test_circle_lap_time(R, v_max, a_perp):
    _, d1, d2 = circle_derivs(R, 360)
    T = float(timing.lap_time(jnp.asarray(d1), jnp.asarray(d2), 5.0, a_perp, v_max))
    expected = 2 * np.pi * R / min(v_max, np.sqrt(a_perp * R))
    np.testing.assert_allclose(T, expected, rtol=1e-13)
    prof = timing.profiles(jnp.asarray(d1), jnp.asarray(d2), 5.0, a_perp, v_max)
    speed = min(v_max, np.sqrt(a_perp * R))
    np.testing.assert_allclose(np.asarray(prof.v), speed, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(prof.a_perp), speed ** 2 / R, rtol=1e-12)  # v^2 kappa
    assert np.abs(np.asarray(prof.a_par)).max() < 1e-9
    expected_bind = timing.BIND_V if v_max < np.sqrt(a_perp * R) else timing.BIND_A_PERP
    assert np.all(np.asarray(prof.binding) == expected_bind)


def test_fitted_nurbs_circle_lap_time():
    R = 6.0
    a = 2 * np.pi * np.arange(400) / 400
    spec = nurbs.NurbsSpec(64, 3)
    theta = nurbs.fit_to_centerline(np.c_[R * np.cos(a), R * np.sin(a)], spec)
    cmap = ConstraintMap.create((-R, -R, R, R), a_par_nominal=5.0, a_perp_nominal=7.0)
    T = float(timing.lap_time_from_theta(theta, spec, 1000, cmap, 30.0))
    # a cubic fit's curvature ripple is O((2 pi / n)^2 / 10) relative, and T is a max over it
    np.testing.assert_allclose(T, 2 * np.pi * R / np.sqrt(7.0 * R), rtol=1e-3)


def random_curve(seed, n=12, S=600):
    rng = np.random.default_rng(seed)
    spec = nurbs.NurbsSpec(n, 3)
    a = 2 * np.pi * np.arange(n) / n
    P = np.c_[8 * np.cos(a), 4 * np.sin(a)] + 0.8 * rng.normal(size=(n, 2))
    theta = np.concatenate([P.reshape(-1), 0.3 * rng.normal(size=n), 0.3 * rng.normal(size=n)])
    return spec, jnp.asarray(theta), nurbs.evaluate(jnp.asarray(theta), spec, S)


def test_largest_ratio_is_exactly_one_and_T_is_the_feasibility_root():
    spec, theta, cs = random_curve(0)
    rng = np.random.default_rng(1)
    cmap = ConstraintMap.create((-10, -6, 10, 6), resolution=0.5, a_par_nominal=4.0,
                                a_perp_nominal=6.0)
    cmap = cmap._replace(M=jnp.asarray(rng.uniform(0.4, 1.6, cmap.M.shape)))
    a_par_max, a_perp_max = limits_at(cmap, cs.c)
    for v_max in (2.5, 50.0):
        prof = timing.profiles(cs.d1, cs.d2, a_par_max, a_perp_max, v_max)
        r = np.asarray(prof.ratios)
        assert abs(r.max() - 1.0) < 1e-12 and np.all(r <= 1.0 + 1e-12)
        # independent: the smallest T with every limit satisfied, by root finding in numpy
        d1, d2 = np.asarray(cs.d1), np.asarray(cs.d2)
        sp = np.linalg.norm(d1, axis=1)
        ap1 = np.sum(d1 * d2, axis=1) / sp
        an1 = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / sp
        apm, anm = np.asarray(a_par_max), np.asarray(a_perp_max)

        def worst(T):
            return max((sp / T / v_max).max(), (np.abs(ap1) / T ** 2 / apm).max(),
                       (np.abs(an1) / T ** 2 / anm).max()) - 1.0

        T_ref = brentq(worst, 1e-3, 1e4, xtol=1e-14, rtol=1e-15)
        np.testing.assert_allclose(float(prof.T), T_ref, rtol=1e-12)
        np.testing.assert_allclose(float(timing.lap_time(cs.d1, cs.d2, a_par_max, a_perp_max, v_max)),
                                   T_ref, rtol=1e-12)
        # binding = the limit with the largest per-sample time
        tl = np.asarray(timing.local_times(cs.d1, cs.d2, a_par_max, a_perp_max, v_max))
        np.testing.assert_array_equal(np.asarray(prof.binding), tl.argmax(axis=1))
    assert set(np.unique(np.asarray(prof.binding))) >= {1, 2}  # both accelerations bind somewhere


def test_accelerations_are_physical_time_derivatives():
    """a_par = dv/dt and a_perp = v^2 kappa on a non-uniformly parametrised curve
    (the paper's |c'|^2 denominators would fail both)."""
    spec, theta, cs = random_curve(2, S=1000)
    T = 7.3
    prof = timing.profiles(cs.d1, cs.d2, 1.0, 1.0, 1.0, T=T)
    v = np.asarray(prof.v)
    h = 1e-6  # central difference of v(t) = |c'(t / T)| / T in time
    u = np.arange(1000) / 1000

    def speed(x):
        return np.linalg.norm(np.asarray(nurbs.evaluate_at(theta, spec, jnp.asarray(x)).d1), axis=1) / T

    dvdt = (speed(u + h) - speed(u - h)) / (2 * h * T)
    np.testing.assert_allclose(np.asarray(prof.a_par), dvdt, rtol=1e-6, atol=1e-6 * np.abs(dvdt).max())
    kappa = np.asarray(nurbs.curvature(cs.d1, cs.d2))
    np.testing.assert_allclose(np.asarray(prof.a_perp), v ** 2 * kappa, rtol=1e-11, atol=1e-12)


def test_slow_region_of_the_map_slows_exactly_its_samples():
    R, S = 5.0, 720
    c, d1, d2 = circle_derivs(R, S)
    cmap = ConstraintMap.create((-R, -R, R, R), resolution=0.25, a_par_nominal=5.0, a_perp_nominal=7.0)
    xn, yn = cmap.node_xy()
    M = np.ones(cmap.M.shape)
    M[xn >= 2.0, :] = 0.5  # a low-grip region: every node with x >= 2 m
    slow = cmap._replace(M=jnp.asarray(M))
    args = (jnp.asarray(d1), jnp.asarray(d2))
    base = timing.profiles(*args, *limits_at(cmap, jnp.asarray(c)), 100.0)
    prof = timing.profiles(*args, *limits_at(slow, jnp.asarray(c)), 100.0)
    # each sample's own minimum time follows the formula with M read by an independent interpolator
    Mq = RegularGridInterpolator((xn, yn), M)(c)
    np.testing.assert_allclose(np.asarray(prof.t_local), 2 * np.pi * np.sqrt(R / (7.0 * Mq)), rtol=1e-12)
    inside = c[:, 0] >= 2.0
    outside = c[:, 0] <= 2.0 - 0.25
    np.testing.assert_allclose(np.asarray(prof.t_local)[inside],
                               np.sqrt(2) * np.asarray(base.t_local)[inside], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(prof.t_local)[outside], np.asarray(base.t_local)[outside],
                               rtol=1e-12)
    # the lap slows by sqrt(2); the limit binds exactly in the region, half-used outside
    np.testing.assert_allclose(float(prof.T), np.sqrt(2) * float(base.T), rtol=1e-12)
    r = np.asarray(prof.ratios)[:, 2]
    np.testing.assert_allclose(r[inside], 1.0, rtol=1e-12)
    np.testing.assert_allclose(r[outside], 0.5, rtol=1e-12)


def test_degenerate_inputs_give_finite_times():
    d1 = jnp.zeros((50, 2))
    d2 = jnp.ones((50, 2))
    assert np.isfinite(float(timing.lap_time(d1, d2, 5.0, 7.0, 10.0)))
    _, e1, e2 = circle_derivs(3.0, 50)
    T = float(timing.lap_time(jnp.asarray(e1), jnp.asarray(e2), 0.0, jnp.zeros(50), 10.0))
    assert np.isfinite(T) and T > 1e3


def test_float32_lap_time():
    _, d1, d2 = circle_derivs(5.0, 500)
    T32 = timing.lap_time(jnp.asarray(d1, jnp.float32), jnp.asarray(d2, jnp.float32),
                          jnp.float32(5.0), jnp.float32(7.0), jnp.float32(30.0))
    assert T32.dtype == jnp.float32
    np.testing.assert_allclose(float(T32), 2 * np.pi * 5 / np.sqrt(35.0), rtol=1e-6)


def test_jit_and_vmap_of_timing_from_theta():
    spec, theta, cs = random_curve(3)
    cmap = ConstraintMap.create((-10, -6, 10, 6))
    f = jax.jit(jax.vmap(lambda th, cm: timing.lap_time_from_theta(th, spec, 600, cm, 8.0),
                         in_axes=(0, None)))
    thetas = jnp.stack([theta, theta * 1.01])
    Ts = np.asarray(f(thetas, cmap))
    np.testing.assert_allclose(Ts[0], float(timing.lap_time_on_map(cs, cmap, 8.0)), rtol=1e-12)
    assert Ts[1] > Ts[0]  # 1 % larger curve at the same limits: slower


def test_scaled_lap_time_equals_the_two_limit_form():
    """``lap_time_scaled_xy`` (one scale per sample) is ``lap_time_xy`` with limits scale * nominal."""
    spec, theta, cs = random_curve(3)
    rng = np.random.default_rng(3)
    scale = jnp.asarray(rng.uniform(0.1, 2.0, cs.c.shape[0]))
    d = (cs.d1[:, 0], cs.d1[:, 1], cs.d2[:, 0], cs.d2[:, 1])
    for v_max in (4.0, 50.0):  # speed-bound and acceleration-bound laps
        T_two = timing.lap_time_xy(*d, scale * 5.0, scale * 7.0, v_max)
        T_scaled = timing.lap_time_scaled_xy(*d, scale, 5.0, 7.0, v_max)
        np.testing.assert_allclose(float(T_scaled), float(T_two), rtol=1e-14)


def test_elliptic_limit_time_scaling():
    """combined=True: on a circle (a_par = 0) the same as the box; on a general curve the
    largest combined ratio (a_par/A)^2 + (a_perp/B)^2 is exactly 1 at T and T is the root of
    the feasibility condition (brentq), never below the box's T."""
    _, d1, d2 = circle_derivs(3.0, 360)
    T_circ = float(timing.lap_time(jnp.asarray(d1), jnp.asarray(d2), 5.0, 7.0, 100.0, combined=True))
    np.testing.assert_allclose(T_circ, 2 * np.pi * 3.0 / np.sqrt(7.0 * 3.0), rtol=1e-13)
    spec, theta, cs = random_curve(4)
    A, B, v_max = 5.0, 7.0, 30.0
    T = float(timing.lap_time(cs.d1, cs.d2, A, B, v_max, combined=True))
    prof = timing.profiles(cs.d1, cs.d2, A, B, v_max, combined=True)
    a_par, a_perp = np.asarray(prof.a_par), np.asarray(prof.a_perp)
    combined = (a_par / A) ** 2 + (a_perp / B) ** 2
    np.testing.assert_allclose(max(combined.max(), (np.asarray(prof.v) / v_max).max() ** 2), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(prof.ratios)[:, 1], np.sqrt(combined), rtol=1e-12)
    v1 = np.linalg.norm(np.asarray(cs.d1), axis=1)
    ap1 = np.sum(np.asarray(cs.d1) * np.asarray(cs.d2), axis=1) / v1
    d1n, d2n = np.asarray(cs.d1), np.asarray(cs.d2)
    an1 = (d1n[:, 0] * d2n[:, 1] - d1n[:, 1] * d2n[:, 0]) / v1

    def worst(t):  # > 0 while some sample is infeasible at lap time t
        return max(np.max((ap1 / t ** 2 / A) ** 2 + (an1 / t ** 2 / B) ** 2), np.max(v1 / t / v_max) ** 2) - 1

    np.testing.assert_allclose(T, brentq(worst, 1e-3, 1e3, xtol=1e-14), rtol=1e-10)
    assert T >= float(timing.lap_time(cs.d1, cs.d2, A, B, v_max)) - 1e-12
    d = (cs.d1[:, 0], cs.d1[:, 1], cs.d2[:, 0], cs.d2[:, 1])
    np.testing.assert_allclose(float(timing.lap_time_scaled_xy(*d, 1.0, A, B, v_max, combined=True)), T,
                               rtol=1e-14)


@pytest.mark.parametrize("combined", [False, True])
def test_split_map_lap_time_is_the_two_limit_form_and_reaches_the_friction_circle(combined):
    """A split map (``M_perp``): ``lap_time_scaled_xy`` with ``scale_perp`` equals
    ``lap_time_xy`` with limits ``M A`` and ``M_perp B``; the objective's lookup gives the
    same, and a circle of radius R on M_perp = mu g / B laps in 2 pi R / sqrt(mu g R)
    (the friction circle, which one M scaling 5 x 7 cannot give both ways)."""
    spec, theta, cs = random_curve(5)
    rng = np.random.default_rng(5)
    s_par = jnp.asarray(rng.uniform(0.1, 2.0, cs.c.shape[0]))
    s_perp = jnp.asarray(rng.uniform(0.1, 2.0, cs.c.shape[0]))
    d = (cs.d1[:, 0], cs.d1[:, 1], cs.d2[:, 0], cs.d2[:, 1])
    for v_max in (4.0, 50.0):
        T_two = timing.lap_time_xy(*d, s_par * 5.0, s_perp * 7.0, v_max, combined)
        T_split = timing.lap_time_scaled_xy(*d, s_par, 5.0, 7.0, v_max, combined, s_perp)
        np.testing.assert_allclose(float(T_split), float(T_two), rtol=1e-14)
    mu_g, R = 1.1 * 9.81, 2.5
    cmap = split_map(ConstraintMap.create((-5, -5, 5, 5), resolution=0.5))
    cmap = cmap._replace(M=jnp.full_like(cmap.M, mu_g / 5.0), M_perp=jnp.full_like(cmap.M, mu_g / 7.0))
    c, d1, d2 = (jnp.asarray(a) for a in circle_derivs(R, 360))
    T = float(timing.lap_time_on_map(nurbs.CurveSamples(c, d1, d2), cmap, 100.0))
    np.testing.assert_allclose(T, 2 * np.pi * R / np.sqrt(mu_g * R), rtol=1e-12)
    a_par, a_perp = limits_at(cmap, c)
    np.testing.assert_allclose(np.asarray(a_par), mu_g, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(a_perp), mu_g, rtol=1e-12)
