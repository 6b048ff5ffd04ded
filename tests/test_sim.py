"""Closed-loop laps on a built-in track: tracking within the grip, errors beyond it, crashes, batches, CasADi."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from jaxrace.grid import Grid
from jaxrace.mpc_casadi import CasadiMPC
from jaxrace.reference import reference_from_path
from jaxrace.scenarios import friction_field, parse_scenario, tightest_corners
from jaxrace.sim import SimSettings, simulate_batch, simulate_host, simulate_jit, start_state
from jaxrace.track import DEFAULT_TRACK, Track
from jaxrace.vehicle import VehicleParams

MU = 1.0
CFG = SimSettings(n_steps=220)           # 11 s: one lap of the 60 % raceline (9.4 s) and a margin
VP = VehicleParams()


@pytest.fixture(scope="module")
def setup():
    track = Track.builtin(DEFAULT_TRACK)
    # a raceline planned at 60 % of the grip: a friction-circle speed profile on the centerline
    ref = reference_from_path(track.xy, 0.6 * MU * 9.81, 0.6 * MU * 9.81, 20.0, n_samples=1000)
    sdf = Grid(jnp.asarray(track.sdf), jnp.asarray(track.sdf_origin), jnp.asarray(track.sdf_resolution))
    corner = np.asarray(track.xy)[tightest_corners(track.xy, track.curvature, 2)[1]]

    def field(factor):
        patches = [] if factor is None else [
            {"shape": "corner", "rank": 2, "radius": 1.5, "factor": factor}]
        return friction_field(parse_scenario({"mu": MU, "resolution": 0.25, "patch": patches}), track)

    return dict(track=track, ref=ref, sdf=sdf, corner=corner, field=field, x0=start_state(ref))


@pytest.fixture(scope="module")
def nominal(setup):
    s = setup
    return jax.tree.map(np.asarray, simulate_jit(s["ref"], s["field"](None), s["sdf"], s["x0"], config=CFG))


def brute_force_closest(xy_ref, p):
    """Distance to the closed polyline over all segments, and the closest sample (numpy)."""
    a, b = xy_ref, np.roll(xy_ref, -1, axis=0)
    ab = b - a
    lam = np.clip(np.sum((p - a) * ab, 1) / np.sum(ab * ab, 1), 0, 1)
    d = np.linalg.norm(p - (a + lam[:, None] * ab), axis=1)
    j = int(np.argmin(d))
    return d[j], (j if lam[j] < 0.5 else (j + 1) % len(a))


def test_raceline_at_60_percent_grip_is_tracked_within_5_cm(setup, nominal):
    lap, ref = nominal, setup["ref"]
    assert lap.lap_completed and not lap.crashed and lap.crash_index == -1
    assert float(lap.lap_time) == pytest.approx(float(ref.T), abs=0.02)
    v = lap.valid
    n_valid = int(v.sum())
    assert v[:n_valid].all() and not v[n_valid:].any()          # valid: the samples before the finish
    assert (n_valid - 1) * 0.05 < float(lap.lap_time) <= n_valid * 0.05
    assert lap.e_hat[v].max() < 0.05
    # e_hat and i_min: the exact distance to the reference polyline (all K segments)
    xy_ref = np.asarray(ref.xy)
    for n in range(0, n_valid, 7):
        d, i = brute_force_closest(xy_ref, lap.states[n, :2])
        assert lap.e_hat[n] == pytest.approx(d, abs=1e-12)
        assert lap.i_min[n] == i
    # the car stays frozen after the lap ended
    assert np.all(lap.states[n_valid:] == lap.states[n_valid])


def test_raceline_at_150_percent_of_patch_grip_leaves_large_errors_there(setup, nominal):
    s = setup
    lap = jax.tree.map(np.asarray, simulate_jit(s["ref"], s["field"](0.4), s["sdf"], s["x0"], config=CFG))
    inside = np.linalg.norm(lap.states[:, :2] - s["corner"], axis=1) < 1.5
    first = int(np.argmax(inside))
    assert inside.any() and first > 20
    assert lap.e_hat[:first].max() < 0.01                          # tracked until the patch
    np.testing.assert_allclose(lap.e_hat[:first], nominal.e_hat[:first], atol=1e-9)
    worst = int(np.argmax(np.where(lap.valid, lap.e_hat, 0)))
    assert lap.e_hat[worst] > 0.2                                  # well above 0.1 m ...
    assert first <= worst <= first + 40                            # ... in and just after the patch
    assert nominal.e_hat[first:first + 40].max() < 0.01            # and only because of the patch


def test_crash_ends_the_lap_where_the_corridor_is_left(setup):
    s = setup
    lap = jax.tree.map(np.asarray, simulate_jit(s["ref"], s["field"](0.2), s["sdf"], s["x0"], config=CFG))
    assert lap.crashed and not lap.lap_completed and np.isinf(lap.lap_time)
    ci = int(lap.crash_index)
    assert lap.valid[:ci + 1].all() and not lap.valid[ci + 1:].any()
    track = s["track"]
    nx, ny = track.sdf.shape
    gx = track.sdf_origin[0] + track.sdf_resolution * np.arange(nx)
    gy = track.sdf_origin[1] + track.sdf_resolution * np.arange(ny)
    sdf = RegularGridInterpolator((gx, gy), track.sdf)

    def clearance(x):
        return float(sdf(x[:2] + VP.lr * np.array([np.cos(x[2]), np.sin(x[2])]))[0])
    assert clearance(lap.states[ci + 1]) < 0.5 * VP.width            # out at the end of the interval
    assert min(clearance(x) for x in lap.states[:ci + 1]) >= 0.5 * VP.width


def test_vmapped_batch_equals_laps_one_by_one(setup):
    s = setup
    normal = np.array([-np.sin(float(s["x0"][2])), np.cos(float(s["x0"][2]))])
    x0s = [s["x0"], s["x0"], s["x0"].at[:2].add(0.05 * normal)]
    fields = [s["field"](None), s["field"](0.4), s["field"](0.7)]
    refs = [s["ref"], s["ref"]._replace(T=s["ref"].T * 1.1), s["ref"]]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    batch = jax.tree.map(np.asarray, simulate_batch(stack(refs), stack(fields), s["sdf"],
                                                    jnp.stack(x0s), config=CFG))
    for i in range(3):
        one = jax.tree.map(np.asarray, simulate_jit(refs[i], fields[i], s["sdf"], x0s[i], config=CFG))
        for name, a, b in zip(one._fields, batch, one):
            np.testing.assert_allclose(a[i], b, rtol=1e-9, atol=1e-9, err_msg=name)


def test_jax_and_casadi_closed_loops_agree(setup):
    """A 3 s stretch from a start 15 cm off the line: mean tracking errors within 20 %."""
    s = setup
    normal = np.array([-np.sin(float(s["x0"][2])), np.cos(float(s["x0"][2]))])
    x0 = s["x0"].at[:2].add(0.15 * normal)
    fr = s["field"](None)
    jax_lap = jax.tree.map(np.asarray, simulate_jit(s["ref"], fr, s["sdf"], x0, config=CFG))
    short = CFG._replace(n_steps=60)
    cas_lap = simulate_host(CasadiMPC(tol=1e-8), s["ref"], fr, s["sdf"], x0, config=short)
    e_j, e_c = jax_lap.e_hat[:60], cas_lap.e_hat
    assert e_c[0] == pytest.approx(0.15, abs=1e-3) and e_c[-1] < 0.01
    assert abs(e_j.mean() - e_c.mean()) < 0.2 * e_c.mean()
    assert np.abs(e_j - e_c).max() < 0.01
    # after the cold start both apply nearly the same inputs
    np.testing.assert_allclose(jax_lap.inputs[20:60], cas_lap.inputs[20:], atol=0.05)


def test_dynamic_plant_delay_and_noise_in_the_simulator():
    """The simulator drives the dynamic plant: it runs (the kinematic MPC now leaves a
    tracking error), noise is reproducible by key and exactly off without it, and a delay
    changes the lap."""
    from jaxrace import plant as dyn
    from jaxrace import sim
    from jaxrace.vehicle import uniform_friction

    track = Track.builtin("oval")
    ref = reference_from_path(jnp.asarray(track.xy), 3.0, 2.0, 4.0, n_samples=400)
    fr = uniform_friction(1.0, track.sdf_origin, np.array(track.sdf.shape) * track.sdf_resolution, 0.5)
    sdf = Grid(jnp.asarray(track.sdf), jnp.asarray(track.sdf_origin), jnp.asarray(track.sdf_resolution))
    x0 = sim.start_state(ref)

    def lap(**kw):
        cfg = sim.SimSettings(n_steps=120, plant="st_pacejka", **{k: v for k, v in kw.items() if k != "key"})
        return sim.simulate_jit(ref, fr, sdf, x0, config=cfg, plant_params=dyn.PlantParams(),
                                key=kw.get("key"))

    clean = lap()
    assert float(np.max(np.asarray(clean.e_hat)[np.asarray(clean.valid)])) > 1e-4
    a = lap(noise=True, key=jax.random.PRNGKey(1))
    b = lap(noise=True, key=jax.random.PRNGKey(1))
    c = lap(noise=True, key=jax.random.PRNGKey(2))
    np.testing.assert_array_equal(np.asarray(a.states), np.asarray(b.states))
    assert not np.allclose(np.asarray(a.states), np.asarray(c.states))
    zero = sim.simulate_jit(ref, fr, sdf, x0, config=sim.SimSettings(n_steps=120, plant="st_pacejka", noise=True),
                            plant_params=dyn.PlantParams(noise_pos=0.0, noise_heading=0.0,
                                                         noise_speed=0.0), key=jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(zero.states), np.asarray(clean.states))
    late = lap(delay=1)
    assert not np.allclose(np.asarray(late.states), np.asarray(clean.states))


def test_delay_compensation_recovers_the_undelayed_tracking_on_the_kinematic_plant():
    """On the MPC's own (kinematic) model the prediction over the delay line is exact, so a
    50 ms input delay with compensation tracks as without delay (mm-level errors), while the
    uncompensated MPC oscillates into a wall (measured: 4 of 4 laps crash on the hairpin)."""
    from jaxrace import plant as dyn
    from jaxrace import sim
    from jaxrace.vehicle import uniform_friction

    track = Track.builtin("hairpin")
    ref = reference_from_path(jnp.asarray(track.xy), 0.4 * 9.81, 0.4 * 9.81, 20.0, n_samples=1000)
    fr = uniform_friction(1.0, track.sdf_origin, np.array(track.sdf.shape) * track.sdf_resolution, 0.5)
    sdf = Grid(jnp.asarray(track.sdf), jnp.asarray(track.sdf_origin), jnp.asarray(track.sdf_resolution))
    x0 = sim.start_state(ref)

    def lap(delay, compensate):
        cfg = sim.SimSettings(n_steps=200, delay=delay, compensate=compensate)
        out = sim.simulate_jit(ref, fr, sdf, x0, config=cfg,
                               plant_params=dyn.PlantParams(delay_steps=float(delay)))
        return out, float(np.max(np.asarray(out.e_hat)[np.asarray(out.valid)]))

    _, e0 = lap(0, True)
    comp, e1 = lap(1, True)
    late, e2 = lap(1, False)
    assert not bool(comp.crashed) and e1 < 2.0 * e0 + 0.005
    assert bool(late.crashed) or e2 > 10.0 * e1


def test_progress_clock_reads_the_reference_at_the_cars_closest_point(setup):
    """``reference_time``: the lap's clock n dt_c ("time"); on "progress" the reference's own
    time at the car's foot point, t_k = k T / K for a car standing on sample k (the samples
    are uniform in time), whatever the lap's clock says."""
    from jaxrace import sim

    ref = setup["ref"]
    K, T = ref.xy.shape[0], float(ref.T)
    for k in (0, 137, 512, 901):
        pos = jnp.asarray(ref.xy[k])
        lap = sim._lap_init(ref, jnp.concatenate([pos, jnp.zeros(3)]))
        lap, _ = sim._measure(lap, 40, ref, CFG)
        t = float(sim.reference_time(lap, 40, ref, CFG._replace(clock="time")))
        assert t == pytest.approx(40 * 0.05)
        t = float(sim.reference_time(lap, 40, ref, CFG._replace(clock="progress")))
        expected = (k if k < K / 2 else k - K) * T / K      # the progress unwraps from the start
        assert t == pytest.approx(expected, abs=1e-6 * T)


def test_a_car_behind_its_plan_is_chased_on_the_clock_not_on_progress(setup):
    """A car that starts at 40 % of the reference speed falls behind its plan in the first
    second. On the lap's clock the MPC makes up the lost time: the car drives faster than the
    reference's speed where it is (measured: by 1.14 m/s) until it is back on schedule. On
    progress it converges to that speed from below (at most 0.064 m/s above it) and keeps its
    deficit (0.088 s) for the rest of the lap."""
    s = setup
    ref, fr = s["ref"], s["field"](None)
    K, T = ref.xy.shape[0], float(ref.T)
    x0 = np.asarray(s["x0"]).copy()
    x0[4] *= 0.4

    def lap(clock):
        out = jax.tree.map(np.asarray, simulate_jit(ref, fr, s["sdf"], jnp.asarray(x0),
                                                    config=CFG._replace(clock=clock)))
        assert bool(out.lap_completed) and not bool(out.crashed)
        v = out.valid
        excess = float(np.max((out.states[:, 4] - np.asarray(ref.speed)[out.i_min])[v]))
        behind = (out.t - out.i_min * T / K)[v & (out.t > 3.0)]     # [s] behind the plan
        return excess, behind

    excess, behind = lap("time")
    assert excess > 0.5 and np.max(np.abs(behind)) < 0.02
    excess, behind = lap("progress")
    assert excess < 0.1 and np.min(behind) > 0.05
