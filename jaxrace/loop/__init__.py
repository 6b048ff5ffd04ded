"""The closed loop of the paper as data: ``LoopState`` and one pure lap ``step``.

``step(problem, state, friction) -> (state, LapRecord)`` is one lap:

1. **drive**: the best raceline becomes a ``Reference`` (uniform in u = t/T) on the
   planning map, and the simulator drives it with the MPC on the friction field the
   planner never sees (``jaxrace.sim.simulate``); the MPC's tyre model has the friction
   identified on the lap before (``jaxrace.tyre_identification``, ``adapt.identify_slip``);
2. **learn**: ``feedback.blame`` + ``feedback.map_update`` turn the tracking errors into
   a new constraint map (one channel, or two for ``adapt.limit_map = "split"``); after a
   lap that failed anywhere (a conservative error) the progressive gain is multiplied by
   ``failure_backoff``; with ``adapt.friction_cap`` no cell grants more than the identified
   tyres' friction circle (``cap_to_friction``), and after a first lap without a crash (lap 1,
   or the first of the run with ``adapt.start_on = "clean"``) the corridor's unlowered cells
   start at ``adapt.friction_start`` of it (``start_at_friction``);
3. **replan**: CMA-ES continues *warm* on the new map (same mean, covariance and step
   size), followed by the gradient polish.

It is pure and jittable (the problem's configuration static) and ``jax.vmap``s over a
batch of states and friction fields: that is how ``jaxrace sweep`` runs many
scenarios and seeds in one compiled call. ``run`` is the thin host loop around it:
it calls ``step`` (as ``host_step``: drive and learn compiled alone, the replan through
the static phase's own CMA-ES block and polish), hands each record to callbacks
(progress line, checkpoint, plots) and stops on request.
"""
from jaxrace.loop.host import (AdaptResult, Lap, adapt, final_raceline, host_step, lap_line, run,  # noqa: F401
                               state_arrays, state_from_arrays, summary, to_host, unbatch)
from jaxrace.loop.lap_step import (LapRecord, Learned, LoopGains, LoopState,  # noqa: F401
                                   arc_length_of, batch_step, cap_to_friction, drive, init_state, learn,
                                   loop_gains, planning_map, reference_of, state_map,
                                   step, step_jit)
from jaxrace.loop.replan import ReplanPrograms, inline_programs, replan, replan_settings  # noqa: F401
from jaxrace.loop.tyres import failure_nodes, floor_to_readings, start_at_friction  # noqa: F401
