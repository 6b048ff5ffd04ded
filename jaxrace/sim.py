"""Closed-loop lap simulator: MPC at the controller rate, grip-limited plant with RK4, vmapped laps.

One lap: the controller runs every ``substeps * dt`` seconds (default 5 x 0.01
s = 20 Hz) and its input is held (zero-order hold) over that many RK4 steps of
the plant (``jaxrace.vehicle.plant_step``, friction looked up at every stage).
At controller rate the simulator records only what the feedback needs: the
state and input, the tracking error ``e_hat`` (the paper's minimum distance
from the car to the reference path, here exactly to the closed polyline
through ``ref.xy``) and the closest reference sample ``i_min``.

* Closest point: exact point-to-segment distance to the segments of a window
  of ``max(window, K // 16)`` samples either side of the previous closest
  segment (a global search over all K segments at the start, or always if
  ``window = 0``). The window keeps the error local when another part of the
  track passes near; it must cover what the foot point can move in one
  controller step (a sixteenth of the lap is far more).
* Lap: the fractional closest-point index is unwrapped into a progress P
  (in samples); the lap is complete when P reaches K, i.e. when the car crosses
  the normal of the reference at ``xy[0]`` (the start line) after a whole lap.
  The lap time is interpolated linearly in P between the two controller samples.
* Crash: the kinematic plant's centre of gravity (rear axle + lr along the heading)
  comes closer than half the car width to the corridor wall, ``sdf < width / 2``; the
  dynamic plants' footprint (length x width rectangle) touches a wall (``sdf`` positive
  inside; checked at every RK4 step). A spin (``plant.spun``) is flagged too.
* Plants (``SimSettings.plant``): "kinematic" (the MPC's own model with a friction
  circle, ``jaxrace.vehicle``; this function's default) or the dynamic single-track "st"
  (``[sim] plant``'s default) / "st_pacejka" (``jaxrace.plant``), which start a lap in
  steady cornering (``plant.steady_cornering``). The controller sees the plant's
  kinematic state (``plant.observe``) plus seeded Gaussian noise (``SimSettings.noise``), and its input reaches the plant
  ``delay`` controller steps late; the tracking error is measured at the true rear axle.
  With a delay the MPC plans from the seen state predicted over the inputs still in the
  delay line (``SimSettings.compensate``, on by default).
* The run ends at the first of the two; later samples are not valid and the
  car is frozen there (so nothing runs off the maps).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrace import plant as dyn
from jaxrace.config import SimConfig as _S
from jaxrace.grid import Grid, bilinear
from jaxrace.mpc import MPCConfig, MPCWeights, init_state, model_step, mpc_step
from jaxrace.plant import PlantParams
from jaxrace.reference import Reference
from jaxrace.vehicle import VehicleParams, dst_state, plant_step

PLANTS = ("kinematic",) + dyn.MODELS


class SimSettings(NamedTuple):
    """Static simulator settings (hashable: a jit static argument).

    Attributes:
      dt: plant RK4 step [s]; substeps: plant steps per controller step.
      n_steps: controller steps simulated (the lap budget is n_steps * substeps * dt s).
      window: closest-point search half-width in samples, at least K // 16 (0: all K
        segments every step).
      mpc: the MPC's static settings.
      plant: "kinematic", "st" or "st_pacejka" (module docstring).
      delay: length of the input delay line in controller steps (the delay itself is
        ``PlantParams.delay_steps``, clipped to it; 0: no delay).
      noise: add ``PlantParams``' observation noise to what the controller sees.
      compensate: with a delay, the MPC plans from the seen state predicted (its own KS
        model) over the inputs still in the delay line, for the time they end: what a car's
        controller does about a known actuation delay. Without it one 50 ms step of delay
        makes the kinematic MPC lose the ST car within 2 s (hairpin at 40 % of the grip:
        4 of 4 laps crash, 0 of 4 with it or without delay).
      clock: the time at which the MPC reads the reference (``reference_time``): "time"
        (the lap's clock, the paper's ``q_ref(t)``) or "progress" (the reference's time at
        the car's closest point).
    """

    dt: float = _S.dt
    substeps: int = _S.substeps
    n_steps: int = 480
    window: int = 32
    mpc: MPCConfig = MPCConfig()
    plant: str = "kinematic"
    delay: int = 0
    noise: bool = False
    compensate: bool = _S.delay_compensation
    clock: str = _S.reference_clock


class LapResult(NamedTuple):
    """One simulated lap at controller rate (J = n_steps samples; batch dims in front when vmapped).

    Attributes:
      t: (J,) sample times [s].
      states: (J, 5) states [x, y, theta, delta, v] at the samples.
      inputs: (J, 2) inputs [a, delta_dot] commanded from the samples on.
      e_hat: (J,) distance [m] from the car (rear axle) to the reference polyline.
      i_min: (J,) int32 closest reference sample.
      valid: (J,) bool, sample taken before the lap ended (finish or crash).
      lap_completed: () bool; lap_time: () [s] (inf if not completed).
      crashed: () bool; crash_index: () int32 last valid sample before the crash (-1: none).
      spun: () bool, the plant's yaw rate or slip angle passed the spin bounds.
    """

    t: jnp.ndarray
    states: jnp.ndarray
    inputs: jnp.ndarray
    e_hat: jnp.ndarray
    i_min: jnp.ndarray
    valid: jnp.ndarray
    lap_completed: jnp.ndarray
    lap_time: jnp.ndarray
    crashed: jnp.ndarray
    crash_index: jnp.ndarray
    spun: jnp.ndarray


def start_state(ref: Reference, vehicle: VehicleParams = VehicleParams()):
    """State (5,) on the reference at t = 0: position, heading, steering atan(L kappa), speed."""
    return jnp.stack([ref.xy[0, 0], ref.xy[0, 1], ref.heading[0],
                      jnp.arctan(vehicle.wheelbase * ref.curvature[0]), ref.speed[0]])


def segment_distances(p, a, b):
    """Distances from p (2,) to the segments a -> b (M, 2) each, and the segment parameters (M,) in [0, 1]."""
    ab = b - a
    lam = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-18), 0.0, 1.0)
    d = p - (a + lam[:, None] * ab)
    return jnp.sqrt(jnp.sum(d * d, -1)), lam


def closest_point(xy_ref, p, i_prev, window: int):
    """Closest point of the closed polyline xy_ref (K, 2) to p (2,).

    Searches the segments ``i_prev - window .. i_prev + window`` (all K if
    ``window`` is 0 or covers the lap). Returns (e_hat [m], i_min (closest
    sample, int32), s (fractional index of the foot point in [0, K)), seg (int32)).
    """
    k = xy_ref.shape[0]
    if window <= 0 or 2 * window + 1 >= k:
        idx = jnp.arange(k)
    else:
        idx = jnp.mod(i_prev + jnp.arange(-window, window + 1), k)
    a = xy_ref[idx]
    b = xy_ref[jnp.mod(idx + 1, k)]
    d, lam = segment_distances(p, a, b)
    j = jnp.argmin(d)
    seg = idx[j].astype(jnp.int32)
    i_min = jnp.where(lam[j] < 0.5, seg, jnp.mod(seg + 1, k)).astype(jnp.int32)
    return d[j], i_min, seg + lam[j], seg


def _wrap_k(ds, k):
    return jnp.mod(ds + 0.5 * k, k) - 0.5 * k


class _Lap(NamedTuple):
    """Bookkeeping of a lap carried through the scan (all scalars but x)."""

    x: jnp.ndarray
    seg: jnp.ndarray
    s: jnp.ndarray
    progress: jnp.ndarray
    ended: jnp.ndarray
    lap_completed: jnp.ndarray
    lap_time: jnp.ndarray
    crashed: jnp.ndarray
    crash_index: jnp.ndarray
    spun: jnp.ndarray


def _lap_init(ref: Reference, x0, pos0=None) -> _Lap:
    k = ref.xy.shape[0]
    _, _, s0, seg0 = closest_point(ref.xy, x0[:2] if pos0 is None else pos0, 0, 0)
    return _Lap(x=x0, seg=seg0, s=s0, progress=_wrap_k(s0, k), ended=jnp.array(False),
                lap_completed=jnp.array(False), lap_time=jnp.array(jnp.inf, ref.xy.dtype),
                crashed=jnp.array(False), crash_index=jnp.array(-1, jnp.int32),
                spun=jnp.array(False))


def _observed(x, config: SimSettings, pp):
    """The plant state as the kinematic state (5,) [x_rear, y_rear, theta, delta, v]."""
    return x if config.plant == "kinematic" else dyn.observe(x, pp)


def _measure(lap: _Lap, n, ref: Reference, config: SimSettings, pp=None):
    """Tracking error and lap progress at sample n: (lap, (e_hat, i_min, valid)).

    The lap ends at sample n if the progress reached K since sample n-1 (the
    lap time is interpolated there); sample n is then no longer valid.
    """
    k = ref.xy.shape[0]
    dt_c = config.dt * config.substeps
    window = max(config.window, k // 16) if config.window > 0 else 0
    e_hat, i_min, s, seg = closest_point(ref.xy, _observed(lap.x, config, pp)[:2], lap.seg, window)
    progress = lap.progress + _wrap_k(s - lap.s, k)
    finished = (~lap.ended) & (progress >= k) & (n > 0)
    frac = (k - lap.progress) / jnp.maximum(progress - lap.progress, 1e-9)
    lap_time = jnp.where(finished, (n - 1 + frac) * dt_c, lap.lap_time)
    ended = lap.ended | finished
    lap = lap._replace(seg=seg, s=s, progress=progress, ended=ended,
                       lap_completed=lap.lap_completed | finished, lap_time=lap_time)
    return lap, (e_hat, i_min, ~ended)


def reference_time(lap: _Lap, n, ref: Reference, config: SimSettings):
    """The time [s] at which the MPC reads the reference at controller sample n: the lap's
    clock ``n dt_c`` ("time") or, with ``config.clock = "progress"``, the reference's time at
    the car's closest point, ``P T / K`` (P: the lap's progress in samples, which are
    uniform in time). Why: on the clock a car that fell behind its plan is chased after it
    (the position cost pulls it forward), so a car that slid on a patch of low grip
    accelerates hardest where the grip is lowest."""
    if config.clock == "time":
        return n * (config.dt * config.substeps)
    return lap.progress * (ref.T / ref.xy.shape[0])


def _advance(lap: _Lap, n, u, friction: Grid, sdf: Grid, vehicle: VehicleParams, config: SimSettings,
             pp=None):
    """Hold u over ``substeps`` RK4 steps of the plant; flag a crash (and a spin); freeze
    the car once the lap ended."""
    dtype = lap.x.dtype
    kinematic = config.plant == "kinematic"

    def clearance(x):  # < 0: the car touches a wall
        if kinematic:
            cog = x[:2] + vehicle.lr * jnp.stack([jnp.cos(x[2]), jnp.sin(x[2])])
            return bilinear(sdf.values, sdf.origin, sdf.resolution, cog) - 0.5 * vehicle.width
        return dyn.footprint_clearance(x, sdf, pp)

    def sub(carry, _):
        xs, cmin, spin = carry
        if kinematic:
            xs = plant_step(xs, u, friction, vehicle, config.dt)
        else:
            xs = dyn.plant_step(xs, u, friction, pp, config.dt, config.plant)
            spin = spin | dyn.spun(xs, pp)
        return (xs, jnp.minimum(cmin, clearance(xs)), spin), None

    (x_new, cmin, spin), _ = jax.lax.scan(sub, (lap.x, jnp.array(jnp.inf, dtype), jnp.array(False)),
                                          None, length=config.substeps)
    crash = (~lap.ended) & (cmin < 0.0)
    spin = (~lap.ended) & spin
    return lap._replace(x=jnp.where(lap.ended, lap.x, x_new), ended=lap.ended | crash,
                        crashed=lap.crashed | crash, spun=lap.spun | spin,
                        crash_index=jnp.where(crash, jnp.asarray(n, jnp.int32), lap.crash_index))


def _result(lap: _Lap, xs, us, e, imin, valid, config: SimSettings) -> LapResult:
    t = jnp.arange(config.n_steps, dtype=xs.dtype) * (config.dt * config.substeps)
    return LapResult(t=t, states=xs, inputs=us, e_hat=e, i_min=imin, valid=valid,
                     lap_completed=lap.lap_completed, lap_time=lap.lap_time, crashed=lap.crashed,
                     crash_index=lap.crash_index, spun=lap.spun)


def simulate(ref: Reference, friction: Grid, sdf: Grid, x0, vehicle: VehicleParams = VehicleParams(),
             weights: MPCWeights = MPCWeights(), config: SimSettings = SimSettings(),
             plant_params: PlantParams = PlantParams(), key=None) -> LapResult:
    """Drive one lap of ``ref`` from x0 with the MPC on the grip-limited plant.

    Args:
      ref: the reference (K samples); friction: Grid of mu over the world;
      sdf: Grid of the corridor's signed distance [m] (positive inside), e.g.
        ``Grid(track.sdf, track.sdf_origin, track.sdf_resolution)``;
      x0: (5,) start state at t = 0, near the reference's start (the MPC tracks
        ``q_ref(t)`` from t = 0 and the lap is counted from the start line);
        ``start_state(ref)`` for a flying start.
      vehicle, weights: arrays/floats (no recompilation when they change); config: static;
      plant_params: the dynamic plants' parameters (also the delay and the noise stds);
      key: PRNG key of the observation noise (``config.noise``; default PRNGKey(0)).
    Returns:
      LapResult. Jittable with ``config`` static; vmap over (ref, friction, x0).

    The loop stops at the end of the lap (a ``lax.while_loop``; vmapped, when the last
    lap of the batch ends), so a generous ``n_steps`` costs nothing. The samples after
    the end hold the frozen final state, the last input and ``valid = False``.
    """
    _check_settings(config)
    dt_c = config.dt * config.substeps
    dtype = ref.xy.dtype
    x0 = jnp.asarray(x0, dtype)
    pp = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), plant_params)
    key = jax.random.PRNGKey(0) if key is None else key
    J = config.n_steps
    bufs = (jnp.zeros((J, 5), dtype), jnp.zeros((J, 2), dtype), jnp.zeros((J,), dtype),
            jnp.zeros((J,), jnp.int32), jnp.zeros((J,), bool))
    lap0 = _lap_init(ref, _plant_start(x0, ref, friction, config, pp), x0[:2])
    mpc0 = init_state(_mpc_state(x0, lap0.x, vehicle, config), ref, 0.0, vehicle, config.mpc)
    line0 = dyn.delay_init(mpc0.u_prev, pp.delay_steps, length=config.delay)
    carry = (jnp.asarray(0, jnp.int32), lap0, mpc0, line0, jnp.zeros(2, dtype), bufs)

    def running(carry):
        n, lap = carry[0], carry[1]
        return (n < J) & ~lap.ended

    def step(carry):
        n, lap, mpc, line, _, (xs, us, es, ims, vs) = carry
        lap, (e_hat, i_min, valid) = _measure(lap, n, ref, config, pp)
        x = _observed(lap.x, config, pp)
        seen = _mpc_state(dyn.noisy_observation(x, jax.random.fold_in(key, n), pp) if config.noise else x,
                          lap.x, vehicle, config)
        t_now = reference_time(lap, n, ref, config)
        if config.delay > 0 and config.compensate:
            x_mpc, t_mpc = _predict_over_delay(seen, line, vehicle, dt_c, config.mpc), t_now + line.steps * dt_c
        else:
            x_mpc, t_mpc = seen, t_now
        u, mpc_new, _ = mpc_step(mpc, x_mpc, ref, t_mpc, weights, vehicle, config.mpc, dt_c)
        mpc = jax.tree.map(lambda new, old: jnp.where(lap.ended, old, new), mpc_new, mpc)
        if config.delay > 0:
            u_plant, line = dyn.delay_push(line, u)
        else:
            u_plant = u
        lap = _advance(lap, n, u_plant, friction, sdf, vehicle, config, pp)
        bufs = (xs.at[n].set(x), us.at[n].set(u), es.at[n].set(e_hat), ims.at[n].set(i_min),
                vs.at[n].set(valid))
        return n + 1, lap, mpc, line, u, bufs

    n_end, lap, _, _, u_last, bufs = jax.lax.while_loop(running, step, carry)
    return _frozen_tail(lap, n_end, u_last, bufs, ref, config, pp)


def _check_settings(config: SimSettings) -> None:
    """ValueError for settings ``simulate`` cannot run (the library's guard; a config file
    gets the same as a ConfigError from ``jaxrace.config``)."""
    if config.plant not in PLANTS:
        raise ValueError(f"simulate: plant must be one of {PLANTS}, got {config.plant!r}")
    if config.mpc.model == "dst" and config.plant == "kinematic":
        raise ValueError("simulate: the 'dst' MPC needs a dynamic plant (yaw rate, slip); use 'ks'")


def _plant_start(x0, ref: Reference, friction: Grid, config: SimSettings, pp):
    """The plant's state at t = 0 from the kinematic x0 (5,): x0 itself for the kinematic
    plant; a dynamic car on a flying start already corners in steady state (its tyre slip
    at ``ref``'s first curvature and the friction there, ``plant.steady_cornering``)."""
    if config.plant == "kinematic":
        return x0
    x7 = dyn.from_kinematic(x0, pp).astype(x0.dtype)
    mu0 = dyn.friction_at(friction, x7[:2]).astype(x0.dtype)
    return dyn.steady_cornering(x7, ref.curvature[0], mu0, pp, config.plant)


def _mpc_state(seen, x_plant, vehicle: VehicleParams, config: SimSettings):
    """What the MPC plans from: the seen kinematic state (5,), or for its "dst" model that
    state with the dynamic plant's yaw rate and body slip (an IMU's yaw rate and a slip
    estimate), (7,)."""
    return seen if config.mpc.model == "ks" else dst_state(seen, x_plant[5], x_plant[6])


def _predict_over_delay(x, line, vehicle: VehicleParams, period, mpc_config: MPCConfig = MPCConfig()):
    """The seen state x (5,) ((7,) for the "dst" MPC) carried forward by the MPC's model over
    the pending inputs of the delay line (``plant.delay_pending``), one controller period each."""
    inputs, pending = dyn.delay_pending(line)

    def step(xs, inp):
        u, live = inp
        nxt = model_step(xs, u, jnp.zeros(2, xs.dtype), vehicle, period, mpc_config.model,
                         mpc_config.substeps)
        return jnp.where(live, nxt, xs), None

    return jax.lax.scan(step, x, (inputs.astype(x.dtype), pending))[0]


def _frozen_tail(lap: _Lap, n_end, u_last, bufs, ref: Reference, config: SimSettings, pp) -> LapResult:
    """After the end the car is frozen: fill the samples from ``n_end`` on with what they
    would have recorded (final state, last input, its error and closest sample)."""
    xs, us, es, ims, vs = bufs
    J = config.n_steps
    x_end = _observed(lap.x, config, pp)
    e_end, i_end, _, _ = closest_point(ref.xy, x_end[:2], lap.seg,
                                       max(config.window, ref.xy.shape[0] // 16)
                                       if config.window > 0 else 0)
    after = jnp.arange(J) >= n_end
    xs = jnp.where(after[:, None], x_end, xs)
    us = jnp.where(after[:, None], u_last, us)
    es = jnp.where(after, e_end, es)
    ims = jnp.where(after, i_end, ims)
    return _result(lap, xs, us, es, ims, vs, config)


_measure_jit = jax.jit(_measure, static_argnames="config")
_advance_jit = jax.jit(_advance, static_argnames="config")


def simulate_host(policy, ref: Reference, friction: Grid, sdf: Grid, x0,
                  vehicle: VehicleParams = VehicleParams(), config: SimSettings = SimSettings(),
                  stop_early: bool = True) -> LapResult:
    """The lap of ``simulate`` with any Python controller (e.g. ``mpc_casadi.CasadiMPC``).

    ``policy(x, ref, t, u_prev) -> u`` gets numpy arrays and returns (2,). The
    plant, tracking error and lap rules are the jitted pieces of ``simulate``.
    With ``stop_early`` the loop stops at the end of the lap (the remaining
    samples are invalid, states frozen). Returns a LapResult of numpy arrays.
    """
    import numpy as np

    if config.plant != "kinematic" or config.delay or config.noise:
        raise ValueError("simulate_host: drives the kinematic plant without delay or noise only")
    measure, advance = _measure_jit, _advance_jit
    dtype = ref.xy.dtype
    lap = _lap_init(ref, jnp.asarray(x0, dtype))
    ref_np = Reference(*[np.asarray(a) for a in ref])
    xs, us, es, ims, vs = [], [], [], [], []
    u_prev = np.zeros(2)
    for n in range(config.n_steps):
        lap, (e_hat, i_min, valid) = measure(lap, n, ref, config=config)
        x = np.asarray(lap.x)
        if bool(lap.ended) and stop_early:
            u = u_prev
        else:
            u = np.asarray(policy(x, ref_np, float(reference_time(lap, n, ref, config)), u_prev),
                           float)
        xs.append(x)
        us.append(u)
        es.append(float(e_hat))
        ims.append(int(i_min))
        vs.append(bool(valid))
        lap = advance(lap, n, jnp.asarray(u, dtype), friction, sdf, vehicle, config=config)
        u_prev = u
    out = _result(lap, jnp.asarray(np.array(xs), dtype), jnp.asarray(np.array(us), dtype),
                  jnp.asarray(es, dtype), jnp.asarray(ims, jnp.int32), jnp.asarray(vs), config)
    return LapResult(*[np.asarray(a) for a in out])


simulate_jit = jax.jit(simulate, static_argnames="config")


def _batched(ref, friction, sdf, x0, vehicle=VehicleParams(), weights=MPCWeights(),
             config=SimSettings(), plant_params=PlantParams(), key=None):
    keys = jax.random.split(jax.random.PRNGKey(0) if key is None else key, x0.shape[0])
    return jax.vmap(simulate, (0, 0, None, 0, None, None, None, None, 0))(
        ref, friction, sdf, x0, vehicle, weights, config, plant_params, keys)


simulate_batch = jax.jit(_batched, static_argnames="config")
simulate_batch.__doc__ = """Laps in parallel: ``simulate`` vmapped over (ref, friction, x0) with a leading batch axis
(same shapes in the batch; the corridor sdf is shared). Returns a LapResult with a batch axis."""
