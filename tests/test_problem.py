"""One problem object: every parameter tuple derived from the config, each default written once."""
import math

import numpy as np

from jaxrace import problem as P
from jaxrace.config import Config, load
from jaxrace.feedback import FeedbackParams
from jaxrace.mpc import MPCConfig, MPCWeights
from jaxrace.objective import ObjectiveParams
from jaxrace.track import Track
from jaxrace.vehicle import VehicleParams


def test_derived_parameters_equal_the_config_defaults():
    c = Config()
    assert P.feedback_params(c) == FeedbackParams()
    # [sim] drives the ST car with the dynamic single-track MPC; the library's MPCConfig() is KS
    assert P.mpc_config(c) == MPCConfig(model="dst")
    assert P.mpc_weights(c) == MPCWeights()
    car = P.vehicle_params(c)
    # the default plant is the ST car, whose tyres the MPC's model knows at mu = 1, loaded by
    # the planned acceleration at its centre-of-gravity height (sim.mpc_load_transfer)
    ref = VehicleParams(slip_front=1.0 / c.sim.C_Sf, slip_rear=1.0 / c.sim.C_Sr, load_height=c.sim.h)
    for k in ref._fields:
        assert math.isclose(getattr(car, k), getattr(ref, k), rel_tol=1e-12), k
    assert math.isclose(car.wheelbase, c.vehicle.wheelbase, rel_tol=1e-12)
    obj = P.objective_params(c)
    ref = ObjectiveParams.create()
    for k in ref._fields:
        assert math.isclose(float(getattr(obj, k)), float(getattr(ref, k)), rel_tol=1e-12), k
    lim = P.speed_limits(c)
    assert (lim.v_max, lim.a_par_max, lim.a_perp_max, lim.friction) == (10.0, 5.0, 7.0, "box")
    assert P.speed_limits(P.loop_config(c)).friction == "ellipse"


def test_sim_keys_reach_the_car():
    c = load(None, {"vehicle": {"wheelbase": 0.4}, "sim": {"lr": 0.2, "a_max": 7.0, "v_switch": 7.3}})
    car = P.vehicle_params(c)
    assert car.wheelbase == 0.4 and car.lr == 0.2 and car.a_max == 7.0 and car.v_switch == 7.3
    assert P.sim_settings(c, 300).n_steps == 300


def test_the_mpc_knows_the_dynamic_plants_tyres_but_not_the_grip():
    # sim.mpc_slip_mu: the MPC's KS model gets the steady slip 1 / (mu C_S) of the ST tyres
    st = P.vehicle_params(load(None, {"sim": {"plant": "st", "mpc_slip_mu": 0.8}}))
    assert math.isclose(st.slip_front, 1.0 / (0.8 * 4.718), rel_tol=1e-12)
    assert math.isclose(st.slip_rear, 1.0 / (0.8 * 5.4562), rel_tol=1e-12)
    for sim in ({"plant": "kinematic", "mpc_slip_mu": 0.8, "mpc_model": "ks"},
                {"plant": "st", "mpc_slip_mu": 0.0, "mpc_model": "ks"}):
        car = P.vehicle_params(load(None, {"sim": sim}))
        assert car.slip_front == 0.0 and car.slip_rear == 0.0, sim


def test_problem_is_a_pytree_with_a_static_layout():
    import jax

    track = Track.builtin("oval")
    prob = P.RacelineProblem.create(load(None, {"optimizer": {"n_control": 16}}), track)
    leaves, treedef = jax.tree_util.tree_flatten(prob)
    again = jax.tree_util.tree_unflatten(treedef, leaves)
    assert again.spec == prob.spec and again.track is track
    # seeds, budgets and loop gains do not change the static key: one compile for a sweep
    other = P.RacelineProblem.create(load(None, {"optimizer": {"n_control": 16, "seed": 3},
                                                 "adapt": {"e_th": 0.2, "laps": 3}}), track)
    assert jax.tree_util.tree_structure(other) == treedef
    theta = np.asarray(P.first_curve(prob, track.xy))
    assert theta.shape == (prob.spec.size,)
    assert 0 < P.terms(prob, theta)["T"] < 60
