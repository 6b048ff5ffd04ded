"""Constraint map: grid layout, lookup against scipy, and no recompilation on new values."""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from jaxrace.constraint_map import ConstraintMap, limits_at, scale_at, with_scale


def test_create_covers_the_box_plus_pad():
    cmap = ConstraintMap.create((-3.0, 1.0, 4.1, 2.0), resolution=0.25, pad=0.5, M0=0.9, V0=0.2,
                                a_par_nominal=4.0, a_perp_nominal=6.5)
    np.testing.assert_allclose(np.asarray(cmap.origin), [-3.5, 0.5])
    xn, yn = cmap.node_xy()
    assert xn[0] == -3.5 and xn[-1] >= 4.6 and xn[-2] < 4.6
    assert yn[-1] >= 2.5 and yn[-2] < 2.5
    assert cmap.M.shape == (len(xn), len(yn)) == cmap.V.shape
    assert np.all(np.asarray(cmap.M) == 0.9) and np.all(np.asarray(cmap.V) == 0.2)
    assert float(cmap.a_par_nominal) == 4.0 and float(cmap.a_perp_nominal) == 6.5
    # from points, and from a Track-like object (its walls set the box)
    pts = np.array([[0.0, 0.0], [2.0, 3.0], [-1.0, 1.0]])
    a = ConstraintMap.create(pts, pad=0.0)
    np.testing.assert_allclose(np.asarray(a.origin), [-1.0, 0.0])
    track = SimpleNamespace(xy=pts, left_boundary=pts + 1.0, right_boundary=pts - 1.0)
    b = ConstraintMap.create(track, pad=0.0)
    np.testing.assert_allclose(np.asarray(b.origin), [-2.0, -1.0])
    assert b.node_xy()[0][-1] >= 3.0 and b.node_xy()[1][-1] >= 4.0


@pytest.mark.parametrize("bad,match", [((0, 0, -1, 1), "xmin <= xmax"), (np.zeros((3, 3)), "shape"),
                                       ((0, 0, np.inf, 1), "finite")])
def test_create_rejects_bad_bounds(bad, match):
    with pytest.raises(ValueError, match=match):
        ConstraintMap.create(bad)


def test_create_rejects_bad_settings():
    with pytest.raises(ValueError, match="resolution"):
        ConstraintMap.create((0, 0, 1, 1), resolution=0.0)
    with pytest.raises(ValueError, match="a_perp_nominal"):
        ConstraintMap.create((0, 0, 1, 1), a_perp_nominal=-1.0)


def test_lookup_equals_scipy_regular_grid_interpolator():
    rng = np.random.default_rng(0)
    cmap = ConstraintMap.create((-4.0, -2.0, 5.0, 3.0), resolution=0.3)
    M = rng.uniform(0.2, 1.8, cmap.M.shape)
    cmap = with_scale(cmap, M)
    xn, yn = cmap.node_xy()
    rgi = RegularGridInterpolator((xn, yn), M)
    q = np.c_[rng.uniform(xn[0], xn[-1], 500), rng.uniform(yn[0], yn[-1], 500)]
    q = np.vstack([q, np.c_[xn[3], yn[5]]])  # a node exactly
    np.testing.assert_allclose(np.asarray(scale_at(cmap, jnp.asarray(q))), rgi(q), rtol=1e-13, atol=1e-13)
    # outside the grid: the value at the nearest border point
    out = np.array([[xn[0] - 3.0, 0.1], [xn[-1] + 1.0, yn[-1] + 2.0]])
    clipped = np.c_[np.clip(out[:, 0], xn[0], xn[-1]), np.clip(out[:, 1], yn[0], yn[-1])]
    np.testing.assert_allclose(np.asarray(scale_at(cmap, jnp.asarray(out))), rgi(clipped), rtol=1e-13)
    a_par, a_perp = limits_at(cmap, jnp.asarray(q))
    np.testing.assert_allclose(np.asarray(a_par), rgi(q) * float(cmap.a_par_nominal), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(a_perp), rgi(q) * float(cmap.a_perp_nominal), rtol=1e-13)


def test_changing_the_map_retraces_nothing():
    traces = []

    @jax.jit
    def f(cmap, xy):
        traces.append(1)  # runs only while tracing
        a_par, a_perp = limits_at(cmap, xy)
        return jnp.sum(a_par + a_perp)

    cmap = ConstraintMap.create((-2.0, -2.0, 2.0, 2.0))
    xy = jnp.asarray(np.random.default_rng(1).uniform(-2, 2, (40, 2)))
    values = []
    for k in range(4):
        new = cmap._replace(M=cmap.M * (0.5 + 0.25 * k), V=cmap.V + k,
                            a_par_nominal=cmap.a_par_nominal + k)
        values.append(float(f(new, xy)))
    assert len(traces) == 1
    assert len(set(values)) == 4  # the new values were used, not baked-in constants
    with pytest.raises(ValueError, match="shape"):
        with_scale(cmap, np.ones((3, 3)))


def test_bilinear_degenerate_grids_and_nan_points_stay_in_bounds():
    """One-row/one-column grids and NaN points: the flat gathers must never read outside the
    grid (they skip bounds handling), so these give the clamped value or NaN, never garbage."""
    from jaxrace.grid import bilinear
    row = np.array([[1.0, 2.0, 4.0]])                     # NX = 1
    q = np.array([[0.0, 0.5], [5.0, 1.5], [-3.0, 9.0]])
    np.testing.assert_allclose(np.asarray(bilinear(row, np.zeros(2), 1.0, q)), [1.5, 3.0, 4.0])
    np.testing.assert_allclose(np.asarray(bilinear(row.T, np.zeros(2), 1.0, q[:, ::-1])), [1.5, 3.0, 4.0])
    grid = np.arange(12.0).reshape(3, 4)
    out = np.asarray(bilinear(grid, np.zeros(2), 0.5, np.array([[np.nan, 0.2], [0.5, 0.5]])))
    assert np.isnan(out[0]) and out[1] == grid[1, 1]
    # gradient w.r.t. the grid values (the gathers' transpose) equals the bilinear weights
    g = jax.grad(lambda v: bilinear(v, jnp.zeros(2), 0.5, jnp.array([[0.25, 0.75]]))[0])(jnp.asarray(grid))
    expect = np.zeros_like(grid)
    expect[0, 1] = expect[0, 2] = expect[1, 1] = expect[1, 2] = 0.25
    np.testing.assert_allclose(np.asarray(g), expect)


def test_bilinear_np_matches_scipy_and_the_jax_lookup_inside_and_outside_the_grid():
    """The host-side lookup (``grid.bilinear_np``) against scipy's order-1 map_coordinates with
    clamping (mode "nearest"), and against the jitted ``grid.bilinear``, on points inside
    and outside the grid; a one-row grid too."""
    from scipy.ndimage import map_coordinates

    from jaxrace.grid import bilinear, bilinear_np
    rng = np.random.default_rng(7)
    origin, res = np.array([-1.0, 2.0]), 0.25
    for shape in ((12, 9), (1, 6)):
        values = rng.standard_normal(shape)
        xy = origin + rng.uniform(-1.0, 4.0, (200, 2))
        g = (xy - origin) / res
        ref = map_coordinates(values, [g[:, 0], g[:, 1]], order=1, mode="nearest")
        np.testing.assert_allclose(bilinear_np(values, origin, res, xy), ref, atol=1e-12)
        np.testing.assert_allclose(bilinear_np(values, origin, res, xy),
                                   np.asarray(bilinear(values, origin, res, xy)), atol=1e-12)
