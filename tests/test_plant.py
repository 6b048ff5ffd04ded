"""Dynamic single-track plant: CommonRoad ST oracle, Magic-Formula tyres, RK4, delay, noise, footprint."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from vehiclemodels.parameters_vehicle1 import parameters_vehicle1
from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

from jaxrace.grid import Grid, node_coordinates
from jaxrace.plant import (DelayLine, PlantParams, constrain_input, delay_init, delay_push, footprint_clearance,
                           footprint_points, from_cr_input, from_kinematic, magic_formula,
                           noisy_observation, observe, pacejka_dynamics, plant_step, spun,
                           st_dynamics, steady_cornering, to_cr_input)
from jaxrace.vehicle import VehicleParams, ks_dynamics, loaded_slip, uniform_friction

P = PlantParams()
G = 9.81


def commonroad_params(p: PlantParams, mu: float, c_s: float):
    """CommonRoad parameter object with the plant's numbers: its ST model has one C_S = -p_ky1 / p_dy1."""
    cp = parameters_vehicle1()
    cp.a, cp.b, cp.h_s, cp.m, cp.I_z = p.lf, p.lr, p.h, p.m, p.I
    cp.steering.min, cp.steering.max = p.s_min, p.s_max
    cp.steering.v_min, cp.steering.v_max = p.sv_min, p.sv_max
    lon = cp.longitudinal
    lon.v_min, lon.v_max, lon.v_switch, lon.a_max = p.v_min, p.v_max, p.v_switch, p.a_max
    cp.tire.p_dy1 = mu
    cp.tire.p_ky1 = -c_s * mu
    return cp


def random_states(seed, n, p: PlantParams):
    """States/inputs over (and beyond) the valid range: low speed, reverse, v_switch, stops, limits."""
    rng = np.random.default_rng(seed)
    x = np.empty((n, 7))
    x[:, 0:2] = rng.uniform(-10, 10, (n, 2))
    x[:, 2] = rng.uniform(p.s_min, p.s_max, n)
    x[:, 3] = rng.uniform(0.1, 15.0, n)
    x[:, 4] = rng.uniform(-math.pi, math.pi, n)
    x[:, 5] = rng.uniform(-4, 4, n)
    x[:, 6] = rng.uniform(-0.5, 0.5, n)
    k = n // 10
    x[:k, 3] = rng.uniform(-0.1, 0.1, k)                                 # kinematic branch
    x[k:2 * k, 3] = rng.uniform(p.v_min, -0.1, k)                        # reverse, dynamic
    x[2 * k:3 * k, 3] = rng.choice([p.v_min, p.v_max, p.v_switch, 0.1, -0.1], k)
    x[3 * k:4 * k, 2] = rng.choice([p.s_min, p.s_max], k)                # steering at the stops
    x[4 * k:5 * k, 2] = rng.choice([p.s_min, p.s_max], k)
    x[4 * k:5 * k, 3] = rng.uniform(-0.1, 0.1, k)                        # ... at low speed
    u = rng.uniform([1.3 * p.sv_min, -1.3 * p.a_max], [1.3 * p.sv_max, 1.3 * p.a_max], (n, 2))
    u[5 * k:6 * k, 0] = 0.0                                              # zero rate at a stop
    x[5 * k:6 * k, 2] = rng.choice([p.s_min, p.s_max], k)
    mu = rng.uniform(0.2, 1.3, n)
    return x, u, mu


def f1tenth_st_dynamic_branch(x, u, mu, p: PlantParams):
    """f1tenth_gym's ST dynamic branch (CommonRoad's equations with separate C_Sf, C_Sr), inputs admissible."""
    g, lf, lr, h, m, I, C_Sf, C_Sr = G, p.lf, p.lr, p.h, p.m, p.I, p.C_Sf, p.C_Sr
    return np.array([
        x[3] * np.cos(x[6] + x[4]), x[3] * np.sin(x[6] + x[4]), u[0], u[1], x[5],
        -mu * m / (x[3] * I * (lr + lf)) * (lf ** 2 * C_Sf * (g * lr - u[1] * h)
                                           + lr ** 2 * C_Sr * (g * lf + u[1] * h)) * x[5]
        + mu * m / (I * (lr + lf)) * (lr * C_Sr * (g * lf + u[1] * h) - lf * C_Sf * (g * lr - u[1] * h)) * x[6]
        + mu * m / (I * (lr + lf)) * lf * C_Sf * (g * lr - u[1] * h) * x[2],
        (mu / (x[3] ** 2 * (lr + lf)) * (C_Sr * (g * lf + u[1] * h) * lr - C_Sf * (g * lr - u[1] * h) * lf) - 1)
        * x[5]
        - mu / (x[3] * (lr + lf)) * (C_Sr * (g * lf + u[1] * h) + C_Sf * (g * lr - u[1] * h)) * x[6]
        + mu / (x[3] * (lr + lf)) * (C_Sf * (g * lr - u[1] * h)) * x[2]])


_st_batch = jax.jit(jax.vmap(st_dynamics, (0, 0, 0, None)))
_pac_batch = jax.jit(jax.vmap(pacejka_dynamics, (0, 0, 0, None)))


@pytest.mark.parametrize("c_s", [P.C_Sf, P.C_Sr])
def test_st_equals_commonroad_vehicle_dynamics_st(c_s):
    # CommonRoad switches to its kinematic branch below 0.1 m/s: use its threshold here
    p = P._replace(C_Sf=c_s, C_Sr=c_s, v_kin=0.1)
    x, u, mu = random_states(0, 1000, p)
    ours = np.asarray(_st_batch(x, u, mu, p))
    cp = commonroad_params(p, 1.0, c_s)
    ref = np.empty_like(ours)
    for i in range(len(x)):
        cp.tire.p_dy1, cp.tire.p_ky1 = mu[i], -c_s * mu[i]          # the friction of sample i
        ref[i] = vehicle_dynamics_st(list(x[i]), list(u[i]), cp)
    assert np.sum(np.abs(x[:, 3]) < 0.1) >= 150                          # the kinematic switch is hit
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)


def test_st_with_separate_front_and_rear_stiffness_equals_f1tenth_gym_formula():
    x, u, mu = random_states(1, 400, P)
    keep = np.abs(x[:, 3]) >= P.v_kin
    x, u, mu = x[keep], u[keep], mu[keep]
    u_adm = np.asarray(jax.vmap(constrain_input, (0, 0, None))(x, u, P))
    ref = np.array([f1tenth_st_dynamic_branch(x[i], u_adm[i], mu[i], P) for i in range(len(x))])
    np.testing.assert_allclose(np.asarray(_st_batch(x, u, mu, P)), ref, rtol=1e-9, atol=1e-9)


def _small_slip_states(scale, n=200, seed=3):
    """Dynamic-branch states whose slip angles are at most ~scale [rad]."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(2.0, 10.0, n)
    r = rng.uniform(-1, 1, n) * scale * v / P.lf
    beta = rng.uniform(-1, 1, n) * scale
    delta = rng.uniform(-1, 1, n) * scale
    x = np.stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), delta, v,
                  rng.uniform(-3, 3, n), r, beta], -1)
    u = np.stack([rng.uniform(-1, 1, n), rng.uniform(-5, 5, n)], -1)
    return x, u, np.full(n, P.mu)


def test_pacejka_reduces_to_linear_st_for_small_slip():
    rel = []
    for scale in [1e-2, 1e-3, 1e-4]:
        x, u, mu = _small_slip_states(scale)
        fs, fp = np.asarray(_st_batch(x, u, mu, P)), np.asarray(_pac_batch(x, u, mu, P))
        np.testing.assert_array_equal(fp[:, :5], fs[:, :5])
        # the tyre-force terms: yaw acceleration and lateral acceleration / v = beta' + psi_dot
        tyre_s = np.stack([fs[:, 5], fs[:, 6] + x[:, 5]], -1)
        tyre_p = np.stack([fp[:, 5], fp[:, 6] + x[:, 5]], -1)
        rel.append(np.max(np.linalg.norm(tyre_p - tyre_s, axis=1) / np.linalg.norm(tyre_s, axis=1)))
    assert rel[1] < 1e-4                                 # alpha ~ 1e-3 rad (brief: < 1e-3)
    assert 50 < rel[0] / rel[1] < 200 and 50 < rel[1] / rel[2] < 200      # O(alpha^2)
    # the normalised Magic Formula has slope B C at 0 and the defaults give B C = C_S
    a = 1e-7
    assert float(magic_formula(a, P.B_f, P.C_f, P.E_f)) / a == pytest.approx(P.C_Sf, rel=1e-10)
    assert float(magic_formula(a, P.B_r, P.C_r, P.E_r)) / a == pytest.approx(P.C_Sr, rel=1e-10)


def test_pacejka_lateral_acceleration_never_exceeds_mu_g_while_linear_does():
    x, u, mu = random_states(4, 500, P)
    x[:, 3] = np.abs(x[:, 3]) + P.v_kin                  # dynamic branch
    fp, fs = np.asarray(_pac_batch(x, u, mu, P)), np.asarray(_st_batch(x, u, mu, P))
    a_lat_p = x[:, 3] * (fp[:, 6] + x[:, 5])             # (F_yf + F_yr) / m
    a_lat_s = x[:, 3] * (fs[:, 6] + x[:, 5])
    assert np.all(np.abs(a_lat_p) <= mu * G * (1 + 1e-12))
    assert np.mean(np.abs(a_lat_s) > mu * G) > 0.3


def _rollout(model, n, dt, p=P, friction_mu=None):
    friction = uniform_friction(p.mu if friction_mu is None else friction_mu, [-50.0, -50.0],
                                [100.0, 100.0], 10.0)

    @jax.jit
    def run(x0, u):
        def body(x, _):
            x = plant_step(x, u, friction, p, dt, model)
            return x, x
        return jax.lax.scan(body, x0, None, length=n)
    return run


@pytest.mark.parametrize("model,rhs", [("st", st_dynamics), ("st_pacejka", pacejka_dynamics)])
def test_rk4_plant_step_matches_solve_ivp_over_one_second(model, rhs):
    # from the kinematic manifold at 3 m/s, accelerating and steering in: the slip transients
    # (eigenvalues -25 ... -60 1/s at this speed) are excited; delta stays inside the stops
    x0 = from_kinematic(jnp.array([0.0, 0.0, 0.3, 0.05, 3.0]), P)
    u = jnp.array([1.0, 0.2])                            # [a, delta_dot]
    f = jax.jit(lambda x: rhs(x, to_cr_input(u), P.mu, P))
    sol = solve_ivp(lambda t, x: np.asarray(f(x)), (0.0, 1.0), np.asarray(x0), method="DOP853",
                    rtol=1e-12, atol=1e-12)
    ref = sol.y[:, -1]
    err = {}
    for dt in (0.01, 0.005):
        x1, _ = _rollout(model, int(round(1.0 / dt)), dt)(x0, u)
        err[dt] = np.max(np.abs(np.asarray(x1) - ref))
    # RK4's global error is O(dt^4): at 0.01 s measured 1e-7 (yaw rate), 2e-9 m (position);
    # 1e-6 leaves a 10x margin, and halving dt must cut it ~16x (fourth order)
    assert err[0.01] < 1e-6
    assert 10 < err[0.01] / err[0.005] < 24


def test_steady_state_yaw_rate_and_slip_match_linear_bicycle_formula():
    # linear bicycle model at a = 0: delta = L r / v + K v r, K = (1/C_Sf - 1/C_Sr) / (mu g)
    # (the understeer gradient [rad/(m/s^2)], > 0: f1tenth's car understeers);
    # beta = r (lr / v - v / (mu C_Sr g)) from the rear slip angle
    delta = 0.1
    x0 = from_kinematic(jnp.array([0.0, 0.0, 0.0, delta, 3.0]), P)
    v = float(x0[3])                                     # CoG speed (3 m/s at the rear axle)
    L = P.wheelbase
    K = (1.0 / P.C_Sf - 1.0 / P.C_Sr) / (P.mu * G)
    assert K > 0
    r_ss = v * delta / (L + K * v * v)
    beta_ss = r_ss * (P.lr / v - v / (P.mu * P.C_Sr * G))
    xs, _ = _rollout("st", 300, 0.01)(x0, jnp.array([0.0, 0.0]))
    assert float(xs[5]) == pytest.approx(r_ss, rel=1e-9)
    assert float(xs[6]) == pytest.approx(beta_ss, rel=1e-9)
    assert r_ss < v * math.tan(delta) / L               # below the kinematic yaw rate
    # the Magic-Formula tyres are softer away from zero slip: still less yaw rate
    xp, _ = _rollout("st_pacejka", 300, 0.01)(x0, jnp.array([0.0, 0.0]))
    assert float(xp[5]) < r_ss


@pytest.mark.parametrize("mu", [1.1, 0.6])
def test_braking_st_car_loses_straight_line_stability_at_the_bicycle_critical_speed(mu):
    """Under braking the load moves forward: the linear-tyre ST car oversteers once
    ``C_r lr < C_f lf`` (per-axle stiffness ``mu C_S Fz``, ``Fz_f = m (g lr - a h) / L``,
    ``Fz_r = m (g lf + a h) / L``) and is unstable in yaw above the bicycle model's critical
    speed ``v_c^2 = C_f C_r L^2 / (m (C_f lf - C_r lr))``. The sign of the largest real
    eigenvalue of the (yaw rate, slip) Jacobian of ``st_dynamics`` flips there. Why it
    matters: f1tenth_gym's car braking at 5 m/s^2 is unstable above 7.3 m/s at mu 1.1
    (benchmarks/README.md), which the kinematic MPC does not model."""
    L, m = P.lf + P.lr, P.m

    def growth(v, a):
        def f(z):
            return st_dynamics(jnp.array([0.0, 0.0, 0.0, v, 0.0, z[0], z[1]]), jnp.array([0.0, a]),
                               mu, P)[5:7]
        return float(np.max(np.linalg.eigvals(np.asarray(jax.jacfwd(f)(jnp.zeros(2)))).real))

    for a in (-3.0, -5.0, -8.0):
        C_f = mu * P.C_Sf * m * (G * P.lr - a * P.h) / L
        C_r = mu * P.C_Sr * m * (G * P.lf + a * P.h) / L
        assert C_f * P.lf > C_r * P.lr                  # oversteer under this braking
        v_c = math.sqrt(C_f * C_r * L * L / (m * (C_f * P.lf - C_r * P.lr)))
        assert growth(0.999 * v_c, a) < 0 < growth(1.001 * v_c, a)
    # coasting, the car understeers: stable at any speed
    C_f, C_r = P.C_Sf * G * P.lr, P.C_Sr * G * P.lf
    assert C_f * P.lf < C_r * P.lr and growth(20.0, 0.0) < 0


def _linear_bicycle_steady_state(v, r, p=P, mu=None):
    """Steering and body slip of the linear bicycle in steady cornering at CoG speed v and yaw
    rate r (a = 0): delta = L r / v + K v r, beta = r (lr / v - v / (mu C_Sr g))."""
    mu = p.mu if mu is None else mu
    K = (1.0 / p.C_Sf - 1.0 / p.C_Sr) / (mu * G)
    return p.wheelbase * r / v + K * v * r, r * (p.lr / v - v / (mu * p.C_Sr * G))


@pytest.mark.parametrize("model", ["st", "st_pacejka"])
def test_steady_cornering_start_is_an_equilibrium_of_the_plant(model):
    # a flying start on a 4 m circle at 5 m/s: started from the kinematic state the car settles
    # (the first half second of a lap); from steady_cornering it holds yaw rate and slip
    kappa, mu = 0.25, 0.9
    x7 = from_kinematic(jnp.array([0.0, 0.0, 0.3, math.atan(P.wheelbase * kappa), 5.0]), P)
    xs = steady_cornering(x7, kappa, mu, P, model)
    rhs = st_dynamics if model == "st" else pacejka_dynamics
    f = rhs(xs, jnp.zeros(2), mu, P)
    assert abs(float(f[5])) < 1e-9 and abs(float(f[6])) < 1e-9
    assert float(xs[5]) == pytest.approx(float(x7[3]) * math.cos(float(xs[6])) * kappa, rel=1e-12)
    np.testing.assert_array_equal(np.asarray(xs)[[0, 1, 3, 4]], np.asarray(x7)[[0, 1, 3, 4]])
    if model == "st":   # the linear bicycle's closed form (an independent reference)
        delta, beta = _linear_bicycle_steady_state(float(xs[3]), float(xs[5]), mu=mu)
        assert float(xs[2]) == pytest.approx(delta, rel=1e-9)
        assert float(xs[6]) == pytest.approx(beta, rel=1e-9)
    held, _ = _rollout(model, 100, 0.01, friction_mu=mu)(xs, jnp.zeros(2))
    assert float(held[5]) == pytest.approx(float(xs[5]), rel=1e-6)
    assert float(steady_cornering(x7.at[3].set(0.2), kappa, mu, P, model)[6]) == float(x7[6])


def test_slip_aware_ks_model_predicts_the_st_rear_axle_in_steady_cornering():
    # the MPC's KS model with the ST tyres' steady slip (vehicle.ks_dynamics, slip = 1/(mu C_S))
    # against the ST plant settled on a circle: the rear axle's yaw rate and its outward drift
    # (the plain KS model predicts no drift and 8-40 % more yaw rate)
    model = VehicleParams(lf=P.lf, lr=P.lr, slip_front=1.0 / (P.mu * P.C_Sf),
                          slip_rear=1.0 / (P.mu * P.C_Sr))
    for v_rear, delta in [(3.0, 0.1), (5.0, 0.1), (7.0, 0.05)]:
        x7 = from_kinematic(jnp.array([0.0, 0.0, 0.0, delta, v_rear]), P)
        xs, _ = _rollout("st", 400, 0.01)(x7, jnp.zeros(2))          # settled at fixed delta
        r, beta, v = float(xs[5]), float(xs[6]), float(xs[3])
        drift_st = -(v * math.sin(beta) - P.lr * r)                    # rear axle, outward [m/s]
        x5 = observe(xs, P)
        f = ks_dynamics(x5, jnp.zeros(2), model)
        th = float(x5[2])
        drift_ks = float(f[0]) * math.sin(th) - float(f[1]) * math.cos(th)
        assert float(f[2]) == pytest.approx(r, rel=5e-3)
        assert drift_ks == pytest.approx(drift_st, rel=3e-2)
        plain = ks_dynamics(x5, jnp.zeros(2), VehicleParams(lf=P.lf, lr=P.lr))
        assert abs(float(plain[2]) - r) > 10 * abs(float(f[2]) - r)
    # without slip the model is CommonRoad's KS (tests/test_vehicle.py) exactly
    x5 = jnp.array([1.0, 2.0, 0.3, 0.2, 6.0])
    np.testing.assert_array_equal(np.asarray(ks_dynamics(x5, jnp.ones(2), VehicleParams())),
                                  np.asarray(jnp.stack([6.0 * jnp.cos(0.3), 6.0 * jnp.sin(0.3),
                                                        6.0 * jnp.tan(0.2) / VehicleParams().wheelbase,
                                                        1.0, 1.0])))


def test_loaded_slip_predicts_the_st_car_cornering_under_acceleration():
    # vehicle.loaded_slip: the ST car loads its axles by the longitudinal acceleration a. At each a,
    # the ST plant's cornering equilibrium (psi_ddot = beta_dot = 0 under input a, by Newton on
    # st_dynamics) against the KS model with the loaded slip: yaw rate and the rear axle's drift.
    model = VehicleParams(lf=P.lf, lr=P.lr, slip_front=1.0 / (P.mu * P.C_Sf),
                          slip_rear=1.0 / (P.mu * P.C_Sr), load_height=P.h)
    # CoG speed [m/s] and yaw rate [rad/s]: a_y 5.4 m/s^2, below the critical speed of the
    # oversteer that braking at 4 m/s^2 gives (8.8 m/s)
    v, r = 6.0, 0.9
    for a in (-4.0, -2.0, 2.0, 5.0):
        def equilibrium(z, a=a):        # z = (delta, beta)
            x7 = jnp.array([0.0, 0.0, z[0], v, 0.0, r, z[1]])
            return st_dynamics(x7, jnp.array([0.0, a]), P.mu, P)[5:7]
        z = jnp.array([0.1, 0.0])
        for _ in range(12):
            z = z - jnp.linalg.solve(jax.jacfwd(equilibrium)(z), equilibrium(z))
        assert float(jnp.max(jnp.abs(equilibrium(z)))) < 1e-9
        beta = float(z[1])
        x5 = observe(jnp.array([0.0, 0.0, z[0], v, 0.0, r, beta]), P)
        drift_st = -(v * math.sin(beta) - P.lr * r)
        th = float(x5[2])
        drift = lambda f: float(f[0]) * math.sin(th) - float(f[1]) * math.cos(th)  # noqa: E731
        f = ks_dynamics(x5, jnp.zeros(2), loaded_slip(model, a))
        assert float(f[2]) == pytest.approx(r, rel=1.5e-2)
        assert drift(f) == pytest.approx(drift_st, rel=3e-2)
        static = ks_dynamics(x5, jnp.zeros(2), model)          # the unloaded slip: 30-78 % off
        assert abs(float(static[2]) - r) > 20 * abs(float(f[2]) - r)
    # no height, or no acceleration: the static slip exactly
    assert loaded_slip(model, 0.0).slip_front == pytest.approx(model.slip_front, rel=1e-15)
    assert float(loaded_slip(model._replace(load_height=0.0), 5.0).slip_rear) == model.slip_rear


def test_mpc_heading_reference_has_the_st_cars_rear_slip_in_steady_cornering():
    # mpc.heading_reference turns the path's heading by the model's rear slip k_r v^2 kappa:
    # against the ST plant settled on a circle, the body's yaw minus the rear axle's direction
    # of travel (the plain tangent heading is off by the whole angle, 0.03-0.11 rad here)
    from jaxrace.mpc import MPCWeights, heading_reference
    from jaxrace.reference import RefPoint
    model = VehicleParams(lf=P.lf, lr=P.lr, slip_front=1.0 / (P.mu * P.C_Sf),
                          slip_rear=1.0 / (P.mu * P.C_Sr))
    assert MPCWeights().slip_heading == 1.0
    for v_rear, delta in [(3.0, 0.1), (5.0, 0.1), (7.0, 0.05)]:
        x7 = from_kinematic(jnp.array([0.0, 0.0, 0.0, delta, v_rear]), P)
        xs, _ = _rollout("st", 400, 0.01)(x7, jnp.zeros(2))
        r, beta, v, psi = float(xs[5]), float(xs[6]), float(xs[3]), float(xs[4])
        along, across = v * math.cos(beta), v * math.sin(beta) - P.lr * r   # rear axle, body frame
        travel = psi + math.atan2(across, along)
        speed = math.hypot(along, across)
        ref = RefPoint(xy=jnp.zeros((1, 2)), heading=jnp.array([travel]), speed=jnp.array([speed]),
                       curvature=jnp.array([r / speed]), a_par=jnp.zeros(1))
        turned = float(heading_reference(ref, psi, model, 1.0)[0])
        assert turned - travel == pytest.approx(psi - travel, rel=3e-2)
        assert psi - travel > 0.03
        assert float(heading_reference(ref, psi, model, 0.0)[0]) == pytest.approx(travel)
        # the kinematic model (no slip) keeps the tangent
        assert float(heading_reference(ref, psi, VehicleParams(), 1.0)[0]) == pytest.approx(travel)


def test_low_speed_circle_has_the_kinematic_radius():
    # below v_kin the kinematic branch: the rear axle runs on a circle of radius L / tan(delta)
    v, delta = 0.3, 0.3
    R = P.wheelbase / math.tan(delta)
    x5 = jnp.array([1.0, -2.0, 0.4, delta, v])
    _, traj = _rollout("st_pacejka", 300, 0.01)(from_kinematic(x5, P), jnp.array([0.0, 0.0]))
    rear = np.asarray(jax.vmap(observe, (0, None))(traj, P))
    centre = np.array([1.0, -2.0]) + R * np.array([-math.sin(0.4), math.cos(0.4)])
    np.testing.assert_allclose(np.linalg.norm(rear[:, :2] - centre, axis=1), R, atol=1e-9)
    np.testing.assert_allclose(rear[:, 4], v, atol=1e-12)
    assert float(traj[-1, 4] - 0.4) == pytest.approx(3.0 * v / R, rel=1e-9)   # psi advanced v t / R


def test_from_kinematic_observe_round_trip():
    rng = np.random.default_rng(5)
    x5 = np.stack([rng.uniform(-10, 10, 100), rng.uniform(-10, 10, 100), rng.uniform(-3, 3, 100),
                   rng.uniform(P.s_min, P.s_max, 100), rng.uniform(-2, 15, 100)], -1)
    x7 = jax.vmap(from_kinematic, (0, None))(x5, P)
    np.testing.assert_allclose(np.asarray(jax.vmap(observe, (0, None))(x7, P)), x5,
                               rtol=1e-13, atol=1e-13)
    # and back: the kinematic manifold is invariant under observe -> from_kinematic
    x7b = jax.vmap(from_kinematic, (0, None))(jax.vmap(observe, (0, None))(x7, P), P)
    np.testing.assert_allclose(np.asarray(x7b), np.asarray(x7), rtol=1e-13, atol=1e-13)
    # the CoG is lr ahead of the rear axle; at low speed the ST RHS is CommonRoad's KS about the CoG
    np.testing.assert_allclose(np.hypot(x7[:, 0] - x5[:, 0], x7[:, 1] - x5[:, 1]), P.lr, rtol=1e-12)


def test_input_order_converters():
    u = jnp.array([[1.0, -2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(to_cr_input(u), [[-2.0, 1.0], [4.0, 3.0]])
    np.testing.assert_array_equal(from_cr_input(to_cr_input(u)), u)


@pytest.mark.parametrize("steps", [0, 1, 3])
def test_delay_line_shifts_by_exactly_steps(steps):
    us = jnp.arange(20.0).reshape(10, 2) + 1.0
    u0 = jnp.array([-1.0, -2.0])

    @jax.jit
    def run(line):
        return jax.lax.scan(lambda ln, u: delay_push(ln, u)[::-1], line, us)[1]

    for line in (delay_init(u0, steps), delay_init(u0, jnp.asarray(float(steps)), length=5)):
        out = np.asarray(run(line))
        expected = np.concatenate([np.tile(np.asarray(u0), (steps, 1)), np.asarray(us)])[:10]
        np.testing.assert_array_equal(out, expected)
    assert isinstance(delay_init(u0, steps), DelayLine)
    assert delay_init(u0, steps).buffer.shape == (steps, 2)


def test_delay_steps_from_params_under_jit_without_recompiling():
    u0 = jnp.zeros(2)
    traces = []

    @jax.jit
    def first_delayed(p):
        traces.append(1)
        line = delay_init(u0, p.delay_steps, length=4)
        out = []
        for k in range(4):
            a, line = delay_push(line, jnp.full(2, k + 1.0))
            out.append(a)
        return jnp.stack(out)

    np.testing.assert_array_equal(first_delayed(P)[:, 0], [0.0, 1.0, 2.0, 3.0])      # default 1
    np.testing.assert_array_equal(first_delayed(P._replace(delay_steps=2.0))[:, 0], [0, 0, 1, 2])
    assert len(traces) == 1


def test_noise_reproducible_and_exactly_off():
    x5 = jnp.array([1.0, 2.0, 0.3, 0.1, 5.0])
    key = jax.random.key(7)
    a, b = noisy_observation(x5, key, P), noisy_observation(x5, key, P)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, noisy_observation(x5, jax.random.key(8), P))
    assert float(a[3]) == 0.1                                           # steering noise 0 by default
    off = P._replace(noise_pos=0.0, noise_heading=0.0, noise_steer=0.0, noise_speed=0.0)
    np.testing.assert_array_equal(noisy_observation(x5, key, off), x5)
    # the sample stds match the parameters
    keys = jax.random.split(key, 4000)
    d = np.asarray(jax.vmap(noisy_observation, (None, 0, None))(x5, keys, P)) - np.asarray(x5)
    np.testing.assert_allclose(d.std(0), [P.noise_pos, P.noise_pos, P.noise_heading, 0.0,
                                          P.noise_speed], rtol=0.06, atol=1e-15)


def straight_wall_sdf(y_wall=1.0, res=0.05):
    """sdf = y_wall - y (walls at y = y_wall, inside below) on a grid over [-3, 3]^2: bilinear is exact."""
    shape = (121, 121)
    xs, ys = node_coordinates(shape, (-3.0, -3.0), res)
    values = np.broadcast_to(y_wall - ys[None, :], shape)
    return Grid(jnp.asarray(values), jnp.array([-3.0, -3.0]), jnp.asarray(res))


@pytest.mark.parametrize("psi", [0.0, 0.4, math.pi / 2, 2.5, -1.0])
def test_footprint_clearance_against_a_straight_wall(psi):
    sdf = straight_wall_sdf()
    x7 = jnp.array([0.2, 0.3, 0.0, 2.0, psi, 0.0, 0.0])
    expected = 1.0 - 0.3 - (0.5 * P.length * abs(math.sin(psi)) + 0.5 * P.width * abs(math.cos(psi)))
    assert float(footprint_clearance(x7, sdf, P)) == pytest.approx(expected, abs=1e-12)
    pts = np.asarray(footprint_points(x7, P))
    assert pts.shape[0] >= 8
    # corners and edge midpoints: every point within the rectangle's half extents in the body frame
    body = (pts - [0.2, 0.3]) @ np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
    assert np.all(np.abs(body[:, 0]) <= 0.5 * P.length + 1e-12)
    assert np.all(np.abs(body[:, 1]) <= 0.5 * P.width + 1e-12)


def test_footprint_touching_the_wall_is_a_crash_and_spun():
    sdf = straight_wall_sdf()
    near = jnp.array([0.0, 1.0 - 0.5 * P.width - 0.01, 0.0, 2.0, 0.0, 0.0, 0.0])
    over = near.at[1].add(0.02)
    assert float(footprint_clearance(near, sdf, P)) > 0 > float(footprint_clearance(over, sdf, P))
    assert not bool(spun(near, P))
    assert bool(spun(near.at[5].set(-1.01 * P.max_yaw_rate), P))
    assert bool(spun(near.at[6].set(1.01 * P.max_beta), P))


def test_vmap_equals_loop_and_float32():
    rng = np.random.default_rng(9)
    n = 8
    x5 = np.stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-3, 3, n),
                   rng.uniform(-0.4, 0.4, n), rng.uniform(0.0, 8.0, n)], -1)
    x7 = jax.vmap(from_kinematic, (0, None))(x5, P)
    u = rng.uniform(-5, 5, (n, 2))
    grids = (uniform_friction(0.8, [-10.0, -10.0], [20.0, 20.0], 1.0), straight_wall_sdf())
    keys = jax.random.split(jax.random.key(0), n)

    def one(x, uu, k, grids):
        friction, sdf = grids
        x1 = plant_step(x, uu, friction, P, 0.01, "st_pacejka")
        return x1, footprint_clearance(x1, sdf, P), spun(x1, P), noisy_observation(observe(x1, P), k, P)

    batch = jax.jit(jax.vmap(one, (0, 0, 0, None)))
    batched = batch(x7, u, keys, grids)
    single = jax.jit(one)
    for i in range(n):
        for b, s in zip(batched, single(x7[i], u[i], keys[i], grids)):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(s), rtol=1e-12, atol=1e-12)
    # float32 state and grids: float32 out (a stable scan carry), close to float64
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    out32 = batch(f32(x7), f32(u), keys, jax.tree.map(f32, grids))
    assert [a.dtype for a in out32] == [jnp.float32, jnp.float32, jnp.bool_, jnp.float32]
    for b32, b64 in zip(out32[:3], batched[:3]):          # (the noise draws differ by dtype)
        np.testing.assert_allclose(np.asarray(b32, float), np.asarray(b64, float), rtol=1e-4, atol=1e-4)


def test_friction_is_read_at_the_cog_and_unknown_model_rejected():
    # mu 0.1 for y > 0, 1.0 below: the same sliding car yaws differently on each side
    shape = (41, 41)
    _, ys = node_coordinates(shape, (-10.0, -10.0), 0.5)
    values = np.where(ys[None, :] > 0.0, 0.1, 1.0) * np.ones(shape)
    field = Grid(jnp.asarray(values), jnp.array([-10.0, -10.0]), jnp.asarray(0.5))
    x = from_kinematic(jnp.array([0.0, 3.0, 0.0, 0.3, 5.0]), P)
    lo = plant_step(x, jnp.zeros(2), field, P, 0.01, "st")
    hi = plant_step(x.at[1].set(-3.0), jnp.zeros(2), field, P, 0.01, "st")
    for mu, got, y in ((0.1, lo, 3.0), (1.0, hi, -3.0)):
        ref = plant_step(x.at[1].set(y), jnp.zeros(2), uniform_friction(mu, [-10.0, -10.0], [20.0, 20.0]),
                         P, 0.01, "st")
        np.testing.assert_allclose(got, ref, rtol=1e-14)
    assert abs(float(lo[5] - hi[5])) > 1e-3
    with pytest.raises(ValueError, match="model"):
        plant_step(x, jnp.zeros(2), field, P, 0.01, "ks")
