"""Kinematic single-track car with F1TENTH limits and a friction-circle grip model.

State ``x = [x, y, theta, delta, v]`` (rear-axle position [m], heading [rad],
front steering angle [rad], speed [m/s]); input ``u = [a, delta_dot]``
(longitudinal acceleration [m/s^2], steering rate [rad/s]); wheelbase
``L = lf + lr``. The nominal model is CommonRoad's kinematic single-track (KS)
model (rear-axle reference point)::

    x' = v cos(theta)      y' = v sin(theta)      theta' = v tan(delta) / L
    delta' = delta_dot     v' = a

(``ks_dynamics`` adds a dynamic car's steady tyre slip when ``VehicleParams.slip_*`` are set:
the MPC's model for the ST plants.)

**Actuator limits** (F1TENTH, NOTES.md section 3), applied exactly as CommonRoad's
``steering_constraints`` / ``acceleration_constraints`` (so the plant *is* KS
when the grip suffices)::

    delta_dot <- 0 if (delta <= -delta_max and delta_dot <= 0) or (delta >= delta_max and delta_dot >= 0)
                 else clip(delta_dot, -delta_dot_max, delta_dot_max)
    a_pos      = a_max * v_switch / v if v > v_switch else a_max      (v_switch = inf: off)
    a         <- 0 if (v <= v_min and a <= 0) or (v >= v_max and a >= 0)
                 else clip(a, -a_max, a_pos)

**Grip** (friction circle of radius ``mu(x, y) g``). The tyres are asked for the
commanded longitudinal acceleration ``a`` and the lateral acceleration the
steering demands, ``a_lat = v^2 tan(delta) / L``. With the demand ratio
``rho = sqrt(a^2 + a_lat^2) / (mu g)``, the delivered acceleration vector is the
demanded one scaled by ``s(rho) = sat(rho) / rho``, where::

    sat(rho) = rho                                               rho <= k
             = k + (1 - k) tanh((rho - k) / (1 - k))             rho >  k

with the knee ``k = grip_knee`` (0.9). ``sat`` is C2 at the knee, strictly
below 1, and tends to 1 (the full circle ``mu g``) for large demands, so the
delivered ``sqrt(a_eff^2 + a_lat_eff^2) = sat(rho) mu g < mu g`` always, and
below the knee nothing changes (``s = 1``: the plant equals KS exactly). Then::

    a_eff     = s a                         (the longitudinal acceleration is cut)
    kappa_eff = a_lat_eff / v^2 = s tan(delta) / L   (the car runs wide)
    theta'    = v kappa_eff = s v tan(delta) / L,    v' = s a

so on a circle driven at a speed above ``sqrt(mu g R)`` with a large steering
demand the followed radius tends to ``v^2 / (mu g)``. The tanh knee keeps the
right-hand side smooth (C2) for RK4; the plant integrates it with RK4 at 0.01 s,
looking ``mu`` up at every RK4 stage from a friction ``Grid`` (``jaxrace.grid``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxrace.config import SimConfig, VehicleConfig
from jaxrace.grid import Grid, bilinear

_V, _S = VehicleConfig, SimConfig   # every default below is written once, there

G = 9.81  # gravity [m/s^2]


class VehicleParams(NamedTuple):
    """Car parameters (F1TENTH gym defaults); floats, passed to jitted code as a pytree.

    Attributes:
      lf, lr: distances of the front / rear axle from the centre of gravity [m].
      width, length: chassis size [m].
      delta_max: steering limit [rad]; delta_dot_max: steering-rate limit [rad/s].
      a_max: acceleration limit [m/s^2]; v_switch: speed above which the
        positive limit falls as a_max v_switch / v [m/s] (inf: off, the default).
      v_min, v_max: speed limits [m/s].
      g: gravity [m/s^2]; grip_knee: demand ratio where tyre saturation starts.
      slip_front, slip_rear: ``1 / (mu C_S)`` per axle [rad]: the steady tyre slip per g of
        lateral acceleration the MPC's model assumes (``ks_dynamics``); 0 (default): the
        plain KS model.
      load_height: centre-of-gravity height [m] of the load transfer the MPC's slip model
        takes from the reference's longitudinal acceleration (``loaded_slip``); 0 (default):
        none.
      yaw_inertia: yaw moment of inertia per unit mass ``I / m`` [m^2] of the MPC's dynamic
        model (``dst_dynamics``).
    """

    lf: float = _V.wheelbase - _S.lr
    lr: float = _S.lr
    width: float = _S.width
    length: float = _S.length
    delta_max: float = _V.delta_max
    delta_dot_max: float = _S.delta_dot_max
    a_max: float = _S.a_max
    v_switch: float = _S.v_switch if _S.v_switch > 0 else float("inf")
    v_min: float = _S.speed_min
    v_max: float = _S.speed_max
    g: float = G
    grip_knee: float = _S.grip_knee
    slip_front: float = 0.0
    slip_rear: float = 0.0
    load_height: float = 0.0
    yaw_inertia: float = _S.inertia / _S.mass

    @property
    def wheelbase(self):
        """L = lf + lr [m]."""
        return self.lf + self.lr


def constrain_input(x, u, p: VehicleParams):
    """CommonRoad's steering and acceleration constraints: (5,), (2,) -> (2,) admissible [a, delta_dot]."""
    delta, v = x[3], x[4]
    a, ddot = u[0], u[1]
    at_limit = ((delta <= -p.delta_max) & (ddot <= 0)) | ((delta >= p.delta_max) & (ddot >= 0))
    ddot = jnp.where(at_limit, 0.0, jnp.clip(ddot, -p.delta_dot_max, p.delta_dot_max))
    # a_max * v_switch / v, written so that v_switch = inf gives a_max without inf/inf
    a_pos = p.a_max * jnp.minimum(1.0, p.v_switch / jnp.maximum(jnp.abs(v), 1e-6))
    a_pos = jnp.where(v > p.v_switch, a_pos, p.a_max)
    stopped = ((v <= p.v_min) & (a <= 0)) | ((v >= p.v_max) & (a >= 0))
    a = jnp.where(stopped, 0.0, jnp.clip(a, -p.a_max, a_pos))
    return jnp.stack([a, ddot])


def saturate(rho, knee):
    """Delivered / available grip for a demand ratio rho >= 0: identity up to ``knee``, then a C2 tanh knee to 1."""
    span = 1.0 - knee
    return jnp.where(rho <= knee, rho, knee + span * jnp.tanh((rho - knee) / span))


def grip_scale(a, a_lat, mu, p: VehicleParams):
    """Factor s in (0, 1] that scales the demanded (a, a_lat) [m/s^2] onto the friction circle mu g."""
    cap = jnp.maximum(mu * p.g, 1e-6)
    demand = jnp.sqrt(a * a + a_lat * a_lat + 1e-30)
    rho = demand / cap
    return jnp.where(rho <= p.grip_knee, 1.0, saturate(rho, p.grip_knee) / jnp.maximum(rho, 1e-30))


def ks_dynamics(x, u, p: VehicleParams):
    """Nominal KS right-hand side, no limits and no grip (the MPC's model): (5,), (2,) -> (5,).

    With ``p.slip_front``/``p.slip_rear`` it is the KS model with the steady slip of linear
    tyres: at lateral acceleration ``a_y`` the axles slip ``alpha = k a_y`` with
    ``k = slip / g`` (the CommonRoad ST tyre law in steady cornering at zero longitudinal
    acceleration). With ``delta = L kappa + alpha_f - alpha_r`` the path curvature is
    ``tan(delta) / (L + (k_f - k_r) v^2)`` (``k_f - k_r``: the understeer gradient) and the
    rear axle drifts outward at ``v alpha_r``. Still five states: the offset of a car's
    steady cornering, not its slip dynamics. The load transfer (``h``) is not in it: with it
    on the input ``a`` the linearised model steers with the brake, and the MPC oscillates
    bang-bang in the braking zones (kidney at 9 m/s); the MPC loads each stage by the
    reference's acceleration instead (``loaded_slip``, ``mpc.stage_vehicles``).
    """
    theta, delta, v = x[2], x[3], x[4]
    k_f, k_r = p.slip_front / p.g, p.slip_rear / p.g
    # floor at L / 2: an oversteering car (k_f < k_r) has no steady state past its critical speed
    kappa = jnp.tan(delta) / jnp.maximum(p.wheelbase + (k_f - k_r) * v * v, 0.5 * p.wheelbase)
    drift = k_r * v * v * v * kappa            # v alpha_r, outward of the turn [m/s]
    return jnp.stack([v * jnp.cos(theta) + drift * jnp.sin(theta),
                      v * jnp.sin(theta) - drift * jnp.cos(theta),
                      v * kappa, u[1], u[0]])


def loaded_slip(p: VehicleParams, a):
    """``p`` with each axle's steady slip at longitudinal acceleration ``a`` [m/s^2] (a scalar).

    CommonRoad's ST car loads its axles ``Fz_f ~ g lr - a h`` and ``Fz_r ~ g lf + a h``
    (``h = p.load_height``), and a linear tyre slips in inverse proportion to its load, so
    the slips of ``ks_dynamics`` scale by ``g lr / (g lr - a h)`` and ``g lf / (g lf + a h)``
    (each load floored at a quarter of the static one). Why: at mu 1.1 accelerating at
    5 m/s^2 through a bend the front slips 1.28x and the rear 0.81x the static slip, so the
    car needs about four times the steer the static model predicts beyond ``L kappa``
    (kidney at 9 m/s: 0.09 rad against 0.027), and when the throttle lifts the steer it
    needs drops at once; the MPC's model without it let the car drift 0.1 m toward the wall
    there. ``h = 0`` or ``a = 0``: ``p`` unchanged.
    """
    ah = a * p.load_height
    g_lr, g_lf = p.g * p.lr, p.g * p.lf
    front = g_lr / jnp.maximum(g_lr - ah, 0.25 * g_lr)
    rear = g_lf / jnp.maximum(g_lf + ah, 0.25 * g_lf)
    return p._replace(slip_front=p.slip_front * front, slip_rear=p.slip_rear * rear)


def plant_dynamics(x, u, mu, p: VehicleParams):
    """Plant right-hand side: actuator limits then the friction circle (module docstring).

    Args:
      x: (5,) state; u: (2,) commanded [a, delta_dot]; mu: () friction coefficient here.
    Returns:
      (5,) state derivative.
    """
    u = constrain_input(x, u, p)
    theta, delta, v = x[2], x[3], x[4]
    yaw_rate = v * jnp.tan(delta) / p.wheelbase
    s = grip_scale(u[0], v * yaw_rate, mu, p)
    return jnp.stack([v * jnp.cos(theta), v * jnp.sin(theta), s * yaw_rate, u[1], s * u[0]])


def rk4(f, x, u, dt):
    """One classical Runge-Kutta step of x' = f(x, u) with u held: returns x(t + dt)."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def friction_at(friction: Grid, xy):
    """Friction coefficient mu at world points (..., 2) [m] by bilinear lookup of the field."""
    return bilinear(friction.values, friction.origin, friction.resolution, xy)


def plant_step(x, u, friction: Grid, p: VehicleParams, dt):
    """One RK4 step [dt s] of the plant with mu looked up at every stage: (5,), (2,) -> (5,)."""
    def f(xs, us):
        return plant_dynamics(xs, us, friction_at(friction, xs[:2]), p)
    return rk4(f, x, u, dt)


#: Speed [m/s] below which ``dst_dynamics`` holds its 1/v terms (the slip dynamics' stiffness
#: grows as 1/v; RK4 at 0.0125 s is stable on it above about 0.5 m/s, as the plant's at 0.01 s).
DST_SPEED_FLOOR = 0.5


def dst_dynamics(z, u, p: VehicleParams):
    """The MPC's dynamic single-track model: linear tyres, yaw rate and body slip (7,), (2,) -> (7,).

    State ``z = [x_r, y_r, theta, delta, v_r, r, beta]``: the KS state (rear-axle position,
    heading, steering, the rear axle's speed along the heading ``v_r = v cos(beta)``) plus the
    yaw rate ``r`` [rad/s] and the slip angle ``beta`` at the centre of gravity [rad]; input
    ``[a, delta_dot]`` (``a`` the CoG's ``v'``, as in CommonRoad). The equations are
    CommonRoad's ST (``plant.st_dynamics``) with the tyre force per unit mass
    ``F_y / m = (g l / L) alpha / slip`` of ``p.slip_front`` / ``p.slip_rear`` (``1 / (mu C_S)``),
    written in z (``p_r = p_cog - lr (cos, sin)(theta)``)::

        alpha_f = delta - beta - lf r / v     alpha_r = -beta + lr r / v     v = v_r / cos(beta)
        r'      = (lf F_yf - lr F_yr) / I     beta' = (F_yf + F_yr) / (m v) - r
        p_r'    = v (cos, sin)(theta + beta) + lr r (sin, -cos)(theta)
        v_r'    = a cos(beta) - v sin(beta) beta'

    The axle loads are the static ones: the load transfer enters through the slips
    (``loaded_slip`` by the reference's acceleration, ``mpc.stage_vehicles``), not through the
    input ``a`` (see ``ks_dynamics`` for why). Its steady state at zero input is
    ``ks_dynamics``' with the same slips. No actuator limits and no friction limit: the MPC
    knows the tyres' stiffness, not the grip. Why: the KS model has no yaw dynamics, so near
    the grip limit it cannot predict the ST car's lagging yaw, or its yaw instability when it
    brakes (critical speed 5-7 m/s on f1tenth_gym's tyres), and chases them bang-bang.
    """
    theta, delta, v_r, r, beta = z[2], z[3], z[4], z[5], z[6]
    lwb = p.wheelbase
    v = v_r / jnp.cos(beta)
    vs = jnp.where(jnp.abs(v) < DST_SPEED_FLOOR, jnp.where(v < 0, -DST_SPEED_FLOOR, DST_SPEED_FLOOR), v)
    f_f = p.g * p.lr / lwb * (delta - beta - p.lf * r / vs) / p.slip_front
    f_r = p.g * p.lf / lwb * (-beta + p.lr * r / vs) / p.slip_rear
    d_beta = (f_f + f_r) / vs - r
    c, s = jnp.cos(theta), jnp.sin(theta)
    course = theta + beta
    return jnp.stack([v * jnp.cos(course) + p.lr * r * s, v * jnp.sin(course) - p.lr * r * c,
                      r, u[1], u[0] * jnp.cos(beta) - v * jnp.sin(beta) * d_beta,
                      (p.lf * f_f - p.lr * f_r) / p.yaw_inertia, d_beta])


def dst_step(z, u, p: VehicleParams, dt, substeps: int = 4):
    """``substeps`` RK4 steps of ``dst_dynamics`` over dt [s] in all: (7,), (2,) -> (7,)."""
    h = dt / substeps
    for _ in range(substeps):
        z = rk4(lambda zs, us: dst_dynamics(zs, us, p), z, u, h)
    return z


def dst_state(x5, r, beta):
    """The MPC's dynamic state (7,) from the KS state x5 (5,), yaw rate r [rad/s] and slip beta [rad]."""
    return jnp.concatenate([jnp.asarray(x5), jnp.stack([r, beta]).astype(jnp.asarray(x5).dtype)])


def ks_step(x, u, p: VehicleParams, dt):
    """One RK4 step [dt s] of the nominal KS model (the MPC's prediction model): (5,), (2,) -> (5,)."""
    return rk4(lambda xs, us: ks_dynamics(xs, us, p), x, u, dt)


def uniform_friction(mu, origin, extent, resolution=1.0, dtype=None) -> Grid:
    """Constant friction field ``mu`` covering [origin, origin + extent] (2,) [m]; a Grid of ``dtype``."""
    dtype = dtype or jnp.result_type(float)
    n = np.maximum(2, np.ceil(np.asarray(extent, float) / resolution).astype(int) + 1)
    return Grid(jnp.full((int(n[0]), int(n[1])), mu, dtype=dtype), jnp.asarray(origin, dtype),
                jnp.asarray(resolution, dtype))
