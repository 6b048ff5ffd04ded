"""The closed loop as data: one pure lap step, batched, and the host loop around it."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import loop, optimize
from jaxrace.config import ConfigError, load
from jaxrace.problem import RacelineProblem, loop_config
from jaxrace.track import Track
from jaxrace.vehicle import uniform_friction

SMALL = {"optimizer": {"n_control": 16, "n_samples": 300, "generations": 10, "block": 5,
                       "polish_steps": 800},
         # the paper's loop (lap 1 at the static pace); the sighting lap has its own test
         "adapt": {"generations_per_lap": 5, "polish_steps": 200, "failure_backoff": 0.5,
                   "sighting_pace": 1.0}}


def friction(track, mu):
    extent = np.array(track.sdf.shape) * track.sdf_resolution
    return uniform_friction(mu, track.sdf_origin, extent, 0.5)


@pytest.fixture(scope="module")
def setup():
    """The small problem on the oval after its static phase (shared by the tests below)."""
    track = Track.builtin("oval")
    config = loop_config(load(None, SMALL))
    problem = RacelineProblem.create(config, track)
    static = optimize.optimize(problem)
    state = loop.init_state(problem, static.theta, static.cma_state, generations=static.generations)
    return track, config, problem.with_lap_budget(static.lap_time), state


def test_low_grip_lowers_the_map_where_the_car_slid(setup):
    """Grip of 0.5 g (4.9 m/s^2) under a plan at 7 m/s^2 lateral: the first lap slides
    (large e_hat or a crash) and the map falls below 1 on the path driven before it."""
    track, config, problem, state = setup
    new, lap = loop.run(problem, state, friction(track, 0.5), 1)
    first = lap[0]
    assert first.crashed or first.max_e_hat >= config.adapt.e_th
    assert first.failed
    # the failure halved the gain of all later progressive steps (failure_backoff)
    assert float(new.progress_scale) == config.adapt.failure_backoff == 0.5
    assert first.map_min < 1.0
    # the last metre driven before the lap ended lies in cells that were lowered
    cmap = loop.state_map(problem, new)
    from jaxrace.constraint_map import scale_at
    assert float(np.min(scale_at(cmap, jnp.asarray(first.path[-20:])))) < 1.0
    M = np.asarray(new.M)
    assert M.min() >= config.adapt.M_min and M.max() <= config.adapt.M_max


def test_high_grip_raises_the_map(setup):
    """Grip of 1.05 g: the static line tracks tight, the map rises and the plan gets faster
    without a crash (lap 2, started at 0.8 of the fitted circle, tracks at about ``e_th``)."""
    track, config, problem, state = setup
    new, laps = loop.run(problem, state, friction(track, 1.05), 2)
    assert not any(r.crashed for r in laps)
    assert laps[0].max_e_hat < config.adapt.e_th and not laps[0].failed
    assert laps[1].max_e_hat < 1.5 * config.adapt.e_th
    assert laps[0].map_max > 1.0
    assert laps[1].planned_lap_time < 0.95 * laps[0].planned_lap_time
    # every failed lap (an error beyond e_th) multiplied the progressive gain by the backoff
    failures = sum(bool(r.failed) for r in laps)
    assert float(new.progress_scale) == config.adapt.failure_backoff ** failures
    assert int(new.lap) == 2
    assert int(new.generations) == int(state.generations) + 2 * config.adapt.generations_per_lap


def test_batched_step_equals_single_steps(setup):
    """``jax.vmap(step)`` over three friction fields gives the records of three single steps."""
    track, config, problem, state = setup
    mus = (0.6, 0.9, 1.1)
    fields = [friction(track, mu) for mu in mus]
    batch_fr = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *fields)
    batch_state = jax.tree_util.tree_map(lambda a: jnp.stack([a] * 3), state)
    b_state, b_rec = loop.batch_step(problem, batch_state, batch_fr)
    for i, fr in enumerate(fields):
        s_state, s_rec = loop.step_jit(problem, state, fr)
        for name in ("planned_lap_time", "executed_lap_time", "max_e_hat", "map_min", "map_max"):
            a, b = float(getattr(b_rec, name)[i]), float(getattr(s_rec, name))
            assert a == pytest.approx(b, rel=1e-5, abs=1e-9), (mus[i], name, a, b)
        assert bool(b_rec.crashed[i]) == bool(s_rec.crashed)
        np.testing.assert_allclose(b_state.M[i], s_state.M, rtol=1e-5, atol=1e-7)
        # the raceline parameters to 1 cm: the warm CMA-ES ranks and the polish amplify the
        # last-bit differences of the vmapped and the single program, which depend on the CPU
        # (an AMD EPYC without AVX-512 gave 3.5e-3 on one control point; earlier CI hosts stayed
        # within 1e-5); the lap times and the map above do not move beyond 1e-5
        np.testing.assert_allclose(b_state.theta[i], s_state.theta, rtol=0, atol=1e-2)
    # the three grips are told apart: different maps after one lap
    assert not np.allclose(b_state.M[0], b_state.M[2])


def test_host_step_is_the_step_through_the_static_phase_programs(setup):
    """``loop.run``'s ``host_step`` (drive and learn, then the replan through the static
    phase's CMA-ES block and polish) gives ``step``'s lap, and compiles no replan of its own:
    the CMA-ES block and the polish of the static phase serve it."""
    from jaxrace import cmaes
    track, config, problem, state = setup
    assert config.adapt.generations_per_lap == config.optimizer.block   # the shared block
    optimize.polish(problem.without_lap_budget(), state.theta, steps=10)  # the static's polish
    blocks, polishes = cmaes._block_fn.cache_info().currsize, optimize._polish_jit._cache_size()
    fr = friction(track, 1.05)
    h_state, h_rec = loop.host_step(problem, state, fr)
    assert cmaes._block_fn.cache_info().currsize == blocks
    assert optimize._polish_jit._cache_size() == polishes
    s_state, s_rec = loop.step_jit(problem, state, fr)
    for name in ("planned_lap_time", "executed_lap_time", "max_e_hat", "map_min", "map_max"):
        a, b = float(getattr(h_rec, name)), float(getattr(s_rec, name))
        assert a == pytest.approx(b, rel=1e-7, abs=1e-12), (name, a, b)
    assert int(h_rec.generations) == int(s_rec.generations) == int(h_state.generations)
    np.testing.assert_allclose(h_state.M, s_state.M, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(h_rec.history, s_rec.history, rtol=1e-7)
    # the raceline to 1 cm, as in the batched test above (the same arithmetic, fused otherwise)
    np.testing.assert_allclose(h_state.theta, s_state.theta, rtol=0, atol=1e-2)
    assert not np.allclose(h_state.theta, state.theta)     # it did replan
    assert int(h_state.cma.generation) == int(s_state.cma.generation) == config.adapt.generations_per_lap


def test_checkpoint_round_trip(setup):
    """A loop state and its laps survive the flat-array checkpoint exactly."""
    track, config, problem, state = setup
    new, laps = loop.run(problem, state, friction(track, 1.05), 1)
    arrays = loop.state_arrays(new, laps)
    back, laps_back = loop.state_from_arrays(state, arrays)
    for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert laps_back[0].executed_lap_time == laps[0].executed_lap_time
    np.testing.assert_array_equal(laps_back[0].path, laps[0].path)
    wrong = dict(arrays, state_000=np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        loop.state_from_arrays(state, wrong)
    # checkpoints from before LoopState.warnings (its last two leaves), and from before
    # .started and .failure_nodes too, load with the template's values for what they lack
    n = len(jax.tree_util.tree_leaves(state))
    for missing in (2, 4):
        older = {k: v for k, v in arrays.items()
                 if k not in {f"state_{n - i:03d}" for i in range(1, missing + 1)}}
        loaded = loop.state_from_arrays(state, older)[0]
        assert np.isinf(np.asarray(loaded.warnings.M)).all()
        np.testing.assert_array_equal(np.asarray(loaded.M), np.asarray(new.M))
        if missing == 4:
            assert not bool(loaded.started) and not np.asarray(loaded.failure_nodes).any()
        else:
            assert bool(loaded.started) == bool(new.started)
    with pytest.raises(ValueError, match="state_000"):
        loop.state_from_arrays(state, {k: v for k, v in arrays.items() if k != "state_000"})


@pytest.mark.parametrize("start_on", ["first", "clean"])
def test_start_lap_is_the_first_lap_or_the_first_clean_lap(setup, start_on):
    """``adapt.start_on``: "first" starts the map on lap 1 if it did not crash, never later;
    "clean" on the first lap that did not crash, once."""
    from jaxrace.loop.lap_step import start_lap
    track, config, problem, state = setup
    p = dataclasses.replace(problem, config=dataclasses.replace(
        config, adapt=dataclasses.replace(config.adapt, start_on=start_on)))
    yes, no = jnp.asarray(True), jnp.asarray(False)
    fresh = state._replace(started=no)
    assert bool(start_lap(p, fresh, 1, no))
    assert not bool(start_lap(p, fresh, 1, yes))
    assert bool(start_lap(p, fresh._replace(lap=jnp.asarray(2)), 3, no)) == (start_on == "clean")
    assert not bool(start_lap(p, state._replace(started=yes, lap=jnp.asarray(2)), 3, no))


def test_wheelbase_changes_the_simulated_car(setup):
    """``vehicle.wheelbase`` reaches the simulated car: the same raceline driven with two
    wheelbases gives two different paths."""
    track, config, problem, state = setup
    fr = friction(track, 1.0)
    paths, steering = [], []
    for wb in (0.3302, 0.40):
        # the kinematic plant: steering = atan(L kappa) (the ST car adds its understeer K a_y)
        cfg = dataclasses.replace(config, vehicle=dataclasses.replace(config.vehicle, wheelbase=wb),
                                  sim=dataclasses.replace(config.sim, plant="kinematic", mpc_model="ks"))
        p = dataclasses.replace(problem, config=cfg)
        ref = loop.reference_of(p, state.theta, p.cmap)
        lap = jax.jit(loop.drive)(p, ref, fr)
        paths.append(np.asarray(lap.states[:, :2]))
        steering.append(np.asarray(lap.states[:, 3]))
    # the MPC knows the car, so the path moves little; the steering it needs moves a lot
    assert np.max(np.abs(paths[0] - paths[1])) > 1e-6
    turn = np.abs(steering[0]) > 0.5 * np.abs(steering[0]).max()
    ratio = np.tan(steering[1][turn]) / np.tan(steering[0][turn])
    assert np.median(ratio) == pytest.approx(0.40 / 0.3302, rel=0.05)


def test_loop_config_sets_the_limit_model():
    """adapt.limits (default ellipse) decides the closed loop's limits, adapt.steer_reserve
    its steering reserve (the car's own limit, kappa_steer, stays), adapt.a_par its nominal
    longitudinal limit (0: the vehicle's)."""
    cfg = load(None, SMALL)
    assert cfg.vehicle.limits == "box" and cfg.adapt.limits == "ellipse"
    assert loop_config(cfg).vehicle.combined
    assert loop_config(cfg).vehicle.a_par == cfg.vehicle.a_par == 5.0   # adapt.a_par 0
    longer = load(None, {"adapt": {"a_par": 5.5}})
    assert (longer.vehicle.a_par, loop_config(longer).vehicle.a_par) == (5.0, 5.5)
    with pytest.raises(ConfigError, match=r"\[adapt\] a_par must be a finite acceleration"):
        load(None, {"adapt": {"a_par": -1.0}})
    reserved = load(None, {"adapt": {"steer_reserve": 0.03}})
    assert reserved.vehicle.steer_reserve == 0.0
    planned = loop_config(reserved).vehicle
    assert planned.steer_reserve == 0.03
    assert planned.kappa_max < reserved.vehicle.kappa_max == planned.kappa_steer
    keep = load(None, {"adapt": {"limits": "vehicle", "steer_reserve": 0.0},
                       "optimizer": {"nlp_refine": 0}})
    assert loop_config(keep) is keep
    # the IPOPT polish's refinement would change the loop's NURBS dimension: turned off
    assert loop_config(load(None, {"adapt": {"limits": "vehicle"}})).optimizer.nlp_refine == 0


def stadium_lap(K=480, half=4.0, R=2.5, v=4.0, a_straight=2.0, a_turn=0.01):
    """A stadium reference (straights along x at y = +-R, semicircles of radius R), samples
    uniform in arc length, with a_par = +a_straight on each straight's first half and
    -a_straight on its second, -a_turn before each turn's apex and +a_turn after it:
    sign changes mid-straight and at the apexes only. Returns (Reference, s) where s (K,)
    says which part each sample is on: 0 straight accelerating, 1 braking, 2 turn before
    the apex, 3 after it."""
    from jaxrace.reference import Reference
    L_s, L_c = 2 * half, np.pi * R
    total = 2 * (L_s + L_c)
    s = np.arange(K) * total / K
    xy, heading, curv, a_par, part = (np.zeros((K, 2)), np.zeros(K), np.zeros(K), np.zeros(K),
                                      np.zeros(K, int))
    for k, sk in enumerate(s):
        lap_half, x = divmod(sk, L_s + L_c)
        sign = 1.0 if lap_half == 0 else -1.0          # first straight at y = -R heading +x
        if x < L_s:
            xy[k] = (sign * (-half + x), -sign * R)
            heading[k] = 0.0 if sign > 0 else np.pi
            a_par[k], part[k] = (a_straight, 0) if x < half else (-a_straight, 1)
        else:
            phi = (x - L_s) / R                         # angle turned in this semicircle
            centre = np.array([sign * half, 0.0])
            xy[k] = centre + R * np.array([sign * np.sin(phi), -sign * np.cos(phi)])
            heading[k] = phi + (0.0 if sign > 0 else np.pi)
            curv[k] = 1.0 / R
            a_par[k], part[k] = (-a_turn, 2) if phi < np.pi / 2 else (a_turn, 3)
    ref = Reference(jnp.asarray(xy), jnp.asarray(heading), jnp.full(K, v), jnp.asarray(curv),
                    jnp.asarray(a_par), jnp.asarray(total / v))
    return ref, part


def synthetic_lap(ref, fail_at=None, e_ok=0.02, e_fail=0.3):
    """A LapResult driven exactly on the reference samples (i_min = k) with tracking error
    e_ok everywhere and e_fail at sample ``fail_at``."""
    from jaxrace.sim import LapResult
    K = ref.xy.shape[0]
    e = np.full(K, e_ok)
    if fail_at is not None:
        e[fail_at] = e_fail
    states = jnp.concatenate([ref.xy, ref.heading[:, None], jnp.zeros((K, 1)), ref.speed[:, None]], 1)
    return LapResult(t=jnp.arange(K) * 0.05, states=states, inputs=jnp.zeros((K, 2)),
                     e_hat=jnp.asarray(e), i_min=jnp.arange(K, dtype=jnp.int32),
                     valid=jnp.ones(K, bool), lap_completed=jnp.asarray(True),
                     lap_time=ref.T, crashed=jnp.asarray(False), crash_index=jnp.asarray(-1),
                     spun=jnp.asarray(False))


def test_crash_variance_acts_on_a_crashed_lap_only(setup):
    """``adapt.crash_variance``: on a confident map (V = 0.01), a lap that crashed lowers the
    failure's cells with the prior variance raised to it (a larger step than without it), and
    a lap whose failure is a warning (no crash) learns exactly what it learns without it."""
    from jaxrace.constraint_map import scale_at
    track, config, problem, state = setup
    cmap = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), problem.cmap)
    cmap = cmap._replace(V=jnp.full(cmap.V.shape, 0.01))
    ref, part = stadium_lap()
    k = int(np.flatnonzero(part == 1)[-5])                # late in a braking zone
    warned = synthetic_lap(ref, k)
    crashed = warned._replace(crashed=jnp.asarray(True), crash_index=jnp.asarray(k),
                              valid=jnp.arange(ref.xy.shape[0]) <= k)
    fb0 = loop.loop_gains(config).feedback._replace(V_crash=0.0)
    fb1 = fb0._replace(V_crash=0.1)
    M = lambda learned: np.asarray(learned.cmap.M)   # noqa: E731
    same = [M(loop.learn(problem, cmap, ref, warned, f)) for f in (fb0, fb1)]
    np.testing.assert_array_equal(same[0], same[1])
    off, on = (loop.learn(problem, cmap, ref, crashed, f) for f in (fb0, fb1))
    M0 = np.asarray(cmap.M)
    d_off, d_on = M(off) - M0, M(on) - M0
    neg = d_off < 0                                      # the cells a conservative error reached
    assert neg.sum() > 0 and float(scale_at(off.cmap, ref.xy[k])) < 1.0
    R = float(fb0.R)
    # the same conservative error e < 0 in both: the steps are K e with K = V / (V + R)
    np.testing.assert_allclose(d_on[neg], d_off[neg] * (0.1 / (0.1 + R)) / (0.01 / (0.01 + R)),
                               rtol=1e-9)
    np.testing.assert_array_equal(d_on[~neg], d_off[~neg])


@pytest.mark.parametrize("limits", ["ellipse", "box"])
def test_split_blame_changes_only_the_channel_whose_limit_was_active(setup, limits):
    """Split map (``limit_map = "split"``): a failure in a turn past its apex (blame region:
    apex -> failure, all cornering) changes only the lateral channel; a failure in a
    straight braking zone (region: mid-straight -> failure) only the longitudinal one.
    Compared with the same lap without the failure, the other channel is bit-identical
    (M and V), and the failing channel drops at the failure."""
    from jaxrace.constraint_map import lateral_scale_at, scale_at, split_map
    track, config, problem, state = setup
    cfg = dataclasses.replace(config, vehicle=dataclasses.replace(config.vehicle, limits=limits))
    p = dataclasses.replace(problem, config=cfg)
    cmap = split_map(jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), p.cmap))
    ref, part = stadium_lap()
    fb = loop.loop_gains(cfg).feedback
    clean = loop.learn(p, cmap, ref, synthetic_lap(ref), fb)
    assert not bool(clean.failed)
    for fail_part, changed, kept in ((3, "M_perp", "M"), (1, "M", "M_perp")):
        idx = np.flatnonzero(part == fail_part)
        k = int(idx[len(idx) * 3 // 4])
        failed = loop.learn(p, cmap, ref, synthetic_lap(ref, k), fb)
        assert bool(failed.failed)
        np.testing.assert_array_equal(np.asarray(getattr(failed.cmap, kept)),
                                      np.asarray(getattr(clean.cmap, kept)))
        V_kept = "V" if kept == "M" else "V_perp"
        np.testing.assert_array_equal(np.asarray(getattr(failed.cmap, V_kept)),
                                      np.asarray(getattr(clean.cmap, V_kept)))
        lookup = lateral_scale_at if changed == "M_perp" else scale_at
        at = ref.xy[k]
        assert float(lookup(failed.cmap, at)) < float(lookup(clean.cmap, at)) - 0.05
        assert float(lookup(failed.cmap, at)) < 1.0


def test_split_loop_state_steps_and_checkpoints(setup):
    """``limit_map = "split"``: the loop state carries M_perp and V_perp, a lap updates both
    channels, and the checkpoint round-trips them."""
    track, config, problem, state = setup
    cfg = dataclasses.replace(config, adapt=dataclasses.replace(config.adapt, limit_map="split"))
    p = dataclasses.replace(problem, config=cfg)
    s0 = loop.init_state(p, state.theta, state.cma, generations=int(state.generations))
    assert s0.M_perp is not None and s0.M_perp.shape == s0.M.shape
    new, laps = loop.run(p, s0, friction(track, 1.05), 1)
    assert not laps[0].crashed
    assert not np.array_equal(np.asarray(new.M), np.asarray(new.M_perp))   # two channels learned
    assert float(jnp.max(new.M_perp)) > 1.0 and float(jnp.max(new.M)) > 1.0
    back, _ = loop.state_from_arrays(s0, loop.state_arrays(new, laps))
    np.testing.assert_array_equal(np.asarray(back.M_perp), np.asarray(new.M_perp))
    np.testing.assert_array_equal(np.asarray(back.V_perp), np.asarray(new.V_perp))


@pytest.mark.parametrize("mu", [0.8, 1.05])
def test_the_loop_fits_the_mpc_tyres_to_the_lap_it_drove(setup, mu):
    """``adapt.identify_slip`` (default): lap 1 is driven with the MPC's tyres at
    ``sim.mpc_slip_mu`` (1.0); the next lap's model has the plant's friction to 6 %, from the
    observed poses alone (0.770 at 0.8: the oval's short turns never settle the yaw; lower
    grip crashes this small problem's plan within 1.6 s, too few samples for a fit)."""
    track, config, problem, state = setup
    assert config.adapt.identify_slip and config.sim.plant == "st"
    new, laps = loop.run(problem, state, friction(track, mu), 1)
    assert laps[0].mpc_slip_mu == pytest.approx(config.sim.mpc_slip_mu)
    assert float(new.mpc_slip_mu) == pytest.approx(mu, rel=0.06)
    # adapt.friction_start (default 0.8): after this clean first lap no unlowered cell grants
    # less than that share of the fitted circle where it is above the prior (mu 1.1), no
    # corridor cell more than it where it is below (mu 0.8), and none more than the circle
    assert not laps[0].crashed and config.adapt.friction_start == 0.8
    cmap = loop.state_map(problem, new)
    A, B = float(cmap.a_par_nominal), float(cmap.a_perp_nominal)
    corridor = np.asarray(problem.geometry.node_in_corridor)
    if config.adapt.limit_map == "split":    # each channel on its own semi-axis (the default)
        # the longitudinal channel at adapt.par_share of the circle
        channels = [(np.asarray(new.M), A / config.adapt.par_share), (np.asarray(new.M_perp), B)]
    else:
        channels = [(np.asarray(new.M), max(A, B) if problem.combined else np.hypot(A, B))]
    for M, reach in channels:
        circle = float(new.mpc_slip_mu) * 9.81 / reach
        if 0.8 * circle >= 1.0:
            kept = (M >= 1.0) & corridor
            assert kept.sum() > 100
            assert M[kept].min() >= 0.8 * circle * (1 - 1e-9)
        else:
            assert M[corridor].max() <= 0.8 * circle * (1 + 1e-9)
            assert np.isclose(M[corridor], 0.8 * circle, rtol=1e-9).sum() > 100
        assert M.max() <= circle * (1 + 1e-9)


@pytest.mark.parametrize("limits,split", [("ellipse", False), ("box", False), ("ellipse", True)])
def test_friction_cap_puts_every_cell_inside_the_identified_friction_circle(setup, limits, split):
    """``adapt.friction_cap``: after a fitted lap every cell's limit set (ellipse or box,
    sampled on its boundary) lies inside the circle mu g, cells already inside keep their
    M; without a fit nothing changes."""
    from jaxrace.constraint_map import split_map
    track, config, problem, state = setup
    cfg = dataclasses.replace(config, vehicle=dataclasses.replace(config.vehicle, limits=limits),
                              adapt=dataclasses.replace(config.adapt, friction_cap=True))
    p = dataclasses.replace(problem, config=cfg)
    cmap = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), p.cmap)
    cmap = split_map(cmap) if split else cmap
    rng = np.random.default_rng(0)
    M = jnp.asarray(rng.uniform(0.3, 2.0, cmap.M.shape))
    cmap = cmap._replace(M=M, M_perp=jnp.asarray(rng.uniform(0.3, 2.0, cmap.M.shape)) if split else None)
    mu = jnp.asarray(0.6)
    capped = loop.cap_to_friction(p, cmap, mu, jnp.asarray(True))
    A, B = float(cmap.a_par_nominal), float(cmap.a_perp_nominal)
    m_par = np.asarray(capped.M)
    m_perp = np.asarray(capped.M_perp) if split else m_par
    if limits == "box":
        reach = np.hypot(m_par * A, m_perp * B)                      # the box's corner
    else:
        phi = np.linspace(0, np.pi / 2, 721)[:, None, None]
        reach = np.max(np.hypot(m_par * A * np.cos(phi), m_perp * B * np.sin(phi)), axis=0)
    assert reach.max() <= 0.6 * 9.81 * (1 + 1e-12)
    assert reach.max() >= 0.6 * 9.81 * (1 - 1e-9)                     # the cap is the circle
    inside = np.asarray(M) * (np.hypot(A, B) if limits == "box" else max(A, B)) < 0.6 * 9.81
    if not split:
        np.testing.assert_array_equal(m_par[inside], np.asarray(M)[inside])
    same = loop.cap_to_friction(p, cmap, mu, jnp.asarray(False))
    np.testing.assert_array_equal(np.asarray(same.M), np.asarray(cmap.M))
    # adapt.cap_share scales the circle: every capped factor by exactly that share
    shared = dataclasses.replace(p, config=dataclasses.replace(
        cfg, adapt=dataclasses.replace(cfg.adapt, cap_share=0.9)))
    low = np.asarray(loop.cap_to_friction(shared, cmap, mu * 0.9, jnp.asarray(True)).M)
    np.testing.assert_allclose(np.asarray(loop.cap_to_friction(shared, cmap, mu, jnp.asarray(True)).M),
                               np.asarray(loop.cap_to_friction(p, cmap, mu * 0.9, jnp.asarray(True)).M),
                               rtol=1e-12)
    assert low.max() < m_par.max()
    if split:
        # adapt.par_share caps the longitudinal channel alone at that share of the circle
        braked = dataclasses.replace(p, config=dataclasses.replace(
            cfg, adapt=dataclasses.replace(cfg.adapt, par_share=0.8)))
        capped_08 = loop.cap_to_friction(braked, cmap, mu, jnp.asarray(True))
        np.testing.assert_allclose(np.asarray(capped_08.M),
                                   np.minimum(np.asarray(cmap.M), 0.8 * 0.6 * 9.81 / A), rtol=1e-12)
        np.testing.assert_array_equal(np.asarray(capped_08.M_perp), m_perp)


@pytest.mark.parametrize("limits,split", [("ellipse", False), ("box", False), ("ellipse", True)])
def test_friction_start_starts_the_corridor_at_a_share_of_the_circle(setup, limits, split):
    """``adapt.friction_start``: after the first fitted lap every corridor cell at or above
    the prior (M >= 1) grants ``friction_start`` of the circle mu g at its largest reach (the
    ellipse's larger semi-axis, the box's corner, each channel by its own semi-axis), cells
    the blame lowered (M < 1) or already beyond keep M; where that share of the circle is
    below the prior (mu 0.5) every corridor cell above it is lowered to it; on a later lap,
    without a fit, or with the option off nothing changes."""
    from jaxrace.constraint_map import split_map
    track, config, problem, state = setup
    cfg = dataclasses.replace(config, vehicle=dataclasses.replace(config.vehicle, limits=limits),
                              adapt=dataclasses.replace(config.adapt, friction_start=0.9))
    p = dataclasses.replace(problem, config=cfg)
    cmap = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), p.cmap)
    cmap = split_map(cmap) if split else cmap
    rng = np.random.default_rng(1)
    M = rng.uniform(0.5, 1.8, cmap.M.shape)
    cmap = cmap._replace(M=jnp.asarray(M), M_perp=jnp.asarray(M[::-1].copy()) if split else None)
    mu, yes = jnp.asarray(1.1), jnp.asarray(True)
    started = loop.start_at_friction(p, cmap, mu, yes, yes)
    A, B = float(cmap.a_par_nominal), float(cmap.a_perp_nominal)
    if split:   # the longitudinal channel at adapt.par_share of the circle (default 0.85)
        channels = [(M, np.asarray(started.M), A / cfg.adapt.par_share),
                    (M[::-1], np.asarray(started.M_perp), B)]
    else:
        channels = [(M, np.asarray(started.M), np.hypot(A, B) if limits == "box" else max(A, B))]
    corridor = np.asarray(p.geometry.node_in_corridor)
    assert 0 < corridor.sum() < corridor.size
    for before, after, reach in channels:
        start = 0.9 * 1.1 * 9.81 / reach
        raised = (before >= 1.0) & (before < start) & corridor     # off the corridor: untouched
        assert raised.sum() > 10 and (~raised).sum() > 10
        np.testing.assert_allclose(after[raised] * reach, 0.9 * 1.1 * 9.81, rtol=1e-12)
        np.testing.assert_array_equal(after[~raised], before[~raised])
    low = loop.start_at_friction(p, cmap, jnp.asarray(0.5), yes, yes)
    low_channels = [np.asarray(low.M)] + ([np.asarray(low.M_perp)] if split else [])
    for (before, _, reach), after in zip(channels, low_channels):
        start = 0.9 * 0.5 * 9.81 / reach
        assert start < 1.0
        lowered = corridor & (before > start)
        assert lowered.sum() > 10 and (corridor & (before < 1.0) & lowered).sum() > 0
        np.testing.assert_allclose(after[lowered], start, rtol=1e-12)
        np.testing.assert_array_equal(after[~lowered], before[~lowered])
    no = jnp.asarray(False)
    for args in ((mu, yes, no), (mu, no, yes)):
        np.testing.assert_array_equal(np.asarray(loop.start_at_friction(p, cmap, *args).M), M)
    off = dataclasses.replace(p, config=dataclasses.replace(
        cfg, adapt=dataclasses.replace(cfg.adapt, friction_start=0.0)))
    np.testing.assert_array_equal(np.asarray(loop.start_at_friction(off, cmap, mu, yes, yes).M), M)
    if split:
        # adapt.par_share: the longitudinal channel starts at that share of the start alone
        braked = dataclasses.replace(p, config=dataclasses.replace(
            cfg, adapt=dataclasses.replace(cfg.adapt, par_share=0.8)))
        started_08 = loop.start_at_friction(braked, cmap, mu, yes, yes)
        start = 0.8 * 0.9 * 1.1 * 9.81 / A
        expect = np.where((M >= 1.0) & corridor, np.maximum(M, start), M)
        np.testing.assert_allclose(np.asarray(started_08.M), expect, rtol=1e-12)
        np.testing.assert_array_equal(np.asarray(started_08.M_perp), np.asarray(started.M_perp))


@pytest.mark.parametrize("patch_radius", [0.0, 1.2])
def test_local_friction_caps_the_nodes_near_a_patch_only(setup, patch_radius):
    """``adapt.local_friction``: samples whose rolling tyre reading is below that fraction of
    the lap's mu lower the nodes within ``patch_radius`` (0: ``radius``) of their CoG to their
    own circle; a node farther than that from every such sample keeps the global cap; above
    the fraction (or with the option off) the readings change nothing. Checked node by node
    against the distances computed here."""
    from jaxrace.tyre_identification import LOCAL_WINDOW, TyreReadings
    track, config, problem, state = setup
    cfg = dataclasses.replace(config, adapt=dataclasses.replace(
        config.adapt, friction_cap=True, local_friction=0.7, patch_radius=patch_radius))
    p = dataclasses.replace(problem, config=cfg)
    cmap = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), p.cmap)
    cmap = cmap._replace(M=jnp.full(cmap.M.shape, 1.5))
    J = 40
    xy = np.asarray(track.xy)[::max(len(track.xy) // J, 1)][:J]
    inv = np.full(J, 1 / 1.1)
    inv[10:20] = 1 / 0.3                                   # a patch of mu 0.3 under 10 samples
    readings = TyreReadings(jnp.asarray(inv), jnp.ones(J, bool), jnp.asarray(xy))
    mu = jnp.asarray(1.1)
    capped = np.asarray(loop.cap_to_friction(p, cmap, mu, jnp.asarray(True), readings).M)
    reach = max(float(cmap.a_par_nominal), float(cmap.a_perp_nominal))   # the ellipse
    nx, ny = cmap.M.shape
    nodes = np.asarray(cmap.origin) + float(cmap.resolution) * np.stack(
        np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1)
    h = LOCAL_WINDOW // 2
    low = np.arange(J)                                    # windows with a majority in the patch
    low = low[[np.median(inv[max(j - h, 0):j + h + 1]) == 1 / 0.3 for j in low]]
    assert list(low) == list(range(10, 20))
    d = np.min(np.linalg.norm(nodes[:, :, None, :] - xy[low][None, None], axis=-1), axis=-1)
    radius = patch_radius or cfg.adapt.radius
    near = d <= radius - 1e-9
    far = d > radius + 1e-9
    np.testing.assert_allclose(capped[near], 0.3 * 9.81 / reach)
    np.testing.assert_allclose(capped[far], min(1.5, 1.1 * 9.81 / reach))
    assert near.sum() > (100 if patch_radius else 10)
    off = dataclasses.replace(p, config=dataclasses.replace(
        cfg, adapt=dataclasses.replace(cfg.adapt, local_friction=0.0)))
    np.testing.assert_allclose(np.asarray(loop.cap_to_friction(off, cmap, mu, jnp.asarray(True), readings).M),
                               min(1.5, 1.1 * 9.81 / reach))
    mild = TyreReadings(jnp.asarray(np.where(inv > 1, 1 / 0.9, inv)), readings.use, readings.cg)
    np.testing.assert_allclose(np.asarray(loop.cap_to_friction(p, cmap, mu, jnp.asarray(True), mild).M),
                               min(1.5, 1.1 * 9.81 / reach))
    # a lap without a fit caps nothing
    np.testing.assert_array_equal(
        np.asarray(loop.cap_to_friction(p, cmap, mu, jnp.asarray(False), readings).M), 1.5)


def test_read_floor_raises_the_nodes_near_readings_but_not_those_near_a_crash(setup):
    """``adapt.read_floor``: on a lap that read a patch, a node within ``radius`` of usable
    readings is raised to that share of the lowest circle read near it (the lap's fit mu where
    a reading is higher); M above the floor, nodes no reading reaches and the ``spared`` nodes
    keep their value; without a fit, without a patch, or off, nothing changes. Node by node
    against distances computed here."""
    from jaxrace.tyre_identification import LOCAL_WINDOW, TyreReadings
    track, config, problem, state = setup
    cfg = dataclasses.replace(config, adapt=dataclasses.replace(config.adapt, read_floor=0.8))
    p = dataclasses.replace(problem, config=cfg)
    cmap = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), p.cmap)
    rng = np.random.default_rng(3)
    M0 = rng.uniform(0.1, 1.6, cmap.M.shape)
    cmap = cmap._replace(M=jnp.asarray(M0))
    J = 40
    xy = np.asarray(track.xy)[::max(len(track.xy) // J, 1)][:J]
    inv = np.full(J, 1 / 1.2)                              # reads above the fit: the fit counts
    inv[10:20] = 1 / 0.3
    use = np.ones(J, bool)
    use[30:] = False                                      # no reading on the last samples
    readings = TyreReadings(jnp.asarray(inv), jnp.asarray(use), jnp.asarray(xy))
    mu, yes = jnp.asarray(1.1), jnp.asarray(True)
    floored = np.asarray(loop.floor_to_readings(p, cmap, mu, yes, readings).M)
    reach = max(float(cmap.a_par_nominal), float(cmap.a_perp_nominal))
    nx, ny = cmap.M.shape
    nodes = np.asarray(cmap.origin) + float(cmap.resolution) * np.stack(
        np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1)
    h = LOCAL_WINDOW // 2
    known = [j for j in range(J) if use[j] and sum(use[max(j - h, 0):j + h + 1]) > h]
    read = np.array([min(1 / np.median(inv[max(j - h, 0):j + h + 1][use[max(j - h, 0):j + h + 1]]), 1.1)
                     for j in known])
    r = cfg.adapt.radius
    d = np.linalg.norm(nodes[:, :, None, :] - xy[known][None, None], axis=-1)       # (NX, NY, k)
    reached, clear = d <= r - 1e-9, np.all(d > r + 1e-9, axis=-1)
    sure = np.any(reached, axis=-1) & np.all(reached | (d > r + 1e-9), axis=-1)
    circle = np.min(np.where(reached, read[None, None], np.inf), axis=-1)
    expect = np.maximum(M0, 0.8 * circle * 9.81 / reach)
    np.testing.assert_allclose(floored[sure], expect[sure], rtol=1e-12)
    np.testing.assert_array_equal(floored[clear], M0[clear])
    raised = floored[sure] > M0[sure]
    assert raised.sum() > 10 and (~raised).sum() > 10
    assert np.isclose(floored[sure], 0.8 * 0.3 * 9.81 / reach).sum() > 2      # the patch's floor
    assert np.isclose(floored[sure], 0.8 * 1.1 * 9.81 / reach).sum() > 2      # the fit's floor
    spared = jnp.asarray(rng.uniform(size=cmap.M.shape) < 0.5)
    kept = np.asarray(loop.floor_to_readings(p, cmap, mu, yes, readings, spared).M)
    np.testing.assert_array_equal(kept[np.asarray(spared)], M0[np.asarray(spared)])
    np.testing.assert_array_equal(kept[~np.asarray(spared)], floored[~np.asarray(spared)])
    np.testing.assert_array_equal(
        np.asarray(loop.floor_to_readings(p, cmap, mu, jnp.asarray(False), readings).M), M0)
    # readings without a patch (all above local_friction of the fit): no floor at all
    uniform = TyreReadings(jnp.asarray(np.full(J, 1 / 1.05)), jnp.asarray(use), jnp.asarray(xy))
    np.testing.assert_array_equal(
        np.asarray(loop.floor_to_readings(p, cmap, mu, yes, uniform).M), M0)
    off = dataclasses.replace(p, config=dataclasses.replace(
        cfg, adapt=dataclasses.replace(cfg.adapt, read_floor=0.0)))
    np.testing.assert_array_equal(np.asarray(loop.floor_to_readings(off, cmap, mu, yes, readings).M), M0)


def test_failure_nodes_are_the_nodes_near_the_car_where_it_failed(setup):
    """``loop.failure_nodes``: the nodes within ``radius`` of the CoG of the failing samples and
    of the last ``floor_spare`` seconds up to the crash; none without either."""
    from jaxrace.sim import LapResult
    track, config, problem, state = setup
    cmap = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), problem.cmap)
    J = 60
    xy = np.asarray(track.xy)[::max(len(track.xy) // J, 1)][:J]
    psi = np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))
    states = np.column_stack([xy, psi, np.zeros(J), np.full(J, 5.0)])
    def lap(crashed, index):
        return LapResult(t=jnp.zeros(J), states=jnp.asarray(states), inputs=jnp.zeros((J, 2)),
                         e_hat=jnp.zeros(J), i_min=jnp.zeros(J, jnp.int32), valid=jnp.ones(J, bool),
                         lap_completed=jnp.asarray(not crashed), lap_time=jnp.asarray(1.0),
                         crashed=jnp.asarray(crashed), crash_index=jnp.asarray(index, jnp.int32),
                         spun=jnp.asarray(False))
    none = jnp.zeros(J, bool)
    lr = problem.config.sim.lr
    cg = xy + lr * np.column_stack([np.cos(psi), np.sin(psi)])
    near = np.asarray(loop.failure_nodes(problem, cmap, lap(True, 40), none, jnp.asarray(cg), seconds=0.5))
    period = config.sim.dt * config.sim.substeps
    window = int(round(0.5 / period))
    picked = cg[40 - window + 1:41]
    nx, ny = cmap.M.shape
    nodes = np.asarray(cmap.origin) + float(cmap.resolution) * np.stack(
        np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1)
    d = np.min(np.linalg.norm(nodes[:, :, None, :] - picked[None, None], axis=-1), axis=-1)
    r = config.adapt.radius
    assert near[d <= r - 1e-9].all() and not near[d > r + 1e-9].any() and near.sum() > 5
    assert not np.asarray(loop.failure_nodes(problem, cmap, lap(False, -1), none, jnp.asarray(cg))).any()
    failing = np.zeros(J, bool)
    failing[[5, 20]] = True
    at = np.asarray(loop.failure_nodes(problem, cmap, lap(False, -1), jnp.asarray(failing), jnp.asarray(cg)))
    d = np.min(np.linalg.norm(nodes[:, :, None, :] - cg[failing][None, None], axis=-1), axis=-1)
    assert at[d <= r - 1e-9].all() and not at[d > r + 1e-9].any() and at.sum() > 2


def test_executed_clearance_on_a_ring_is_the_footprint_distance_to_the_circles():
    """``loop.executed_clearance`` (the footprint against the track's sdf) of poses in a ring
    of walls at radii 2.2 and 3.8 m equals the analytic distance of the footprint's points
    to the two circles (to the sdf grid's interpolation error)."""
    from jaxrace import sim
    from jaxrace.loop.held_warnings import executed_clearance
    from jaxrace.plant import footprint_points

    th = np.arange(240) / 240 * 2 * np.pi
    track = Track.from_arrays(np.c_[3.0 * np.cos(th), 3.0 * np.sin(th)], np.full(240, 0.8),
                              np.full(240, 0.8), name="ring")
    config = loop_config(load(None, SMALL))
    problem = RacelineProblem.create(config, track)
    rng = np.random.default_rng(3)
    phi, r, yaw = rng.uniform(0, 2 * np.pi, 40), rng.uniform(2.6, 3.4, 40), rng.uniform(-0.3, 0.3, 40)
    heading = phi + np.pi / 2 + yaw
    states = np.c_[r * np.cos(phi), r * np.sin(phi), heading, np.zeros(40), np.full(40, 3.0)]
    zeros = jnp.zeros(40)
    lap = sim.LapResult(t=zeros, states=jnp.asarray(states), inputs=jnp.zeros((40, 2)), e_hat=zeros,
                        i_min=jnp.zeros(40, jnp.int32), valid=jnp.ones(40, bool),
                        lap_completed=jnp.asarray(True), lap_time=jnp.asarray(1.0),
                        crashed=jnp.asarray(False), crash_index=jnp.asarray(-1), spun=jnp.asarray(False))
    got = np.asarray(executed_clearance(problem, lap, jnp.float64))
    pp = loop.lap_step.plant_params(config)
    want = []
    for (x, y, h) in states[:, :3]:
        cog = np.array([x, y]) + config.sim.lr * np.array([np.cos(h), np.sin(h)])
        pts = np.asarray(footprint_points(jnp.array([cog[0], cog[1], 0, 0, h, 0, 0]), pp))
        rad = np.linalg.norm(pts, axis=1)
        want.append(min(np.min(rad - 2.2), np.min(3.8 - rad)))
    np.testing.assert_allclose(got, want, atol=0.01)
    assert np.ptp(want) > 0.3                   # the poses span near-wall and open space


def test_sighting_lap_drives_the_same_path_slower_and_keeps_the_map(setup):
    """``adapt.sighting_pace`` p: lap 1 is planned at T / sqrt(p) (the time scaling is one
    factor in time, so every acceleration is p times the static line's); at 0.5 g, where the
    static pace slides, the sighting lap at p = 0.4 does not crash, and the map after it is the
    friction start from its tyre readings alone: with the start (and the caps) off it is the
    prior."""
    track, config, problem, state = setup
    static_T = float(loop.reference_of(problem, state.theta, loop.state_map(problem, state)).T)
    pace = 0.4
    adapt = dataclasses.replace(config.adapt, sighting_pace=pace, friction_start=0.0,
                                friction_cap=False, read_floor=0.0, local_friction=0.0)
    paced = dataclasses.replace(problem, config=dataclasses.replace(config, adapt=adapt))
    new, laps = loop.run(paced, state, friction(track, 0.5), 1)
    first = laps[0]
    assert float(first.planned_lap_time) == pytest.approx(static_T / np.sqrt(pace), rel=1e-5)
    assert not first.crashed
    assert first.executed_lap_time == pytest.approx(first.planned_lap_time, rel=0.05)
    assert int(first.cells_updated) == 0
    assert first.sighting and not first.failed
    assert "sighting" in loop.lap_line(first)
    np.testing.assert_array_equal(np.asarray(new.M), np.asarray(state.M))
    np.testing.assert_array_equal(np.asarray(new.failure_nodes), np.asarray(state.failure_nodes))
    # lap 2 drives the plan at full pace again
    _, laps2 = loop.run(paced, new, friction(track, 0.5), 2)   # up to lap 2
    assert float(laps2[0].planned_lap_time) < 0.8 * float(first.planned_lap_time)
    assert not laps2[0].sighting
