"""The closed loop's state and its pure lap ``step`` (drive -> learn -> replan); see ``jaxrace.loop``."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrace import cmaes, feedback, nurbs, sim, timing
from jaxrace.constraint_map import ConstraintMap, lateral_scale_at, observed_range, scale_at, split_map
from jaxrace.feedback import FeedbackParams
from jaxrace.grid import Grid
from jaxrace.loop.held_warnings import WarningMemory, empty_memory, held_errors, ramp_errors
from jaxrace.loop.replan import replan
from jaxrace.loop.tyres import (cap_to_friction, failure_nodes, floor_to_readings, friction_read,
                                next_slip_mu, slip_on, start_at_friction, tyre_readings)
from jaxrace.problem import (RacelineProblem, feedback_params, map_limits, mpc_weights, plant_params,
                             sim_settings, slip_at, vehicle_params, wide_dtype)
from jaxrace.program_cache import cached_jit
from jaxrace.reference import Reference, reference_from_derivatives


class LoopGains(NamedTuple):
    """The closed loop's numeric settings (arrays: a sweep batches them per cell).

    Attributes:
      feedback: FeedbackParams of the map update.
      failure_backoff: () factor of the progressive gain after a failed lap.
      explore: () the planner optimises on ``M + explore sqrt(V)``.
    """

    feedback: FeedbackParams
    failure_backoff: jnp.ndarray
    explore: jnp.ndarray


class LoopState(NamedTuple):
    """Everything the loop carries from one lap to the next (a pytree; batch it in front).

    Attributes:
      theta: (4n,) parameters of the current raceline.
      cma: CMAState of the warm CMA-ES.
      M, V: (NX, NY) constraint map scale factors and variances.
      progress_scale: () multiplier of ``w_plus`` (halved after failures).
      lap: () int32 laps driven so far; generations: () int32 CMA-ES generations so far.
      seed: () int32, lap l samples CMA-ES with ``PRNGKey(seed + l)``.
      gains: LoopGains.
      M_perp, V_perp: (NX, NY) the lateral channel of a split map (``[adapt] limit_map =
        "split"``; M then scales the longitudinal limit alone), else None.
      mpc_slip_mu: () friction of the MPC's tyre-slip model on the next lap [-]
        (``sim.mpc_slip_mu`` at first; refit after every lap with ``adapt.identify_slip``,
        ``jaxrace.tyre_identification``).
      started: () bool, the map was started at the identified friction circle
        (``loop.start_at_friction``, once per run).
      failure_nodes: (NX, NY) bool, map nodes near a failure of the run so far
        (``loop.failure_nodes``; ``adapt.read_floor`` spares them).
      warnings: WarningMemory of the first warning near each node (``adapt.repeat_drop``).
    """

    theta: jnp.ndarray
    cma: cmaes.CMAState
    M: jnp.ndarray
    V: jnp.ndarray
    progress_scale: jnp.ndarray
    lap: jnp.ndarray
    generations: jnp.ndarray
    seed: jnp.ndarray
    gains: LoopGains
    M_perp: jnp.ndarray | None = None
    V_perp: jnp.ndarray | None = None
    mpc_slip_mu: jnp.ndarray | None = None
    started: jnp.ndarray | None = None
    failure_nodes: jnp.ndarray | None = None
    warnings: WarningMemory | None = None


class LapRecord(NamedTuple):
    """One lap (arrays; a leading batch axis when vmapped).

    Attributes:
      lap: lap number (1 = first lap driven, on the static raceline).
      planned_lap_time: lap time of the driven raceline on the map it was planned on [s].
      executed_lap_time: simulated lap time [s] (inf if the lap was not completed).
      max_e_hat, mean_e_hat: largest and mean tracking error of the lap [m] (NaN: none).
      crashed: the car touched a wall; spun: it passed the spin bounds; failed: a
        conservative error anywhere.
      map_min, map_max: range of M over the cells updated so far (all cells if none).
      cells_updated: cells this lap's update touched.
      generations: total CMA-ES generations when the next raceline was planned.
      path: (J, 2) executed positions [m]; valid: (J,) bool samples driven.
      reference: (K, 2) the planned raceline that was driven [m].
      history: (G,) best cost per warm CMA-ES generation after the lap (NaN once stopped).
      mpc_slip_mu: friction of the MPC's slip model on this lap (0: a model without slip).
      sighting: the lap was driven at ``adapt.sighting_pace``.
    """

    lap: jnp.ndarray
    planned_lap_time: jnp.ndarray
    executed_lap_time: jnp.ndarray
    max_e_hat: jnp.ndarray
    mean_e_hat: jnp.ndarray
    crashed: jnp.ndarray
    spun: jnp.ndarray
    failed: jnp.ndarray
    map_min: jnp.ndarray
    map_max: jnp.ndarray
    cells_updated: jnp.ndarray
    generations: jnp.ndarray
    path: jnp.ndarray
    valid: jnp.ndarray
    reference: jnp.ndarray
    history: jnp.ndarray
    mpc_slip_mu: jnp.ndarray
    sighting: jnp.ndarray | None = None


# ----------------------------------------------------------------------------- pieces

def loop_gains(config) -> LoopGains:
    """LoopGains from a Config's [adapt] section (wide dtype)."""
    wide = wide_dtype()
    a = config.adapt
    fb = jax.tree_util.tree_map(lambda v: jnp.asarray(v, wide), feedback_params(config))
    return LoopGains(fb, jnp.asarray(a.failure_backoff, wide), jnp.asarray(a.explore, wide))


def init_state(problem: RacelineProblem, theta, cma_state: cmaes.CMAState,
               seed: int | None = None, gains: LoopGains | None = None,
               generations: int = 0) -> LoopState:
    """The loop's state after the static phase: raceline ``theta`` (4n,) and its CMA-ES state
    on the nominal map (M = 1, V = V0); ``generations``: those of the static phase."""
    if jnp.shape(theta)[-1] != problem.spec.size:
        raise ValueError(f"init_state: the raceline has {jnp.shape(theta)[-1]} parameters, the loop's "
                         f"NURBS {problem.spec.size}: a static raceline refined by the IPOPT polish "
                         "cannot start the loop; build the problem from problem.loop_config(config), "
                         "which turns optimizer.nlp_refine off")
    wide = wide_dtype()
    cfg = problem.config
    cmap = problem.cmap
    if cfg.adapt.limit_map == "split":
        cmap = split_map(cmap)
    as_wide = lambda a: None if a is None else jnp.asarray(a, wide)  # noqa: E731
    return LoopState(theta=jnp.asarray(theta, wide),
                     cma=jax.tree_util.tree_map(jnp.asarray, cma_state),
                     M=as_wide(cmap.M), V=as_wide(cmap.V),
                     progress_scale=jnp.asarray(1.0, wide), lap=jnp.asarray(0, jnp.int32),
                     generations=jnp.asarray(generations, jnp.int32),
                     seed=jnp.asarray(cfg.optimizer.seed if seed is None else seed, jnp.int32),
                     gains=loop_gains(cfg) if gains is None else gains,
                     M_perp=as_wide(cmap.M_perp), V_perp=as_wide(cmap.V_perp),
                     mpc_slip_mu=jnp.asarray(cfg.sim.mpc_slip_mu, wide),
                     started=jnp.asarray(False), failure_nodes=jnp.zeros(cmap.M.shape, bool),
                     warnings=empty_memory(cmap.M.shape, wide))


def state_map(problem: RacelineProblem, state: LoopState) -> ConstraintMap:
    """The state's constraint map (the problem's grid with the state's M and V, and its
    lateral channel if split)."""
    cmap = jax.tree_util.tree_map(lambda a: jnp.asarray(a, state.M.dtype), problem.cmap)
    return cmap._replace(M=state.M, V=state.V, M_perp=state.M_perp, V_perp=state.V_perp)


def planning_map(cmap: ConstraintMap, explore) -> ConstraintMap:
    """The map the planner optimises on: ``M + explore * sqrt(V)`` (optimism where unsure),
    on each channel of a split map."""
    bonus = lambda M, V: M + jnp.maximum(explore, 0.0) * jnp.sqrt(V)  # noqa: E731
    if cmap.split:
        return cmap._replace(M=bonus(cmap.M, cmap.V), M_perp=bonus(cmap.M_perp, cmap.V_perp))
    return cmap._replace(M=bonus(cmap.M, cmap.V))


def reference_of(problem: RacelineProblem, theta, cmap: ConstraintMap, pace=1.0) -> Reference:
    """The raceline as a ``Reference``: K = n_samples samples c(k/K) with exact derivatives,
    timed by the time scaling on ``cmap``; ``pace`` < 1 drives the same path at that share of
    its accelerations (lap time T / sqrt(pace): the time scaling is one factor in time)."""
    v = problem.config.vehicle
    cs = nurbs.evaluate(theta, problem.spec, problem.n_samples)
    a_par, a_perp = map_limits(cmap, cs.c)
    T = timing.lap_time(cs.d1, cs.d2, a_par, a_perp, v.v_max, v.combined)
    return reference_from_derivatives(cs.c, cs.d1, cs.d2, T / jnp.sqrt(jnp.asarray(pace, T.dtype)))


def drive(problem: RacelineProblem, ref: Reference, friction: Grid, key=None,
          slip_mu=None) -> sim.LapResult:
    """Simulate one lap of ``ref`` with a flying start on the simulated car of ``[sim]``
    (``key``: PRNG key of the sensor noise, default PRNGKey(0); ``slip_mu``: friction of the
    MPC's slip model, default ``sim.mpc_slip_mu``)."""
    if problem.sim_steps <= 0:
        raise ValueError("drive: the problem has no lap budget; use problem.with_lap_budget(T)")
    dt = ref.xy.dtype
    car = vehicle_params(problem.config)
    if slip_mu is not None and car.slip_rear > 0:
        car = car._replace(**slip_at(problem.config, jnp.maximum(jnp.asarray(slip_mu, dt), 1e-3)))
    cast = lambda a: jnp.asarray(a, dt)  # noqa: E731
    return sim.simulate(ref, jax.tree_util.tree_map(cast, friction),
                        jax.tree_util.tree_map(cast, problem.sdf), sim.start_state(ref, car),
                        car, mpc_weights(problem.config),
                        sim_settings(problem.config, problem.sim_steps),
                        plant_params(problem.config), key)


def arc_length_of(problem: RacelineProblem, xy) -> jnp.ndarray:
    """(K,) arc length [m] of the nearest centerline point of each point (K, 2)."""
    g = problem.geometry
    c = jnp.asarray(g.centerline, xy.dtype)

    def nearest(p):
        return jnp.argmin(jnp.sum((c - p) ** 2, axis=-1))

    idx = jax.lax.map(nearest, xy, batch_size=256)
    return jnp.asarray(g.centerline_s, xy.dtype)[idx]


class Learned(NamedTuple):
    """Result of ``learn``: the new map, cells touched, whether the lap failed anywhere,
    ``failing`` (J,) bool: the valid samples with a conservative (negative) error, and the
    new WarningMemory (None if none was given)."""

    cmap: ConstraintMap
    cells_updated: jnp.ndarray
    failed: jnp.ndarray
    failing: jnp.ndarray | None = None
    warnings: WarningMemory | None = None


def learn(problem: RacelineProblem, cmap: ConstraintMap, ref: Reference, lap: sim.LapResult,
          fb: FeedbackParams, grip_mu=None, warnings: WarningMemory | None = None) -> Learned:
    """Blame regions + Kalman map update from one executed lap (paper Sec. III-D).

    ``fb.w_plus`` includes the progress scale; ``fb.V_crash`` acts on a crashed lap only.
    ``failed`` is True where any executed sample got a conservative (negative) modulated
    error, i.e. it reached ``e_th`` or ended the lap in a crash. A split map updates each
    channel with its weight of every sample's error (``feedback.channel_weights``).
    ``grip_mu`` (J,): the tyres' friction read at each sample (NaN: unknown), for
    ``adapt.warning_grip_share``; ``warnings``: the run's WarningMemory (``held_errors``).
    """
    a, dt, k = problem.config.adapt, ref.xy.dtype, ref.xy.shape[0]
    fb = fb._replace(V_crash=jnp.where(lap.crashed, fb.V_crash, 0.0))   # only a crash resets V
    lap_len = jnp.sum(jnp.linalg.norm(jnp.roll(ref.xy, -1, axis=0) - ref.xy, axis=1))
    max_region = jnp.maximum(jnp.round(a.max_region / lap_len * k).astype(jnp.int32), 1)
    a_par_max, a_perp_max = map_limits(cmap, ref.xy)
    util = feedback.limit_utilisation(ref.speed, ref.curvature, ref.a_par, a_par_max, a_perp_max,
                                      problem.combined)
    grip = a.conservative == "grip"
    e_hat = jnp.asarray(lap.e_hat, dt)
    if a.error_point == "footprint":
        s = problem.config.sim
        e_hat = feedback.footprint_error(jnp.asarray(lap.states, dt), e_hat, ref.xy, ref.heading,
                                         lap.i_min, s.lr, s.length, s.width)
    crash = feedback.crash_sample(lap.valid, lap.crashed)
    e_hat, warnings = held_errors(problem, cmap, ref, lap, e_hat, fb.e_th, crash, grip_mu, warnings)
    form, conservative = a.error_form, None
    if grip:
        conservative = _grip_errors(problem, cmap, lap, a_par_max, a_perp_max)
    elif form == "ramp" and a.ramp_share > 0 and grip_mu is not None:   # the ramp where far inside
        form, conservative = "margin", ramp_errors(problem, ref, lap, e_hat, fb, crash, grip_mu)
    blamed = feedback.blame(ref.a_par, e_hat, lap.i_min, lap.valid, fb,
                            max_region, crashed=lap.crashed, form=form,
                            utilisation=util if a.gate_by_utilisation else None,
                            conservative=conservative, extend_below=a.extend_below)
    failing = lap.valid & (blamed.modulated < 0)
    failed = jnp.any(failing)
    s_ref = arc_length_of(problem, ref.xy) if a.spread == "corridor" else None
    if not cmap.split:
        upd = _update_channel(problem, cmap.M, cmap.V, cmap, ref, blamed.error, blamed.measured,
                              s_ref, fb)
        return Learned(cmap._replace(M=upd.M, V=upd.V), jnp.sum(upd.updated).astype(jnp.int32), failed,
                       failing, warnings)
    weights = feedback.channel_weights(*feedback.limit_shares(
        ref.speed, ref.curvature, ref.a_par, a_par_max, a_perp_max, problem.combined))
    new, cells = {}, jnp.zeros(cmap.M.shape, bool)
    for name, M, V, weight, lookup in (("par", cmap.M, cmap.V, weights[0], scale_at),
                                       ("perp", cmap.M_perp, cmap.V_perp, weights[1], lateral_scale_at)):
        # "grip" conservative errors are fractions of the channel's own factor (_grip_errors)
        error = jnp.where((blamed.error < 0) & grip, blamed.error * lookup(cmap, ref.xy), blamed.error)
        upd = _update_channel(problem, M, V, cmap, ref, error * weight,
                              blamed.measured & (weight > feedback.SHARE_MIN), s_ref, fb)
        new[name], cells = upd, cells | upd.updated
    return Learned(cmap._replace(M=new["par"].M, V=new["par"].V, M_perp=new["perp"].M,
                                 V_perp=new["perp"].V), jnp.sum(cells).astype(jnp.int32), failed, failing,
                   warnings)


def _update_channel(problem: RacelineProblem, M, V, cmap: ConstraintMap, ref: Reference, error,
                    measured, s_ref, fb: FeedbackParams) -> feedback.MapUpdate:
    """The Kalman-like update of one channel (M, V) (NX, NY) from per-point errors (K,),
    spread across the corridor when ``adapt.spread`` says so (``s_ref``: the points' arc length)."""
    a, g = problem.config.adapt, problem.geometry
    dt = ref.xy.dtype
    extra = None
    if s_ref is not None:
        extra = feedback.corridor_errors(error, measured, s_ref, jnp.asarray(g.node_s, dt),
                                         g.node_in_corridor, jnp.asarray(g.length, dt), a.radius)
    return feedback.map_update(M, V, cmap.origin, cmap.resolution, ref.xy, error, measured,
                               a.radius, fb, feedback.window_halfwidth(a.radius, a.map_resolution),
                               extra_negative=extra)


def _grip_errors(problem: RacelineProblem, cmap: ConstraintMap, lap: sim.LapResult, a_par_max,
                 a_perp_max):
    """(J,) conservative errors from the grip the car executed (``adapt.conservative = "grip"``;
    ``a_par_max``, ``a_perp_max`` (K,) [m/s^2]: the map's limits at the reference samples).

    Single map: ``feedback.grip_errors`` of the executed grip in units of M. Split map: the
    same as fractions of each channel's factors, ``(1 - safety) rho - 1`` (at most
    ``-min_cut``) with rho the share of the limits planned at each sample's closest
    reference point that the car executed; ``learn`` multiplies them by each channel's M."""
    a, s = problem.config.adapt, problem.config.sim
    dt = a_par_max.dtype
    period = s.dt * s.substeps
    window = max(int(round(a.grip_window / period)), 1)
    if cmap.split:
        lim_par, lim_perp = a_par_max[lap.i_min], a_perp_max[lap.i_min]
    else:
        lim_par, lim_perp = cmap.a_par_nominal.astype(dt), cmap.a_perp_nominal.astype(dt)
    grip = feedback.executed_grip(jnp.asarray(lap.states, dt), lap.valid, period, lim_par, lim_perp,
                                  problem.combined, window)
    m_planned = (jnp.ones_like(grip) if cmap.split
                 else (a_par_max / cmap.a_par_nominal.astype(dt))[lap.i_min])
    return feedback.grip_errors(grip, m_planned, a.grip_safety, a.grip_min_cut)


#: The most laps at ``adapt.sighting_pace`` (they end with the map's start from the tyres).
SIGHTING_LAPS = 3


def _started(state: LoopState):
    """Whether the run's map was started at the friction circle (a state built without the
    flag counts as started after its first lap)."""
    return state.lap >= 1 if state.started is None else state.started


def start_lap(problem: RacelineProblem, state: LoopState, lap_no, crashed):
    """() bool: this lap starts the map at the friction circle (``adapt.start_on``): "first",
    lap 1 if it did not crash (the start is then skipped for good), or "clean", the first lap
    of the run that did not crash. Why "clean": with two patches lap 1 crashes in one and
    lap 2 in the other, and skipping the start left the rest of the track climbing from the
    prior a few per cent a lap."""
    if problem.config.adapt.start_on == "first":
        return (lap_no == 1) & ~crashed
    return ~_started(state) & ~crashed


# ----------------------------------------------------------------------------- the step

class Driven(NamedTuple):
    """The lap driven and learnt from, before the replan (``drive_and_learn``).

    Attributes:
      state: the next LoopState, but for ``theta``, ``cma`` and ``generations`` (the lap's).
      record: the LapRecord, but for ``generations`` and ``history`` (None).
      plan: ConstraintMap the replan optimises on; key: its PRNG key.
    """

    state: LoopState
    record: LapRecord
    plan: ConstraintMap
    key: jnp.ndarray


def drive_and_learn(problem: RacelineProblem, state: LoopState, friction: Grid) -> Driven:
    """Steps 1 and 2 of ``step``: drive the lap, then the blame regions and the map update."""
    g = state.gains
    lap_no = state.lap + 1
    cmap = state_map(problem, state)
    pace = problem.config.adapt.sighting_pace
    sighting = (pace < 1.0) & ~_started(state) & (lap_no <= SIGHTING_LAPS)
    ref = reference_of(problem, state.theta, planning_map(cmap, g.explore), jnp.where(sighting, pace, 1.0))
    lap = drive(problem, ref, friction, jax.random.fold_in(jax.random.PRNGKey(state.seed), lap_no),
                state.mpc_slip_mu)
    readings = tyre_readings(problem, lap, state.mpc_slip_mu.dtype)
    slip_mu, fitted = next_slip_mu(problem, readings, state.mpc_slip_mu)
    fb = g.feedback._replace(w_plus=g.feedback.w_plus * state.progress_scale)
    a = problem.config.adapt   # the read circle, for the grip-share hold and the gated ramp
    reads = a.warning_grip_share > 0 or (a.error_form == "ramp" and a.ramp_share > 0)
    grip_mu = friction_read(problem, readings, slip_mu, fitted) if reads else None
    learned = learn(problem, cmap, ref, lap, fb, grip_mu, state.warnings)
    if pace < 1.0:   # a clean sighting lap shows the tyres, not the map's limits: nor its failures
        keep = sighting & ~lap.crashed
        back = lambda old, new: jnp.where(keep, old, new)  # noqa: E731
        learned = Learned(jax.tree_util.tree_map(back, cmap, learned.cmap),
                          jnp.where(keep, 0, learned.cells_updated), learned.failed & ~keep,
                          learned.failing & ~keep, jax.tree_util.tree_map(back, state.warnings,
                                                                          learned.warnings))
    # the start trusts a uniform grip: not after a lap that crashed (a patch, or less grip)
    start_now = start_lap(problem, state, lap_no, lap.crashed)
    started = start_at_friction(problem, learned.cmap, slip_mu, fitted, start_now)
    capped = cap_to_friction(problem, started, slip_mu, fitted, readings)
    spared = state.failure_nodes
    if problem.config.adapt.read_floor > 0:    # the floor spares the nodes near any failure
        spared = failure_nodes(problem, cmap, lap, learned.failing, readings.cg.astype(slip_mu.dtype))
        spared = spared if state.failure_nodes is None else spared | state.failure_nodes
    learned = learned._replace(cmap=floor_to_readings(problem, capped, slip_mu, fitted, readings,
                                                      spared))
    scale = jnp.where(learned.failed, state.progress_scale * g.failure_backoff, state.progress_scale)
    e = jnp.where(lap.valid, lap.e_hat, jnp.nan)
    any_valid = jnp.any(lap.valid)
    lo, hi = observed_range(learned.cmap, problem.config.adapt.V0)
    record = LapRecord(
        lap=lap_no, planned_lap_time=ref.T,
        executed_lap_time=jnp.where(lap.lap_completed, lap.lap_time, jnp.inf),
        max_e_hat=jnp.where(any_valid, jnp.nanmax(e), jnp.nan),
        mean_e_hat=jnp.where(any_valid, jnp.nanmean(e), jnp.nan),
        crashed=lap.crashed, spun=lap.spun, failed=learned.failed, map_min=lo, map_max=hi,
        cells_updated=learned.cells_updated, generations=state.generations,
        path=lap.states[:, :2], valid=lap.valid, reference=ref.xy, history=None,
        mpc_slip_mu=state.mpc_slip_mu if slip_on(problem) else jnp.zeros_like(state.mpc_slip_mu),
        sighting=sighting)
    new = state._replace(M=learned.cmap.M, V=learned.cmap.V, progress_scale=scale, lap=lap_no,
                         M_perp=learned.cmap.M_perp, V_perp=learned.cmap.V_perp, mpc_slip_mu=slip_mu,
                         started=_started(state) | (start_now & fitted), failure_nodes=spared,
                         warnings=learned.warnings)
    key = jax.random.fold_in(jax.random.PRNGKey(state.seed + lap_no), 0)
    return Driven(new, record, planning_map(learned.cmap, g.explore), key)


def replanned(driven: Driven, theta, cma: cmaes.CMAState, history):
    """Step 3's result put in: (new LoopState, LapRecord) from ``replan``'s output."""
    generations = driven.state.generations + cma.generation
    return (driven.state._replace(theta=theta, cma=cma, generations=generations),
            driven.record._replace(generations=generations, history=history))


def step(problem: RacelineProblem, state: LoopState, friction: Grid):
    """One lap of the closed loop: drive -> blame and map update -> warm CMA-ES -> polish.

    Args:
      problem: the RacelineProblem (with a lap budget, ``with_lap_budget``).
      state: LoopState; friction: Grid of mu (the truth the planner never sees).

    Returns:
      (new LoopState, LapRecord). Pure; ``jax.vmap(step, (None, 0, 0))`` runs a batch.
    """
    driven = drive_and_learn(problem, state, friction)
    return replanned(driven, *replan(problem, driven.state.theta, driven.state.cma, driven.plan,
                                     driven.key))


step_jit = cached_jit(step)
batch_step = cached_jit(jax.vmap(step, in_axes=(None, 0, 0)), key=("vmap", "step", (None, 0, 0)))
batch_step.__doc__ = "``step`` vmapped over a leading axis of states and friction fields."
