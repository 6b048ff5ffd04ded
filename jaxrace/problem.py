"""One raceline problem: everything the optimiser, the closed loop and the tools share.

``RacelineProblem.create(config, track)`` is built once per (config, track): the
NURBS layout, the objective's parameters and array arguments, the dtype, the
initial CMA-ES spreads, the nominal constraint map and the corridor geometry the
map update needs. ``jaxrace.optimize``, ``jaxrace.loop``, the CLI, the app and the
benchmarks all take a problem; none of them wires the objective by hand.

A problem is a pytree: its arrays are leaves, its configuration and shapes are
static. So ``jax.jit(f)(problem, ...)`` compiles once per layout and a changed
map or sdf (same shapes) recompiles nothing.

This module also derives every numeric parameter tuple from a ``Config``, one
function each (``objective_params``, ``feedback_params``, ``vehicle_params``,
``mpc_config``, ``mpc_weights``, ``sim_settings``, ``speed_limits``): the
defaults live in ``jaxrace.config`` only.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import nurbs
from jaxrace.config import Config
from jaxrace.constraint_map import ConstraintMap, limits_at
from jaxrace.feedback import FeedbackParams
from jaxrace.grid import Grid, bilinear_np
from jaxrace.mpc import MPCConfig, MPCWeights
from jaxrace.objective import ObjectiveParams, make_objective, objective_terms
from jaxrace.plant import PlantParams
from jaxrace.program_cache import cached_jit
from jaxrace.sim import SimSettings
from jaxrace.vehicle import VehicleParams

from jaxrace import speed_profile as sp  # noqa: E402
from jaxrace.speed_profile import Limits  # noqa: E402

#: The optimiser plans with ``margin + MARGIN_BUFFER`` [m]: between its samples the curve
#: may bulge a few millimetres further out, and the dense check must still pass.
MARGIN_BUFFER = 0.005
#: ... and ``kappa_max * (1 - CURVATURE_BUFFER)``: a hairpin's curvature peaks between samples
#: (JFR_racingv5: 1.352 against 1.348 1/m without it; ``optimize.polish_to_dense_check``).
CURVATURE_BUFFER = 0.005


# ----------------------------------------------------------------------------- derived params

def objective_params(config: Config) -> ObjectiveParams:
    """ObjectiveParams of the config's limits and penalty weights (no buffers)."""
    return ObjectiveParams.from_config(config)


def planning_params(config: Config) -> ObjectiveParams:
    """ObjectiveParams the optimiser plans with: the limits tightened by the buffers above,
    so that the dense check of the result passes."""
    params = objective_params(config)
    return params._replace(margin=params.margin + MARGIN_BUFFER,
                           kappa_max=params.kappa_max * (1.0 - CURVATURE_BUFFER))


def feedback_params(config: Config) -> FeedbackParams:
    """FeedbackParams from the [adapt] section."""
    a = config.adapt
    return FeedbackParams(e_th=a.e_th, w_plus=a.w_plus, w_minus=a.w_minus, R=a.R, Q=a.Q,
                          M_min=a.M_min, M_max=a.M_max, e_max=a.e_max,
                          relative=a.relative_progress, V_crash=a.crash_variance)


def speed_limits(config: Config) -> Limits:
    """Limits of the forward-backward speed profile (the first curve's timing)."""
    v = config.vehicle
    return Limits(v_max=v.v_max, a_par_max=v.a_par, a_perp_max=v.a_perp, friction=v.limits)


def vehicle_params(config: Config) -> VehicleParams:
    """The simulated car: wheelbase and steering limit of [vehicle], the rest of [sim]."""
    v, s = config.vehicle, config.sim
    return VehicleParams(lf=v.wheelbase - s.lr, lr=s.lr, width=s.width, length=s.length,
                         delta_max=v.delta_max, delta_dot_max=s.delta_dot_max, a_max=s.a_max,
                         v_switch=s.v_switch if s.v_switch > 0 else math.inf, v_min=s.speed_min,
                         v_max=s.speed_max, grip_knee=s.grip_knee, yaw_inertia=s.inertia / s.mass,
                         **mpc_slip(config))


def mpc_slip(config: Config) -> dict:
    """The tyres the MPC's model knows (``vehicle.ks_dynamics``): ``1 / (mpc_slip_mu C_S)`` per
    axle, for a dynamic plant with ``sim.mpc_slip_mu > 0`` (the stiffness
    identified at that friction); none for the kinematic plant, which does not slip."""
    s = config.sim
    if s.plant == "kinematic" or s.mpc_slip_mu <= 0:
        return {"slip_front": 0.0, "slip_rear": 0.0}
    return {**slip_at(config, s.mpc_slip_mu), "load_height": s.h * s.mpc_load_transfer}


def slip_at(config: Config, mu) -> dict:
    """The steady slip ``1 / (mu C_S)`` per axle of [sim]'s tyres at friction ``mu`` (a float
    or a traced array: the loop's identified friction, ``tyre_identification``)."""
    s = config.sim
    return {"slip_front": 1.0 / (mu * s.C_Sf), "slip_rear": 1.0 / (mu * s.C_Sr)}


def plant_params(config: Config) -> PlantParams:
    """The dynamic plant of [sim] (with [vehicle]'s wheelbase and steering limit)."""
    v, s = config.vehicle, config.sim
    return PlantParams(C_Sf=s.C_Sf, C_Sr=s.C_Sr, lf=v.wheelbase - s.lr, lr=s.lr, h=s.h, m=s.mass,
                       I=s.inertia, s_min=-v.delta_max, s_max=v.delta_max,
                       sv_min=-s.delta_dot_max, sv_max=s.delta_dot_max,
                       v_switch=s.v_switch if s.v_switch > 0 else 1e9, a_max=s.a_max,
                       v_min=s.speed_min, v_max=s.speed_max, width=s.width, length=s.length,
                       B_f=s.C_Sf / s.tyre_C, C_f=s.tyre_C, E_f=s.tyre_E,
                       B_r=s.C_Sr / s.tyre_C, C_r=s.tyre_C, E_r=s.tyre_E, v_kin=s.v_kin,
                       max_yaw_rate=s.max_yaw_rate, max_beta=s.max_beta,
                       noise_pos=s.noise_pos, noise_heading=s.noise_heading,
                       noise_steer=s.noise_steer, noise_speed=s.noise_speed,
                       delay_steps=float(s.delay_steps))


def mpc_config(config: Config) -> MPCConfig:
    """The MPC's static settings from [sim]."""
    s = config.sim
    return MPCConfig(s.mpc_horizon, s.mpc_dt, s.mpc_iterations, model=s.mpc_model, substeps=s.mpc_substeps)


def mpc_weights(config: Config) -> MPCWeights:
    """The MPC's cost weights from [sim]."""
    s = config.sim
    return MPCWeights(q_pos=s.q_pos, q_head=s.q_head, q_v=s.q_v, r_da=s.r_da, r_ddd=s.r_ddd,
                      r_a=s.r_a, r_dd=s.r_dd, w_bound=s.w_bound,
                      disturbance_gain=s.disturbance_gain,
                      disturbance_lateral=s.disturbance_lateral, disturbance_yaw=s.disturbance_yaw,
                      slip_heading=s.mpc_slip_heading)


def sim_settings(config: Config, n_steps: int) -> SimSettings:
    """The simulator's static settings with a budget of ``n_steps`` controller steps."""
    s = config.sim
    noise = max(s.noise_pos, s.noise_heading, s.noise_steer, s.noise_speed) > 0
    return SimSettings(dt=s.dt, substeps=s.substeps, n_steps=int(n_steps), mpc=mpc_config(config),
                       plant=s.plant, delay=int(s.delay_steps), noise=bool(noise),
                       compensate=bool(s.delay_compensation), clock=s.reference_clock)


def lap_steps(config: Config, lap_time: float) -> int:
    """Controller steps of a lap budget of ``sim.lap_budget * lap_time`` [s], rounded up to 100
    (so nearby lap times share one compiled simulator)."""
    s = config.sim
    n = math.ceil(s.lap_budget * float(lap_time) / (s.dt * s.substeps) / 100.0) * 100
    return int(max(n, 100))


def loop_config(config: Config) -> Config:
    """The config the closed loop plans with: ``vehicle.limits`` from ``adapt.limits`` (unless
    "vehicle"), ``vehicle.steer_reserve`` and ``a_par`` from ``adapt``'s (``a_par`` unless 0), and
    ``optimizer.nlp_refine`` above 1 set to 0: the loop's CMA-ES continues from the static
    raceline at the spec's dimension, which a refined curve would not have."""
    o, a, v = config.optimizer, config.adapt, config.vehicle
    if o.nlp_refine > 1:
        config = dataclasses.replace(config, optimizer=dataclasses.replace(o, nlp_refine=0))
    a_par = a.a_par if a.a_par > 0 else v.a_par
    if (v.steer_reserve, v.a_par) != (a.steer_reserve, a_par):
        config = dataclasses.replace(config, vehicle=dataclasses.replace(v, steer_reserve=a.steer_reserve, a_par=a_par))
    lim = config.adapt.limits
    if lim == "vehicle" or lim == config.vehicle.limits:
        return config
    return dataclasses.replace(config, vehicle=dataclasses.replace(config.vehicle, limits=lim))


# ----------------------------------------------------------------------------- resolution

#: ``suggest_resolution``: a control point per this much lap [m] or turning [deg], whichever
#: gives more, and samples per control point.
CONTROL_SPACING_M = 2.0
CONTROL_TURNING_DEG = 30.0
SAMPLES_PER_CONTROL = 35
#: ``suggest_resolution`` never proposes more control points than this: CMA-ES decomposes a
#: (4n x 4n) covariance every generation (n = 300: dimension 1200, about 0.5 s on 2 cores).
MAX_AUTO_CONTROL = 300


def suggest_resolution(track) -> tuple[int, int]:
    """(n_control, n_samples) for a track: one control point per 2 m of lap or per 30 deg of
    the centerline's total turning, whichever is more (at least 16), and 35 samples per
    control point (at least 1000, rounded up to 100).

    A cubic span follows about 30 deg of turning well; a wiggly lap (JFR_racingv5: 56 m but
    1700 deg of turning) needs twice the points its length suggests: there 28 points gave
    13.22 s, 40 gave 12.45 s and 56 with 2000 samples 12.29 s, while on f1_aut (95 m,
    900 deg) 95 points were slower (14.54 s) than 47 (14.02 s) after the same 300 generations.
    """
    ds = np.diff(np.asarray(track.s), append=float(track.length))
    turning = float(np.degrees(np.sum(np.abs(np.asarray(track.curvature)) * ds)))
    n = int(max(16, round(float(track.length) / CONTROL_SPACING_M), round(turning / CONTROL_TURNING_DEG)))
    if n > MAX_AUTO_CONTROL:
        import warnings
        warnings.warn(f"{getattr(track, 'name', 'track')}: {n} control points would follow its "
                      f"{float(track.length):.0f} m lap at {CONTROL_SPACING_M:g} m spacing; using "
                      f"{MAX_AUTO_CONTROL} ({float(track.length) / MAX_AUTO_CONTROL:.1f} m apart) "
                      "so that a CMA-ES generation stays under a second (set --n-control to choose)")
        n = MAX_AUTO_CONTROL
    samples = int(max(1000, math.ceil(SAMPLES_PER_CONTROL * n / 100.0) * 100))
    return n, samples


def with_resolution(config: Config, track) -> Config:
    """The config with ``suggest_resolution(track)`` as n_control and n_samples."""
    n, samples = suggest_resolution(track)
    return dataclasses.replace(config, optimizer=dataclasses.replace(
        config.optimizer, n_control=n, n_samples=samples))


# ----------------------------------------------------------------------------- the problem

class CorridorGeometry(NamedTuple):
    """What the map update needs of the track, per constraint-map node and centerline point.

    Attributes:
      node_s: (NX, NY) arc length [m] of each node's nearest centerline point.
      node_in_corridor: (NX, NY) bool, nodes within one map cell of the corridor (the
        bilinear lookup of points near a wall reads nodes just outside it).
      centerline: (N, 2) centerline [m]; centerline_s: (N,) its arc length [m].
      length: () lap length [m].
    """

    node_s: jnp.ndarray
    node_in_corridor: jnp.ndarray
    centerline: jnp.ndarray
    centerline_s: jnp.ndarray
    length: jnp.ndarray


def nominal_map(track, config: Config) -> ConstraintMap:
    """Uniform map M = 1 over the track with the config's nominal limits and resolution."""
    v, a = config.vehicle, config.adapt
    return ConstraintMap.create(track, resolution=a.map_resolution, V0=a.V0,
                                a_par_nominal=v.a_par, a_perp_nominal=v.a_perp)


def corridor_geometry(track, cmap: ConstraintMap) -> CorridorGeometry:
    """CorridorGeometry of a track for the nodes of ``cmap`` (numpy, float64)."""
    from scipy.spatial import cKDTree

    nodes = np.stack(np.meshgrid(*cmap.node_xy(), indexing="ij"), axis=-1)
    _, idx = cKDTree(np.asarray(track.xy)).query(nodes.reshape(-1, 2))
    node_s = np.asarray(track.s)[idx].reshape(nodes.shape[:2])
    sdf = bilinear_np(track.sdf, track.sdf_origin, float(track.sdf_resolution), nodes)
    return CorridorGeometry(node_s, sdf > -1.5 * float(cmap.resolution), np.asarray(track.xy),
                            np.asarray(track.s), np.asarray(float(track.length)))


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True, eq=False)
class RacelineProblem:
    """A raceline problem on one track (a pytree: arrays are leaves, the rest static).

    Static:
      config: the Config (its vehicle.limits already the one planned with); track: the
        Track; spec: NurbsSpec; sim_steps: controller steps of a simulated lap (0 until
        ``with_lap_budget``).
    Arrays (in the objective's dtype, ``dtype``):
      sdf: Grid of the corridor's signed distance [m]; params: ObjectiveParams the
        optimiser plans with; stds: (4n,) initial CMA-ES spreads; cmap: the nominal
        ConstraintMap (M = 1); geometry: CorridorGeometry of its nodes.
    """

    config: Config
    track: object
    spec: nurbs.NurbsSpec
    sim_steps: int
    sdf: Grid
    params: ObjectiveParams
    stds: jnp.ndarray
    cmap: ConstraintMap
    geometry: CorridorGeometry

    # pytree protocol ------------------------------------------------------------
    def tree_flatten(self):
        # the static part is the config with the values that never shape a trace set to
        # their defaults (budgets, names, and the gains the loop carries as arrays), so a
        # sweep over seeds, scenarios or feedback gains compiles one program
        return ((self.sdf, self.params, self.stds, self.cmap, self.geometry),
                (trace_config(self.config), self.track, self.spec, self.sim_steps))

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*aux, *children)

    # construction ---------------------------------------------------------------
    @classmethod
    def create(cls, config: Config, track, dtype=None) -> "RacelineProblem":
        """The problem of ``track`` under ``config`` (``dtype`` default: ``objective_dtype``)."""
        spec = nurbs.check_spec(nurbs.NurbsSpec(config.optimizer.n_control, config.optimizer.degree))
        dtype = dtype or objective_dtype(config)
        cmap = nominal_map(track, config)
        cast = lambda a: jnp.asarray(a, dtype)  # noqa: E731
        o = config.optimizer
        n = o.n_control
        stds = np.concatenate([np.full(2 * n, o.std_control), np.full(n, o.std_weight),
                               np.full(n, o.std_knot)])
        geom = corridor_geometry(track, cmap)
        return cls(config=config, track=track, spec=spec, sim_steps=0,
                   sdf=Grid(cast(track.sdf), cast(track.sdf_origin), cast(track.sdf_resolution)),
                   params=jax.tree_util.tree_map(cast, planning_params(config)),
                   stds=jnp.asarray(stds), cmap=jax.tree_util.tree_map(cast, cmap),
                   geometry=CorridorGeometry(cast(geom.node_s), jnp.asarray(geom.node_in_corridor),
                                             cast(geom.centerline), cast(geom.centerline_s),
                                             cast(geom.length)))

    def with_lap_budget(self, lap_time: float) -> "RacelineProblem":
        """The same problem with a simulator budget for laps of about ``lap_time`` [s]."""
        return dataclasses.replace(self, sim_steps=lap_steps(self.config, lap_time))

    def without_lap_budget(self) -> "RacelineProblem":
        """The same problem as the planner sees it (no simulator budget): a program that never
        simulates then has one key for the static phase and the loop."""
        return self if self.sim_steps == 0 else dataclasses.replace(self, sim_steps=0)

    # static views -----------------------------------------------------------------
    @property
    def n_samples(self) -> int:
        """Samples of u in [0, 1) the objective uses."""
        return self.config.optimizer.n_samples

    @property
    def combined(self) -> bool:
        """Elliptic (combined) acceleration limits instead of the paper's box."""
        return self.config.vehicle.combined

    @property
    def dtype(self):
        """The objective's dtype."""
        return self.sdf.values.dtype

    @property
    def popsize(self) -> int:
        """CMA-ES population (``optimizer.popsize``, 0: the tutorial's default)."""
        from jaxrace.cmaes import default_popsize
        return self.config.optimizer.popsize or default_popsize(self.spec.size)

    def cost_fn(self) -> Callable:
        """Batched cost ``f(thetas (lambda, 4n), sdf, cmap, params) -> (lambda,)``
        (one function object per layout, so every run reuses one compiled CMA-ES block)."""
        return _population_cost(self.spec, self.n_samples, self.combined)

    def objective_args(self, cmap: ConstraintMap | None = None) -> tuple:
        """The array arguments of ``cost_fn`` on ``cmap`` (default: the nominal map)."""
        cmap = self.cmap if cmap is None else cmap
        return (self.sdf, jax.tree_util.tree_map(lambda a: jnp.asarray(a, self.dtype), cmap),
                self.params)


#: Config keys that no jitted function reads from the static config: budgets and names
#: (used on the host) and the loop's gains (carried as arrays in ``loop.LoopGains``).
TRACE_FREE_KEYS = {
    "optimizer": ("generations", "seed", "polish_steps", "block", "nlp_refine", "nlp_rounds",
                  "nlp_per_span"),
    "adapt": ("laps", "scenario", "explore", "e_th", "w_plus", "w_minus", "R", "Q", "M_min",
              "M_max", "e_max", "relative_progress", "failure_backoff", "crash_variance"),
}


def trace_config(config: Config) -> Config:
    """``config`` with the ``TRACE_FREE_KEYS`` at their defaults (the jit cache key)."""
    default = Config()
    changes = {}
    for section, keys in TRACE_FREE_KEYS.items():
        base = getattr(default, section)
        changes[section] = dataclasses.replace(getattr(config, section),
                                               **{k: getattr(base, k) for k in keys})
    return dataclasses.replace(config, **changes)


def objective_dtype(config: Config):
    """float64 when requested (``optimizer.dtype``) and JAX has x64 enabled, else float32.

    The CLI enables x64 for a run that asks for float64, so that the config it records
    is the one that ran; library callers enable it themselves."""
    if config.optimizer.dtype == "float64":
        if not jax.config.jax_enable_x64:
            raise ValueError("optimizer.dtype = 'float64' needs JAX's x64 mode: call "
                             "jax.config.update('jax_enable_x64', True) before building the "
                             "problem (the CLI does this for you)")
        return jnp.float64
    return jnp.float32


def wide_dtype():
    """The widest float JAX makes now (the CMA-ES state and the polish use it)."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


@functools.lru_cache(maxsize=32)
def _population_cost(spec: nurbs.NurbsSpec, n_samples: int, combined: bool) -> Callable:
    terms = make_objective(spec, n_samples, combined=combined)

    def cost(thetas, sdf: Grid, cmap, params):
        return terms(thetas, sdf.values, sdf.origin, sdf.resolution, cmap, params).cost

    cost.program_key = ("population_cost", spec, int(n_samples), bool(combined))
    return cost


# ----------------------------------------------------------------------------- evaluation

def map_limits(cmap: ConstraintMap, xy):
    """(a_par_max, a_perp_max) (S,) [m/s^2] from the map at points xy (S, 2), in xy's dtype."""
    return limits_at(jax.tree_util.tree_map(lambda a: jnp.asarray(a, xy.dtype), cmap), xy)


def terms(problem: RacelineProblem, theta, cmap: ConstraintMap | None = None,
          n_samples: int | None = None) -> dict:
    """Objective terms (``T``, ``phi_dist``, ``phi_curv``, ``cost``) of one theta as floats,
    in the wide dtype, at ``n_samples`` (default: the problem's)."""
    cmap = problem.cmap if cmap is None else cmap
    wide = wide_dtype()
    cast = lambda a: jnp.asarray(a, wide)  # noqa: E731
    t = _terms_jit(cast(theta), problem.spec, n_samples or problem.n_samples,
                   cast(problem.sdf.values), cast(problem.sdf.origin), cast(problem.sdf.resolution),
                   jax.tree_util.tree_map(cast, cmap), jax.tree_util.tree_map(cast, problem.params),
                   combined=problem.combined)
    return {k: float(v) for k, v in t._asdict().items()}


_terms_jit = cached_jit(objective_terms, static_argnums=(1, 2), static_argnames=("method", "combined"))


def first_curve(problem: RacelineProblem, path, cmap: ConstraintMap | None = None) -> np.ndarray:
    """Parameters (4n,) of a NURBS fitted to a closed path (N, 2) at time-optimal u = t/T.

    The path gets its time-optimal speed profile (forward-backward, the problem's limits,
    scaled by ``cmap`` if given) and the NURBS is fitted at ``u_i = t_i / T``: its
    parametric speed then already follows that profile, so the time scaling starts
    near the path's best lap time (a chord-length fit drives at constant speed and
    CMA-ES would spend thousands of generations learning to brake).
    """
    closed, _ = sp.resample_closed(np.asarray(path, dtype=float), 0.1)
    scale = 1.0
    if cmap is not None:
        scale = bilinear_np(cmap.M, cmap.origin, float(cmap.resolution), closed.xy)
    prof = sp.speed_profile(closed.ds, closed.kappa, speed_limits(problem.config), scale)
    u = prof.t / prof.lap_time
    B = nurbs.basis_matrix(problem.spec, u)
    P, *_ = np.linalg.lstsq(B, closed.xy, rcond=None)
    n = problem.spec.n_control
    return np.concatenate([P.reshape(-1), np.zeros(n), np.zeros(n)])
