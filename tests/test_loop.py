"""The closed loop as data: one pure lap step, batched, and the host loop around it."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import loop, optimize
from jaxrace.config import load
from jaxrace.problem import RacelineProblem, loop_config
from jaxrace.track import Track
from jaxrace.vehicle import uniform_friction

SMALL = {"optimizer": {"n_control": 16, "n_samples": 300, "generations": 10, "block": 5,
                       "polish_steps": 800},
         "adapt": {"generations_per_lap": 5, "polish_steps": 200}}


def friction(track, mu):
    extent = np.array(track.sdf.shape) * track.sdf_resolution
    return uniform_friction(mu, track.sdf_origin, extent, 0.5)


@pytest.fixture(scope="module")
def setup():
    """The small problem on the oval after its static phase (shared by the tests below)."""
    track = Track.builtin("oval")
    config = loop_config(load(None, SMALL))
    problem = RacelineProblem.create(config, track)
    static = optimize.optimize(problem)
    state = loop.init_state(problem, static.theta, static.cma_state, generations=static.generations)
    return track, config, problem.with_lap_budget(static.lap_time), state


def test_low_grip_lowers_the_map_where_the_car_slid(setup):
    """Grip of 0.5 g (4.9 m/s^2) under a plan at 7 m/s^2 lateral: the first lap slides
    (large e_hat or a crash) and the map falls below 1 on the path driven before it."""
    track, config, problem, state = setup
    new, lap = loop.run(problem, state, friction(track, 0.5), 1)
    first = lap[0]
    assert first.crashed or first.max_e_hat >= config.adapt.e_th
    assert first.failed
    # the failure halved the gain of all later progressive steps (failure_backoff)
    assert float(new.progress_scale) == config.adapt.failure_backoff == 0.5
    assert first.map_min < 1.0
    # the last metre driven before the lap ended lies in cells that were lowered
    cmap = loop.state_map(problem, new)
    from jaxrace.constraint_map import scale_at
    assert float(np.min(scale_at(cmap, jnp.asarray(first.path[-20:])))) < 1.0
    M = np.asarray(new.M)
    assert M.min() >= config.adapt.M_min and M.max() <= config.adapt.M_max


def test_high_grip_raises_the_map(setup):
    """Grip of 1.05 g: tracking stays tight, the map rises and the plan gets faster."""
    track, config, problem, state = setup
    new, laps = loop.run(problem, state, friction(track, 1.05), 2)
    assert all(not r.crashed and r.max_e_hat < config.adapt.e_th for r in laps)
    assert laps[0].map_max > 1.0
    assert laps[1].planned_lap_time < laps[0].planned_lap_time
    assert float(new.progress_scale) == 1.0   # clean laps leave the progressive gain alone
    assert int(new.lap) == 2
    assert int(new.generations) == int(state.generations) + 2 * config.adapt.generations_per_lap


def test_batched_step_equals_single_steps(setup):
    """``jax.vmap(step)`` over three friction fields gives the records of three single steps."""
    track, config, problem, state = setup
    mus = (0.6, 0.9, 1.1)
    fields = [friction(track, mu) for mu in mus]
    batch_fr = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *fields)
    batch_state = jax.tree_util.tree_map(lambda a: jnp.stack([a] * 3), state)
    b_state, b_rec = loop.batch_step(problem, batch_state, batch_fr)
    for i, fr in enumerate(fields):
        s_state, s_rec = loop.step_jit(problem, state, fr)
        for name in ("planned_lap_time", "executed_lap_time", "max_e_hat", "map_min", "map_max"):
            a, b = float(getattr(b_rec, name)[i]), float(getattr(s_rec, name))
            assert a == pytest.approx(b, rel=1e-5, abs=1e-9), (mus[i], name, a, b)
        assert bool(b_rec.crashed[i]) == bool(s_rec.crashed)
        np.testing.assert_allclose(b_state.M[i], s_state.M, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(b_state.theta[i], s_state.theta, rtol=1e-5, atol=1e-6)
    # the three grips are told apart: different maps after one lap
    assert not np.allclose(b_state.M[0], b_state.M[2])


def test_checkpoint_round_trip(setup):
    """A loop state and its laps survive the flat-array checkpoint exactly."""
    track, config, problem, state = setup
    new, laps = loop.run(problem, state, friction(track, 1.05), 1)
    arrays = loop.state_arrays(new, laps)
    back, laps_back = loop.state_from_arrays(state, arrays)
    for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert laps_back[0].executed_lap_time == laps[0].executed_lap_time
    np.testing.assert_array_equal(laps_back[0].path, laps[0].path)
    wrong = dict(arrays, state_000=np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        loop.state_from_arrays(state, wrong)


def test_wheelbase_changes_the_simulated_car(setup):
    """``vehicle.wheelbase`` reaches the simulated car: the same raceline driven with two
    wheelbases gives two different paths."""
    track, config, problem, state = setup
    fr = friction(track, 1.0)
    paths, steering = [], []
    for wb in (0.3302, 0.40):
        # the kinematic plant: steering = atan(L kappa) (the ST car adds its understeer K a_y)
        cfg = dataclasses.replace(config, vehicle=dataclasses.replace(config.vehicle, wheelbase=wb),
                                  sim=dataclasses.replace(config.sim, plant="kinematic"))
        p = dataclasses.replace(problem, config=cfg)
        ref = loop.reference_of(p, state.theta, p.cmap)
        lap = jax.jit(loop.drive)(p, ref, fr)
        paths.append(np.asarray(lap.states[:, :2]))
        steering.append(np.asarray(lap.states[:, 3]))
    # the MPC knows the car, so the path moves little; the steering it needs moves a lot
    assert np.max(np.abs(paths[0] - paths[1])) > 1e-6
    turn = np.abs(steering[0]) > 0.5 * np.abs(steering[0]).max()
    ratio = np.tan(steering[1][turn]) / np.tan(steering[0][turn])
    assert np.median(ratio) == pytest.approx(0.40 / 0.3302, rel=0.05)


def test_loop_config_sets_the_limit_model():
    """adapt.limits (default ellipse) decides the closed loop's limits."""
    cfg = load(None, SMALL)
    assert cfg.vehicle.limits == "box" and cfg.adapt.limits == "ellipse"
    assert loop_config(cfg).vehicle.combined
    keep = load(None, {"adapt": {"limits": "vehicle"}})
    assert loop_config(keep) is keep
