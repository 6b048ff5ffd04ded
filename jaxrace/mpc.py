"""Trajectory-tracking MPC in JAX: iLQR (Gauss-Newton) with projected input boxes, fixed budget.

The optimal control problem (the same in ``mpc_casadi``), over inputs
``U = (u_0 .. u_{N-1})``, ``u_k = [a_k, delta_dot_k]``, from the measured state
``x_0`` with the nominal kinematic model ``x_{k+1} = RK4(ks, x_k, u_k, dt)``
(``jaxrace.vehicle.ks_step``; the MPC knows nothing of the grip)::

    min_U  sum_{k=1..N} [ q_pos |p_k - p_ref(t + k dt)|^2 + q_head (theta_k - theta_ref)^2
                          + q_v (v_k - v_ref)^2
                          + w_bound (relu(|delta_k| - delta_max)^2 + relu(v_k - v_max)^2
                                     + relu(v_min - v_k)^2) ]
         + sum_{k=0..N-1} [ r_da (a_k - a_{k-1})^2 + r_ddd (delta_dot_k - delta_dot_{k-1})^2
                            + r_a a_k^2 + r_dd delta_dot_k^2 ]
    s.t.   -a_max <= a_k <= a_max,  -delta_dot_max <= delta_dot_k <= delta_dot_max

with ``u_{-1}`` the input applied last and the reference heading unwrapped
continuously from the car's heading, turned into the turn by the model's steady rear
slip angle where the model has tyres (``heading_reference``). The steering-angle and speed bounds are
exterior penalties (they are state bounds, not input boxes; the plant enforces
them hard anyway).

Solver (why): the cost is a sum of squares, so Gauss-Newton is natural, and
with only input boxes a Riccati recursion (iLQR / box-DDP) solves each
Gauss-Newton subproblem in O(N) work on 7 x 7 matrices (state plus the last
input, for the rate cost), against O(N^3) for a condensed 2N x 2N QP: measured
here, 64 batched 40 x 40 Cholesky factorisations per QP iteration cost more
than a whole iLQR iteration. Inputs at a bound whose gradient points outwards
are held (projected Newton per stage); a line search tries the step lengths
1, 1/2, 1/4 in one vmapped rollout and keeps the best, or the current inputs
if none lowers the cost. Every loop has a fixed length, so a control step is
jittable, vmappable over laps, and warm-started from the previous solution
shifted by one step (its active set comes with it). Two iterations per step
by default: one (a real-time iteration) is about twice as fast but recovers
from large errors (a slide, an offset start) with 3-5x larger mean errors. The
small matrices are nested lists of scalars (see below): the fastest form for
XLA on CPU. With the default budget from a warm start the first
input agrees with IPOPT on the same OCP to about 1e-3 (tests).

``MPCConfig.model = "dst"`` (``[sim] mpc_model``'s default): the prediction model is the dynamic
single track with linear tyres (``vehicle.dst_dynamics``, state (7,): the KS state, yaw rate
and body slip; 4 RK4 substeps), the same cost on the first five states, the Riccati pass on a
9 x 9 augmented state (``mpc_riccati._augmented_jacobians_dst``). Why: the KS model has no yaw
dynamics, and near the grip it chased the ST car's lagging yaw bang-bang (benchmarks/README.md).

Optional (``MPCWeights.disturbance_gain`` > 0, off by default): offset-free MPC, the
prediction model ``model_step`` = KS step + a sideways drift and a yaw-rate offset
estimated from the last step's residual (``update_disturbance``); it removes the steady
offset a car with tyres leaves (ST plant, 3 m circle at 5 m/s^2: 6.3 cm -> 0.5 cm) but
destabilises trail braking on f1tenth_gym's car, hence off.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrace.config import MPC_MODELS as MODELS  # noqa: F401 (the prediction models, by name)
from jaxrace.config import SimConfig as _S  # every default below is written once, there
from jaxrace.mpc_riccati import backward_pass, stage_step  # noqa: F401 (re-exported)
from jaxrace.reference import Reference, RefPoint, reference_at
from jaxrace.vehicle import VehicleParams, dst_step, ks_step, loaded_slip


class MPCConfig(NamedTuple):
    """Static settings (shapes and iteration budget; hashable, a jit static argument).

    Attributes:
      horizon: N prediction steps; dt: step length [s].
      gn_iters: iLQR (Gauss-Newton) iterations per control step.
      alphas: line-search step lengths, tried in parallel (the current inputs are
        kept if none lowers the cost).
      model: the prediction model, one of ``MODELS``: "ks", the kinematic single track with
        the tyres' steady slip (``vehicle.ks_dynamics``, state (5,)), or "dst", the dynamic
        single track with linear tyres (``vehicle.dst_dynamics``, state (7,): the KS state,
        yaw rate and body slip); substeps: RK4 steps per MPC step of "dst" (its slip
        dynamics are stiff at low speed).
    """

    horizon: int = _S.mpc_horizon
    dt: float = _S.mpc_dt
    gn_iters: int = _S.mpc_iterations
    alphas: tuple = (1.0, 0.5, 0.25)
    model: str = "ks"        # as ``SimSettings.plant`` is "kinematic": the library's plain default
    substeps: int = _S.mpc_substeps


class MPCWeights(NamedTuple):
    """Cost weights (floats or arrays: changing them does not recompile).

    Attributes: q_pos [1/m^2], q_head [1/rad^2], q_v [s^2/m^2] on the predicted
    states; r_da, r_ddd on input changes between steps; r_a, r_dd on the inputs;
    w_bound on violations of the steering-angle and speed bounds.
    ``disturbance_gain`` (in [0, 1]) is not a cost weight but the filter gain of the
    disturbance estimate (``update_disturbance``; 0: off, the nominal model alone) and
    ``disturbance_lateral`` / ``disturbance_yaw`` (0 or 1) its channels.
    ``slip_heading`` (0 or 1, not a weight either): the heading reference turned by the
    model's steady rear slip (``heading_reference``).
    """

    q_pos: float = _S.q_pos
    q_head: float = _S.q_head
    q_v: float = _S.q_v
    r_da: float = _S.r_da
    r_ddd: float = _S.r_ddd
    r_a: float = _S.r_a
    r_dd: float = _S.r_dd
    w_bound: float = _S.w_bound
    disturbance_gain: float = _S.disturbance_gain
    disturbance_lateral: float = _S.disturbance_lateral
    disturbance_yaw: float = _S.disturbance_yaw
    slip_heading: float = _S.mpc_slip_heading


class MPCState(NamedTuple):
    """Carried between control steps: ``U`` (N, 2) last solution, ``u_prev`` (2,) input applied
    last, ``x_prev`` (5,) the state seen at the last step, ``d`` (2,) the disturbance estimate
    [sideways drift of the rear axle m/s, yaw-rate offset rad/s]."""

    U: jnp.ndarray
    u_prev: jnp.ndarray
    x_prev: jnp.ndarray
    d: jnp.ndarray


def horizon_reference(ref: Reference, t, config: MPCConfig) -> RefPoint:
    """The reference at ``t + k dt``, k = 1..N: a RefPoint of shape (N,)."""
    k = jnp.arange(1, config.horizon + 1, dtype=ref.xy.dtype)
    return reference_at(ref, t + config.dt * k)


def _wrap(a):
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def unwrap_heading(theta_ref, theta0):
    """Reference headings (N,) made continuous and within pi of the car's heading theta0 at the start."""
    first = theta0 + _wrap(theta_ref[0] - theta0)
    steps = _wrap(jnp.diff(theta_ref))
    return jnp.concatenate([first[None], first + jnp.cumsum(steps)])


def heading_reference(ref_h: RefPoint, theta0, vehicle: VehicleParams, on):
    """The heading (N,) the car's body must have along the horizon reference: the path's
    heading, unwrapped from theta0, plus (``on`` = 1) the rear axle's steady slip angle
    ``alpha_r = k_r v^2 kappa`` of the model (``vehicle.ks_dynamics``; ``vehicle`` scalar
    or per stage, ``stage_vehicles``). Why: a car with
    tyres moves along its path with the body yawed into the turn by ``alpha_r`` (0.14 rad
    at 8 m/s^2 on mu 1.1); a heading cost on the path's tangent alone fights the slip the
    model predicts (measured: 0.1-0.5 points of lap time at the end of 15 laps)."""
    alpha_r = vehicle.slip_rear / vehicle.g * ref_h.speed ** 2 * ref_h.curvature
    return unwrap_heading(ref_h.heading, theta0) + on * alpha_r


def _bounds(vehicle: VehicleParams, dtype):
    lo = jnp.array([-vehicle.a_max, -vehicle.delta_dot_max], dtype)
    return lo, -lo


def _state_residual(x, p_ref, th_ref, v_ref, w: MPCWeights, vehicle: VehicleParams):
    """Residuals (7,) of one predicted state: position (2), heading, speed, 3 bound penalties."""
    sq = jnp.sqrt
    relu = lambda z: jnp.maximum(z, 0.0)  # noqa: E731
    return jnp.stack([
        sq(w.q_pos) * (x[0] - p_ref[0]), sq(w.q_pos) * (x[1] - p_ref[1]),
        sq(w.q_head) * (x[2] - th_ref), sq(w.q_v) * (x[4] - v_ref),
        sq(w.w_bound) * relu(jnp.abs(x[3]) - vehicle.delta_max),
        sq(w.w_bound) * relu(x[4] - vehicle.v_max),
        sq(w.w_bound) * relu(vehicle.v_min - x[4])])


def _input_weights(w: MPCWeights):
    return (jnp.stack([w.r_da, w.r_ddd]), jnp.stack([w.r_a, w.r_dd]))


def model_step(x, u, d, vehicle: VehicleParams, dt, model: str = "ks", substeps: int = 1):
    """The prediction model: the KS step plus the disturbance d (2,) held over the step,
    a sideways drift d[0] [m/s] of the rear axle (across the heading at the step's start)
    and a yaw-rate offset d[1] [rad/s]. d = 0 is ``ks_step`` exactly. With ``model`` "dst"
    the dynamic single track's ``substeps`` RK4 steps (x (7,); no disturbance)."""
    if model == "dst":
        return dst_step(x, u, vehicle, dt, substeps)
    xn = ks_step(x, u, vehicle, dt)
    th = x[2]
    zero = jnp.zeros_like(th)
    return xn + dt * jnp.stack([-d[0] * jnp.sin(th), d[0] * jnp.cos(th), d[1], zero, zero])


def stage_vehicles(vehicle: VehicleParams, a_ref, dtype) -> VehicleParams:
    """The prediction model's car at each stage: ``vehicle`` with the steady slip loaded
    by the reference's longitudinal acceleration ``a_ref`` (N,) [m/s^2] there
    (``vehicle.loaded_slip``); every leaf (N,). Why the reference's and not the
    predicted input's: with the load on the decision variable the linearised model
    steers with the brake, and the MPC oscillated bang-bang in braking zones (kidney at
    9 m/s); the reference's is a known function of the stage."""
    a_ref = jnp.asarray(a_ref, dtype)
    loaded = jax.vmap(lambda a: loaded_slip(vehicle, a))(a_ref)
    return jax.tree_util.tree_map(lambda leaf: jnp.broadcast_to(jnp.asarray(leaf, dtype), a_ref.shape),
                                  loaded)


def _stages(vehicle: VehicleParams, n, dtype, stages):
    """``stages`` if given, else ``vehicle`` at every one of n stages (unloaded)."""
    return stage_vehicles(vehicle, jnp.zeros(n, dtype), dtype) if stages is None else stages


def rollout(x0, U, vehicle: VehicleParams, dt, d=None, stages=None, model: str = "ks",
            substeps: int = 1):
    """Predicted states (N, n) x_1..x_N of the model from x0 (n,) under U (N, 2) (d: (2,)
    disturbance; stages: the car per stage, ``stage_vehicles``, default ``vehicle`` unloaded;
    model, substeps: ``model_step``'s)."""
    d = jnp.zeros(2, U.dtype) if d is None else d

    def step(x, inp):
        u, car = inp
        xn = model_step(x, u, d, car, dt, model, substeps)
        return xn, xn
    return jax.lax.scan(step, x0, (U, _stages(vehicle, U.shape[0], U.dtype, stages)))[1]


#: The disturbance estimate is clipped here: [m/s] sideways, [rad/s] in yaw rate.
DISTURBANCE_LIMIT = (2.0, 2.0)


def update_disturbance(d, x_prev, u_prev, x, gain, mask, vehicle: VehicleParams, period):
    """Offset-free MPC's disturbance estimate (Pannocchia & Rawlings 2003), per control step.

    The nominal model's one-step prediction from the last seen state ``x_prev`` (5,) under
    the input applied ``u_prev`` (2,) over ``period`` [s] is compared with the state seen
    now ``x`` (5,); the residual across the predicted heading and in heading, per second,
    is low-pass filtered into ``d`` (2,) with ``gain`` in [0, 1] (0: d stays 0), channels
    where ``mask`` (2,) is 0 kept at 0. Why: a car with tyres drifts sideways and yaws
    slower than ``v tan(delta) / L``; the kinematic model alone then tracks with a steady
    offset (ST plant, 3 m circle at 5 m/s^2: 6.3 cm; with gain 0.03: 0.5 cm after 4 s).
    """
    pred = ks_step(x_prev, u_prev, loaded_slip(vehicle, u_prev[0]), period)
    th = pred[2]
    r = x - pred
    raw = jnp.stack([(-jnp.sin(th) * r[0] + jnp.cos(th) * r[1]) / period,
                     ((r[2] + jnp.pi) % (2.0 * jnp.pi) - jnp.pi) / period])
    lim = jnp.asarray(DISTURBANCE_LIMIT, d.dtype)
    new = jnp.clip(d + gain * (raw * mask - d), -lim, lim)
    return jnp.where(gain > 0, new, d)        # off: exactly the nominal model, NaN-safe


def _cost(X, U, u_prev, p_ref, th_ref, v_ref, w, vehicle):
    r = jax.vmap(_state_residual, (0, 0, 0, 0, None, None))(X, p_ref, th_ref, v_ref, w, vehicle)
    w_rate, w_mag = _input_weights(w)
    dU = U - jnp.concatenate([u_prev[None], U[:-1]])
    return jnp.sum(r * r) + jnp.sum(w_rate * dU * dU) + jnp.sum(w_mag * U * U)


def ocp_cost(x0, U, u_prev, ref_h: RefPoint, w: MPCWeights, vehicle: VehicleParams, dt, d=None,
             model: str = "ks", substeps: int = 1):
    """The OCP objective for inputs U (N, 2) from x0 (5,) ((7,) for "dst") with horizon
    reference ref_h (N,): a scalar."""
    stages = stage_vehicles(vehicle, ref_h.a_par, U.dtype)
    X = rollout(x0, U, vehicle, dt, d, stages, model, substeps)
    th = heading_reference(ref_h, x0[2], stages, w.slip_heading)
    return _cost(X, U, u_prev, ref_h.xy, th, ref_h.speed, w, vehicle)


def _state_derivatives(x, p_ref, th_ref, v_ref, w: MPCWeights, vehicle: VehicleParams):
    """Gauss-Newton gradient g (n,) and diagonal Hessian h (n,) of the state cost of x (n,)
    (halved; the cost reads the first five states only, so a "dst" state's yaw rate and slip
    get zeros)."""
    relu = lambda z: jnp.maximum(z, 0.0)  # noqa: E731
    over_d = relu(jnp.abs(x[3]) - vehicle.delta_max)
    over_v = relu(x[4] - vehicle.v_max)
    under_v = relu(vehicle.v_min - x[4])
    one = jnp.ones_like(x[0])
    g = jnp.stack([w.q_pos * (x[0] - p_ref[0]), w.q_pos * (x[1] - p_ref[1]),
                   w.q_head * (x[2] - th_ref),
                   w.w_bound * over_d * jnp.sign(x[3]),
                   w.q_v * (x[4] - v_ref) + w.w_bound * (over_v - under_v)])
    h = jnp.stack([w.q_pos * one, w.q_pos * one, w.q_head * one,
                   w.w_bound * (over_d > 0),
                   w.q_v + w.w_bound * ((over_v > 0) | (under_v > 0))]).astype(x.dtype)
    pad = jnp.zeros(x.shape[0] - 5, x.dtype)
    return jnp.concatenate([g, pad]), jnp.concatenate([h, pad])


def _linearise(x0, U, X, u_prev, p_ref, th_ref, v_ref, w, vehicle, dt, d, stages, model="ks",
               substeps=1):
    """Model Jacobians and cost derivatives along (X, U): the inputs of ``backward_pass``.

    Returns a tuple of (N, ...) arrays: J (N, 5, 3), the derivatives of
    ``ks_step``'s x, y, theta (columns) at x_0..x_{N-1} along theta, delta, v, a,
    delta_dot (rows; the only non-trivial entries, see ``backward_pass``), or for "dst"
    J (N, 7, 7), the derivatives of all seven states along theta, delta, v, r, beta, a,
    delta_dot; g, h (N, n) the state-cost gradient and diagonal Hessian at x_1..x_N;
    du (N, 2) the input changes u_k - u_{k-1}.
    """
    Xprev = jnp.concatenate([x0[None], X[:-1]])
    Uprev = jnp.concatenate([u_prev[None], U[:-1]])
    n = x0.shape[0]
    eye = jnp.eye(n, dtype=U.dtype)
    rows = 3 if model == "ks" else n

    def jac(x, u, car):   # forward-mode directions past x and y (they enter nothing)
        tangent = lambda e: jax.jvp(  # noqa: E731
            lambda z: model_step(z[:n], z[n:], d, car, dt, model, substeps),
            (jnp.concatenate([x, u]),), (jnp.concatenate([jnp.zeros(2, x.dtype), e]),))[1][:rows]
        return jax.vmap(tangent)(eye)
    Jm = jax.vmap(jac)(Xprev, U, stages)
    g, h = jax.vmap(_state_derivatives, (0, 0, 0, 0, None, None))(X, p_ref, th_ref, v_ref, w, vehicle)
    return Jm, g, h, U - Uprev


def _forward(x0, u_prev, U, X, k, K, alpha, lo, hi, stages, dt, d, model="ks", substeps=1):
    """Closed-loop rollout u = clip(U + alpha k + K (z - z_bar)) of the nominal model: (U_new, X_new)."""
    Zbar = jnp.concatenate([jnp.concatenate([x0[None], X[:-1]]),
                            jnp.concatenate([u_prev[None], U[:-1]])], -1)

    def step(carry, inp):
        x, up = carry
        ub, kk, KK, zb, car = inp
        dz = jnp.concatenate([x, up]) - zb
        fb = sum(KK[:, j] * dz[j] for j in range(dz.shape[0]))  # unrolled: see the note above
        u = jnp.clip(ub + alpha * kk + fb, lo, hi)
        xn = model_step(x, u, d, car, dt, model, substeps)
        return (xn, u), (u, xn)

    return jax.lax.scan(step, (x0, u_prev), (U, k, K, Zbar, stages))[1]


def solve(x0, U, u_prev, ref_h: RefPoint, w: MPCWeights, vehicle: VehicleParams,
          config: MPCConfig, iters=None, d=None):
    """Run the fixed budget of iLQR (Gauss-Newton) iterations from the initial guess U.

    Args:
      x0: (5,) measured state ((7,) with ``config.model`` "dst", ``vehicle.dst_state``);
      U: (N, 2) initial inputs (clipped into the box);
      u_prev: (2,) input applied last; ref_h: horizon reference (N,).
      iters: iteration count (default ``config.gn_iters``); may be a traced
        integer, so that one compiled solver serves every budget.
      d: (2,) disturbance of the prediction model (``model_step``; default 0).
    Returns:
      (U, cost): improved inputs (N, 2) and their OCP cost.
    """
    dt = config.dt
    lo, hi = _bounds(vehicle, U.dtype)
    U = jnp.clip(U, lo, hi)
    stages = stage_vehicles(vehicle, ref_h.a_par, U.dtype)
    th_ref = heading_reference(ref_h, x0[2], stages, w.slip_heading)
    alphas = jnp.array(config.alphas, U.dtype)
    cost = lambda X, Uc: _cost(X, Uc, u_prev, ref_h.xy, th_ref, ref_h.speed, w, vehicle)  # noqa: E731
    d = jnp.zeros(2, U.dtype) if d is None else jnp.asarray(d, U.dtype)
    model, sub = config.model, config.substeps
    X = rollout(x0, U, vehicle, dt, d, stages, model, sub)
    J0 = cost(X, U)

    def iteration(_, carry):
        U, X, J = carry
        lin = _linearise(x0, U, X, u_prev, ref_h.xy, th_ref, ref_h.speed, w, vehicle, dt, d, stages,
                         model, sub)
        k, K = backward_pass(lin, U, lo, hi, w, dt)
        Uc, Xc = jax.vmap(_forward, (None, None, None, None, None, None, 0) + (None,) * 7)(
            x0, u_prev, U, X, k, K, alphas, lo, hi, stages, dt, d, model, sub)
        Jc = jax.vmap(cost)(Xc, Uc)
        best = jnp.argmin(Jc)
        # keep the current inputs unless a step lowers the cost (monotone)
        better = Jc[best] < J
        pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        return pick(Uc[best], U), pick(Xc[best], X), pick(Jc[best], J)

    iters = config.gn_iters if iters is None else iters
    U, X, J = jax.lax.fori_loop(0, iters, iteration, (U, X, J0))
    return U, J


def feedforward(x0, ref_h: RefPoint, vehicle: VehicleParams, config: MPCConfig):
    """Initial guess (N, 2) from the reference: a = a_par_ref, delta_dot from delta_ref = atan(L kappa_ref)."""
    delta_ref = jnp.arctan(vehicle.wheelbase * ref_h.curvature)
    ddot = jnp.diff(jnp.concatenate([x0[3:4], delta_ref])) / config.dt
    return jnp.stack([ref_h.a_par, ddot], -1)


def init_state(x0, ref: Reference, t0, vehicle: VehicleParams, config: MPCConfig) -> MPCState:
    """Warm start for the first control step at time t0 [s]: the reference feed-forward."""
    lo, hi = _bounds(vehicle, ref.xy.dtype)
    U = jnp.clip(feedforward(x0, horizon_reference(ref, t0, config), vehicle, config), lo, hi)
    return MPCState(U=U, u_prev=U[0], x_prev=jnp.asarray(x0, U.dtype), d=jnp.zeros(2, U.dtype))


def mpc_step(state: MPCState, x, ref: Reference, t, w: MPCWeights, vehicle: VehicleParams,
             config: MPCConfig, period=None):
    """One control step at time t [s] from state x (5,) ((7,) for ``config.model`` "dst").

    ``period``: time [s] since the last step (default ``config.dt``), for the
    disturbance estimate (``update_disturbance``, on when ``w.disturbance_gain > 0``).

    Returns:
      (u, new_state, cost): the input (2,) to apply now, the warm start for the
      next step (solution shifted by one step), the OCP cost reached.
    """
    ref_h = horizon_reference(ref, t, config)
    period = config.dt if period is None else period
    x = jnp.asarray(x, state.U.dtype)
    mask = jnp.stack([jnp.asarray(w.disturbance_lateral, x.dtype),
                      jnp.asarray(w.disturbance_yaw, x.dtype)])
    if config.model == "dst":                 # its model has the slip the estimate stands in for
        d = state.d
    else:
        d = update_disturbance(state.d, state.x_prev, state.u_prev, x, w.disturbance_gain, mask,
                               vehicle, period)
        d = jnp.where(t > 0, d, state.d)      # no previous step at the first one
    U, J = solve(x, state.U, state.u_prev, ref_h, w, vehicle, config, d=d)
    shifted = jnp.concatenate([U[1:], U[-1:]])
    return U[0], MPCState(U=shifted, u_prev=U[0], x_prev=x, d=d), J
