"""The MPC's tyre-slip friction fitted to observed poses, against the ST plant (CommonRoad's
equations, ``tests/test_plant.py``) driven in steady cornering and through a slalom."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import plant, tyre_identification
from jaxrace.vehicle import uniform_friction

P = plant.PlantParams()
PERIOD = 0.05          # controller rate 20 Hz
SUBSTEPS = 5           # plant at 100 Hz


def drive_open_loop(mu, v, delta_of_t, seconds=8.0):
    """The ST plant (linear tyres) at constant speed with steering ``delta_of_t(t)``, observed at
    controller rate: (J, 5) states as the controller sees them (``plant.observe``)."""
    fr = uniform_friction(mu, (-200.0, -200.0), (400.0, 400.0), 50.0)
    x7 = jnp.array([0.0, 0.0, float(delta_of_t(0.0)), v, 0.0, 0.0, 0.0])
    x7 = plant.steady_cornering(x7, jnp.tan(x7[2]) / (P.lf + P.lr), mu, P, "st")
    step = jax.jit(lambda x, u: plant.plant_step(x, u, fr, P, PERIOD / SUBSTEPS, "st"))
    seen = []
    for j in range(int(seconds / PERIOD)):
        t = j * PERIOD
        seen.append(np.asarray(plant.observe(x7, P)))
        for i in range(SUBSTEPS):
            ts = t + i * PERIOD / SUBSTEPS
            rate = (float(delta_of_t(ts + PERIOD / SUBSTEPS)) - float(x7[2])) / (PERIOD / SUBSTEPS)
            x7 = step(x7, jnp.array([0.0, rate]))     # [a, delta_dot]: zero acceleration
    return jnp.asarray(np.array(seen))


@pytest.mark.parametrize("mu", [0.4, 0.6, 1.1])
def test_steady_circle_gives_the_plants_friction(mu):
    """On a circle at 4 m/s with 0.08 rad of steering (a_y about 3.5 m/s^2) the fit returns
    the plant's mu to 2 % (0.393, 0.596, 1.099: the small-angle slip law is the bias at 0.4,
    where the rear axle slips 0.07 rad)."""
    states = drive_open_loop(mu, 4.0, lambda t: 0.08)
    valid = jnp.ones(states.shape[0], bool)
    fit = tyre_identification.identify_mu(states, valid, PERIOD, P.C_Sr, P.g, 1.0)
    assert bool(fit.fitted) and int(fit.samples) > 100
    assert float(fit.mu) == pytest.approx(mu, rel=0.02)


def test_slow_slalom_gives_the_friction_and_a_fast_one_overestimates_it():
    """A 0.2 Hz slalom at 5 m/s: within 2 % (0.810 for 0.8). At 0.5 Hz the yaw dynamics lag
    the steering and the static fit reads 0.88: the estimate errs high (less slip predicted)
    on fast transients, which a lap's corners are not."""
    mu = 0.8
    fits = []
    for hz in (0.2, 0.5):
        states = drive_open_loop(mu, 5.0, lambda t: 0.1 * np.sin(2 * np.pi * hz * t), seconds=20.0)
        fits.append(tyre_identification.identify_mu(states, jnp.ones(states.shape[0], bool),
                                                    PERIOD, P.C_Sr, P.g, 1.0))
    assert bool(fits[0].fitted) and float(fits[0].mu) == pytest.approx(mu, rel=0.02)
    assert float(fits[1].mu) > 1.05 * mu


def test_a_straight_or_a_short_lap_keeps_the_previous_friction():
    """Too few samples with lateral acceleration (a straight; 15 valid samples): no fit."""
    straight = drive_open_loop(0.6, 4.0, lambda t: 0.0, seconds=3.0)
    fit = tyre_identification.identify_mu(straight, jnp.ones(straight.shape[0], bool), PERIOD,
                                          P.C_Sr, P.g, 0.9)
    assert not bool(fit.fitted) and float(fit.mu) == 0.9
    circle = drive_open_loop(0.6, 4.0, lambda t: 0.12, seconds=3.0)
    short = jnp.arange(circle.shape[0]) < 15
    fit = tyre_identification.identify_mu(circle, short, PERIOD, P.C_Sr, P.g, 0.9)
    assert not bool(fit.fitted) and float(fit.mu) == 0.9 and int(fit.samples) < 15
