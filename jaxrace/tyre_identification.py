"""The MPC's tyre model, identified from the lap the car just drove.

The MPC's kinematic model knows the dynamic car's steady tyre slip at one friction
``mu`` (``vehicle.ks_dynamics``: ``1 / (mu C_S)`` rad per g of lateral acceleration per
axle). If that ``mu`` is wrong, the car tracks with a steady offset that says nothing
about the grip limit: at mu 0.6 with the model at mu 1 the tracking error on kidney stays
above ``e_th`` however far the map is lowered (the loop ends 47 % above the OCP; with the
model at the true 0.6, 11 %). At mu 1.1 the model at 0.6 is as bad the other way round.

So after each lap the loop reads ``mu`` off what the car did, from the poses it observed
(no friction is told), by the single-track car's force balance at every sample: from the
centre of gravity's motion (positions by central differences, its speed ``v``, body slip
``beta`` and yaw rate ``r``)

    F_yf + F_yr = m v (beta_dot + r),      I r_dot = lf F_yf - lr F_yr
    =>  F_yr = (lf m v (beta_dot + r) - I r_dot) / (lf + lr),

the rear tyre's force, and with its slip ``alpha_r = -beta + lr r / v`` and load
``F_zr = m (g lf + a h) / (lf + lr)`` (CommonRoad's ST car, whose linear tyres give
``F_yr = mu C_Sr F_zr alpha_r``) each sample's reading

    1 / mu_k = C_Sr alpha_r F_zr / F_yr .

The lap's friction is the median of the readings (``identify_mu``); a rolling median
along the lap gives the friction where the car is (``local_mu``), which finds a patch of
low grip on the first lap through it. A first version used the steady-state law
``alpha_r = a_y / (mu C_Sr g)``: its readings lag the yaw dynamics, so a 0.5 Hz slalom
read 8 % high, the two 0.22 patches on kidney read 0.3-0.6 (and the samples just after
them 0.5 on a 1.1 track); the force balance reads the patches at 0.22 and no window of
the high-grip part of that lap below 0.82.
Pure and jittable; every array (J,) or (J, 5), batch in front with vmap.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxrace.plant import PlantParams

#: Samples used by the fit: the rear tyre's force at least that of this lateral acceleration
#: [m/s^2] (the slip of a straight is noise) and speed at least ``V_MIN`` [m/s]. ``V_MIN``
#: keeps clear of the plants' kinematic branch (``[sim] v_kin``, 0.5 m/s), where a car shows
#: no slip; 1.5 (before 2026-12-25) left unread the tightest hairpins, where the two patches
#: are: a sighting lap takes JFR_racingv5's at 1.3-1.4 m/s, and read none of the first patch's
#: 24 samples before its apex (0.8: 21 from the end of the turn-in on, each at 0.22, the truth).
A_Y_MIN = 1.5
V_MIN = 0.8
#: Fewer usable samples than this in a lap: no estimate (the model keeps its friction).
MIN_SAMPLES = 20
#: The estimate is clipped to this range of mu [-].
MU_RANGE = (0.1, 2.0)


class SlipFit(NamedTuple):
    """Result of ``identify_mu``.

    Attributes:
      mu: () friction the MPC's slip model should use [-] (the previous one where no fit).
      fitted: () bool, the lap had at least ``MIN_SAMPLES`` usable samples.
      samples: () int32 usable samples.
    """

    mu: jnp.ndarray
    fitted: jnp.ndarray
    samples: jnp.ndarray


class ObservedMotion(NamedTuple):
    """Rates of the observed states by central differences at controller rate, each (J,).

    Attributes:
      vx, vy: rear-axle velocity [m/s]; psi_dot: yaw rate [rad/s] (heading wrapped);
      v_dot: longitudinal acceleration [m/s^2]; inner: samples whose two neighbours are
      valid too (never the lap's first or last: no wrap across its ends).
    """

    vx: jnp.ndarray
    vy: jnp.ndarray
    psi_dot: jnp.ndarray
    v_dot: jnp.ndarray
    inner: jnp.ndarray


def _rate(a, period):
    """Central difference (J,) of a sampled signal (wraps at the ends; ``inner`` masks them)."""
    return (jnp.roll(a, -1) - jnp.roll(a, 1)) / (2.0 * period)


def _wrap(angle):
    """Angle(s) wrapped into [-pi, pi)."""
    return (angle + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def observed_motion(states, valid, period) -> ObservedMotion:
    """``ObservedMotion`` of states (J, 5) [x_rear, y_rear, psi, delta, v] (valid (J,) bool,
    period () [s] between samples); also read by ``feedback.executed_grip``."""
    dpsi = _wrap(jnp.roll(states[:, 2], -1) - jnp.roll(states[:, 2], 1))
    inner = valid & jnp.roll(valid, 1) & jnp.roll(valid, -1)
    inner = inner.at[0].set(False).at[-1].set(False)
    return ObservedMotion(_rate(states[:, 0], period), _rate(states[:, 1], period),
                          dpsi / (2.0 * period), _rate(states[:, 4], period), inner)


class TyreReadings(NamedTuple):
    """Per-sample readings of the rear tyre (``rear_tyre_readings``), each (J,) or (J, 2).

    Attributes:
      inv_mu: 1 / mu_k of each sample (module docstring; meaningless where not ``use``).
      use: samples with a usable reading (rear force, speed, and two valid neighbours
        either side for the second differences).
      cg: (J, 2) centre of gravity [m] (where the plant reads the friction).
    """

    inv_mu: jnp.ndarray
    use: jnp.ndarray
    cg: jnp.ndarray


def rear_tyre_readings(states, valid, period, p: PlantParams) -> TyreReadings:
    """``TyreReadings`` of a lap's observed states (J, 5) [x_rear, y_rear, psi, delta, v]
    (valid (J,) bool, period () [s] between samples), by the force balance of the module
    docstring with the car's parameters ``p`` (C_Sr, lf, lr, h, m, I, g)."""
    lwb = p.lf + p.lr
    psi = states[:, 2]
    m = observed_motion(states, valid, period)
    cg = states[:, :2] + p.lr * jnp.stack([jnp.cos(psi), jnp.sin(psi)], axis=-1)

    # CoG velocity = rear-axle velocity + r x (lr along the heading)
    vx = m.vx - p.lr * jnp.sin(psi) * m.psi_dot
    vy = m.vy + p.lr * jnp.cos(psi) * m.psi_dot
    v = jnp.sqrt(vx * vx + vy * vy)
    beta = _wrap(jnp.arctan2(vy, vx) - psi)
    beta_dot = _wrap(jnp.roll(beta, -1) - jnp.roll(beta, 1)) / (2.0 * period)
    r, r_dot, a = m.psi_dot, _rate(m.psi_dot, period), _rate(v, period)
    fy_r = (p.lf * p.m * v * (beta_dot + r) - p.I * r_dot) / lwb
    fz_r = p.m * (p.g * p.lf + a * p.h) / lwb
    alpha_r = -beta + p.lr * r / jnp.maximum(v, V_MIN)
    # the rates of rates need two valid samples either side (inner is False at both ends,
    # so the rolls never reach across them)
    inner2 = m.inner & jnp.roll(m.inner, 1) & jnp.roll(m.inner, -1)
    use = inner2 & (jnp.abs(fy_r) >= A_Y_MIN * p.m * p.lf / lwb) & (v >= V_MIN)
    inv_mu = p.C_Sr * alpha_r * fz_r / jnp.where(use, fy_r, 1.0)
    return TyreReadings(jnp.where(use, inv_mu, jnp.nan), use, cg)


def identify_mu(states, valid, period, p: PlantParams, mu_prev) -> SlipFit:
    """The friction of the MPC's slip model fitted to one lap (module docstring).

    Args:
      states: (J, 5) observed states; valid: (J,) bool; period: () controller period [s];
      p: the car's parameters (``problem.plant_params``); mu_prev: () the model's friction
        on this lap (kept where the lap cannot tell).
    """
    return fit_readings(rear_tyre_readings(states, valid, period, p), mu_prev)


def fit_readings(reading: TyreReadings, mu_prev) -> SlipFit:
    """``identify_mu`` from a lap's ``TyreReadings``."""
    n = jnp.sum(reading.use)
    # the median of the samples' own 1 / mu: where the grip varies (two patches of mu 0.22
    # on a mu 1.1 track) the few samples in the patches do not pull the whole lap's model
    # toward them, as they pull a least-squares fit
    inv_mu = jnp.nanmedian(reading.inv_mu)
    fitted = (n >= MIN_SAMPLES) & (inv_mu > 0)
    mu = jnp.clip(1.0 / jnp.where(fitted, inv_mu, 1.0), *MU_RANGE)
    return SlipFit(jnp.where(fitted, mu, mu_prev), fitted, n.astype(jnp.int32))


#: Samples in the rolling median of ``local_mu`` (odd): 5 at 20 Hz is a quarter second.
LOCAL_WINDOW = 5


def local_mu(reading: TyreReadings):
    """(mu (J,), known (J,) bool): the friction where the car is, the rolling median of
    ``LOCAL_WINDOW`` consecutive readings (a reading of its own is too noisy: in transients
    single samples read 0.5 on a 1.1 track); ``known`` where the window holds a majority of
    usable readings."""
    h = LOCAL_WINDOW // 2
    window = jnp.stack([jnp.roll(reading.inv_mu, k) for k in range(-h, h + 1)], axis=-1)
    # column k holds sample j - k; no window across the lap's ends (not periodic in time)
    source = jnp.arange(reading.inv_mu.shape[0])[:, None] - jnp.arange(-h, h + 1)[None, :]
    inside = (source >= 0) & (source < reading.inv_mu.shape[0])
    window = jnp.where(inside, window, jnp.nan)
    count = jnp.sum(jnp.isfinite(window), axis=-1)
    inv = jnp.nanmedian(window, axis=-1)
    known = reading.use & (count > h) & (inv > 0)
    mu = jnp.clip(1.0 / jnp.where(known, inv, 1.0), *MU_RANGE)
    return mu, known
