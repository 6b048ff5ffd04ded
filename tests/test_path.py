"""jaxrace.path: closed-path spline, arc length, tangents / curvature, resampling, area."""
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad

from jaxrace import path


def ellipse(a=6.0, b=3.5, n=800, phase=0.0):
    u = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    return np.column_stack([a * np.cos(u), b * np.sin(u)]), u


def ellipse_curvature(a, b, u):
    return a * b / (a**2 * np.sin(u) ** 2 + b**2 * np.cos(u) ** 2) ** 1.5


def test_circle_tangents_and_curvature():
    r, n = 5.0, 400
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    xy = r * np.column_stack([np.cos(th), np.sin(th)])
    tangent, kappa = path.tangents_curvature(xy)
    np.testing.assert_allclose(tangent, np.column_stack([-np.sin(th), np.cos(th)]), atol=1e-8)
    np.testing.assert_allclose(kappa, 1.0 / r, rtol=1e-4)
    np.testing.assert_allclose(path.left_normal(tangent), -xy / r, atol=1e-8)
    # clockwise: same radius, negative curvature
    _, kappa_cw = path.tangents_curvature(xy[::-1])
    np.testing.assert_allclose(kappa_cw, -1.0 / r, rtol=1e-4)


def test_ellipse_curvature_against_analytic():
    a, b = 6.0, 3.5
    xy, u = ellipse(a, b, 800)
    _, kappa = path.tangents_curvature(xy)
    np.testing.assert_allclose(kappa, ellipse_curvature(a, b, u), rtol=1e-4)
    # the formula itself on exact derivatives (numpy and JAX arrays)
    d1 = np.column_stack([-a * np.sin(u), b * np.cos(u)])
    d2 = np.column_stack([-a * np.cos(u), -b * np.sin(u)])
    np.testing.assert_allclose(path.curvature(d1, d2), ellipse_curvature(a, b, u), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(path.curvature(jnp.asarray(d1), jnp.asarray(d2))),
                               ellipse_curvature(a, b, u), rtol=1e-12)


def test_arc_length_against_quad():
    a, b = 6.0, 3.0
    xy, _ = ellipse(a, b, 500)
    perimeter = quad(lambda t: np.hypot(a * np.sin(t), b * np.cos(t)), 0, 2 * np.pi, epsabs=1e-13)[0]
    assert path.spline_length(xy) == pytest.approx(perimeter, rel=1e-8)
    # the polygon's chord length is shorter, by ~ sum h^3 kappa^2 / 24
    s, length = path.closed_arclength(xy)
    assert s[0] == 0.0 and np.all(np.diff(s) > 0)
    assert length < perimeter and length == pytest.approx(perimeter, rel=1e-4)
    np.testing.assert_allclose(path.segment_lengths(xy).sum(), length, rtol=1e-15)
    # spline arc length of every piece against quad on the spline itself
    spline, s, length = path.periodic_spline(xy)
    knots = np.append(s, length)
    pieces = path.spline_arc_lengths(spline, knots)
    for k in (0, 137, 499):
        ref = quad(lambda t: np.linalg.norm(spline(t, 1)), knots[k], knots[k + 1], epsabs=1e-14)[0]
        assert pieces[k] == pytest.approx(ref, rel=1e-10)
    np.testing.assert_allclose(spline(knots[-1]), xy[0], atol=1e-12)


def test_resampling_is_uniform_and_on_the_curve():
    a, b = 6.0, 3.0
    xy, u = ellipse(a, b, 500)
    new, (w,) = path.resample_spline(xy, 0.1, np.cos(u))
    seg = path.segment_lengths(new)
    assert seg.mean() == pytest.approx(0.1, rel=0.01)
    np.testing.assert_allclose(seg, seg.mean(), rtol=1e-3)
    np.testing.assert_allclose((new[:, 0] / a) ** 2 + (new[:, 1] / b) ** 2, 1.0, atol=1e-8)
    np.testing.assert_allclose(w, new[:, 0] / a, atol=2e-3)        # the field moves along
    with pytest.raises(ValueError, match="field of shape"):
        path.resample_spline(xy, 0.1, np.ones(3))
    with pytest.raises(ValueError, match="step"):
        path.resample_spline(xy, 0.0)
    lin, ds = path.resample_polyline(xy, 0.25)
    np.testing.assert_allclose(path.segment_lengths(lin)[:-1], ds, rtol=0.02)
    np.testing.assert_array_equal(lin[0], xy[0])


def test_signed_area_and_orientation_far_from_the_origin():
    xy, _ = ellipse(6.0, 3.5, 400)
    area = np.pi * 6.0 * 3.5
    assert path.signed_area(xy) == pytest.approx(area, rel=1e-3)
    assert path.signed_area(xy[::-1]) == pytest.approx(-area, rel=1e-3)
    # UTM-like and 1e9 m offsets: the shoelace sum about the origin cancels away (the
    # area was computed as a difference of ~1e18 m^2 terms), about the first point it does not
    for offset in (np.array([600000.0, 5340000.0]), np.array([1e9, 1e9])):
        assert path.signed_area(xy + offset) == pytest.approx(area, rel=1e-3)
        assert path.is_counter_clockwise(xy + offset) and not path.is_counter_clockwise(xy[::-1] + offset)


def test_uniform_spline_sparse_relations_and_sampler():
    rng = np.random.default_rng(4)
    m = 13
    p = rng.normal(size=m)
    d1, d2 = path.periodic_spline_operators(m)
    t, s, p1, q1 = path.periodic_spline_sparse(m)
    mm = np.linalg.solve(t.toarray(), s @ p)
    np.testing.assert_allclose(mm, d2 @ p, atol=1e-12)
    np.testing.assert_allclose(p1 @ p + q1 @ mm, d1 @ p, atol=1e-12)
    b0, _, _ = path.periodic_spline_sampler(m, 5)
    np.testing.assert_allclose(path.sample_uniform_spline(p, 5), b0 @ p, atol=1e-12)
    pts = rng.normal(size=(m, 2))
    np.testing.assert_allclose(path.sample_uniform_spline(pts, 3), path.periodic_spline_sampler(m, 3)[0] @ pts,
                               atol=1e-12)


def test_smoothing_removes_rounding_noise_only():
    r = 151.0 / (2 * np.pi)            # a 151 m ring, 1000 points, written with 4 decimals
    th = np.linspace(0, 2 * np.pi, 1000, endpoint=False)
    exact = r * np.column_stack([np.cos(th), np.sin(th)])
    rounded = np.round(exact, 4)
    _, k_raw = path.tangents_curvature(rounded)
    assert 1.0 / np.abs(k_raw).max() < 0.8 * r       # the spline turns 0.1 mm of rounding into curvature
    smooth = path.smooth_closed(rounded, 1e-4 / np.sqrt(12.0))
    assert np.sqrt(np.mean(np.sum((smooth - rounded) ** 2, axis=1) / 2)) == pytest.approx(1e-4 / np.sqrt(12), rel=1e-3)
    _, k = path.tangents_curvature(smooth)
    np.testing.assert_allclose(k, 1.0 / r, rtol=0.01)
    assert path.smooth_closed(rounded, 0.0) is not None
    np.testing.assert_array_equal(path.smooth_closed(rounded, 0.0), rounded)
    # an exact ellipse is left as it is (it is its own best fit within the noise)
    xy, u = ellipse(6.0, 3.5, 800)
    _, k = path.tangents_curvature(path.smooth_closed(np.round(xy, 4), 1e-4 / np.sqrt(12.0)))
    np.testing.assert_allclose(k, ellipse_curvature(6.0, 3.5, u), rtol=2e-3)


@pytest.mark.parametrize("n", [3, 4, 9, 400])
def test_periodic_cubic_equals_scipy_periodic_cubic_spline(n):
    """``path.periodic_cubic`` (our banded solve) against scipy's periodic ``CubicSpline``:
    points and derivatives 0..3 inside and outside the period (wrapped), any input shape."""
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng(n)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 2.0, n))]) + 3.0
    y = rng.normal(size=(n + 1, 2))
    y[-1] = y[0]
    ref, ours = CubicSpline(t, y, bc_type="periodic"), path.periodic_cubic(t, y)
    u = rng.uniform(t[0] - t[-1], 2 * t[-1], (50, 3))
    for nu in range(4):
        want = ref(u, nu)
        np.testing.assert_allclose(ours(u, nu), want, rtol=0, atol=1e-12 * np.abs(want).max())
    np.testing.assert_allclose(ours(t[-1]), y[0], atol=1e-13)
    with pytest.raises(ValueError, match="derivative order"):
        ours(u, 4)
