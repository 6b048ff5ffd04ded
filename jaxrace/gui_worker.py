"""The worker side of the raceline GUI (``jaxrace.gui``): CMA-ES and the polish in one
background thread that never touches matplotlib or the GUI's state; it puts
:class:`GuiUpdate` messages in the GUI's queue, which the main thread drains."""
from __future__ import annotations

import threading
import time
from typing import NamedTuple

import numpy as np

from jaxrace import cmaes, optimize
from jaxrace.config import Config


class GuiUpdate(NamedTuple):
    """A message from the worker to the main thread.

    Attributes:
      kind: "progress" (after a CMA-ES block or polish stage), "done" or "error".
      theta: (4n,) best parameters so far (None for "error").
      generation: total CMA-ES generations of the GUI session after this update.
      lap_time: lap time of theta at the optimiser's samples [s]; cost: its penalised cost [s].
      source: "cma" or "polish".
      message: status line.
      time: ``time.monotonic()`` when the worker emitted it [s].
    """

    kind: str
    theta: np.ndarray | None
    generation: int
    lap_time: float
    cost: float
    source: str
    message: str
    time: float


class GuiWorker:
    """The worker side of :class:`jaxrace.gui.RacelineGUI` (a mixin: it reads the GUI's
    ``problem``, ``_terms``, ``cmap``, ``_stop``, ``_queue`` and ``_check_idle``)."""

    def _cma_work(self, theta, config: Config, generations: int, seed: int, base: int, emit):
        """CMA-ES from theta; emits a progress update per block. Touches no GUI state."""
        o = config.optimizer
        problem = self.problem(config)
        t0 = time.perf_counter()

        def callback(progress: cmaes.Progress):
            g = int(np.asarray(progress.state.generation))
            terms = self._terms(progress.best_x, config)
            rate = g / max(time.perf_counter() - t0, 1e-9)
            emit(GuiUpdate("progress", np.asarray(progress.best_x, np.float64), base + g,
                           terms["T"], terms["cost"], "cma",
                           f"CMA-ES generation {g}/{generations} ({rate:.0f} gen/s)",
                           time.monotonic()))
            return self._stop.is_set()  # read after the update: Stop ends the run within a block

        res = cmaes.run(problem.cost_fn(), theta, o.sigma0,
                        objective_args=problem.objective_args(self.cmap), callback=callback,
                        **optimize.cma_options(problem, generations, seed))
        best = np.asarray(res.best_x, np.float64)
        terms = self._terms(best, config)
        how = "stopped" if res.stop_reason == "callback" else f"done ({res.stop_reason})"
        emit(GuiUpdate("done", best, base + int(res.generations), terms["T"], terms["cost"], "cma",
                       f"CMA-ES {how} after {int(res.generations)} generations, "
                       f"{time.perf_counter() - t0:.1f} s", time.monotonic()))

    def _polish_work(self, theta, config: Config, steps: int, base: int, emit):
        """optax polish stage by stage (``optimize.POLISH_SCHEDULE``), an update after each.

        Each stage is ``optimize.polish`` with that one stage; the next starts from the best
        point so far, and Stop takes effect between stages.
        """
        schedule = optimize.POLISH_SCHEDULE
        per_stage = max(steps // len(schedule), 1)
        current = np.asarray(theta, np.float64)
        t0 = time.perf_counter()
        done = 0
        for k, stage in enumerate(schedule):
            if self._stop.is_set():
                break
            current = optimize.polish(self.problem(config), current, self.cmap, steps=per_stage,
                                      schedule=(stage,))
            done += per_stage
            terms = self._terms(current, config)
            emit(GuiUpdate("progress", current, base, terms["T"], terms["cost"], "polish",
                           f"polish stage {k + 1}/{len(schedule)} ({done} Adam steps)",
                           time.monotonic()))
        terms = self._terms(current, config)
        emit(GuiUpdate("done", current, base, terms["T"], terms["cost"], "polish",
                       f"polish: {done} Adam steps, {time.perf_counter() - t0:.1f} s",
                       time.monotonic()))

    def _guarded(self, work, *args):
        """Run ``work(*args, emit)`` in the worker; report an exception as an "error" update."""
        try:
            work(*args, self._queue.put)
        except Exception as err:  # shown in the status line instead of killing the thread silently
            self._queue.put(GuiUpdate("error", None, 0, float("nan"), float("nan"), "",
                                      f"{type(err).__name__}: {err}", time.monotonic()))

    def _start(self, what: str, work, args, blocking: bool) -> None:
        self._check_idle(what)
        self._stop.clear()
        if blocking:
            def emit(update):
                self._apply(update)
                self.redraw()
                self._flush()
            work(*args, emit)
            return
        self._thread = threading.Thread(target=self._guarded, args=(work,) + tuple(args),
                                        name="jaxrace-gui-worker", daemon=True)
        self._thread.start()
