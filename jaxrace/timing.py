"""Spatial time scaling (paper Sec. III-B) with the dimensionally correct accelerations.

With ``u = t / T`` the physical profiles along the raceline ``c(u)`` are

    v      = |c'| / T
    a_par  = (c' . c'') / (T^2 |c'|)        (tangential)
    a_perp = (c' x c'') / (T^2 |c'|)        (lateral, = v^2 kappa)

(the paper prints ``|c'|^2`` in the denominators, a typo: NOTES.md section 1). With
``v1, a_par1, a_perp1`` their values at ``T = 1``, every sample k needs at least

    T_k = max( v1/v_max, sqrt(|a_par1| / a_par_max(q_k)), sqrt(|a_perp1| / a_perp_max(q_k)) )

and the minimum feasible lap time is ``T = max_k T_k``. All functions take the
derivative arrays, so analytic curves can be fed directly; ``*_from_theta`` wrap the NURBS.

``combined=True`` (static) replaces the paper's box (both limits at once) by the ellipse
``(a_par / a_par_max)^2 + (a_perp / a_perp_max)^2 <= 1``, a tyre's friction circle:

    T_k = max( v1/v_max, ((a_par1 / a_par_max)^2 + (a_perp1 / a_perp_max)^2)^(1/4) )

The box lets a plan brake at 5 and turn at 7 m/s^2 at once (8.6 m/s^2 combined), which
no tyre with mu < 0.88 delivers.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxrace import nurbs
from jaxrace.constraint_map import ConstraintMap, limits_at

#: Floors of the guards: a degenerate sample (|c'| -> 0) or a map value <= 0 gives a
#: huge but finite lap time instead of a NaN.
SPEED_FLOOR = 1e-9
LIMIT_FLOOR = 1e-9

#: Codes of the binding limit.
BIND_V, BIND_A_PAR, BIND_A_PERP = 0, 1, 2


class Profiles(NamedTuple):
    """Time-scaled profiles at the minimum lap time.

    Attributes:
      T: () lap time [s].
      v: (S,) speed [m/s].
      a_par: (S,) longitudinal (tangential) acceleration [m/s^2], signed.
      a_perp: (S,) lateral acceleration [m/s^2], signed, positive turning left.
      ratios: (S, 3) v / v_max, |a_par| / a_par_max, |a_perp| / a_perp_max at T (max over all = 1).
      binding: (S,) int32 limit that sets the sample's own minimum time T_k
        (0 = v, 1 = a_par, 2 = a_perp).
      t_local: (S,) T_k [s], the lap time this sample alone would need.
    """

    T: jnp.ndarray
    v: jnp.ndarray
    a_par: jnp.ndarray
    a_perp: jnp.ndarray
    ratios: jnp.ndarray
    binding: jnp.ndarray
    t_local: jnp.ndarray


def unit_profiles(d1, d2):
    """Speed and accelerations at T = 1 from c' and c'' (S, 2).

    Returns:
      (v1, a_par1, a_perp1), each (S,); |c'| is floored at SPEED_FLOOR.
    """
    return unit_profiles_xy(d1[..., 0], d1[..., 1], d2[..., 0], d2[..., 1])


def unit_profiles_xy(d1x, d1y, d2x, d2y):
    """``unit_profiles`` on components (each (S,)): (v1, a_par1, a_perp1)."""
    speed = jnp.sqrt(jnp.maximum(d1x * d1x + d1y * d1y, SPEED_FLOOR ** 2))
    inv = 1.0 / speed
    return speed, (d1x * d2x + d1y * d2y) * inv, (d1x * d2y - d1y * d2x) * inv


def _acceleration_t2(r_par, r_perp, combined: bool):
    """Squared per-sample time of the acceleration limits from the unit-time ratios
    ``r = |a1| / a_max``: the box's larger one, or the ellipse's norm."""
    if combined:
        return jnp.sqrt(r_par * r_par + r_perp * r_perp)
    return jnp.maximum(r_par, r_perp)


def local_times(d1, d2, a_par_max, a_perp_max, v_max, combined: bool = False):
    """Per-sample minimum times of the three limits (S, 3) [s]: columns v, a_par, a_perp.

    Args:
      d1, d2: (S, 2) c', c''.
      a_par_max, a_perp_max: (S,) or scalar limits [m/s^2] at the samples (floored at LIMIT_FLOOR).
      v_max: scalar speed limit [m/s].
      combined: elliptic limit (module docstring); both acceleration columns then hold
        its time.
    """
    v1, ap1, an1 = unit_profiles(d1, d2)
    t_v = v1 / v_max
    r_par = jnp.abs(ap1) / jnp.maximum(a_par_max, LIMIT_FLOOR)
    r_perp = jnp.abs(an1) / jnp.maximum(a_perp_max, LIMIT_FLOOR)
    if combined:
        t_par = t_perp = jnp.sqrt(_acceleration_t2(r_par, r_perp, True))
    else:
        t_par, t_perp = jnp.sqrt(r_par), jnp.sqrt(r_perp)
    return jnp.stack(jnp.broadcast_arrays(t_v, t_par, t_perp), axis=-1)


def lap_time(d1, d2, a_par_max, a_perp_max, v_max, combined: bool = False):
    """Minimum feasible lap time T () [s] = max over samples and limits of ``local_times``.

    Args: d1, d2: (S, 2) c', c''; a_par_max, a_perp_max: (S,) or scalar [m/s^2]; v_max [m/s];
    combined: elliptic instead of box limits.
    """
    return lap_time_xy(d1[..., 0], d1[..., 1], d2[..., 0], d2[..., 1], a_par_max, a_perp_max, v_max,
                       combined)


def lap_time_xy(d1x, d1y, d2x, d2y, a_par_max, a_perp_max, v_max, combined: bool = False):
    """``lap_time`` on components (each (S,)) -> () [s]."""
    v1, ap1, an1 = unit_profiles_xy(d1x, d1y, d2x, d2y)
    # squared form: one sqrt per lap instead of two per sample
    acc = _acceleration_t2(jnp.abs(ap1) / jnp.maximum(a_par_max, LIMIT_FLOOR),
                           jnp.abs(an1) / jnp.maximum(a_perp_max, LIMIT_FLOOR), combined)
    t2 = jnp.maximum((v1 / v_max) ** 2, acc)
    return jnp.sqrt(jnp.max(t2, axis=-1))


def lap_time_scaled_xy(d1x, d1y, d2x, d2y, scale, a_par_nominal, a_perp_nominal, v_max,
                       combined: bool = False, scale_perp=None):
    """``lap_time_xy`` with limits ``scale * nominal`` (scale (S,), nominal limits ()) -> () [s].

    Equal to ``lap_time_xy(..., scale * a_par_nominal, scale * a_perp_nominal, v_max)``
    (limits floored at LIMIT_FLOOR as there), but the scale enters once per sample:
    ``max(|a_par1| / A, |a_perp1| / B) / scale``. Under jit the map lookup behind
    ``scale`` is then fused into one consumer instead of being recomputed for each
    limit (measured 3x on the lookup alone).

    ``scale_perp`` (S,): a split map's lateral factors; ``scale`` then scales the
    longitudinal limit alone (``lap_time_xy`` with ``scale * A``, ``scale_perp * B``).
    """
    v1, ap1, an1 = unit_profiles_xy(d1x, d1y, d2x, d2y)
    lo = jnp.minimum(a_par_nominal, a_perp_nominal)
    floor = LIMIT_FLOOR / jnp.maximum(lo, LIMIT_FLOOR)
    s = jnp.maximum(scale, floor)
    r_par = jnp.abs(ap1) / jnp.maximum(a_par_nominal, LIMIT_FLOOR)
    r_perp = jnp.abs(an1) / jnp.maximum(a_perp_nominal, LIMIT_FLOOR)
    if scale_perp is None:
        acc = _acceleration_t2(r_par, r_perp, combined) / s
    else:
        acc = _acceleration_t2(r_par / s, r_perp / jnp.maximum(scale_perp, floor), combined)
    t2 = jnp.maximum((v1 / v_max) ** 2, acc)
    return jnp.sqrt(jnp.max(t2, axis=-1))


def profiles(d1, d2, a_par_max, a_perp_max, v_max, T=None, combined: bool = False) -> Profiles:
    """Profiles, limit ratios and binding limits at lap time T (default: the minimum one).

    Args:
      d1, d2: (S, 2) c', c''.
      a_par_max, a_perp_max: (S,) or scalar limits [m/s^2].
      v_max: scalar speed limit [m/s].
      T: lap time [s]; None for ``lap_time``.
      combined: elliptic limit; both acceleration ratio columns then hold
        ``sqrt((a_par / a_par_max)^2 + (a_perp / a_perp_max)^2)``.
    """
    tl = local_times(d1, d2, a_par_max, a_perp_max, v_max, combined)
    if T is None:
        T = jnp.max(tl)
    v1, ap1, an1 = unit_profiles(d1, d2)
    v, ap, an = v1 / T, ap1 / T ** 2, an1 / T ** 2
    r_par = jnp.abs(ap) / jnp.maximum(a_par_max, LIMIT_FLOOR)
    r_perp = jnp.abs(an) / jnp.maximum(a_perp_max, LIMIT_FLOOR)
    if combined:
        r_par = r_perp = _acceleration_t2(r_par, r_perp, True)
    ratios = jnp.stack(jnp.broadcast_arrays(v / v_max, r_par, r_perp), axis=-1)
    return Profiles(T=jnp.asarray(T), v=v, a_par=ap, a_perp=an, ratios=ratios,
                    binding=jnp.argmax(tl, axis=-1).astype(jnp.int32), t_local=jnp.max(tl, axis=-1))


def lap_time_on_map(curve: nurbs.CurveSamples, cmap: ConstraintMap, v_max):
    """Lap time () [s] of sampled curve (c, c', c'') with limits from the map at c."""
    a_par_max, a_perp_max = limits_at(cmap, curve.c)
    return lap_time(curve.d1, curve.d2, a_par_max, a_perp_max, v_max)


def lap_time_from_theta(theta, spec: nurbs.NurbsSpec, n_samples: int, cmap: ConstraintMap, v_max):
    """Lap time () [s] of the NURBS theta (4n,) at u_k = k / S on the constraint map."""
    return lap_time_on_map(nurbs.evaluate(theta, spec, n_samples), cmap, v_max)


def profiles_from_theta(theta, spec: nurbs.NurbsSpec, n_samples: int, cmap: ConstraintMap, v_max,
                        T=None) -> Profiles:
    """``profiles`` of the NURBS theta (4n,) at u_k = k / S with limits from the map."""
    cs = nurbs.evaluate(theta, spec, n_samples)
    a_par_max, a_perp_max = limits_at(cmap, cs.c)
    return profiles(cs.d1, cs.d2, a_par_max, a_perp_max, v_max, T)
