"""Dynamic single-track plant: a car that slides before it crashes.

Pure, jittable, vmappable JAX; floats in ``PlantParams`` (a pytree argument, no
recompilation when values change); float32 and float64 alike.

**State** (CommonRoad ST order, reference point the centre of gravity, CoG)::

    x7 = [x, y, delta, v, psi, psi_dot, beta]
         CoG position [m], front steering angle [rad], CoG speed [m/s] (magnitude of
         the CoG velocity, along psi + beta), heading [rad], yaw rate [rad/s], slip
         angle at the CoG [rad]

**Input** ``u_cr = [delta_dot, a]`` (steering rate [rad/s], acceleration [m/s^2]) in
CommonRoad's order inside this module; the rest of jaxrace uses ``u = [a, delta_dot]``
(``to_cr_input`` / ``from_cr_input``) and the kinematic rear-axle state
``x5 = [x_rear, y_rear, theta, delta, v]`` (``from_kinematic`` / ``observe``).

**Actuator limits**: CommonRoad's ``steering_constraints`` and ``acceleration_constraints``
(``delta_dot`` set to 0 at the steering stops, else clipped to [sv_min, sv_max];
``a`` clipped to [-a_max, a_pos], a_pos = a_max v_switch / v above v_switch, and 0
at the speed limits), exactly as ``vehicle_dynamics_st`` applies them.

**Single-track equations** (wheelbase ``L = lf + lr``, ``g`` 9.81 m/s^2, ``mu`` the
friction coefficient under the car)::

    Fz_f = m (g lr - a h) / L          Fz_r = m (g lf + a h) / L       (load transfer)
    alpha_f = delta - beta - lf psi_dot / v      alpha_r = -beta + lr psi_dot / v
    x' = v cos(psi + beta)   y' = v sin(psi + beta)   delta' = delta_dot   v' = a
    psi' = psi_dot
    psi_dot' = (lf F_yf - lr F_yr) / I
    beta'    = (F_yf + F_yr) / (m v) - psi_dot

with the lateral tyre forces

* ``"st"`` (linear tyres, CommonRoad/f1tenth_gym ``vehicle_dynamics_st``):
  ``F_y = mu C_S Fz alpha`` (C_Sf front, C_Sr rear; written out, these are the
  equations of Althoff & Wuersching, "CommonRoad: Vehicle Models", 2020, sec. 5,
  which f1tenth_gym uses with its own C_Sf, C_Sr);
* ``"st_pacejka"`` (simplified Magic Formula, Pacejka, "Tire and Vehicle Dynamics",
  ch. 4): ``F_y = D sin(C atan(B alpha - E (B alpha - atan(B alpha))))``, ``D = mu Fz``,
  per axle (B_f, C_f, E_f), (B_r, C_r, E_r). Its slope at zero slip is
  ``B C D = B C mu Fz``, so with ``B = C_S / C`` it equals the linear tyre to first
  order (the plants agree for small slip) while the force saturates at ``mu Fz``:
  the car can no longer corner beyond ``mu g`` and slides.

**Low speed**: for ``|v| < v_kin`` the RHS is CommonRoad's kinematic branch (KS
model about the CoG, ``beta_kin = atan(lr tan(delta) / L)``,
``psi' = v cos(beta_kin) tan(delta) / L``, and the time derivatives of the kinematic
yaw rate and slip for the last two states, verbatim from ``vehicle_dynamics_st``,
including its ``(tan(delta)^2 lr / L)^2`` term in ``beta'``). CommonRoad switches at
0.1 m/s, f1tenth_gym at 0.5 m/s; the default here is f1tenth_gym's 0.5 m/s because
the dynamic branch's stiffness grows as 1/v and RK4 at 0.01 s is stable on it only
above about 0.45 m/s with these parameters (amplification of the [psi_dot, beta]
modes <= 0.96 at 0.5 m/s for any a in [-a_max, a_max], > 1 at 0.4 m/s). The switch is
hard, as in both references (no blend).

**Friction field**: ``plant_step`` reads ``mu`` at every RK4 stage from a friction
``Grid`` at the CoG, by ``bilinear``. The Grid holds the friction coefficient ``mu``
itself (as ``jaxrace.scenarios.friction_field`` and ``vehicle.uniform_friction``
build it), not a factor relative to ``PlantParams.mu``; ``PlantParams.mu`` is the
nominal value to build a uniform field from.

**Speeds below zero**: the dynamic branch is CommonRoad's for any sign of v; driven
in reverse faster than v_kin it is unstable (as in CommonRoad and f1tenth_gym).

Units SI throughout (m, s, rad, kg, N).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.config import SimConfig as _S, VehicleConfig as _V
from jaxrace.delay_line import DelayLine, delay_init, delay_pending, delay_push  # noqa: F401 (re-exported)
from jaxrace.grid import Grid, bilinear

MODELS = ("st", "st_pacejka")


class PlantParams(NamedTuple):
    """Dynamic plant parameters; floats only (a pytree passed to jitted code).

    Vehicle (f1tenth_gym defaults, NOTES.md section 3):
      mu: nominal friction coefficient [-] (the plant reads mu from the friction Grid).
      C_Sf, C_Sr: cornering stiffness per unit load and friction [1/rad], front / rear.
      lf, lr: CoG to front / rear axle [m]; h: CoG height [m]; m: mass [kg];
      I: yaw moment of inertia [kg m^2].
      s_min, s_max: steering stops [rad]; sv_min, sv_max: steering-rate limits [rad/s].
      v_switch: speed above which the positive acceleration limit falls as
        a_max v_switch / v [m/s]; a_max [m/s^2]; v_min, v_max: speed limits [m/s].
      width, length: chassis footprint, centred on the CoG [m]; g: gravity [m/s^2].

    Tyres (simplified Magic Formula, D = mu Fz):
      B_f, C_f, E_f / B_r, C_r, E_r: stiffness, shape and curvature factors per axle.
      Defaults: shape C = 1.5 and curvature E = 0, the rear-tyre values identified
      for ForzaETH's F1TENTH car (NUC1) and simulator model (SIM), published with
      their race stack (github.com/ForzaETH/race_stack, system_identification/id_analyser/models/:
      NUC1/NUC1_pacejka.txt rear C 1.5, E 1.1; SIM/SIM_pacejka.txt rear C 1.5,
      E 1.3e-15; their model F_y = mu Fz D sin(C atan(...)) is this one with D folded
      into mu). E = 0 since the formula needs E <= 1; C = 1.5 in both fits may be a
      bound of their fit. Their front fits (C 0.13 / 0.48 with peak factors D 12.3 /
      2.0) are ill-conditioned and not used. Their B is not used either (it belongs to
      their stiffness and D != 1): here B = C_S / C, so that the small-slip slope
      B C D equals the linear ST tyre's mu C_S Fz (B_f = 4.718 / 1.5,
      B_r = 5.4562 / 1.5); keep B = C_S / C when changing C_S or C. With these values
      the force peaks at mu Fz at alpha = tan(pi / 3) / B (0.55 rad front, 0.48 rad
      rear) and is 79 % (front) / 74 % (rear) of the linear tyre's at 0.2 rad.

    Low speed and spin:
      v_kin: below |v| < v_kin the RHS is the kinematic branch [m/s] (module docstring).
      max_yaw_rate [rad/s], max_beta [rad]: ``spun`` bounds. 8 rad/s is over twice
        the largest steady yaw rate the grip allows at full lock, sqrt(mu g tan(s_max) / L)
        = 3.7 rad/s; 0.8 rad is 3.5 x the kinematic slip at full lock (0.23 rad).

    Sensors and actuators:
      noise_pos [m], noise_heading [rad], noise_steer [rad], noise_speed [m/s]:
        standard deviations of the observation noise (``noisy_observation``).
      delay_steps: input delay in ``delay_push`` calls (rounded; a buffer length, so
        ``delay_init`` needs it concrete or a fixed ``length``).
    """

    mu: float = 1.0489
    C_Sf: float = _S.C_Sf
    C_Sr: float = _S.C_Sr
    lf: float = _V.wheelbase - _S.lr
    lr: float = _S.lr
    h: float = _S.h
    m: float = _S.mass
    I: float = _S.inertia
    s_min: float = -_V.delta_max
    s_max: float = _V.delta_max
    sv_min: float = -_S.delta_dot_max
    sv_max: float = _S.delta_dot_max
    v_switch: float = 7.319          # f1tenth_gym's ([sim] v_switch defaults to 0: off)
    a_max: float = _S.a_max
    v_min: float = _S.speed_min
    v_max: float = _S.speed_max
    width: float = _S.width
    length: float = _S.length
    g: float = 9.81
    B_f: float = _S.C_Sf / _S.tyre_C
    C_f: float = _S.tyre_C
    E_f: float = _S.tyre_E
    B_r: float = _S.C_Sr / _S.tyre_C
    C_r: float = _S.tyre_C
    E_r: float = _S.tyre_E
    v_kin: float = _S.v_kin
    max_yaw_rate: float = _S.max_yaw_rate
    max_beta: float = _S.max_beta
    noise_pos: float = 0.02
    noise_heading: float = math.radians(1.0)
    noise_steer: float = 0.0
    noise_speed: float = 0.05
    delay_steps: float = 1.0

    @property
    def wheelbase(self):
        """L = lf + lr [m]."""
        return self.lf + self.lr


# ----------------------------------------------------------------------------- inputs


def to_cr_input(u):
    """jaxrace input [a, delta_dot] (..., 2) -> CommonRoad order [delta_dot, a] (..., 2)."""
    u = jnp.asarray(u)
    return jnp.stack([u[..., 1], u[..., 0]], axis=-1)


def from_cr_input(u_cr):
    """CommonRoad input [delta_dot, a] (..., 2) -> jaxrace order [a, delta_dot] (..., 2)."""
    return to_cr_input(u_cr)


def constrain_input(x7, u_cr, p: PlantParams):
    """CommonRoad's steering and acceleration constraints: (7,), (2,) [delta_dot, a] -> (2,)."""
    delta, v = x7[2], x7[3]
    ddot, a = u_cr[0], u_cr[1]
    at_stop = ((delta <= p.s_min) & (ddot <= 0)) | ((delta >= p.s_max) & (ddot >= 0))
    ddot = jnp.where(at_stop, 0.0, jnp.clip(ddot, p.sv_min, p.sv_max))
    a_pos = jnp.where(v > p.v_switch, p.a_max * p.v_switch / jnp.where(v > p.v_switch, v, 1.0),
                      p.a_max)
    at_limit = ((v <= p.v_min) & (a <= 0)) | ((v >= p.v_max) & (a >= 0))
    a = jnp.where(at_limit, 0.0, jnp.clip(a, -p.a_max, a_pos))
    return jnp.stack([ddot, a]).astype(jnp.result_type(x7, u_cr))


# ----------------------------------------------------------------------------- tyres


def magic_formula(alpha, B, C, E):
    """Simplified Magic Formula normalised by D: sin(C atan(B alpha - E (B alpha - atan(B alpha)))) [-]."""
    ba = B * alpha
    return jnp.sin(C * jnp.arctan(ba - E * (ba - jnp.arctan(ba))))


def _linear_tyres(alpha_f, alpha_r, fz_f, fz_r, mu, p):
    return mu * p.C_Sf * fz_f * alpha_f, mu * p.C_Sr * fz_r * alpha_r


def _pacejka_tyres(alpha_f, alpha_r, fz_f, fz_r, mu, p):
    return (mu * fz_f * magic_formula(alpha_f, p.B_f, p.C_f, p.E_f),
            mu * fz_r * magic_formula(alpha_r, p.B_r, p.C_r, p.E_r))


# ----------------------------------------------------------------------------- dynamics


def _single_track(x7, u_cr, mu, p: PlantParams, tyres):
    """Constrained ST right-hand side with the given lateral tyre law and the kinematic switch."""
    x7 = jnp.asarray(x7)
    u = constrain_input(x7, jnp.asarray(u_cr), p)
    ddot, a = u[0], u[1]
    delta, v, psi, r, beta = x7[2], x7[3], x7[4], x7[5], x7[6]
    lwb = p.lf + p.lr
    kinematic = jnp.abs(v) < p.v_kin

    # kinematic branch (CommonRoad vehicle_dynamics_st, |v| < v_kin), reference point the CoG
    tan_d, cos_d = jnp.tan(delta), jnp.cos(delta)
    beta_k = jnp.arctan(tan_d * p.lr / lwb)
    d_beta = (p.lr * ddot) / (lwb * cos_d ** 2 * (1.0 + (tan_d ** 2 * p.lr / lwb) ** 2))
    dd_psi = (a * jnp.cos(beta) * tan_d - v * jnp.sin(beta) * d_beta * tan_d
              + v * jnp.cos(beta) * ddot / cos_d ** 2) / lwb
    f_kin = jnp.stack([v * jnp.cos(beta_k + psi), v * jnp.sin(beta_k + psi), ddot, a,
                       v * jnp.cos(beta_k) * tan_d / lwb, dd_psi, d_beta])

    # dynamic branch; v replaced where the kinematic branch is taken (no 1/0, finite gradients)
    vs = jnp.where(kinematic, 1.0, v)
    fz_f = p.m * (p.g * p.lr - a * p.h) / lwb
    fz_r = p.m * (p.g * p.lf + a * p.h) / lwb
    alpha_f = delta - beta - p.lf * r / vs
    alpha_r = -beta + p.lr * r / vs
    fy_f, fy_r = tyres(alpha_f, alpha_r, fz_f, fz_r, mu, p)
    f_dyn = jnp.stack([v * jnp.cos(beta + psi), v * jnp.sin(beta + psi), ddot, a, r,
                       (p.lf * fy_f - p.lr * fy_r) / p.I,
                       (fy_f + fy_r) / (p.m * vs) - r])
    return jnp.where(kinematic, f_kin, f_dyn)


def st_dynamics(x7, u_cr, mu, p: PlantParams):
    """CommonRoad ``vehicle_dynamics_st`` with linear tyres, its input constraints and kinematic switch.

    Args:
      x7: (7,) state [x, y, delta, v, psi, psi_dot, beta]; u_cr: (2,) [delta_dot, a]
        (CommonRoad order) [rad/s, m/s^2]; mu: () friction coefficient under the car.
    Returns:
      (7,) state derivative (SI units per second).
    """
    return _single_track(x7, u_cr, mu, p, _linear_tyres)


def pacejka_dynamics(x7, u_cr, mu, p: PlantParams):
    """The single-track RHS of ``st_dynamics`` with Magic-Formula lateral forces (D = mu Fz).

    Same arguments, shapes and units as ``st_dynamics``; equals it to first order in the
    slip angles when B = C_S / C (the defaults).
    """
    return _single_track(x7, u_cr, mu, p, _pacejka_tyres)


_RHS = {"st": st_dynamics, "st_pacejka": pacejka_dynamics}


def _rhs(model: str):
    try:
        return _RHS[model]
    except KeyError:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}") from None


def friction_at(friction: Grid, xy):
    """Friction coefficient mu at world points (..., 2) [m] by bilinear lookup of the field."""
    return bilinear(friction.values, friction.origin, friction.resolution, xy)


def plant_step(x7, u, friction: Grid, p: PlantParams, dt, model: str = "st_pacejka"):
    """One RK4 step of the dynamic plant, input held, mu looked up at the CoG at every stage.

    Args:
      x7: (7,) state; u: (2,) command in jaxrace's order [a, delta_dot] [m/s^2, rad/s];
      friction: Grid of mu; p: PlantParams; dt: step [s];
      model: static, "st" (linear tyres) or "st_pacejka" (Magic Formula).
    Returns:
      (7,) state at t + dt, in x7's dtype.
    """
    f = _rhs(model)
    x7 = jnp.asarray(x7)
    dtype = x7.dtype
    u_cr = to_cr_input(jnp.asarray(u, dtype))

    def rhs(xs):
        mu = friction_at(friction, xs[:2]).astype(dtype)
        return f(xs, u_cr, mu, p).astype(dtype)

    k1 = rhs(x7)
    k2 = rhs(x7 + 0.5 * dt * k1)
    k3 = rhs(x7 + 0.5 * dt * k2)
    k4 = rhs(x7 + dt * k3)
    return (x7 + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)).astype(dtype)


# ----------------------------------------------------------------------------- converters


def from_kinematic(x5, p: PlantParams):
    """Kinematic rear-axle state (5,) [x_r, y_r, theta, delta, v_r] -> ST state (7,).

    The car on the kinematic manifold: CoG = rear axle + lr along theta, psi = theta,
    beta = atan(lr tan(delta) / L), yaw rate v_r tan(delta) / L, and the CoG speed
    v = v_r / cos(beta) (the rear axle moves along the heading at v_r; the CoG also
    turns about it). ``observe`` inverts this exactly.
    """
    x5 = jnp.asarray(x5)
    xr, yr, th, delta, vr = x5[0], x5[1], x5[2], x5[3], x5[4]
    lwb = p.lf + p.lr
    beta = jnp.arctan(p.lr * jnp.tan(delta) / lwb)
    return jnp.stack([xr + p.lr * jnp.cos(th), yr + p.lr * jnp.sin(th), delta,
                      vr / jnp.cos(beta), th, vr * jnp.tan(delta) / lwb, beta])


def steady_cornering(x7, kappa, mu, p: PlantParams, model: str, iterations: int = 8):
    """The ST state (7,) x7 moved onto steady cornering at its speed on a path of curvature
    ``kappa`` [1/m]: yaw rate ``v cos(beta) kappa`` (the rear axle's speed over the path radius),
    and the steering and body slip that hold it (``psi_ddot = beta_dot = 0`` at zero input),
    found by Newton's method from x7's own (kinematic) values; position and heading kept.

    Why: a lap with a flying start begins in a corner the car is already driving; started on
    the kinematic manifold (no tyre slip) the ST car spends its first half second settling
    and that transient, not the grip, sets the lap's largest tracking error. Below ``v_kin``
    (the kinematic branch) x7 is returned unchanged.
    """
    f = _rhs(model)
    zero = jnp.zeros(2, x7.dtype)

    def with_slip(z):
        delta = jnp.clip(z[0], p.s_min, p.s_max)
        r = x7[3] * jnp.cos(z[1]) * kappa
        return x7.at[2].set(delta).at[5].set(r).at[6].set(z[1])

    def residual(z):
        return f(with_slip(z), zero, mu, p)[5:7] * jnp.array([p.I / p.m, 1.0], x7.dtype)

    def newton(z, _):
        # the 2 x 2 Newton step by Cramer's rule: no LAPACK call inside the batched lap
        (a, b), (c, d) = jax.jacfwd(residual)(z) + 1e-12 * jnp.eye(2, dtype=z.dtype)
        r = residual(z)
        step = jnp.stack([d * r[0] - b * r[1], a * r[1] - c * r[0]]) / (a * d - b * c)
        return z - step, None

    z, _ = jax.lax.scan(newton, jnp.stack([x7[2], x7[6]]), None, length=iterations)
    ok = jnp.all(jnp.isfinite(z)) & (jnp.abs(x7[3]) >= p.v_kin) & (jnp.abs(z[1]) < p.max_beta)
    return jnp.where(ok, with_slip(z), x7)


def observe(x7, p: PlantParams):
    """What the controller sees: ST state (7,) -> kinematic state (5,) [x_r, y_r, psi, delta, v_obs].

    Rear-axle position (CoG - lr along psi), heading psi, steering delta, and
    v_obs = v cos(beta): the rear axle's velocity component along the heading, i.e.
    what rear-wheel odometry measures and the speed of the MPC's KS model (rear-axle
    reference); it is the exact inverse of ``from_kinematic``. The lateral velocity
    of a sliding car is not observed.
    """
    x7 = jnp.asarray(x7)
    x, y, delta, v, psi, beta = x7[0], x7[1], x7[2], x7[3], x7[4], x7[6]
    return jnp.stack([x - p.lr * jnp.cos(psi), y - p.lr * jnp.sin(psi), psi, delta,
                      v * jnp.cos(beta)])


# ----------------------------------------------------------------------------- sensors


def noise_std(p: PlantParams, dtype=None):
    """Observation noise standard deviations (5,) for [x_r, y_r, theta, delta, v]."""
    return jnp.asarray([p.noise_pos, p.noise_pos, p.noise_heading, p.noise_steer,
                        p.noise_speed], dtype)


def noisy_observation(x5, key, p: PlantParams):
    """x5 (5,) plus independent Gaussian noise of ``noise_std(p)``; exactly x5 if the stds are 0.

    Reproducible by ``key`` (a jax.random key); heading noise is not wrapped.
    """
    x5 = jnp.asarray(x5)
    std = noise_std(p, x5.dtype)
    return x5 + std * jax.random.normal(key, x5.shape, x5.dtype)


# ----------------------------------------------------------------------------- safety


def footprint_points(x7, p: PlantParams):
    """(12, 2) world points [m] on the car's length x width rectangle around the CoG.

    The four corners, three more points on each long side (quarters) and the
    midpoints of the short sides: spacing at most length / 4 = 0.145 m.
    """
    x7 = jnp.asarray(x7)
    hl, hw = 0.5 * p.length, 0.5 * p.width
    s = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    body = np.concatenate([np.stack([s, np.ones(5)], -1), np.stack([s, -np.ones(5)], -1),
                           [[1.0, 0.0], [-1.0, 0.0]]])              # (12, 2) in units of (hl, hw)
    bx, by = body[:, 0] * hl, body[:, 1] * hw
    c, sn = jnp.cos(x7[4]), jnp.sin(x7[4])
    return jnp.stack([x7[0] + c * bx - sn * by, x7[1] + sn * bx + c * by], axis=-1)


def footprint_clearance(x7, sdf: Grid, p: PlantParams):
    """Smallest signed distance [m] of the footprint points to the walls (sdf > 0 inside).

    Bilinear lookups of the sdf Grid at ``footprint_points``; the car touches a wall
    (crash) when the clearance is < 0. Returns () in x7's dtype.
    """
    pts = footprint_points(x7, p)
    d = bilinear(sdf.values, sdf.origin, sdf.resolution, pts)
    return jnp.min(d).astype(jnp.asarray(x7).dtype)


def spun(x7, p: PlantParams):
    """() bool: the car is spinning, |psi_dot| > max_yaw_rate or |beta| > max_beta."""
    x7 = jnp.asarray(x7)
    return (jnp.abs(x7[5]) > p.max_yaw_rate) | (jnp.abs(x7[6]) > p.max_beta)
