"""The closed loop on a demo track: learning from a lap, and resuming a stopped run."""
import numpy as np
import pytest

from jaxrace import adapt
from jaxrace.config import load
from jaxrace.track import Track
from jaxrace.vehicle import uniform_friction

SMALL = {"optimizer": {"n_control": 16, "n_samples": 300, "generations": 10, "block": 5,
                       "polish_steps": 800},
         "adapt": {"generations_per_lap": 5}}


def friction(track, mu):
    extent = np.array(track.sdf.shape) * track.sdf_resolution
    return uniform_friction(mu, track.sdf_origin, extent, 0.5)


@pytest.fixture(scope="module")
def track():
    return Track.builtin("oval")


def test_low_grip_lowers_the_map_where_the_car_slid(track, tmp_path):
    """Grip of 0.5 g (4.9 m/s^2) under a plan at 7 m/s^2 lateral: the first lap slides
    (large e_hat or a crash) and the map falls below 1 on the path driven before it."""
    config = load(None, SMALL)
    res = adapt.adapt(track, friction(track, 0.5), config, laps=1, progress=False, out_dir=tmp_path)
    first = res.laps[0]
    assert first.crashed or first.max_e_hat >= config.adapt.e_th
    # the failure halved the gain of all later progressive steps (failure_backoff)
    z = np.load(tmp_path / "adapt_checkpoint.npz")
    assert float(z["progress_scale"]) == config.adapt.failure_backoff == 0.5
    assert first.map_min < 1.0
    # the last metre driven before the lap ended lies in cells that were lowered
    path = res.paths[0]
    end = path[-20:]
    m_end = np.asarray(res.constraint_map.lookup(end))
    assert m_end.min() < 1.0
    # the learned map is lower where the car drove, never above its bound
    M = np.asarray(res.constraint_map.M)
    assert M.min() >= config.adapt.M_min and M.max() <= config.adapt.M_max


def test_high_grip_raises_the_map(track):
    """Grip of 1.05 g: tracking stays tight, the map rises and the plan gets faster."""
    config = load(None, SMALL)
    res = adapt.adapt(track, friction(track, 1.05), config, laps=2, progress=False)
    assert all(not r.crashed and r.max_e_hat < config.adapt.e_th for r in res.laps)
    assert res.laps[0].map_max > 1.0
    assert res.laps[1].planned_lap_time < res.laps[0].planned_lap_time


def test_resume_continues_where_it_stopped(track, tmp_path):
    config = load(None, SMALL)
    fr = friction(track, 1.05)
    a = adapt.adapt(track, fr, config, laps=1, out_dir=tmp_path, progress=False)
    b = adapt.adapt(track, fr, config, laps=2, out_dir=tmp_path, resume=True, progress=False)
    assert len(b.laps) == 2
    assert b.laps[0] == a.laps[0]          # lap 1 restored from the checkpoint, not re-driven
    assert b.feedback_start == a.feedback_start
    # clean laps (no e_hat >= e_th, no crash) leave the progressive gain untouched
    assert all(not r.crashed and r.max_e_hat < config.adapt.e_th for r in b.laps)
    assert float(np.load(tmp_path / "adapt_checkpoint.npz")["progress_scale"]) == 1.0
    np.testing.assert_array_equal(b.history[:len(a.history)], a.history)


def test_loop_config_sets_the_limit_model_and_checks_the_static_phase(track):
    """adapt.limits (default ellipse) decides the closed loop's limits; a static raceline
    planned with other limits is refused with a clear message, not silently mixed."""
    from types import SimpleNamespace

    cfg = load(None, SMALL)
    assert cfg.vehicle.limits == "box" and cfg.adapt.limits == "ellipse"
    assert adapt.loop_config(cfg).vehicle.combined
    keep = load(None, {"adapt": {"limits": "vehicle"}})
    assert adapt.loop_config(keep) is keep
    with pytest.raises(ValueError, match="planned with 'box' limits"):
        adapt.adapt(track, friction(track, 1.0), cfg, laps=1, progress=False,
                    static=SimpleNamespace(config=cfg))
