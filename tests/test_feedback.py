"""Blame regions and the map update against a literal pure-Python transcription of the paper."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import feedback as fb


def ref_transition(a_par, i_min):
    """The paper's i_transition, read as intended: the last crossing z < i_min, else Z[-1].

    (Taken literally, max({z < i_min} U {Z[-1]}) is always Z[-1], the largest crossing:
    the union must be read as the wrap-around fallback.)
    """
    k = len(a_par)
    s = np.sign(a_par)
    z = [i for i in range(k) if s[(i + 1) % k] != s[i]]
    if not z:
        return i_min
    before = [q for q in z if q < i_min]
    return max(before) if before else z[-1]


def test_transition_indices_match_paper_definition():
    rng = np.random.default_rng(0)
    for trial in range(20):
        k = 60
        a = np.sin(np.linspace(0, 2 * np.pi * rng.integers(1, 5), k, endpoint=False) + rng.uniform(0, 6))
        i_min = rng.integers(0, k, size=40)
        got = np.asarray(fb.transition_indices(fb.acceleration_sign_changes(a), i_min))
        want = [ref_transition(a, int(i)) for i in i_min]
        np.testing.assert_array_equal(got, want)
    # no sign change at all: empty region
    got = fb.transition_indices(fb.acceleration_sign_changes(np.ones(10)), np.array([3, 7]))
    np.testing.assert_array_equal(got, [3, 7])


def test_modulated_error():
    e_hat = np.array([0.0, 0.05, 0.1, 0.3])
    np.testing.assert_allclose(fb.modulated_error(e_hat, 0.1, 2.0, -3.0, "paper"),
                               [0.0, 0.1, -0.3, -0.9])
    np.testing.assert_allclose(fb.modulated_error(e_hat, 0.1, 2.0, -3.0, "margin"),
                               [0.2, 0.1, -0.3, -0.9])
    # the conservative branch saturates at e_max (a slide's length is not missing grip)
    np.testing.assert_allclose(fb.modulated_error(e_hat, 0.1, 2.0, -3.0, "margin", e_max=0.2),
                               [0.2, 0.1, -0.3, -0.6])
    with pytest.raises(ValueError, match="form"):
        fb.modulated_error(e_hat, 0.1, 2.0, -3.0, "other")


def test_ramp_error_grows_from_zero_at_the_threshold_to_the_paper_step_at_e_max():
    """``form="ramp"``: the margin's progressive branch; above ``e_th`` the straight line from
    0 at e_th to ``w_minus e_max`` at e_max (here -3 * 0.3 = -0.9), flat beyond."""
    e_hat = np.array([0.0, 0.05, 0.1, 0.106, 0.2, 0.3, 0.5])
    line = -3.0 * 0.3 * (np.minimum(e_hat, 0.3) - 0.1) / (0.3 - 0.1)
    want = np.where(e_hat < 0.1, 2.0 * (0.1 - e_hat), line)
    np.testing.assert_allclose(fb.modulated_error(e_hat, 0.1, 2.0, -3.0, "ramp", e_max=0.3), want,
                               atol=1e-15)
    np.testing.assert_allclose(want[[2, 3, 4, 5, 6]], [0.0, -0.027, -0.45, -0.9, -0.9], atol=1e-12)


def test_ramp_blame_takes_the_paper_step_at_a_crash():
    """A crash with ``e_hat`` below ``e_th`` is a whole failure under "ramp" too: its sample
    gets the paper's ``w_minus max(e_hat, e_th)``, the other samples the ramp."""
    k, j = 40, 10
    a_par = jnp.where(jnp.arange(k) < 20, 1.0, -1.0)
    e_hat = jnp.asarray([0.0] * 6 + [0.2, 0.02, 0.02, 0.05])
    i_min = jnp.arange(j) * 2 + 10
    params = fb.FeedbackParams(e_th=0.1, w_minus=-2.0, e_max=0.3)
    res = fb.blame(a_par, e_hat, i_min, jnp.ones(j, bool), params, 40, crashed=True, form="ramp")
    assert float(res.modulated[-1]) == pytest.approx(-2.0 * 0.1)          # the crash
    assert float(res.modulated[6]) == pytest.approx(-2.0 * 0.3 * 0.1 / 0.2)  # a warning of 0.2 m
    assert float(res.modulated[7]) == pytest.approx(params.w_plus * 0.08)


def ref_blame(a_par, e_hat, i_min, valid, p, max_region, form):
    k = len(a_par)
    lists = [[] for _ in range(k)]
    for j in range(len(e_hat)):
        if not valid[j]:
            continue
        if e_hat[j] >= p.e_th:
            e = p.w_minus * e_hat[j]
        else:
            e = p.w_plus * (e_hat[j] if form == "paper" else p.e_th - e_hat[j])
        i_tr = ref_transition(a_par, int(i_min[j]))
        length = min((i_min[j] - i_tr) % k, max_region)
        for q in range(length + 1):
            lists[(i_min[j] - q) % k].append(e)
    err = np.zeros(k)
    for i, l in enumerate(lists):
        if l:
            neg = [x for x in l if x < 0]
            err[i] = min(neg) if neg else np.mean(l)
    return err, np.array([bool(l) for l in lists])


@pytest.mark.parametrize("form", ["paper", "margin"])
def test_blame_matches_reference(form):
    rng = np.random.default_rng(1)
    k, j = 80, 50
    a = np.sin(np.linspace(0, 6 * np.pi, k, endpoint=False) + 0.3)
    e_hat = rng.uniform(0, 0.25, j)
    i_min = np.sort(rng.integers(0, k, j))
    valid = np.arange(j) < 45
    p = fb.FeedbackParams(e_th=0.12, w_plus=3.0, w_minus=-5.0)
    res = fb.blame(a, e_hat, i_min, valid, p, max_region=9, form=form)
    err, meas = ref_blame(a, e_hat, i_min, valid, p, 9, form)
    np.testing.assert_allclose(res.error, err, atol=1e-12)
    np.testing.assert_array_equal(res.measured, meas)


@pytest.mark.parametrize("V_crash", [0.0, 0.1, 0.5])
def test_map_update_kalman_equations(V_crash):
    """The update cell by cell against the literal equations; ``V_crash`` (a crashed lap's
    ``adapt.crash_variance``) raises the prior variance of the cells with a conservative
    error to at least itself (0.1 < V: no change), and only theirs."""
    nx, ny, res = 12, 10, 0.25
    origin = np.array([-1.0, -0.5])
    M = np.ones((nx, ny))
    V = np.full((nx, ny), 0.2)
    pts = np.array([[0.3, 0.4], [0.9, 0.6]])
    err = np.array([-0.5, 0.2])
    p = fb.FeedbackParams(R=0.1, Q=0.01, M_min=0.1, M_max=2.0, V_crash=V_crash)
    radius = 0.3
    M1, V1, upd, _ = fb.map_update(M, V, origin, res, pts, err, np.array([True, True]), radius, p,
                                fb.window_halfwidth(radius, res))
    # literal per-cell reference
    n_neg = 0
    for ix in range(nx):
        for iy in range(ny):
            node = origin + res * np.array([ix, iy])
            hits = [err[q] for q in range(2) if np.linalg.norm(node - pts[q]) <= radius]
            if not hits:
                assert M1[ix, iy] == 1.0 and V1[ix, iy] == 0.2 and not upd[ix, iy]
                continue
            neg = [h for h in hits if h < 0]
            e = min(neg) if neg else np.mean(hits)
            prior = max(0.2, V_crash) if neg else 0.2
            gain = prior / (prior + 0.1)
            assert M1[ix, iy] == pytest.approx(np.clip(1.0 + gain * e, 0.1, 2.0), abs=1e-12)
            assert V1[ix, iy] == pytest.approx((1 - gain) * prior + 0.01, abs=1e-12)
            n_neg += bool(neg)
    assert upd.sum() > 4 and 0 < n_neg < upd.sum()


def test_repeated_updates_converge_variance():
    """With constant measurements V converges to the fixed point of V = (1 - V/(V+R)) V + Q."""
    p = fb.FeedbackParams(R=0.05, Q=0.005)
    M = np.ones((3, 3)); V = np.full((3, 3), 1.0)
    pts = np.array([[0.25, 0.25]])
    for _ in range(60):
        M, V, _, _ = fb.map_update(M, V, np.zeros(2), 0.25, pts, np.array([0.0]), np.array([True]),
                                0.01, p, 1)
    v = float(V[1, 1])
    assert v == pytest.approx(v * p.R / (v + p.R) + p.Q, rel=1e-9)
    # analytic fixed point: V^2 - Q V - Q R = 0
    assert v == pytest.approx((p.Q + np.sqrt(p.Q ** 2 + 4 * p.Q * p.R)) / 2, rel=1e-9)


def test_corridor_errors_match_a_literal_loop():
    """Conservative errors reach every corridor node within radius along the track (periodic)."""
    rng = np.random.default_rng(5)
    k, length, radius = 40, 30.0, 1.2
    point_s = np.sort(rng.uniform(0, length, k))
    err = rng.normal(0, 0.5, k)
    meas = rng.random(k) < 0.8
    node_s = rng.uniform(0, length, (9, 7))
    inside = rng.random((9, 7)) < 0.7
    e_neg, has = fb.corridor_errors(err, meas, point_s, node_s, inside, length, radius)
    for ix in range(9):
        for iy in range(7):
            hits = []
            for q in range(k):
                d = abs(node_s[ix, iy] - point_s[q])
                d = min(d, length - d)
                if inside[ix, iy] and meas[q] and err[q] < 0 and d <= radius:
                    hits.append(err[q])
            assert bool(has[ix, iy]) == bool(hits)
            assert float(e_neg[ix, iy]) == pytest.approx(min(hits) if hits else 0.0, abs=1e-12)


def test_corridor_spread_lowers_the_whole_cross_section():
    """A failure on one side of a straight corridor lowers the far side too (not only a disc),
    merged into map_update by the most-negative rule; positive errors stay in the disc."""
    res, radius = 0.25, 0.5
    origin = np.array([0.0, -1.0])
    nx, ny = 41, 9                                   # x in [0, 10], y in [-1, 1]
    gx = origin[0] + res * np.arange(nx)
    node_s = np.repeat(gx[:, None], ny, axis=1)      # centerline along y = 0, s = x
    inside = np.ones((nx, ny), bool)
    pts = np.array([[5.0, 0.75], [2.0, 0.75]])       # driven near the left wall
    err = np.array([-0.8, 0.05])
    meas = np.array([True, True])
    p = fb.FeedbackParams(R=0.05, Q=0.005)
    extra = fb.corridor_errors(err, meas, pts[:, 0], node_s, inside, 40.0, radius)
    M = np.ones((nx, ny)); V = np.full((nx, ny), 0.1)
    M1, _, upd, _ = fb.map_update(M, V, origin, res, pts, err, meas, radius, p,
                               fb.window_halfwidth(radius, res), extra_negative=extra)
    M0, _, _, _ = fb.map_update(M, V, origin, res, pts, err, meas, radius, p, fb.window_halfwidth(radius, res))
    far = (20, 0)                                    # node (5.0, -1.0): 1.75 m from the failure
    assert M0[far] == 1.0 and M1[far] == pytest.approx(1.0 + 0.1 / 0.15 * -0.8)
    assert M1[28, 0] == 1.0                          # s = 7 m: outside the band
    assert M1[8, 0] == 1.0 and M1[8, 7] > 1.0        # the positive error stays in its disc


def test_utilisation_scales_only_positive_errors():
    """Positive errors are scaled by the planned limit utilisation; failures are not softened."""
    rng = np.random.default_rng(2)
    k, j = 80, 50
    a = np.sin(np.linspace(0, 6 * np.pi, k, endpoint=False) + 0.3)
    e_hat = rng.uniform(0, 0.25, j)
    i_min = np.sort(rng.integers(0, k, j))
    valid = np.ones(j, bool)
    p = fb.FeedbackParams(e_th=0.12)
    util = rng.uniform(0, 1.3, k)
    plain = fb.blame(a, e_hat, i_min, valid, p, max_region=9)
    gated = fb.blame(a, e_hat, i_min, valid, p, max_region=9, utilisation=util)
    err = np.asarray(plain.error)
    want = np.where(err > 0, err * np.clip(util, 0, 1), err)
    np.testing.assert_allclose(gated.error, want, atol=1e-12)
    assert (err < 0).any() and (err > 0).any()


def test_limit_utilisation_of_a_circle():
    """On a circle at v = sqrt(a_perp_max R) the lateral limit is used exactly (1)."""
    R, a_perp = 2.0, 7.0
    v = np.full(10, np.sqrt(a_perp * R))
    u = fb.limit_utilisation(v, np.full(10, 1 / R), np.zeros(10), np.full(10, 5.0), np.full(10, a_perp))
    np.testing.assert_allclose(u, 1.0, rtol=1e-12)
    u2 = fb.limit_utilisation(0.5 * v, np.full(10, 1 / R), np.full(10, -2.5), 5.0, a_perp)
    np.testing.assert_allclose(u2, 0.5, rtol=1e-12)   # max(0.25 lateral, 0.5 longitudinal)


def test_progressive_step_is_relative_to_M():
    """relative = 1: M += K e M for e > 0 (a lowered cell creeps back slowly); relative = 0:
    the paper's additive step; negative errors are additive either way."""
    M = np.array([[0.2, 1.0, 0.2]]); V = np.full((1, 3), 0.1)
    pts = np.array([[0.0, 0.0], [0.0, 0.25], [0.0, 0.5]])
    err = np.array([0.1, 0.1, -0.15])
    meas = np.ones(3, bool)
    gain = 0.1 / (0.1 + 0.05)
    for r, want in ((1.0, [0.2 + gain * 0.1 * 0.2, 1.0 + gain * 0.1, 0.2 - gain * 0.15]),
                    (0.0, [0.2 + gain * 0.1, 1.0 + gain * 0.1, 0.2 - gain * 0.15])):
        p = fb.FeedbackParams(R=0.05, M_min=0.0, relative=r)
        M1, _, _, _ = fb.map_update(M, V, np.zeros(2), 0.25, pts, err, meas, 0.01, p, 1)
        np.testing.assert_allclose(np.asarray(M1)[0], want, rtol=1e-12)


def test_feedback_defaults_equal_the_config_defaults():
    """FeedbackParams() (library default) and the [adapt] section default are one set of gains."""
    from jaxrace.problem import feedback_params
    from jaxrace.config import Config
    assert feedback_params(Config()) == fb.FeedbackParams()


def test_map_update_reports_the_failed_cells():
    """``failed`` is exactly the updated cells whose measurement was negative."""
    M, V = np.ones((8, 8)), np.full((8, 8), 0.1)
    pts = np.array([[0.5, 0.5], [1.5, 1.5]])
    up = fb.map_update(M, V, np.zeros(2), 0.25, pts, np.array([-0.2, 0.05]), np.array([True, True]),
                       0.3, fb.FeedbackParams(), fb.window_halfwidth(0.3, 0.25))
    failed, updated, M1 = np.asarray(up.failed), np.asarray(up.updated), np.asarray(up.M)
    assert failed.any() and (updated & ~failed).any()
    assert np.all(M1[failed] < 1.0) and np.all(M1[updated & ~failed] > 1.0)
    assert not np.any(failed & ~updated)


def test_executed_grip_on_a_circle_is_the_lateral_acceleration_over_the_nominal_limit():
    """Constant speed v on a circle of radius R: a_perp = v^2 / R, a_par = 0, so the executed
    share of the nominal limits is v^2 / (R B) (ellipse and box alike); invalid samples and
    the lap's two ends (no central difference) count 0 before the trailing window."""
    R, v, period = 3.0, 4.0, 0.05
    t = np.arange(60) * period
    phi = v * t / R
    states = np.stack([R * np.cos(phi), R * np.sin(phi), phi + np.pi / 2, np.zeros_like(t),
                       np.full_like(t, v)], -1)
    valid = np.ones(60, bool)
    valid[40:] = False
    for combined in (True, False):
        rho = np.asarray(fb.executed_grip(jnp.asarray(states), jnp.asarray(valid), period, 5.0, 7.0,
                                          combined, window=1))
        np.testing.assert_allclose(rho[1:39], v * v / R / 7.0, rtol=1e-6)
        assert rho[0] == 0.0 and np.all(rho[39:] == 0.0)
    held = np.asarray(fb.executed_grip(jnp.asarray(states), jnp.asarray(valid), period, 5.0, 7.0,
                                       True, window=5))
    np.testing.assert_allclose(held[39:43], v * v / R / 7.0, rtol=1e-6)   # the window: j-4..j
    assert held[43] == 0.0


def test_grip_errors_move_toward_the_executed_grip_and_always_cut_a_little():
    grip = jnp.asarray([0.6, 1.02, 1.5])
    M = jnp.asarray([1.0, 1.0, 1.0])
    e = np.asarray(fb.grip_errors(grip, M, safety=0.05, min_cut=0.05))
    np.testing.assert_allclose(e, [0.95 * 0.6 - 1.0, -0.05, -0.05], rtol=1e-6)


def test_blame_uses_the_given_conservative_errors_where_samples_fail():
    k, j = 40, 10
    a_par = jnp.where(jnp.arange(k) < 20, 1.0, -1.0)
    e_hat = jnp.asarray([0.0] * 8 + [0.2, 0.05])
    i_min = jnp.arange(j) * 2 + 10
    params = fb.FeedbackParams()
    cons = jnp.full((j,), -0.25)
    res = fb.blame(a_par, e_hat, i_min, jnp.ones(j, bool), params, 40, conservative=cons)
    ref = fb.blame(a_par, e_hat, i_min, jnp.ones(j, bool), params, 40)
    assert float(res.modulated[8]) == -0.25                    # the failing sample
    assert float(ref.modulated[8]) == pytest.approx(params.w_minus * 0.2)
    np.testing.assert_array_equal(np.asarray(res.modulated[:8]), np.asarray(ref.modulated[:8]))


def test_footprint_error_of_an_aligned_and_a_yawed_car():
    """``footprint_error`` on a straight reference along x: an aligned car at lateral offset e
    gives e; a car yawed by dpsi gives the farthest corner's |y| less half the width, the
    corners placed by a rotation matrix about the rear axle (length 0.58, width 0.31, lr 0.17)."""
    K = 50
    ref_xy = jnp.stack([jnp.linspace(-5.0, 5.0, K), jnp.zeros(K)], axis=-1)
    heading = jnp.zeros(K)
    L, W, lr = 0.58, 0.31, 0.17
    cases = [(0.05, 0.0), (-0.08, 0.0), (0.0, 0.16), (0.03, -0.3)]
    states = jnp.asarray([[0.0, e, dpsi, 0.0, 3.0] for e, dpsi in cases])
    e_hat = jnp.abs(states[:, 1])
    i_min = jnp.full(len(cases), K // 2)
    got = np.asarray(fb.footprint_error(states, e_hat, ref_xy, heading, i_min, lr, L, W))
    for (e, dpsi), g in zip(cases, got):
        R = np.array([[np.cos(dpsi), -np.sin(dpsi)], [np.sin(dpsi), np.cos(dpsi)]])
        local = np.array([[lr + sx * L / 2, sy * W / 2] for sx in (1, -1) for sy in (1, -1)])
        ys = (local @ R.T)[:, 1] + e
        expected = max(np.max(np.abs(ys)) - W / 2, abs(e))
        assert g == pytest.approx(expected, abs=1e-12)
    assert got[0] == pytest.approx(0.05) and got[1] == pytest.approx(0.08)
    assert got[2] == pytest.approx((lr + L / 2) * np.sin(0.16) + W / 2 * np.cos(0.16) - W / 2)


def test_grip_demand_is_the_planned_acceleration_over_the_friction_circle():
    """sqrt(a_par^2 + (v^2 kappa)^2) / (mu g), by hand; a warning asked for less than the share
    is held below e_th, one that asked for more or where the friction is unknown (NaN) is not."""
    v, kappa, a_par = jnp.array([5.0, 8.0, 8.0]), jnp.array([0.2, -0.1, 0.1]), jnp.array([3.0, -4.0, 0.0])
    mu = jnp.array([0.9, 1.1, jnp.nan])
    d = np.asarray(fb.grip_demand(v, kappa, a_par, mu))
    np.testing.assert_allclose(d[:2], [math.hypot(3.0, 5.0) / (0.9 * 9.81),
                                       math.hypot(4.0, 6.4) / (1.1 * 9.81)], rtol=1e-12)
    assert np.isnan(d[2])
    out = np.asarray(fb.hold_warnings(jnp.array([0.2, 0.2, 0.2]), 0.1, jnp.asarray(d) < 0.68))
    assert out[0] < 0.1 and out[1] == 0.2 and out[2] == 0.2      # d = 0.66, 0.70 and NaN


def test_open_space_warnings_hold_only_the_warnings_far_from_the_walls():
    """A warning (e_hat >= e_th) with at least ``open_clearance`` to the walls is held just
    below e_th; one near a wall, an error below e_th and a kept sample (the crash) are not."""
    e = jnp.array([0.05, 0.12, 0.12, 0.30, 0.10, 0.20])
    clearance = jnp.array([0.40, 0.40, 0.05, 0.20, 0.30, 0.50])
    keep = jnp.array([False, False, False, False, False, True])
    out = np.asarray(fb.open_space_warnings(e, clearance, 0.1, 0.15, keep=keep))
    below = 0.1 * (1 - 1e-6)
    np.testing.assert_allclose(out, [0.05, below, 0.12, below, below, 0.20], rtol=1e-12)
    assert np.all(out[[1, 3, 4]] < 0.1)
    # held just below e_th, the margin form's error is a progressive step of about zero
    m = np.asarray(fb.modulated_error(jnp.asarray(out), 0.1, 1.0, -2.0))
    assert np.all(np.abs(m[[1, 3, 4]]) < 1e-6) and m[2] < 0 and m[5] < 0


def test_a_blame_region_no_acceleration_limit_bound_reaches_back_one_crossing():
    """``extend_below``: a failure at sample 70 of a lap accelerating on 0-29 and 60-89 and
    braking on 30-59 and 90-99. The paper's region runs from the crossing at 59 to 70; planned
    at 0.3 of its limits there (the speed limit bound it) it reaches back to the crossing at 29
    (the braking phase planned at 0.9, where the map can act); where a sample of the region
    was planned at 0.85 it stays the paper's; and off (0) it is the paper's."""
    K = 100
    a_par = np.where((np.arange(K) // 30) % 2 == 0, 1.0, -1.0)
    a_par[90:] = -1.0
    util = np.full(K, 0.3)
    util[40:59] = 0.9
    params = fb.FeedbackParams()
    args = (jnp.asarray(a_par), jnp.array([0.2]), jnp.array([70]), jnp.array([True]), params, 50)
    paper = fb.blame(*args, utilisation=jnp.asarray(util))
    longer = fb.blame(*args, utilisation=jnp.asarray(util), extend_below=0.8)
    expect = lambda lo: (np.arange(K) >= lo) & (np.arange(K) <= 70)  # noqa: E731
    np.testing.assert_array_equal(np.asarray(paper.measured), expect(59))
    np.testing.assert_array_equal(np.asarray(longer.measured), expect(29))
    e = params.w_minus * 0.2                                         # the paper's step at 0.2 m
    np.testing.assert_allclose(np.asarray(longer.error)[29:71], e)
    assert np.all(np.asarray(longer.error)[71:] == 0) and np.all(np.asarray(longer.error)[:29] == 0)
    util[62] = 0.85                                                  # a bound sample: no reach
    kept = fb.blame(*args, utilisation=jnp.asarray(util), extend_below=0.8)
    np.testing.assert_array_equal(np.asarray(kept.measured), expect(59))
    capped = fb.blame(*args[:-1], 20, utilisation=jnp.asarray(np.full(K, 0.3)), extend_below=0.8)
    np.testing.assert_array_equal(np.asarray(capped.measured), expect(50))   # max_region holds
    with pytest.raises(ValueError, match="extend_below reads the planned shares"):
        fb.blame(*args, extend_below=0.8)                            # no shares: not a silent no-op
