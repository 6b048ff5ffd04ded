"""Warnings the map does not act on: ``loop.held_warnings.hold_repeated`` case by case, and
``learn`` with it against ``learn`` on the same lap with that warning removed by hand."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import loop
from jaxrace.constraint_map import ConstraintMap
from jaxrace.loop.held_warnings import IMPROVED, WORSE, empty_memory, hold_repeated

E_TH, DROP, RADIUS = 0.1, 0.1, 0.5


def grid_map():
    """A 21 x 21 node map at 0.25 m from the origin (only its grid is read)."""
    shape = (21, 21)
    return ConstraintMap(M=jnp.ones(shape), V=jnp.full(shape, 0.1), origin=jnp.zeros(2),
                         resolution=0.25, a_par_nominal=jnp.asarray(5.0),
                         a_perp_nominal=jnp.asarray(7.0))


def one_warning(memory, e, m, keep=False, pos=(2.5, 2.5)):
    """hold_repeated on a lap of two samples: a warning (or not) at ``pos``, a quiet one far off."""
    e_hat = jnp.asarray([e, 0.02])
    return hold_repeated(memory, grid_map(), jnp.asarray([pos, (0.2, 0.2)]), e_hat,
                         jnp.asarray([m, 1.0]), jnp.ones(2, bool), E_TH, DROP, RADIUS, 2,
                         keep=jnp.asarray([keep, False]))


def test_the_first_warning_is_acted_on_and_remembered_within_the_radius():
    cmap = grid_map()
    e_out, mem = one_warning(empty_memory(cmap.M.shape, jnp.float64), 0.12, 0.9)
    assert float(e_out[0]) == 0.12                         # acted on: unchanged
    x = np.arange(21) * 0.25
    d = np.hypot(x[:, None] - 2.5, x[None, :] - 2.5)
    near = d <= RADIUS + 1e-9
    np.testing.assert_allclose(np.asarray(mem.M)[near], 0.9)
    np.testing.assert_allclose(np.asarray(mem.e)[near], 0.12)
    assert np.all(np.isinf(np.asarray(mem.M)[~near]))


@pytest.mark.parametrize("e,m,held,anchored", [
    (0.12, 0.80, True, False),                    # lowered by 1 - 0.8 / 0.9 > DROP, error the same
    (0.12 - IMPROVED + 0.001, 0.80, True, False),  # ... a little smaller still counts as the same
    (0.12 + WORSE - 0.001, 0.80, True, False),     # ... and a little larger
    (0.12, 0.85, False, False),                   # lowered by 5.6 % < DROP: acted on, memory kept
    (0.105, 0.80, False, True),                   # smaller by 0.015 > IMPROVED: the grip's, re-anchored
    (0.16, 0.80, False, True),                    # larger by 0.04 > WORSE: something new
    (0.12, 0.95, False, True),                    # the map rose above the first warning's factor
    (0.09, 0.50, False, False),                   # below e_th: no warning at all
])
def test_a_repeated_warning_is_held_only_if_the_map_fell_and_the_error_stayed(e, m, held, anchored):
    cmap = grid_map()
    _, first = one_warning(empty_memory(cmap.M.shape, jnp.float64), 0.12, 0.9)
    e_out, mem = one_warning(first, e, m)
    if held:
        assert E_TH * (1 - 1e-5) < float(e_out[0]) < E_TH
    else:
        assert float(e_out[0]) == e
    i = 10                                                 # the node at (2.5, 2.5)
    if anchored:
        assert (float(mem.M[i, i]), float(mem.e[i, i])) == (m, e)
    else:
        np.testing.assert_array_equal(np.asarray(mem.M), np.asarray(first.M))
        np.testing.assert_array_equal(np.asarray(mem.e), np.asarray(first.e))


def test_the_crash_is_never_held():
    cmap = grid_map()
    _, first = one_warning(empty_memory(cmap.M.shape, jnp.float64), 0.12, 0.9)
    e_out, _ = one_warning(first, 0.12, 0.8, keep=True)
    assert float(e_out[0]) == 0.12


def test_learn_with_a_held_repeat_learns_what_the_lap_without_that_warning_learns():
    """On the oval's small problem: a stadium lap whose braking zone warned once at M 1, then
    again as large at M 0.85 (below 0.9 of it): the second ``learn`` with the memory gives the
    map that ``learn`` without the memory gives for the same lap with that error set just
    below ``e_th`` by hand; without ``repeat_drop`` it lowers the map there."""
    from jaxrace.config import load
    from jaxrace.problem import RacelineProblem, loop_config
    from jaxrace.track import Track
    from test_loop import SMALL, stadium_lap, synthetic_lap

    config = loop_config(load(None, SMALL))
    on = dataclasses.replace(config, adapt=dataclasses.replace(config.adapt, repeat_drop=DROP))
    problem = RacelineProblem.create(on, Track.builtin("oval"))
    cmap = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), problem.cmap)
    ref, part = stadium_lap()
    k = int(np.flatnonzero(part == 1)[-5])                  # late in a braking zone
    lap = synthetic_lap(ref, k, e_fail=0.14)
    fb = loop.loop_gains(on).feedback
    memory = empty_memory(cmap.M.shape, jnp.float64)
    first = loop.learn(problem, cmap, ref, lap, fb, warnings=memory)
    assert first.failed and np.isfinite(np.asarray(first.warnings.M)).any()
    lowered = cmap._replace(M=cmap.M * 0.85)
    again = loop.learn(problem, lowered, ref, lap, fb, warnings=first.warnings)
    by_hand = lap._replace(e_hat=lap.e_hat.at[k].set(E_TH * (1 - 1e-6)))
    reference = loop.learn(problem, lowered, ref, by_hand, fb)
    assert not again.failed
    np.testing.assert_allclose(np.asarray(again.cmap.M), np.asarray(reference.cmap.M), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(again.cmap.V), np.asarray(reference.cmap.V), rtol=1e-12)
    off = dataclasses.replace(problem, config=config)       # repeat_drop 0: the warning acts
    acted = loop.learn(off, lowered, ref, lap, fb, warnings=first.warnings)
    assert acted.failed
    assert float(np.min(np.asarray(acted.cmap.M) - np.asarray(reference.cmap.M))) < -1e-3


def test_ramp_errors_take_the_ramp_only_far_inside_the_circle_read():
    """``ramp_errors``: four warnings of 0.15 m planned at 0.3, 0.59, 0.61 and 0.9 of a
    1.0 g circle (a_par 0, v^2 kappa = share g), one at 0.3 where the tyres read nothing, and a
    crash at 0.3: the ramp ``-2 * 0.3 * 0.05 / 0.2`` only below ``ramp_share`` 0.6 with a reading,
    the paper's ``-2 * 0.15`` elsewhere and at the crash."""
    from types import SimpleNamespace

    from jaxrace.feedback import FeedbackParams
    from jaxrace.loop.held_warnings import ramp_errors
    from jaxrace.reference import Reference
    from jaxrace.vehicle import G

    share = np.array([0.3, 0.59, 0.61, 0.9, 0.3, 0.3])
    n = share.size
    ref = Reference(xy=jnp.zeros((n, 2)), heading=jnp.zeros(n), speed=jnp.full(n, 2.0),
                    curvature=jnp.asarray(share * G / 4.0), a_par=jnp.zeros(n), T=jnp.asarray(1.0))
    lap = SimpleNamespace(i_min=jnp.arange(n))
    problem = SimpleNamespace(config=SimpleNamespace(adapt=SimpleNamespace(ramp_share=0.6)))
    fb = FeedbackParams(e_th=0.1, w_minus=-2.0, e_max=0.3)
    grip_mu = jnp.asarray([1.0, 1.0, 1.0, 1.0, np.nan, 1.0])
    crash = jnp.asarray([False] * 5 + [True])
    got = np.asarray(ramp_errors(problem, ref, lap, jnp.full(n, 0.15), fb, crash, grip_mu))
    ramp, paper = -2.0 * 0.3 * 0.05 / 0.2, -2.0 * 0.15
    np.testing.assert_allclose(got, [ramp, ramp, paper, paper, paper, paper], rtol=1e-12)
