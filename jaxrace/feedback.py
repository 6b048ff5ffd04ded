"""Error feedback: blame regions and the Kalman-like constraint-map update (paper, Sec. III-D/E).

Data flow of one lap: the planned reference (K samples uniform in u, with its
longitudinal acceleration ``a_par``) and the executed lap (J controller steps, each with
its tracking error ``e_hat`` and closest reference index ``i_min``) become one modulated
error per reference sample, which updates the map cells near those samples.

* Zero crossings ``Z`` of ``sign(a_par)`` (closed lap: the last sample's neighbour is
  the first) split the lap into accelerating and braking phases.
* Each executed sample is blamed on the reference section from ``i_transition`` (the
  last crossing before ``i_min``, or the lap's last by wrap-around) to ``i_min``: the
  *blame region* (optionally one phase further back where no acceleration limit bound).
* The modulated error (``w_minus < 0``) is fed to every reference sample of the
  region and from there to every map cell within ``radius``. The paper's form is
  ``e = w_plus * e_hat`` if ``e_hat < e_th`` else ``w_minus * e_hat``. Its
  progressive branch vanishes when tracking is perfect, so in a noise-free
  simulator a car that tracks its raceline to a millimetre never gets faster.
  The default ``"margin"`` form therefore rewards the unused error budget,
  ``e = w_plus * (e_th - e_hat)`` below the threshold (largest far from the
  limit, zero at it), and keeps the paper's conservative branch above it;
  ``form="paper"`` gives the paper's equation exactly.
* Per cell, one measurement per lap: the most negative error that reached it if any did
  (safety first), else the mean of the positive ones (samples of one lap are correlated:
  each as an independent measurement would collapse ``V`` within a lap).
* Conservative errors may also be spread *across the corridor* (``corridor_errors``):
  to every cell whose nearest centerline point lies within ``radius`` (along the
  track) of a blamed point's. Low grip is a property of the surface, not of the line
  that found it; lowering only a disc around the driven line lets the next plan move
  sideways into cells still at the optimistic prior and fail again.
* Kalman-like update of each measured cell: ``K = V / (V + R)``, ``M += K e`` (in ``[M_min, M_max]``), ``V = (1 - K) V + Q``.
* A *split* map (``ConstraintMap.M_perp``) has one such update per channel, each sample's
  error shared by how much of its limit use each limit carried (``channel_weights``).

All functions are pure, jittable and work on arrays; no Python loop over samples.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrace.config import AdaptConfig as _A  # every default below is written once, there
from jaxrace.grid import window_nodes
from jaxrace.tyre_identification import observed_motion
from jaxrace.vehicle import G


class FeedbackParams(NamedTuple):
    """Gains of the error feedback (arrays or floats, so they can be swept without recompiling).

    Attributes:
      e_th: error threshold [m] between progressive (below) and conservative (at or above) updates.
      w_plus: gain of small errors [1/m], > 0.
      w_minus: gain of large errors [1/m], < 0.
      R: measurement-noise variance.
      Q: process-noise variance.
      M_min, M_max: bounds of the scale factors.
      e_max: conservative errors saturate here [m] (beyond it: how far the car slid).
      relative: exponent of M in the progressive step ``M += K e M^relative`` (e > 0; 1:
        a cell lowered to 0.2 creeps back at a fifth of the speed; 0: the paper's).
      V_crash: conservative cells get at least this variance before the update
        (``adapt.crash_variance``; ``loop.learn`` sets it to 0 on a lap without a crash).
    """

    e_th: float = _A.e_th
    w_plus: float = _A.w_plus
    w_minus: float = _A.w_minus
    R: float = _A.R
    Q: float = _A.Q
    M_min: float = _A.M_min
    M_max: float = _A.M_max
    e_max: float = _A.e_max
    relative: float = _A.relative_progress
    V_crash: float = _A.crash_variance


class BlameResult(NamedTuple):
    """Errors attributed to the reference samples of one lap.

    Attributes:
      error: (K,) modulated error per reference sample (0 where none).
      measured: (K,) bool, sample lies in at least one blame region.
      i_transition: (J,) start of each executed sample's blame region.
      modulated: (J,) modulated error of each executed sample.
    """

    error: jnp.ndarray
    measured: jnp.ndarray
    i_transition: jnp.ndarray
    modulated: jnp.ndarray


def acceleration_sign_changes(a_par):
    """Zero crossings of the longitudinal acceleration on a closed lap.

    Args:
      a_par: (K,) longitudinal acceleration of the reference samples [m/s^2].

    Returns:
      (K,) bool, ``Z[i]`` is True where ``sign(a_par[i+1]) != sign(a_par[i])``
      (index K-1 compares with sample 0).
    """
    sign = jnp.sign(a_par)
    return sign != jnp.roll(sign, -1)


def transition_indices(crossings, i_min):
    """The last zero crossing before ``i_min`` (or the lap's last one) for every executed sample.

    The paper prints ``max({z in Z | z < i_min} U {Z[-1]})``; read literally that is
    always ``Z[-1]`` (the largest crossing), so the union is taken as the intended
    wrap-around fallback: ``max{z < i_min}`` if it exists, else ``Z[-1]``.

    Args:
      crossings: (K,) bool zero-crossing mask from ``acceleration_sign_changes``.
      i_min: (J,) int closest reference sample of each executed sample.

    Returns:
      (J,) int. Where the lap has no crossing at all, ``i_min`` itself (empty
      region; the region length cap of ``blame`` then decides).
    """
    k = crossings.shape[0]
    idx = jnp.where(crossings, jnp.arange(k), -1)
    last_before = jax.lax.cummax(idx)                     # largest z <= k
    strictly_before = jnp.concatenate([jnp.array([-1]), last_before[:-1]])  # largest z < k
    last_of_lap = last_before[-1]
    prev = jnp.where(strictly_before >= 0, strictly_before, last_of_lap)
    i_tr = prev[i_min]
    return jnp.where(last_of_lap >= 0, i_tr, i_min)


ERROR_FORMS = ("margin", "paper", "ramp")


def modulated_error(e_hat, e_th, w_plus, w_minus, form: str = "margin", e_max=math.inf):
    """Modulated error (elementwise) of tracking errors e_hat [m].

    ``form="paper"``: ``w_plus * e_hat`` if ``e_hat < e_th`` else ``w_minus * e_hat``.
    ``form="margin"`` (default): ``w_plus * (e_th - e_hat)`` below the threshold, the
    paper's ``w_minus * e_hat`` at or above it (see the module docstring for why).
    ``form="ramp"``: the margin's, but above ``e_th`` ``w_minus e_max (e_hat - e_th) /
    (e_max - e_th)``, 0 at ``e_th`` to the paper's at ``e_max`` (finite, > ``e_th``).
    ``e_max``: the conservative branch uses ``min(e_hat, e_max)`` (default: no cap)."""
    if form not in ERROR_FORMS:
        raise ValueError(f"modulated_error: form must be one of {ERROR_FORMS}, got {form!r}")
    below = w_plus * (e_th - e_hat) if form in ("margin", "ramp") else w_plus * e_hat
    e_cap = jnp.minimum(e_hat, e_max)
    above = (w_minus * e_max * (e_cap - e_th) / (e_max - e_th) if form == "ramp"
             else w_minus * e_cap)
    return jnp.where(e_hat < e_th, below, above)


def crash_sample(valid, crashed):
    """(J,) bool: the lap's last valid sample (``valid`` a prefix) if it ended in a crash."""
    return jnp.logical_and(crashed, jnp.arange(valid.shape[0]) == (jnp.sum(valid) - 1))


def blame(ref_a_par, e_hat, i_min, valid, params: FeedbackParams, max_region: int,
          crashed=False, form: str = "margin", utilisation=None, conservative=None,
          extend_below=0.0):
    """Attribute the executed lap's errors to reference samples through blame regions.

    Args:
      ref_a_par: (K,) longitudinal acceleration of the planned reference [m/s^2].
      e_hat: (J,) tracking error of the executed samples [m].
      i_min: (J,) int closest reference index of each executed sample.
      valid: (J,) bool, samples driven before the lap ended or the car crashed.
      params: FeedbackParams.
      max_region: longest blame region in reference samples (static int).
      crashed: bool (scalar), the lap ended in a crash: its last valid sample
        counts as an error of at least ``e_th`` whatever ``e_hat`` it had.
      form: modulated-error form, "margin" (default), "paper" or "ramp" (static).
      utilisation: optional (K,) share in [0, 1] of its acceleration limits that each
        reference sample was planned to use (``limit_utilisation``). Positive errors
        reaching a sample are scaled by it: a sample planned at 30 % of the limits that
        tracked well says nothing about grip above them (cells next to a lowered patch
        would creep up lap after lap until a plan used them and failed).
      conservative: optional (J,) errors (< 0) that replace the conservative branch
        ``w_minus * e_hat`` where a sample fails (``grip_errors``: sized by the grip that
        was missing instead of by how far the car slid).
      extend_below: with ``utilisation`` (needed: ValueError), a region planned below this
        share of its limits everywhere (none bound) reaches back one more crossing (0: off).

    Returns:
      BlameResult.
    """
    k = ref_a_par.shape[0]
    i_min = jnp.asarray(i_min, jnp.int32)
    crossings = acceleration_sign_changes(ref_a_par)
    i_tr = transition_indices(crossings, i_min)
    e_eff = jnp.where(crash_sample(valid, crashed), jnp.maximum(e_hat, params.e_th), e_hat)
    e = modulated_error(e_eff, params.e_th, params.w_plus, params.w_minus, form, params.e_max)
    if form == "ramp":   # a crash is a whole failure whatever its e_hat: the paper's step
        paper = modulated_error(e_eff, params.e_th, params.w_plus, params.w_minus, "margin", params.e_max)
        e = jnp.where(crash_sample(valid, crashed), paper, e)
    if conservative is not None:
        e = jnp.where(e_eff >= params.e_th, jnp.minimum(conservative, 0.0), e)
    length = jnp.minimum(jnp.mod(i_min - i_tr, k), max_region)        # (J,)
    def region(n):   # (J, K): reference samples i_min - n .. i_min of each valid sample
        return (jnp.mod(jnp.arange(k)[None, :] - (i_min - n)[:, None], k) <= n[:, None]) & valid[:, None]
    if extend_below > 0 and utilisation is None:
        raise ValueError("feedback.blame: extend_below reads the planned shares; pass utilisation")
    if extend_below > 0:   # why: benchmarks/README.md, kidney
        bound = jnp.max(jnp.where(region(length), utilisation[None, :], 0.0), axis=1) >= extend_below
        i_before = transition_indices(crossings, i_tr)     # the crossing before the region's
        longer = jnp.minimum(jnp.mod(i_min - i_before, k), max_region)
        length = jnp.where(bound, length, jnp.maximum(length, longer))
    covers = region(length)
    neg = jnp.logical_and(covers, (e < 0)[:, None])
    pos = jnp.logical_and(covers, (e >= 0)[:, None])
    neg_min = jnp.min(jnp.where(neg, e[:, None], 0.0), axis=0)
    pos_mean = jnp.sum(jnp.where(pos, e[:, None], 0.0), axis=0) / jnp.maximum(jnp.sum(pos, axis=0), 1)
    if utilisation is not None:
        pos_mean = pos_mean * jnp.clip(utilisation, 0.0, 1.0)
    error = jnp.where(jnp.any(neg, axis=0), neg_min, pos_mean)
    measured = jnp.any(covers, axis=0)
    return BlameResult(jnp.where(measured, error, 0.0), measured, i_tr, e)


def footprint_error(states, e_hat, ref_xy, ref_heading, i_min, lr, length, width):
    """(J,) tracking error of the car's footprint: how far its rectangle (``length`` x
    ``width`` [m], centred ``lr`` [m] ahead of the rear axle) reaches beyond the band of
    half-width ``width / 2`` around the reference, at least ``e_hat``.

    For a car aligned with the reference this is its lateral offset, ``e_hat``; yawed by
    ``dpsi`` against it, the nose adds about ``(lr + length / 2) sin dpsi``. A dynamic car
    corners with its rear axle slipping (0.16 rad at a_y 5 m/s^2 on mu 0.6): its nose then
    points 0.07 m inside the line, and at an apex planned at the margin the front corner
    touches the wall while the rear axle, which ``e_hat`` measures, is on the line.

    Args: states (J, 5) [x_rear, y_rear, psi, delta, v]; e_hat (J,) [m]; ref_xy (K, 2),
    ref_heading (K,) the reference; i_min (J,) closest reference samples.
    """
    psi = states[:, 2]
    fwd = jnp.stack([jnp.cos(psi), jnp.sin(psi)], axis=-1)
    left = jnp.stack([-jnp.sin(psi), jnp.cos(psi)], axis=-1)
    centre = states[:, :2] + lr * fwd
    signs = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]], states.dtype)
    corners = (centre[:, None, :] + signs[None, :, 0:1] * 0.5 * length * fwd[:, None, :]
               + signs[None, :, 1:2] * 0.5 * width * left[:, None, :])          # (J, 4, 2)
    h = ref_heading[i_min]
    normal = jnp.stack([-jnp.sin(h), jnp.cos(h)], axis=-1)                      # (J, 2)
    lateral = jnp.sum((corners - ref_xy[i_min][:, None, :]) * normal[:, None, :], axis=-1)
    return jnp.maximum(jnp.max(jnp.abs(lateral), axis=-1) - 0.5 * width, e_hat)


def hold_warnings(e_hat, e_th, where, keep=None):
    """(J,) ``e_hat`` with each warning (``e_hat >= e_th``) at the samples ``where`` (J,) bool
    held just below ``e_th`` (the map there neither falls nor rises); ``keep`` (J,) bool:
    samples never held (the crash)."""
    e_hat = jnp.asarray(e_hat)
    held = (e_hat >= e_th) & where
    if keep is not None:
        held = held & ~keep
    return jnp.where(held, jnp.minimum(e_hat, e_th * (1.0 - 1e-6)).astype(e_hat.dtype), e_hat)


def open_space_warnings(e_hat, clearance, e_th, open_clearance, keep=None):
    """(J,) ``e_hat`` with each warning (``e_hat >= e_th``) where the car's footprint had at
    least ``open_clearance`` [m] to every wall (``clearance`` (J,) [m]) held just below
    ``e_th``: a tracker that errs in open space has not found the grip's limit, and the
    map there should neither fall nor rise. ``keep`` (J,) bool: samples never held (the
    crash)."""
    return hold_warnings(e_hat, e_th, clearance >= open_clearance, keep)


def grip_demand(speed, curvature, a_par, mu, g=G):
    """(J,) share of the friction circle ``mu g`` a reference asks for: ``sqrt(a_par^2 +
    (v^2 kappa)^2) / (mu g)`` (speed [m/s], curvature [1/m], a_par [m/s^2], mu [-], each (J,))."""
    a_perp = speed * speed * curvature
    return jnp.sqrt(a_par * a_par + a_perp * a_perp) / jnp.maximum(mu * g, 1e-9)


def limit_utilisation(speed, curvature, a_par, a_par_max, a_perp_max, combined: bool = False):
    """(K,) share of the acceleration limits a reference uses per sample:
    ``max(|a_par| / a_par_max, v^2 |kappa| / a_perp_max)`` (1 where a limit binds), or
    with ``combined`` (elliptic limits) the norm of the two ratios.

    Args: speed (K,) [m/s], curvature (K,) [1/m], a_par (K,) [m/s^2]; limits (K,) [m/s^2].
    """
    r_par = jnp.abs(a_par) / jnp.maximum(a_par_max, 1e-9)
    r_perp = speed * speed * jnp.abs(curvature) / jnp.maximum(a_perp_max, 1e-9)
    if combined:
        return jnp.sqrt(r_par * r_par + r_perp * r_perp)
    return jnp.maximum(r_par, r_perp)


#: A split map's channel whose weight (``channel_weights``) at a sample is below this is not
#: measured by it: its scale factor and its variance stay (no information, no confidence).
SHARE_MIN = 0.05


def limit_shares(speed, curvature, a_par, a_par_max, a_perp_max, combined: bool = False):
    """((K,), (K,)) how much of its limit use each reference sample owes to the
    longitudinal and to the lateral limit, for a split map's blame (they sum to 1).

    With ``r_par = |a_par| / a_par_max`` and ``r_perp = v^2 |kappa| / a_perp_max``: the
    ellipse (``combined``) shares ``r^2 / (r_par^2 + r_perp^2)`` (each channel's part of
    the squared norm that reaches 1 at the limit); the box gives all to the larger ratio
    (the limit that binds). A sample using neither limit splits evenly.

    Args: speed (K,) [m/s], curvature (K,) [1/m], a_par (K,) [m/s^2]; limits (K,) [m/s^2].
    """
    r_par = jnp.abs(a_par) / jnp.maximum(a_par_max, 1e-9)
    r_perp = speed * speed * jnp.abs(curvature) / jnp.maximum(a_perp_max, 1e-9)
    if combined:
        q_par, q_perp = r_par * r_par, r_perp * r_perp
        total = q_par + q_perp
        share_par = jnp.where(total > 0, q_par / jnp.where(total > 0, total, 1.0), 0.5)
    else:
        share_par = jnp.where(r_par > r_perp, 1.0, jnp.where(r_par < r_perp, 0.0, 0.5))
    return share_par, 1.0 - share_par


def channel_weights(share_par, share_perp):
    """((K,), (K,)) the part of each sample's error a split map's channels take:
    ``share / max(share_par, share_perp)``. The channel whose limit dominated takes the
    whole error, as the single map would; the other in proportion (both all of it where
    the two limits shared evenly, none where a limit was unused). Dividing the error by
    the shares instead halves every step where braking and turning overlap, and the map
    then learns slower than the single one (f1_aut, mu 1.1: 4.6 % in 15 laps against 6.8 %)."""
    top = jnp.maximum(jnp.maximum(share_par, share_perp), 1e-12)
    return share_par / top, share_perp / top


def executed_grip(states, valid, period, a_par_nominal, a_perp_nominal, combined: bool,
                  window: int):
    """(J,) the largest share of the nominal limits the car *executed* over the last
    ``window`` controller samples: ``max_{k in (j - window, j]} rho_k`` with
    ``rho = |(a_par / A, a_perp / B)|`` (ellipse) or its max-norm (box), A, B the nominal limits.

    The executed accelerations are central differences at controller rate of the seen
    states (J, 5) [x, y, theta, delta, v]: ``a_par = dv/dt``, ``a_perp = v dtheta/dt``
    (``period`` [s] between samples); samples not ``valid`` count 0. In units of the map's
    scale factor M, rho is the grip the car really had while it was failing: a tyre that
    saturates caps the executed accelerations at what the road gives.
    """
    m = observed_motion(states, valid, period)
    r_par = jnp.abs(m.v_dot) / a_par_nominal
    r_perp = jnp.abs(states[:, 4] * m.psi_dot) / a_perp_nominal
    rho = jnp.sqrt(r_par * r_par + r_perp * r_perp) if combined else jnp.maximum(r_par, r_perp)
    rho = jnp.where(m.inner, rho, 0.0)
    # trailing max: pad window - 1 zeros in front, then a sliding max of width window
    padded = jnp.concatenate([jnp.zeros(window - 1, rho.dtype), rho])
    return jax.lax.reduce_window(padded, jnp.array(0.0, rho.dtype), jax.lax.max, (window,), (1,),
                                 "VALID")


def grip_errors(grip, M_planned, safety, min_cut):
    """(J,) conservative errors sized by the missing grip: ``(1 - safety) grip - M``, at
    most ``-min_cut M`` (a failure always lowers the map a little, also where it came from
    something the executed accelerations do not show).

    Args: grip (J,) ``executed_grip``; M_planned (J,) the map's scale factor at each
    sample's closest reference point; safety, min_cut: fractions in [0, 1).

    With the Kalman gain K the cell moves ``K`` of the way to the grip measured, so one
    failure at low grip lowers the map to what the car achieved, not to ``M_min``.
    """
    return jnp.minimum((1.0 - safety) * grip - M_planned, -min_cut * M_planned)


def window_halfwidth(radius: float, resolution: float) -> int:
    """Static half-width (cells) of the square window holding every cell within ``radius``."""
    return int(math.ceil(radius / resolution))


def corridor_errors(error, measured, point_s, node_s, node_in_corridor, length, radius):
    """Conservative errors spread across the corridor at the same arc length.

    Args:
      error: (K,) modulated error per reference point; measured: (K,) bool.
      point_s: (K,) arc length [m] of each point's nearest centerline point.
      node_s: (NX, NY) arc length [m] of each map node's nearest centerline point.
      node_in_corridor: (NX, NY) bool, nodes that can hold limits of the lap (inside
        the corridor or next to it).
      length: lap length [m] (arc lengths wrap around).
      radius: half-length [m] along the track of the band a point reaches.

    Returns:
      (e_neg, has_neg): (NX, NY) most negative error reaching each node (0 where
      none) and whether one did.
    """
    d = jnp.abs(node_s.reshape(-1)[None, :] - point_s[:, None])          # (K, N)
    d = jnp.minimum(d, length - d)
    hit = ((d <= radius) & node_in_corridor.reshape(-1)[None, :]
           & (measured & (error < 0))[:, None])
    e_neg = jnp.min(jnp.where(hit, error[:, None], 0.0), axis=0)
    return e_neg.reshape(node_s.shape), jnp.any(hit, axis=0).reshape(node_s.shape)


class MapUpdate(NamedTuple):
    """Result of ``map_update``, all (NX, NY).

    Attributes:
      M: new scale factors; V: new variances.
      updated: bool, cells the update touched.
      failed: bool, cells whose measurement was conservative (a negative error).
    """

    M: jnp.ndarray
    V: jnp.ndarray
    updated: jnp.ndarray
    failed: jnp.ndarray


def map_update(M, V, origin, resolution, points, error, measured, radius, params: FeedbackParams,
               halfwidth: int, extra_negative=None) -> MapUpdate:
    """Kalman-like update of the constraint map from per-point errors.

    Args:
      M: (NX, NY) scale factors; V: (NX, NY) variances.
      origin: (2,) world position of node (0, 0) [m]; resolution: node spacing [m].
      points: (K,) x 2 reference positions the errors belong to [m].
      error: (K,) modulated error per point; measured: (K,) bool.
      radius: cells whose node lies within this distance [m] of a measured point are updated.
      params: FeedbackParams (R, Q, M_min, M_max, V_crash used).
      halfwidth: static window half-width in cells, ``window_halfwidth(radius, resolution)``.
      extra_negative: optional (e_neg, has_neg) (NX, NY) conservative errors from
        elsewhere (``corridor_errors``), merged by the same most-negative rule.

    Returns:
      MapUpdate (M_new, V_new, updated, failed).
    """
    ix, iy, near = window_nodes(points, origin, resolution, M.shape, radius, halfwidth)
    use = near & measured[:, None]
    e = jnp.broadcast_to(error[:, None], use.shape).ravel()
    use = use.ravel()
    is_neg = use & (e < 0)
    is_pos = use & (e >= 0)
    neg_min = jnp.zeros_like(M).at[ix, iy].min(jnp.where(is_neg, e, 0.0))
    has_neg = jnp.zeros(M.shape, bool).at[ix, iy].max(is_neg)
    pos_sum = jnp.zeros_like(M).at[ix, iy].add(jnp.where(is_pos, e, 0.0))
    pos_cnt = jnp.zeros_like(M).at[ix, iy].add(is_pos.astype(M.dtype))
    updated = jnp.zeros(M.shape, bool).at[ix, iy].max(use)
    if extra_negative is not None:
        e_extra, has_extra = extra_negative
        neg_min = jnp.minimum(neg_min, jnp.where(has_extra, e_extra, 0.0))
        has_neg = has_neg | has_extra
        updated = updated | has_extra
    e_cell = jnp.where(has_neg, neg_min, pos_sum / jnp.maximum(pos_cnt, 1.0))
    V = jnp.where(has_neg, jnp.maximum(V, params.V_crash), V)             # a failure resets confidence
    gain = V / (V + params.R)                                             # K = V / (V + R)
    step = gain * e_cell * jnp.where(e_cell > 0, jnp.maximum(M, 0.0) ** params.relative, 1.0)
    M_new = jnp.clip(M + step, params.M_min, params.M_max)                # M+ = M- + K e (M^r if e > 0)
    V_new = (1.0 - gain) * V + params.Q                                   # V+ = (1 - K) V- + Q
    return MapUpdate(jnp.where(updated, M_new, M), jnp.where(updated, V_new, V), updated,
                     updated & has_neg)
