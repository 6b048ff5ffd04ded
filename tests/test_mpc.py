"""Reference contract and the tracking MPC: analytic curves, IPOPT/SQP on the same OCP, vmap, float32."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import mpc as M
from jaxrace.mpc_casadi import CasadiMPC
from jaxrace.reference import reference_at, reference_from_path, reference_from_samples
from jaxrace.track import DEFAULT_TRACK, Track
from jaxrace.vehicle import VehicleParams, ks_step

VP = VehicleParams()
# the solver tests' weights: r_dd as it was when they were set up (1e-4; the default is now
# 1e-2 for the ST car), so their scenarios still push the inputs onto their bounds
W = M.MPCWeights(r_dd=1e-4)
CFG = M.MPCConfig()
# one compiled solver for every iteration budget (a traced count)
_solve = jax.jit(lambda x, U, up, rh, n: M.solve(x, U, up, rh, W, VP, CFG, iters=n))


def solve(x, U, up, rh, w, vp, config):
    assert w is W and vp is VP and config.horizon == CFG.horizon and config.dt == CFG.dt
    return _solve(x, U, up, rh, jnp.asarray(config.gn_iters))


def ellipse(a, b, T, K):
    """Samples c(k/K) of x = a cos(2 pi u), y = b sin(2 pi u) and the exact physical quantities."""
    u = np.arange(K) / K
    w = 2 * np.pi
    c = np.column_stack([a * np.cos(w * u), b * np.sin(w * u)])
    d1 = np.column_stack([-a * w * np.sin(w * u), b * w * np.cos(w * u)])
    d2 = np.column_stack([-a * w * w * np.cos(w * u), -b * w * w * np.sin(w * u)])
    n1 = np.linalg.norm(d1, axis=1)
    exact = dict(speed=n1 / T, heading=np.arctan2(d1[:, 1], d1[:, 0]),
                 curvature=(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / n1 ** 3,
                 a_par=np.sum(d1 * d2, axis=1) / (T * T * n1))
    return c, exact


@pytest.mark.parametrize("method,tol", [("spectral", 1e-9), ("fd6", 2e-5)])
def test_reference_from_samples_matches_analytic_ellipse(method, tol):
    T = 8.0
    xy, exact = ellipse(6.0, 3.5, T, 400)
    ref = reference_from_samples(jnp.asarray(xy), T, method=method)
    assert float(ref.T) == T
    for name, val in exact.items():
        got = np.asarray(getattr(ref, name))
        if name == "heading":
            got = np.angle(np.exp(1j * (got - val)))
            val = 0.0
        scale = max(1.0, float(np.max(np.abs(val))))
        np.testing.assert_allclose(got, val, atol=tol * scale, err_msg=name)


def test_reference_at_interpolates_between_samples_periodically():
    T, K = 8.0, 400
    xy, exact = ellipse(6.0, 3.5, T, K)
    ref = reference_from_samples(jnp.asarray(xy), T)
    t = np.linspace(-T, 2 * T, 1237)                  # off-sample times, outside one period too
    rp = reference_at(ref, jnp.asarray(t))
    u = np.mod(t / T, 1.0)
    true = np.column_stack([6.0 * np.cos(2 * np.pi * u), 3.5 * np.sin(2 * np.pi * u)])
    np.testing.assert_allclose(np.asarray(rp.xy), true, atol=2e-7)     # cubic Hermite, h^4
    w = 2 * np.pi
    d1 = np.column_stack([-6.0 * w * np.sin(w * u), 3.5 * w * np.cos(w * u)])
    np.testing.assert_allclose(np.asarray(rp.speed), np.linalg.norm(d1, axis=1) / T, atol=2e-3)
    dh = np.angle(np.exp(1j * (np.asarray(rp.heading) - np.arctan2(d1[:, 1], d1[:, 0]))))
    assert np.max(np.abs(dh)) < 2e-3
    # exactly on the samples: the samples themselves
    rk = reference_at(ref, jnp.arange(K) * T / K)
    np.testing.assert_allclose(np.asarray(rk.xy), xy, atol=1e-12)


def test_reference_from_path_on_a_circle_is_constant_lateral_limit():
    R, a_lat = 4.0, 5.0
    th = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    ref = reference_from_path(np.column_stack([R * np.cos(th), R * np.sin(th)]), a_lat, 3.0, 20.0,
                              n_samples=500)
    v = math.sqrt(a_lat * R)
    assert float(ref.T) == pytest.approx(2 * np.pi * R / v, rel=1e-4)   # spline through 300 points
    np.testing.assert_allclose(np.asarray(ref.speed), v, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(ref.curvature), 1.0 / R, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(ref.a_par), 0.0, atol=1e-2)   # profile kinks


def test_reference_input_errors():
    with pytest.raises(ValueError, match="reference_from_samples"):
        reference_from_samples(jnp.zeros((5, 3)), 1.0)
    with pytest.raises(ValueError, match="method"):
        reference_from_samples(jnp.ones((16, 2)), 1.0, method="cubic")
    with pytest.raises(ValueError, match="reference_from_path"):
        reference_from_path(np.zeros((3, 2)), 1.0, 1.0, 1.0)


def test_ks_step_jacobian_has_the_structure_the_riccati_step_assumes():
    """backward_pass hard-codes the zeros and ones of the nominal KS step's Jacobians."""
    rng = np.random.default_rng(0)
    jac = jax.jit(jax.jacfwd(ks_step, argnums=(0, 1)), static_argnums=3)
    for _ in range(20):
        x = jnp.asarray(rng.uniform([-10, -10, -4, -0.4, -2], [10, 10, 4, 0.4, 12]))
        u = jnp.asarray(rng.uniform([-9, -3], [9, 3]))
        A, B = (np.asarray(m) for m in jac(x, u, VP, CFG.dt))
        np.testing.assert_array_equal(A[:, :2], np.eye(5)[:, :2])     # x, y enter nothing
        np.testing.assert_array_equal(A[2:, 2], [1, 0, 0])             # theta: only x, y
        np.testing.assert_array_equal(A[3:], np.eye(5)[3:])            # delta, v integrate inputs
        np.testing.assert_allclose(B[3:], [[0, CFG.dt], [CFG.dt, 0]], rtol=0, atol=1e-15)


@pytest.fixture(scope="module")
def track_ref():
    track = Track.builtin(DEFAULT_TRACK)
    return reference_from_path(track.xy, 0.6 * 9.81, 0.6 * 9.81, 20.0, n_samples=1000)


def perturbed_state(ref, t, dx=(0.1, -0.05, 0.05, 0.02, -0.3)):
    rp = reference_at(ref, t)
    return jnp.array([rp.xy[0] + dx[0], rp.xy[1] + dx[1], rp.heading + dx[2], dx[3],
                      rp.speed + dx[4]])


@pytest.fixture(scope="module")
def ipopt():
    return CasadiMPC(weights=W, tol=1e-10)


def test_converged_jax_mpc_equals_ipopt_and_sqp(track_ref, ipopt):
    """A large perturbation (10 cm, 0.05 rad, -0.3 m/s): the steering-rate bound is active."""
    t = 2.0
    x = perturbed_state(track_ref, t)
    ref_h = M.horizon_reference(track_ref, t, CFG)
    U0 = M.feedforward(x, ref_h, VP, CFG)
    Uc, Xc, Jc, ok = ipopt.solve(np.asarray(x), ref_h, np.asarray(U0[0]), U_init=np.asarray(U0))
    assert ok
    assert np.any(np.abs(Uc[:, 1]) >= VP.delta_dot_max - 1e-6)        # a bound is active
    Uj, Jj = solve(x, U0, U0[0], ref_h, W, VP, config=CFG._replace(gn_iters=30))
    np.testing.assert_allclose(np.asarray(Uj[0]), Uc[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(Uj), Uc, atol=1e-5)
    assert float(Jj) == pytest.approx(Jc, rel=1e-8)
    # the CasADi states are the JAX rollout of the same inputs, the costs the same function
    np.testing.assert_allclose(np.asarray(M.rollout(x, jnp.asarray(Uc), VP, CFG.dt)), Xc[1:],
                               atol=1e-8)
    assert float(M.ocp_cost(x, jnp.asarray(Uc), U0[0], ref_h, W, VP, CFG.dt)) == pytest.approx(
        Jc, rel=1e-8)
    sqp = CasadiMPC(method="sqp", weights=W, tol=1e-10)
    Us, _, Js, ok = sqp.solve(np.asarray(x), ref_h, np.asarray(U0[0]), U_init=np.asarray(U0))
    assert ok and Js == pytest.approx(Jc, rel=1e-7)
    np.testing.assert_allclose(Us[0], Uc[0], atol=1e-5)


@pytest.mark.parametrize("t", [1.0, 3.0, 7.0])
def test_warm_started_default_budget_first_control_close_to_ipopt(track_ref, ipopt, t):
    """The closed-loop situation: previous solution shifted, state a few mm off its prediction."""
    rng = np.random.default_rng(int(t * 10))
    x = perturbed_state(track_ref, t, (0.03, -0.02, 0.02, 0.0, -0.1))
    x = x.at[3].set(jnp.arctan(VP.wheelbase * reference_at(track_ref, t).curvature))
    ref_h = M.horizon_reference(track_ref, t, CFG)
    U0 = M.feedforward(x, ref_h, VP, CFG)
    U, _ = solve(x, U0, U0[0], ref_h, W, VP, config=CFG._replace(gn_iters=30))
    x1 = ks_step(x, U[0], VP, CFG.dt) + jnp.asarray(rng.normal(0, [5e-3, 5e-3, 2e-3, 1e-3, 1e-2]))
    ref_h1 = M.horizon_reference(track_ref, t + CFG.dt, CFG)
    Uw = jnp.concatenate([U[1:], U[-1:]])
    Uj, Jj = solve(x1, Uw, U[0], ref_h1, W, VP, config=CFG)
    Uc, _, Jc, ok = ipopt.solve(np.asarray(x1), ref_h1, np.asarray(U[0]), U_init=np.asarray(Uw))
    assert ok
    np.testing.assert_allclose(np.asarray(Uj[0]), Uc[0], atol=2e-3)
    assert float(Jj) == pytest.approx(Jc, rel=1e-4)


def test_solver_never_increases_the_cost_and_respects_the_box(track_ref):
    x = perturbed_state(track_ref, 4.0, (0.4, 0.3, -0.3, 0.2, 2.0))    # far off: bounds bind
    ref_h = M.horizon_reference(track_ref, 4.0, CFG)
    U0 = M.feedforward(x, ref_h, VP, CFG)
    J_prev = float(M.ocp_cost(x, jnp.clip(U0, -jnp.array([VP.a_max, VP.delta_dot_max]),
                                          jnp.array([VP.a_max, VP.delta_dot_max])),
                              U0[0], ref_h, W, VP, CFG.dt))
    for iters in (1, 2, 4, 8):
        U, J = solve(x, U0, U0[0], ref_h, W, VP, config=CFG._replace(gn_iters=iters))
        assert float(J) <= J_prev + 1e-12
        J_prev = float(J)
        assert np.all(np.abs(np.asarray(U)) <= [VP.a_max + 1e-12, VP.delta_dot_max + 1e-12])
    assert np.any(np.abs(np.asarray(U[:, 0])) >= VP.a_max - 1e-9)


def test_float32_solve_matches_float64(track_ref):
    x = perturbed_state(track_ref, 3.0, (0.03, -0.02, 0.02, 0.0, -0.1))
    ref_h = M.horizon_reference(track_ref, 3.0, CFG)
    U0 = M.feedforward(x, ref_h, VP, CFG)
    U64, _ = solve(x, U0, U0[0], ref_h, W, VP, config=CFG)
    f32 = lambda a: a.astype(jnp.float32)  # noqa: E731
    ref32 = jax.tree.map(f32, ref_h)
    U32, J32 = jax.jit(M.solve, static_argnames="config")(f32(x), f32(U0), f32(U0[0]), ref32, W, VP,
                                                          config=CFG)
    assert U32.dtype == jnp.float32 and np.isfinite(float(J32))
    np.testing.assert_allclose(np.asarray(U32), np.asarray(U64), atol=2e-3)


def test_model_step_with_a_disturbance_keeps_the_riccati_structure_and_d0_is_ks_step():
    """The disturbed model (offset-free MPC) adds theta-dependent terms to x, y only, so the
    hard-coded zeros of backward_pass still hold; d = 0 is the nominal step bit for bit."""
    rng = np.random.default_rng(1)
    d = jnp.asarray([0.3, -0.2])
    jac = jax.jit(jax.jacfwd(M.model_step, argnums=(0, 1)), static_argnums=4)
    for _ in range(10):
        x = jnp.asarray(rng.uniform([-10, -10, -4, -0.4, -2], [10, 10, 4, 0.4, 12]))
        u = jnp.asarray(rng.uniform([-9, -3], [9, 3]))
        A, B = (np.asarray(m) for m in jac(x, u, d, VP, CFG.dt))
        np.testing.assert_array_equal(A[:, :2], np.eye(5)[:, :2])
        np.testing.assert_array_equal(A[3:], np.eye(5)[3:])
        np.testing.assert_array_equal(np.asarray(M.model_step(x, u, jnp.zeros(2), VP, CFG.dt)),
                                      np.asarray(ks_step(x, u, VP, CFG.dt)))


def test_disturbance_estimate_converges_to_a_constant_drift():
    """A car that drifts sideways at 0.4 m/s and yaws 0.1 rad/s faster than the KS model
    (straight, so the heading frame is the same at both ends of a step): the filtered
    estimate converges to the true disturbance geometrically, (1 - gain)^n."""
    truth = jnp.asarray([0.4, 0.1])
    x = jnp.asarray([0.0, 0.0, 0.3, 0.0, 5.0])
    u = jnp.zeros(2)
    period = 0.05
    d = jnp.zeros(2)
    gain = 0.3
    for _ in range(30):
        x_next = ks_step(x, u, VP, period) + period * jnp.stack(
            [-truth[0] * jnp.sin(x[2]), truth[0] * jnp.cos(x[2]), truth[1], 0.0, 0.0])
        d = M.update_disturbance(d, x, u, x_next, gain, jnp.ones(2), VP, period)
        x = x_next
    # the yaw offset turns the heading, so the lateral channel sees a small frame change
    np.testing.assert_allclose(np.asarray(d), np.asarray(truth), atol=0.02 + 0.7 ** 30)
    off = M.update_disturbance(jnp.zeros(2), x, u, x + 1.0, 0.0, jnp.ones(2), VP, period)
    np.testing.assert_array_equal(np.asarray(off), [0.0, 0.0])
    masked = M.update_disturbance(jnp.zeros(2), x, u, x_next, 1.0, jnp.asarray([1.0, 0.0]), VP,
                                  period)
    assert float(masked[1]) == 0.0


def test_solve_with_the_loaded_slip_model_reaches_a_stationary_point_of_its_cost(track_ref):
    """With per-stage loads (``stage_vehicles`` from the reference's a_par) the iLQR's
    linearisation, forward pass and cost use one model: its converged inputs are a
    stationary point of ``ocp_cost`` (autodiff gradient) and differ from the unloaded ones."""
    veh = VehicleParams(slip_front=1.0 / 4.718, slip_rear=1.0 / 5.4562, load_height=0.074)
    t = 2.0
    rh = M.horizon_reference(track_ref, t, CFG)
    assert float(jnp.max(jnp.abs(rh.a_par))) > 1.0           # the loads change along the horizon
    x = perturbed_state(track_ref, t)
    U0 = M.feedforward(x, rh, veh, CFG)
    run = jax.jit(lambda v: M.solve(x, U0, U0[0], rh, W, v, CFG, iters=40))
    U, J = run(veh)
    cost = lambda U, v=veh: M.ocp_cost(x, U, U0[0], rh, W, v, CFG.dt)  # noqa: E731
    assert float(J) == pytest.approx(float(cost(U)), rel=1e-12)
    g = np.asarray(jax.grad(cost)(U))
    lo, hi = np.array([-VP.a_max, -VP.delta_dot_max]), np.array([VP.a_max, VP.delta_dot_max])
    free = (np.asarray(U) > lo + 1e-6) & (np.asarray(U) < hi - 1e-6)
    assert np.max(np.abs(g[free])) < 1e-6 * max(float(J), 1.0)
    U_static, _ = run(veh._replace(load_height=0.0))
    assert float(jnp.max(jnp.abs(U[:, 1] - U_static[:, 1]))) > 1e-3
