"""The MPC's dynamic single-track model ("dst"): CommonRoad's ST equations, the Riccati
structure, the solver's stationarity, and laps on the ST car."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import mpc as M
from jaxrace import plant as P
from jaxrace.config import Config, ConfigError, validate
from jaxrace.mpc_riccati import _augmented_jacobians_dst
from jaxrace.reference import reference_at, reference_from_path
from jaxrace.track import DEFAULT_TRACK, Track
from jaxrace.vehicle import VehicleParams, dst_state, dst_step, dst_dynamics, loaded_slip

PP = P.PlantParams(v_switch=1e9)
MU = 0.9
#: the MPC's car: f1tenth_gym's tyres known at MU, its CoG height for the load transfer
VP = VehicleParams(slip_front=1.0 / (MU * PP.C_Sf), slip_rear=1.0 / (MU * PP.C_Sr),
                   load_height=PP.h, yaw_inertia=PP.I / PP.m)
CFG = M.MPCConfig(model="dst")
#: a longer line search than the loop's three steps: from the feed-forward the dst model's full
#: Gauss-Newton steps overshoot (its yaw dynamics are far less linear than KS), and with step
#: lengths down to 1/100 the iterations reach the stationary point instead of stalling
CFG_LONG = CFG._replace(alphas=(1.0, 0.5, 0.25, 0.1, 0.03, 0.01))


def dst_of(x7):
    """CommonRoad's ST state (7,) -> the MPC's dst state (7,)."""
    return dst_state(P.observe(x7, PP), x7[5], x7[6])


def test_dst_dynamics_is_commonroads_single_track_in_the_mpcs_coordinates():
    """Against ``plant.st_dynamics`` (CommonRoad ST, linear tyres, load transfer by a):
    the time derivative of the dst state along the ST car's motion (chain rule through
    ``observe``, by jvp) equals ``dst_dynamics`` with the slips loaded by the same a."""
    rng = np.random.default_rng(1)
    for _ in range(30):
        x7 = jnp.asarray(rng.uniform([-5, -5, -0.35, 1.0, -3, -2, -0.15], [5, 5, 0.35, 9.5, 3, 2, 0.15]))
        u = jnp.asarray([rng.uniform(-7, 7), rng.uniform(-3, 3)])
        f7 = P.st_dynamics(x7, P.to_cr_input(u), MU, PP)
        _, dz = jax.jvp(dst_of, (x7,), (f7,))
        np.testing.assert_allclose(dst_dynamics(dst_of(x7), u, loaded_slip(VP, u[0])), dz,
                                   rtol=1e-10, atol=1e-10)


def test_dst_step_jacobian_has_the_structure_the_riccati_step_assumes():
    """``_augmented_jacobians_dst`` reads 7 forward-mode directions and fills the rest with
    zeros and ones: the result equals the dense Jacobian of the substepped RK4 step."""
    rng = np.random.default_rng(2)
    dt = CFG.dt
    for _ in range(10):
        z = jnp.asarray(rng.uniform([-9, -9, -3, -0.35, 1.0, -2, -0.15], [9, 9, 3, 0.35, 9.5, 2, 0.15]))
        u = jnp.asarray([rng.uniform(-7, 7), rng.uniform(-3, 3)])
        A, B = (np.asarray(m) for m in jax.jacfwd(dst_step, argnums=(0, 1))(z, u, VP, dt, CFG.substeps))
        jm = np.concatenate([A[:, 2:], B], axis=1).T          # jm[i, r] = d x_r / d direction_i
        A9, B9 = _augmented_jacobians_dst(jm, dt)
        A9 = np.array([[float(e) for e in row] for row in A9])
        B9 = np.array([[float(e) for e in row] for row in B9])
        np.testing.assert_allclose(A9[:7, :7], A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(B9[:7], B, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(A9[7:], 0.0)
        np.testing.assert_array_equal(B9[7:], np.eye(2))


@pytest.fixture(scope="module")
def track_ref():
    track = Track.builtin(DEFAULT_TRACK)
    return reference_from_path(track.xy, 0.6 * 9.81, 0.6 * 9.81, 20.0, n_samples=1000)


def test_dst_solve_reaches_a_stationary_point_of_its_cost(track_ref):
    """The converged iLQR inputs of the dst model are a stationary point of ``ocp_cost``
    with the same model (autodiff gradient zero in the free inputs), and they differ from
    the KS model's (the yaw dynamics change the plan)."""
    t = 2.0
    rh = M.horizon_reference(track_ref, t, CFG)
    rp = reference_at(track_ref, t)
    x5 = jnp.array([rp.xy[0] + 0.1, rp.xy[1] - 0.05, rp.heading + 0.05, 0.02, rp.speed - 0.3])
    x = dst_state(x5, rp.speed * rp.curvature + 0.2, jnp.asarray(0.02))
    w = M.MPCWeights(r_dd=1e-4)
    U0 = M.feedforward(x, rh, VP, CFG)
    U, J = jax.jit(lambda: M.solve(x, U0, U0[0], rh, w, VP, CFG_LONG, iters=40))()
    cost = lambda U: M.ocp_cost(x, U, U0[0], rh, w, VP, CFG.dt, model="dst",  # noqa: E731
                                substeps=CFG.substeps)
    assert float(J) == pytest.approx(float(cost(U)), rel=1e-12)
    g = np.asarray(jax.grad(cost)(U))
    lo, hi = np.array([-VP.a_max, -VP.delta_dot_max]), np.array([VP.a_max, VP.delta_dot_max])
    free = (np.asarray(U) > lo + 1e-6) & (np.asarray(U) < hi - 1e-6)
    assert free.sum() > 20
    assert np.max(np.abs(g[free])) < 1e-6 * max(float(J), 1.0)
    U_ks, _ = jax.jit(lambda: M.solve(x5, U0, U0[0], rh, w, VP, M.MPCConfig(), iters=40))()
    assert float(jnp.max(jnp.abs(U[:, 1] - U_ks[:, 1]))) > 1e-2


def test_dst_mpc_tracks_the_linear_st_car_it_models_closer_than_ks():
    """On CommonRoad's ST car with linear tyres at the friction the MPC knows (its own model
    but for the actuator limits and the load transfer by the applied acceleration), a lap
    planned at 60 % of the grip: the dst MPC's mean tracking error is under 1 cm and under a
    third of the KS model's (measured: 0.52 cm against 2.12 cm); with a 50 ms input delay
    its compensation predicts with its own model and stays under 2 cm (measured 1.31 cm)."""
    from jaxrace import sim
    from jaxrace.grid import Grid
    from jaxrace.vehicle import uniform_friction

    mu = 1.0
    track = Track.builtin(DEFAULT_TRACK)
    sdf = Grid(jnp.asarray(track.sdf), jnp.asarray(track.sdf_origin), jnp.asarray(track.sdf_resolution))
    fr = uniform_friction(mu, track.sdf_origin, np.array(track.sdf.shape) * track.sdf_resolution, 0.5)
    car = VP._replace(slip_front=1.0 / (mu * PP.C_Sf), slip_rear=1.0 / (mu * PP.C_Sr))
    ref = reference_from_path(track.xy, 0.6 * mu * 9.81, 0.6 * mu * 9.81, 20.0, n_samples=1000)

    def mean_error(model, delay=0):
        cfg = sim.SimSettings(n_steps=220, plant="st", mpc=M.MPCConfig(model=model), delay=delay)
        lap = sim.simulate_jit(ref, fr, sdf, sim.start_state(ref), car, M.MPCWeights(), cfg, PP)
        assert bool(lap.lap_completed) and not bool(lap.crashed)
        return float(np.mean(np.asarray(lap.e_hat)[np.asarray(lap.valid)]))

    ks, dst = mean_error("ks"), mean_error("dst")
    assert dst < 0.01 and dst < ks / 3
    assert mean_error("dst", delay=1) < 0.02


def test_dst_config_needs_a_dynamic_plant_and_known_tyres():
    base = Config()
    for sim in (dict(mpc_model="dst", plant="kinematic"), dict(mpc_model="dst", mpc_slip_mu=0.0),
                dict(mpc_model="dst", disturbance_gain=0.1), dict(mpc_model="dyn")):
        config = dataclasses.replace(base, sim=dataclasses.replace(base.sim, **sim))
        with pytest.raises(ConfigError, match="mpc_model"):
            validate(config, "my.toml")
    validate(dataclasses.replace(base, sim=dataclasses.replace(base.sim, mpc_model="dst")))


def test_the_simulator_refuses_the_dst_mpc_on_the_kinematic_plant(track_ref):
    """The kinematic plant has no yaw rate or slip to hand over (and the MPC no tyres for it)."""
    from jaxrace import sim
    with pytest.raises(ValueError, match="dynamic plant"):
        sim.simulate(track_ref, None, None, sim.start_state(track_ref),
                     config=sim.SimSettings(plant="kinematic", mpc=CFG))
