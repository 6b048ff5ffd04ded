"""The friction read off observed poses by the single-track force balance, against the ST
plant (CommonRoad's equations, ``tests/test_plant.py``) driven in steady cornering, through
slaloms and across a patch of low grip."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import plant, tyre_identification
from jaxrace.vehicle import uniform_friction

P = plant.PlantParams()
PERIOD = 0.05          # controller rate 20 Hz
SUBSTEPS = 5           # plant at 100 Hz


def drive_open_loop(mu, v, delta_of_t, seconds=8.0, friction=None):
    """The ST plant (linear tyres) at constant speed with steering ``delta_of_t(t)``, observed at
    controller rate: (J, 5) states as the controller sees them (``plant.observe``) and the
    friction under the CoG at each (J,) (``friction``: a Grid, default uniform ``mu``)."""
    fr = uniform_friction(mu, (-200.0, -200.0), (400.0, 400.0), 50.0) if friction is None else friction
    x7 = jnp.array([0.0, 0.0, float(delta_of_t(0.0)), v, 0.0, 0.0, 0.0])
    x7 = plant.steady_cornering(x7, jnp.tan(x7[2]) / (P.lf + P.lr), mu, P, "st")
    step = jax.jit(lambda x, u: plant.plant_step(x, u, fr, P, PERIOD / SUBSTEPS, "st"))
    seen, under = [], []
    for j in range(int(seconds / PERIOD)):
        t = j * PERIOD
        seen.append(np.asarray(plant.observe(x7, P)))
        under.append(float(plant.friction_at(fr, x7[:2])))
        for i in range(SUBSTEPS):
            ts = t + i * PERIOD / SUBSTEPS
            rate = (float(delta_of_t(ts + PERIOD / SUBSTEPS)) - float(x7[2])) / (PERIOD / SUBSTEPS)
            x7 = step(x7, jnp.array([0.0, rate]))     # [a, delta_dot]: zero acceleration
    if friction is None:
        return jnp.asarray(np.array(seen))
    return jnp.asarray(np.array(seen)), np.array(under)


@pytest.mark.parametrize("mu", [0.4, 0.6, 1.1])
def test_steady_circle_gives_the_plants_friction(mu):
    """On a circle at 4 m/s with 0.08 rad of steering (a_y about 3.5 m/s^2) the fit returns
    the plant's mu to 0.5 % (0.39992, 0.59985, 1.0997; the steady-state law of the first
    version read 0.393 at 0.4)."""
    states = drive_open_loop(mu, 4.0, lambda t: 0.08)
    valid = jnp.ones(states.shape[0], bool)
    fit = tyre_identification.identify_mu(states, valid, PERIOD, P, 1.0)
    assert bool(fit.fitted) and int(fit.samples) > 100
    assert float(fit.mu) == pytest.approx(mu, rel=0.005)


@pytest.mark.parametrize("hz,tol", [(0.2, 0.02), (0.5, 0.02), (1.0, 0.04)])
def test_slaloms_give_the_friction_through_the_yaw_transients(hz, tol):
    """Slaloms at 5 m/s on mu 0.8: 0.799 at 0.2 Hz, 0.794 at 0.5 Hz, 0.778 at 1 Hz (the
    steady-state law read 0.88 at 0.5 Hz: its slip lags the yaw dynamics); every rolling
    window of ``local_mu`` within 6 %."""
    mu = 0.8
    states = drive_open_loop(mu, 5.0, lambda t: 0.1 * np.sin(2 * np.pi * hz * t), seconds=20.0)
    valid = jnp.ones(states.shape[0], bool)
    fit = tyre_identification.identify_mu(states, valid, PERIOD, P, 1.0)
    assert bool(fit.fitted) and float(fit.mu) == pytest.approx(mu, rel=tol)
    local, known = tyre_identification.local_mu(
        tyre_identification.rear_tyre_readings(states, valid, PERIOD, P))
    local = np.asarray(local)[np.asarray(known)]
    assert local.size > 250 and np.all(np.abs(local / mu - 1) < 0.06)


def test_local_friction_finds_a_patch_and_the_lap_median_ignores_it():
    """Fixed steering at 4 m/s on mu 1.1 where x > 4 m has mu 0.3 (31 % of 13 s; the car
    drifts wide there): where the CoG has been on one grip for 0.4 s the rolling reading is
    within 8 % of it; the lap's median stays on the majority's grip."""
    fr = uniform_friction(1.1, (-10.0, -10.0), (20.0, 20.0), 0.1)
    x_nodes = np.asarray(fr.origin)[0] + np.arange(fr.values.shape[0]) * float(fr.resolution)
    fr = fr._replace(values=jnp.where(jnp.asarray(x_nodes)[:, None] > 4.0, 0.3, fr.values))
    states, under = drive_open_loop(1.1, 4.0, lambda t: 0.08, seconds=13.0, friction=fr)
    valid = jnp.ones(states.shape[0], bool)
    reading = tyre_identification.rear_tyre_readings(states, valid, PERIOD, P)
    local, known = (np.asarray(a) for a in tyre_identification.local_mu(reading))
    settled = np.array([np.allclose(under[max(j - 8, 0):j + 3], under[j]) for j in range(len(under))])
    for grip in (0.3, 1.1):
        at = known & settled & np.isclose(under, grip)
        assert at.sum() > 20 and np.all(np.abs(local[at] / grip - 1) < 0.08), grip
    fit = tyre_identification.identify_mu(states, valid, PERIOD, P, 1.0)
    assert float(fit.mu) == pytest.approx(1.1, rel=0.05)


def test_a_straight_or_a_short_lap_keeps_the_previous_friction():
    """Too few samples with lateral acceleration (a straight; 15 valid samples): no fit."""
    straight = drive_open_loop(0.6, 4.0, lambda t: 0.0, seconds=3.0)
    fit = tyre_identification.identify_mu(straight, jnp.ones(straight.shape[0], bool), PERIOD,
                                          P, 0.9)
    assert not bool(fit.fitted) and float(fit.mu) == 0.9
    circle = drive_open_loop(0.6, 4.0, lambda t: 0.12, seconds=3.0)
    short = jnp.arange(circle.shape[0]) < 15
    fit = tyre_identification.identify_mu(circle, short, PERIOD, P, 0.9)
    assert not bool(fit.fitted) and float(fit.mu) == 0.9 and int(fit.samples) < 15


@pytest.mark.parametrize("v", [1.2, 1.4])
def test_a_hairpin_at_sighting_speed_is_read(v):
    """A 0.22 patch's hairpin as a sighting lap drives it (0.4 rad of steering at 1.2-1.4 m/s,
    a_y 1.8-2.5 m/s^2, 0.85-1.2 of the circle: the linear tyres slide on): above ``V_MIN`` and
    clear of the plant's kinematic branch (0.5 m/s) every rolling reading is within 2 % of
    0.22 (with ``V_MIN`` 1.5, as before, none is made)."""
    mu = 0.22
    states = drive_open_loop(mu, v, lambda t: 0.4, seconds=6.0)
    valid = jnp.ones(states.shape[0], bool)
    reading = tyre_identification.rear_tyre_readings(states, valid, PERIOD, P)
    local, known = (np.asarray(a) for a in tyre_identification.local_mu(reading))
    assert known.sum() > 100 and np.all(np.abs(local[known] / mu - 1) < 0.02)
