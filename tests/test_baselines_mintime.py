"""Minimum-time OCP against analytic laps, the speed profile on its own path, and the other baselines."""
import warnings

import numpy as np
import pytest

from jaxrace.baselines.mincurv import mincurv
from jaxrace.baselines.mintime import mintime
from jaxrace.baselines.speed_profile import Limits, centerline_result, speed_profile_xy
from jaxrace.grid import Grid, bilinear
from jaxrace.track import Track, TrackWarning

BOX = Limits(v_max=10.0, a_par_max=5.0, a_perp_max=7.0)
ELLIPSE = BOX._replace(friction="ellipse")


def ring(radius, half_width, n=200):
    th = np.arange(n) / n * 2 * np.pi
    xy = np.c_[radius * np.cos(th), radius * np.sin(th)]
    return Track.from_arrays(xy, np.full(n, half_width), np.full(n, half_width), name="ring")


def ellipse_track(a=8.0, b=4.0, half_width=1.0, n=600):
    t = np.arange(n) / n * 2 * np.pi
    return Track.from_arrays(np.c_[a * np.cos(t), b * np.sin(t)], np.full(n, half_width),
                             np.full(n, half_width), name="ellipse")


@pytest.mark.parametrize("lim", [BOX, ELLIPSE], ids=["box", "ellipse"])
def test_ring_equals_analytic(lim):
    """In a narrow ring the fastest lap is the innermost circle at the cornering speed
    (radius R - (w - margin); the left normal of a counter-clockwise ring points inward)."""
    r, w, margin = 5.0, 0.4, 0.3
    res = mintime(ring(r, w), lim, margin, step=0.25)
    r_in = r - (w - margin)
    lap = 2 * np.pi * r_in / min(lim.v_max, np.sqrt(lim.a_perp_max * r_in))
    assert res.lap_time == pytest.approx(lap, rel=5e-3)
    np.testing.assert_allclose(np.linalg.norm(res.xy, axis=1), r_in, atol=1e-4)
    _, prof = speed_profile_xy(res.xy, lim)
    assert prof.lap_time == pytest.approx(lap, rel=5e-3)


def test_vmax_limited_ring_and_uniform_grip():
    """A large ring is driven at v_max; a grip factor 0.5 on a small ring (lateral-limited)
    slows the lap by sqrt(2), given as a scalar, per track point, or as a uniform Grid."""
    big = mintime(ring(20.0, 0.4, n=300), BOX, 0.3, step=0.5)
    assert big.lap_time == pytest.approx(2 * np.pi * 19.9 / BOX.v_max, rel=5e-3)
    track = ring(4.0, 0.4)
    base = mintime(track, BOX, 0.3, step=0.25)
    half = mintime(track, BOX, 0.3, step=0.25, scale=0.5)
    assert half.lap_time == pytest.approx(base.lap_time * np.sqrt(2), rel=1e-4)
    per_point = mintime(track, BOX, 0.3, step=0.25, scale=np.full(track.n_points, 0.5))
    assert per_point.lap_time == pytest.approx(half.lap_time, rel=1e-6)
    grid = Grid(values=np.full((20, 20), 0.5), origin=np.array([-5.0, -5.0]), resolution=0.5)
    gridded = mintime(track, BOX, 0.3, step=0.25, scale=grid)
    assert gridded.lap_time == pytest.approx(half.lap_time, rel=1e-6)


def test_speed_profile_on_ocp_path_and_ordering():
    """The speed profile on the OCP's own path reproduces its lap time (1 %), and the OCP
    is at least as fast as the centerline and the minimum-curvature line under the same limits."""
    track = ellipse_track()
    for lim in (BOX, ELLIPSE):
        res = mintime(track, lim, 0.3, step=0.2)
        _, prof = speed_profile_xy(res.xy, lim)
        assert prof.lap_time == pytest.approx(res.lap_time, rel=1e-2)
        assert np.max(np.abs(res.ax)) <= lim.a_par_max * (1 + 1e-6)
        assert np.max(np.abs(res.info["a_lat"])) <= lim.a_perp_max * (1 + 1e-6)
        assert np.all(res.v <= lim.v_max * (1 + 1e-9))
        # inside the walls with the margin (signed distance of the corridor polygon)
        sdf = np.asarray(bilinear(track.sdf, track.sdf_origin, track.sdf_resolution, res.xy))
        assert sdf.min() >= 0.3 - 0.02
        assert res.lap_time < centerline_result(track, lim).lap_time
        assert res.lap_time <= mincurv(track, lim, 0.3, iterative=True).lap_time * (1 + 2e-3)


def test_sdf_walls_match_width_walls_on_an_exact_corridor():
    """With the walls given by the corridor polygon's signed distance instead of the widths,
    the same corridor gives the same lap (the sdf is bilinear on a 5 cm grid)."""
    track = ellipse_track(n=300)
    widths = mintime(track, BOX, 0.3, step=0.25)
    walls = mintime(track, BOX, 0.3, step=0.25, walls="sdf")
    assert walls.lap_time == pytest.approx(widths.lap_time, rel=5e-3)
    sdf = np.asarray(bilinear(track.sdf, track.sdf_origin, track.sdf_resolution, walls.xy))
    assert sdf.min() >= 0.3 - 1e-6


def test_curvature_bound_forces_a_wider_circle():
    """With kappa_max below 1/R_in the innermost circle is no longer allowed: the lap
    follows the circle of radius 1/kappa_max (inside the ring) at its cornering speed."""
    r, w, margin = 5.0, 0.5, 0.3
    res = mintime(ring(r, w), BOX, margin, step=0.25, kappa_max=1 / 4.95)
    rad = np.linalg.norm(res.xy, axis=1)
    assert rad.min() >= 4.95 - 1e-3
    lap = 2 * np.pi * 4.95 / np.sqrt(BOX.a_perp_max * 4.95)
    assert res.lap_time == pytest.approx(lap, rel=5e-3)
    kappa = np.abs(res.info["a_lat"]) / res.v ** 2
    assert kappa.max() <= 1 / 4.95 * (1 + 1e-6)


def test_local_low_grip_is_between_the_uniform_cases():
    track = ellipse_track(n=300)
    low = np.where(track.xy[:, 0] > 0, 0.5, 1.0)
    full = mintime(track, BOX, 0.3, step=0.25).lap_time
    part = mintime(track, BOX, 0.3, step=0.25, scale=low).lap_time
    all_low = mintime(track, BOX, 0.3, step=0.25, scale=0.5).lap_time
    assert full < part < all_low
    # the same patch as a grip Grid in world coordinates (evaluated at the car's position)
    gx = -10.0 + 0.25 * np.arange(81)
    grid = Grid(values=np.where(gx[:, None] > 0, 0.5, 1.0) * np.ones((81, 61)),
                origin=np.array([-10.0, -7.5]), resolution=0.25)
    gridded = mintime(track, BOX, 0.3, step=0.25, scale=grid)
    assert full < gridded.lap_time < all_low
    assert gridded.lap_time == pytest.approx(part, rel=0.02)
    sig = np.asarray(bilinear(grid.values, grid.origin, grid.resolution, gridded.xy))
    assert np.all(np.abs(gridded.ax) <= BOX.a_par_max * sig + 1e-6)
    assert np.all(np.abs(gridded.info["a_lat"]) <= BOX.a_perp_max * sig + 1e-6)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="margin"):
        mintime(ring(5.0, 0.25), BOX, 0.3)
    with pytest.raises(ValueError, match="scale"):
        mintime(ring(5.0, 0.5), BOX, 0.3, scale=np.ones(7))
    with pytest.raises(ValueError, match="walls"):
        mintime(ring(5.0, 0.5), BOX, 0.3, walls="polygon")
    with pytest.raises(ValueError, match="friction"):
        mintime(ring(5.0, 0.5), BOX._replace(friction="round"), 0.3)


def square_with_walls(corner_radius, half=3.0, half_width=0.9, wall=1.0, ds=0.05, res=0.05):
    """A square lap (centerline half-size ``half``, corners rounded to ``corner_radius``) in a
    square-annulus room: the SDF is the analytic distance to the walls |x|,|y| = half -+ wall
    (sharp corners), as a map's, and the widths ``half_width`` are conservative (from_arrays
    narrows them where they exceed the corner radius). A corner of radius 0.3 m with the
    inner wall 1 m away is the kink of a real map's centerline: the car may pass beyond its
    centre of curvature."""
    a, r = half - corner_radius, corner_radius
    pts = []
    for k, (cx, cy) in enumerate([(a, a), (-a, a), (-a, -a), (a, -a)]):
        th = k * np.pi / 2 + np.linspace(0, np.pi / 2, max(int(np.pi / 2 * r / ds), 2), endpoint=False)
        pts.append(np.c_[cx + r * np.cos(th), cy + r * np.sin(th)])
        p0 = np.array([cx, cy]) + r * np.array([np.cos(th[0] + np.pi / 2), np.sin(th[0] + np.pi / 2)])
        p1 = np.array([[-a, a], [-a, -a], [a, -a], [a, a]][k]) + (p0 - [cx, cy])
        m = int(np.linalg.norm(p1 - p0) / ds)
        pts.append(p0 + np.linspace(0, 1, m, endpoint=False)[:, None] * (p1 - p0))
    xy = np.vstack(pts)
    g = np.arange(-half - wall - 0.5, half + wall + 0.5 + 1e-9, res)
    gx, gy = np.meshgrid(g, g, indexing="ij")

    def outside_box(h):   # signed distance to the square |x|, |y| <= h (> 0 outside)
        qx, qy = np.abs(gx) - h, np.abs(gy) - h
        return np.hypot(np.maximum(qx, 0), np.maximum(qy, 0)) + np.minimum(np.maximum(qx, qy), 0)

    sdf = np.minimum(-outside_box(half + wall), outside_box(half - wall))
    with warnings.catch_warnings():   # the widths narrowed at a tight corner (TrackWarning)
        warnings.simplefilter("ignore", TrackWarning)
        return Track.from_arrays(xy, np.full(len(xy), half_width), np.full(len(xy), half_width),
                                 name=f"square_r{corner_radius}", sdf=sdf,
                                 sdf_origin=np.array([g[0], g[0]]), sdf_resolution=res)


def chord_time(xy, v):
    """The lap time of nodes xy at speeds v: chord / mean speed, summed over the closed lap."""
    seg = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
    vv = np.append(v, v[0])
    return float(np.sum(seg / (0.5 * (vv[1:] + vv[:-1]))))


def test_path_lap_time_of_a_regular_polygon():
    """N nodes on a circle at constant speed: N chords of 2 R sin(pi / N) at v."""
    from jaxrace.baselines.mintime import path_lap_time
    th = np.arange(12) / 12 * 2 * np.pi
    xy = 3.0 * np.c_[np.cos(th), np.sin(th)]
    chord = 6.0 * np.sin(np.pi / 12)
    assert path_lap_time(xy, np.full(12, 2.0)) == pytest.approx(12 * chord / 2.0, rel=1e-12)
    v = 1.0 + np.arange(12) % 2    # 1, 2, 1, 2 ...: every chord at mean speed 1.5
    assert path_lap_time(xy, v) == pytest.approx(12 * chord / 1.5, rel=1e-12)


def test_sdf_frame_past_a_tight_corner_is_consistent():
    """The SDF walls let the car pass beyond the kinked centerline's centre of curvature
    (the centerline's frame folds there: the old OCP reported -6.06 s for a path of 8.09 s).
    On the smoothed reference line the lap equals its own path's chord time (0.5 %), the
    frame never folds, the nodes keep the margin, and the lap equals the one on a smooth
    centerline through the same room (the frame must not change the optimum)."""
    track = square_with_walls(0.3)
    # the corner's centre of curvature is (2.7, 2.7); the room is free (with the margin) beyond it
    assert float(bilinear(track.sdf, track.sdf_origin, track.sdf_resolution, np.array([2.4, 2.4]))) > 0.3
    kinked = mintime(track, BOX, 0.3, step=0.25, walls="sdf")
    assert kinked.info["frame_smoothing_m"] > 0
    assert kinked.info["path_lap_time"] == pytest.approx(chord_time(kinked.xy, kinked.v), rel=1e-12)
    assert kinked.lap_time == pytest.approx(kinked.info["path_lap_time"], rel=5e-3)
    nk = kinked.info["n"] * kinked.info["kappa"]
    assert nk.max() <= 0.85 + 1e-6 and kinked.info["max_n_kappa"] == pytest.approx(nk.max())
    x, y = np.abs(kinked.xy).T   # the analytic room: 2 <= max(|x|, |y|) <= 4, less the margin
    inner = np.hypot(np.maximum(x - 2.0, 0), np.maximum(y - 2.0, 0))
    assert np.all(np.maximum(x, y) <= 4.0 - 0.3 + 1e-3) and np.all(inner >= 0.3 - 2e-3)
    smooth = mintime(square_with_walls(1.0), BOX, 0.3, step=0.25, walls="sdf")
    assert smooth.lap_time == pytest.approx(smooth.info["path_lap_time"], rel=5e-3)
    assert kinked.lap_time == pytest.approx(smooth.lap_time, rel=5e-3)
    # the grip factor is carried into the smoothed frame (per track point; v_max not reached)
    half = mintime(track, BOX, 0.3, step=0.25, walls="sdf", scale=np.full(track.n_points, 0.5))
    assert half.lap_time == pytest.approx(kinked.lap_time * np.sqrt(2), rel=1e-3)


def test_guard_alone_keeps_the_centerline_frame_from_folding():
    """Without the smoothing (frame_nk=None) the guard n kappa <= nk_max holds the car on
    the near side of the kink's centre of curvature: a positive lap, close to its path's
    time (the trapezoid is coarse where the frame is compressed 7-fold), and no faster than
    the smoothed frame, which may use the room the guard closes."""
    track = square_with_walls(0.3)
    guarded = mintime(track, BOX, 0.3, step=0.25, walls="sdf", frame_nk=None, nk_max=0.85)
    assert guarded.info["frame_smoothing_m"] == 0.0 and guarded.info["guard_active"] > 0
    assert np.max(guarded.info["n"] * guarded.info["kappa"]) <= 0.85 + 1e-6
    assert guarded.lap_time == pytest.approx(guarded.info["path_lap_time"], rel=2e-2)
    free = mintime(track, BOX, 0.3, step=0.25, walls="sdf")
    assert guarded.lap_time > free.lap_time
    with pytest.raises(ValueError, match="nk_max"):
        mintime(track, BOX, 0.3, walls="sdf", nk_max=1.0)
