"""The loop's tyres: the MPC's slip model refit to each lap's readings, and the map held to
(and started at) the friction circle those readings give (``jaxrace.tyre_identification``)."""
from __future__ import annotations

import jax.numpy as jnp

from jaxrace import sim, tyre_identification
from jaxrace.constraint_map import ConstraintMap
from jaxrace.feedback import window_halfwidth
from jaxrace.grid import min_near
from jaxrace.problem import RacelineProblem, mpc_slip, plant_params
from jaxrace.vehicle import G


def slip_on(problem: RacelineProblem) -> bool:
    """The MPC's model has tyre slip (a dynamic plant with ``sim.mpc_slip_mu > 0``)."""
    return mpc_slip(problem.config)["slip_rear"] > 0


def tyre_readings(problem: RacelineProblem, lap: sim.LapResult, dt):
    """The lap's ``tyre_identification.TyreReadings``; the last ``adapt.crash_cut`` seconds
    before a crash left out (the car sliding into the wall, out of control: large angles, a
    spin)."""
    s = problem.config.sim
    period = s.dt * s.substeps
    j = jnp.arange(lap.valid.shape[0])
    cut = max(int(round(problem.config.adapt.crash_cut / period)), 1)
    steady = lap.valid & ~(lap.crashed & (j > lap.crash_index - cut))
    return tyre_identification.rear_tyre_readings(jnp.asarray(lap.states, dt), steady, period,
                                                  plant_params(problem.config))


def next_slip_mu(problem: RacelineProblem, readings, slip_mu):
    """(mu, fitted): friction of the MPC's slip model for the next lap, refit to this lap's
    tyre readings (``tyre_identification.fit_readings``) with ``adapt.identify_slip``, else
    unchanged; whether this lap gave a fit."""
    if not (problem.config.adapt.identify_slip and slip_on(problem)):
        return slip_mu, jnp.asarray(False)
    fit = tyre_identification.fit_readings(readings, slip_mu)
    return fit.mu.astype(slip_mu.dtype), fit.fitted


def patch_readings(problem: RacelineProblem, readings, mu, fitted):
    """(local (J,), known (J,), patch (J,)): the rolling friction reading of each sample
    (``tyre_identification.local_mu``, in ``mu``'s dtype), where it is known, and where it
    reads a patch: below ``adapt.local_friction`` of the lap's fit ``mu`` (none if that is 0
    or the lap gave no fit)."""
    local, known = tyre_identification.local_mu(readings)
    local, known = local.astype(mu.dtype), fitted & known
    return local, known, known & (local < problem.config.adapt.local_friction * mu)


def friction_read(problem: RacelineProblem, readings, mu, fitted):
    """(J,) the friction the tyres read at each sample: the lap's fit ``mu``, or the rolling
    reading where it is known and lower (a patch); NaN everywhere if the lap gave no fit."""
    local, known, _ = patch_readings(problem, readings, mu, fitted)
    return jnp.where(fitted, jnp.where(known, jnp.minimum(local, mu), mu), jnp.nan)


def cap_to_friction(problem: RacelineProblem, cmap: ConstraintMap, mu, fitted,
                    readings=None) -> ConstraintMap:
    """The map with no limit beyond the friction circle ``mu g`` of the identified tyres
    (``adapt.friction_cap``; ``fitted``: only after a lap that gave a fit).

    The ellipse ``(a_par / M A)^2 + (a_perp / M B)^2 <= 1`` lies inside the circle of radius
    ``mu g`` iff ``M max(A, B) <= mu g`` (the box's corner: ``M sqrt(A^2 + B^2) <= mu g``); a
    split map caps each channel by its own semi-axis. Why: under uniform low grip every
    corner of the static plan is beyond the tyres, and the blame lowers only the one that
    failed; the next lap then fails at the next corner, and so on. The cap lowers all of them
    after the first failure, from what the car measured of its own tyres (the friction is
    still never told). With ``readings`` (the lap's ``TyreReadings``) and
    ``adapt.local_friction``, the nodes near samples that read less than that fraction of
    ``mu`` get the circle of their own reading (``tyre_identification.local_mu``), out to
    ``adapt.patch_radius`` (default ``adapt.radius``). Every
    circle is scaled by ``adapt.cap_share`` (1: the circle itself)."""
    a = problem.config.adapt
    if not (a.friction_cap and a.identify_slip and slip_on(problem)):
        return cmap
    grip, patch = a.cap_share * mu * G, None
    if readings is not None and a.local_friction > 0:
        local, _, patch = patch_readings(problem, readings, mu, fitted)
        local_grip = a.cap_share * local * G
        reach = a.patch_radius if a.patch_radius > 0 else a.radius
        halfwidth = window_halfwidth(reach, a.map_resolution)

    def capped(M, semi_axis):
        M = jnp.where(fitted, jnp.minimum(M, grip / semi_axis), M)
        if patch is None:
            return M
        return min_near(M, cmap.origin, cmap.resolution, readings.cg.astype(mu.dtype),
                        local_grip / semi_axis, patch, reach, halfwidth)

    return _per_channel(problem, cmap, capped, mu.dtype)


def floor_to_readings(problem: RacelineProblem, cmap: ConstraintMap, mu, fitted, readings,
                      spared=None) -> ConstraintMap:
    """On a lap whose readings found a patch (a rolling reading below ``adapt.local_friction``
    of the fit ``mu``), the map with every node near the lap's tyre readings at least
    ``adapt.read_floor`` of the friction circle they read there (``cap_share`` of it; 0: off),
    but for the nodes ``spared`` (NX, NY) bool marks (``failure_nodes``: near a failure of
    the run). Each channel of a split map by its own semi-axis.

    The circle at a node is that of the lowest rolling reading (``tyre_identification.
    local_mu``, at most the lap's fit ``mu``) of the samples within ``adapt.radius`` of it;
    nodes no reading reaches keep their M.

    Why: the blame lowers by how far the car slid, up to 6 m back along the lap and across
    the corridor. With two 0.22 patches, one failure after another took a region several
    metres wide, mostly of full grip, to M 0.13-0.2 (the patches read 0.31): the loop ended
    6-22 % above the OCP. The readings are within 1-2 % of the truth, so what they read
    bounds how far down a failure that the blame region or the corridor carried there needs
    to take the map. Where the car itself failed, the blame decides: a floor there kept wall1
    at mu 0.9 crashing on one spot from lap 10 on (the crash read the full circle, and the
    floor undid the lowering of every warning before it); sparing only the nodes near
    crashes still let it crash three times; a floor that only bounded each lap's lowering
    (never raising a node) did about as well (within 2.4 points, 5 maps x 2 seeds). Only
    with a patch: under uniform grip the blame region puts a failure's cause upstream of it
    (the braking before a corner), and undoing that made kidney at mu 1.1 crash on laps 4
    and 5 of the README's first command."""
    a = problem.config.adapt
    if not (a.read_floor > 0 and a.identify_slip and slip_on(problem)):
        return cmap
    local, known, patch = patch_readings(problem, readings, mu, fitted)
    circle = min_near(jnp.full(cmap.M.shape, jnp.inf, mu.dtype), cmap.origin, cmap.resolution,
                      readings.cg.astype(mu.dtype), jnp.minimum(local, mu) * G, known,
                      a.radius, window_halfwidth(a.radius, a.map_resolution))
    floor = a.read_floor * a.cap_share * circle
    # only on a lap that read a patch: under uniform grip a failure's cause may lie
    # upstream, where the blame region put it
    held = jnp.any(patch) & (circle < jnp.inf)
    if spared is not None:
        held = held & ~spared

    def floored(M, semi_axis):
        return jnp.where(held, jnp.maximum(M, floor / semi_axis), M)

    return _per_channel(problem, cmap, floored, mu.dtype)


def failure_nodes(problem: RacelineProblem, cmap: ConstraintMap, lap: sim.LapResult, failing,
                  cg, seconds=None):
    """(NX, NY) bool: the map nodes within ``adapt.radius`` of the car's centre of gravity
    ``cg`` (J, 2) [m] (``TyreReadings.cg``) at the lap's ``failing`` (J,) samples (a
    conservative error, ``Learned.failing``) and over the last ``seconds`` (default
    ``adapt.floor_spare``) before its crash, if it crashed."""
    a = problem.config.adapt
    marked = failing | crash_samples(problem, lap, a.floor_spare if seconds is None else seconds)
    near = min_near(jnp.zeros(cmap.M.shape, cg.dtype), cmap.origin, cmap.resolution, cg,
                    -jnp.ones(marked.shape, cg.dtype), marked, a.radius,
                    window_halfwidth(a.radius, a.map_resolution))
    return near < 0


def crash_samples(problem: RacelineProblem, lap: sim.LapResult, seconds):
    """(J,) bool: the samples of the last ``seconds`` before the lap's crash, the last valid
    one included (none if it did not crash)."""
    s = problem.config.sim
    window = max(int(round(seconds / (s.dt * s.substeps))), 1)
    j = jnp.arange(lap.valid.shape[0])
    return lap.crashed & (j > lap.crash_index - window) & (j <= lap.crash_index)


def _per_channel(problem: RacelineProblem, cmap: ConstraintMap, update, dtype) -> ConstraintMap:
    """The map with ``update(M, semi_axis)`` applied to each channel: a split map's M with the
    longitudinal semi-axis A and M_perp with B; a single map's M with the largest
    acceleration M = 1 grants [m/s^2] (the ellipse's larger semi-axis, the box's corner).

    A split map's longitudinal channel gets ``A / adapt.par_share``: every circle ``update``
    grants it (the cap, the start, the floor) is then that share of the circle. Why: braking hard
    unloads the ST car's rear axle (0.42 of its load at 8.8 m/s^2), so braking on the circle
    into a corner takes it past its critical speed, where turning on the circle does not."""
    A, B = cmap.a_par_nominal.astype(dtype), cmap.a_perp_nominal.astype(dtype)
    if cmap.split:
        A = A / jnp.asarray(problem.config.adapt.par_share, dtype)
        return cmap._replace(M=update(cmap.M, A), M_perp=update(cmap.M_perp, B))
    reach = jnp.maximum(A, B) if problem.combined else jnp.sqrt(A * A + B * B)
    return cmap._replace(M=update(cmap.M, reach))


def start_at_friction(problem: RacelineProblem, cmap: ConstraintMap, mu, fitted,
                      first) -> ConstraintMap:
    """After the lap that starts the map (``first``: ``loop.start_lap``, by default the run's
    first lap without a crash), if it gave a fit, the corridor starts at ``adapt.friction_start``
    of the identified friction circle ``mu g`` (each channel of a split map by its own
    semi-axis): where that start is above the prior, every cell the blame left at or above
    the prior (M >= 1) is raised to it (a cell already beyond keeps its M); where it is below
    (low grip), every cell above it is lowered to it.

    Why: the progressive step raises M by a few per cent a lap (``w_plus``), so at high grip
    the loop was still 10 % above the OCP after 15 laps with every lap faster than the one
    before; the tyres were read within 1-2 % on the first lap. Cells the first lap's
    failures lowered keep their value (at low grip, or the start where that is lower), and
    the blame goes on from the new start. A first lap
    that crashed says the grip is not the uniform circle the fit reads (two patches: the start
    raised the second, unseen patch; a 0.9 start took the crashes from 27 to 40 in 150 laps),
    so the start waits for a lap without one (``adapt.start_on``)."""
    a = problem.config.adapt
    if not (a.friction_start > 0 and a.identify_slip and slip_on(problem)):
        return cmap
    go = first & fitted & problem.geometry.node_in_corridor   # the cells a raceline can reach

    def started(M, semi_axis):
        start = a.friction_start * mu * G / semi_axis
        # below the prior too: else at low grip the first plan after the start lap ran at the
        # cap (the whole circle), not at friction_start of it; wall1 at mu 0.6 crashed there
        up = jnp.where(M >= 1.0, jnp.maximum(M, start), M)
        return jnp.where(go, jnp.where(start < 1.0, jnp.minimum(M, start), up), M)

    return _per_channel(problem, cmap, started, mu.dtype)
