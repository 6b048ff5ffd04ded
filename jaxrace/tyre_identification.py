"""The MPC's tyre model, identified from the lap the car just drove.

The MPC's kinematic model knows the dynamic car's steady tyre slip at one friction
``mu`` (``vehicle.ks_dynamics``: ``1 / (mu C_S)`` rad per g of lateral acceleration per
axle). If that ``mu`` is wrong, the car tracks with a steady offset that says nothing
about the grip limit: at mu 0.6 with the model at mu 1 the tracking error on kidney stays
above ``e_th`` however far the map is lowered (the loop ends 47 % above the OCP; with the
model at the true 0.6, 11 %). At mu 1.1 the model at 0.6 is as bad the other way round.

So after each lap the loop fits ``mu`` to what the car did, from the poses it observed
(no friction is told): at the rear axle of a car with linear tyres in steady cornering

    alpha_r = -v_lat / v = a_y / (mu C_Sr g),      a_y = v psi_dot,

with ``v_lat`` the rear axle's velocity across the heading. Central differences of the
observed positions and headings at controller rate give ``v_lat`` and ``psi_dot``; the
estimate is the median over the samples with ``|a_y| >= A_Y_MIN`` of each one's

    1 / mu_k = alpha_r,k C_Sr g / a_y,k .

Measured on kidney's static raceline (ST car, no delay, no noise): mu 1.1 -> 1.085,
0.9 -> 0.890, 0.6 -> 0.597, and 0.600 from a lap that crashed (linear tyres stay
linear while the car slides, so sliding samples are as informative as the others).
Pure and jittable; every array (J,) or (J, 5), batch in front with vmap.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

#: Samples used by the fit: lateral acceleration at least this [m/s^2] (the slip of a
#: straight is noise) and speed at least ``V_MIN`` [m/s].
A_Y_MIN = 1.5
V_MIN = 1.5
#: Fewer usable samples than this in a lap: no estimate (the model keeps its friction).
MIN_SAMPLES = 20
#: The loop leaves out this much of a lap before a crash [s] (the slide into the wall).
CRASH_CUT = 0.5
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


def observed_motion(states, valid, period) -> ObservedMotion:
    """``ObservedMotion`` of states (J, 5) [x_rear, y_rear, psi, delta, v] (valid (J,) bool,
    period () [s] between samples); also read by ``feedback.executed_grip``."""
    def rate(a):
        return (jnp.roll(a, -1) - jnp.roll(a, 1)) / (2.0 * period)

    dpsi = jnp.roll(states[:, 2], -1) - jnp.roll(states[:, 2], 1)
    dpsi = (dpsi + jnp.pi) % (2.0 * jnp.pi) - jnp.pi
    inner = valid & jnp.roll(valid, 1) & jnp.roll(valid, -1)
    inner = inner.at[0].set(False).at[-1].set(False)
    return ObservedMotion(rate(states[:, 0]), rate(states[:, 1]), dpsi / (2.0 * period),
                          rate(states[:, 4]), inner)


def rear_axle_slip(states, valid, period):
    """(alpha_r, a_y, inner) (J,) each: rear slip angle [rad], lateral acceleration [m/s^2]
    and the samples whose two neighbours are valid too (``observed_motion``).

    Args:
      states: (J, 5) observed states [x_rear, y_rear, psi, delta, v] at controller rate.
      valid: (J,) bool samples driven; period: () controller period [s].
    """
    m = observed_motion(states, valid, period)
    psi, v = states[:, 2], states[:, 4]
    v_lat = -jnp.sin(psi) * m.vx + jnp.cos(psi) * m.vy        # left of the heading
    return -v_lat / jnp.maximum(v, V_MIN), v * m.psi_dot, m.inner


def identify_mu(states, valid, period, C_Sr, g, mu_prev) -> SlipFit:
    """The friction of the MPC's slip model fitted to one lap (module docstring).

    Args:
      states: (J, 5) observed states; valid: (J,) bool; period: () controller period [s];
      C_Sr: () rear cornering stiffness per unit load and friction [1/rad]; g: () [m/s^2];
      mu_prev: () the model's friction on this lap (kept where the lap cannot tell).
    """
    alpha_r, a_y, inner = rear_axle_slip(states, valid, period)
    use = inner & (jnp.abs(a_y) >= A_Y_MIN) & (states[:, 4] >= V_MIN)
    n = jnp.sum(use)
    # the median of the samples' own 1 / mu: where the grip varies (two patches of mu 0.22
    # on a mu 1.1 track) the few samples that slide in the patches do not pull the whole
    # lap's model toward them, as they pull a least-squares fit
    inv_k = alpha_r * C_Sr * g / jnp.where(use, a_y, 1.0)
    inv_mu = jnp.nanmedian(jnp.where(use, inv_k, jnp.nan))
    fitted = (n >= MIN_SAMPLES) & (inv_mu > 0)
    mu = jnp.clip(1.0 / jnp.where(fitted, inv_mu, 1.0), *MU_RANGE)
    return SlipFit(jnp.where(fitted, mu, mu_prev), fitted, n.astype(jnp.int32))
