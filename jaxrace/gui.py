"""Interactive raceline editor and optimiser: the paper's "integrated GUI" in matplotlib.

``jaxrace gui TRACK`` opens one window: the track (walls, centerline), the raceline
coloured by speed with its NURBS control points, the lap time over the generations,
the speed profile, and the buttons Optimize / Stop / Polish / Save / Reset. A left
click adds a control point between the two nearest ones, a right click removes the
nearest one.

All logic lives in :class:`RacelineGUI`, whose plain methods (``optimize``, ``stop``,
``polish``, ``save``, ``add_point``, ``remove_point``, ``reset``, ``redraw``) run
headless on the Agg backend; the buttons and mouse handlers only call them.

Threads. ``optimize`` and ``polish`` compute in one background thread that never
touches matplotlib or the GUI's state: it puts :class:`GuiUpdate` messages in a
queue, which a canvas timer drains on the main thread (``drain``), applying them and
redrawing. With ``blocking=True`` the same work runs in the caller's thread and each
update is applied at once.

Editing the control net. Inserting a breakpoint into a B-spline's knot vector adds
one control point and leaves the curve unchanged (Boehm's knot insertion); for a
NURBS this holds for the homogeneous curve ``(w x, w y, w)(u)``, a polynomial
B-spline. Both edits are therefore one linear least-squares fit of the homogeneous
curve, sampled densely at the same ``u``, onto the new breakpoints: with a breakpoint
inserted the old curve lies in the new space and the fit is exact (the parametrisation
``u = t / T``, hence the speed profile and lap time, is kept); with one removed it is
the closest curve with ``n - 1`` control points.

Modules: the worker side is ``jaxrace.gui_worker`` (:class:`GuiUpdate`), the drawing
``jaxrace.gui_figure``; :class:`RacelineGUI` mixes both in, and their names are
importable from here too.
"""
from __future__ import annotations

import dataclasses
import functools  # noqa: F401  (importable from here, as before the split)
import queue
import threading
import time
from pathlib import Path
from typing import NamedTuple  # noqa: F401

import jax  # noqa: F401
import jax.numpy as jnp  # noqa: F401
import numpy as np

from jaxrace import cmaes, export, nurbs, optimize, timing  # noqa: F401
from jaxrace.problem import RacelineProblem, map_limits, nominal_map, terms as problem_terms  # noqa: F401
from jaxrace.config import Config
from jaxrace.constraint_map import ConstraintMap, limits_at  # noqa: F401
from jaxrace.edit import (FIT_SAMPLES_PER_POINT, insert_control_point,  # noqa: F401
                          nearest_edge, refit, remove_control_point)
from jaxrace.gui_figure import VIEW_SAMPLES, GuiFigure, _view  # noqa: F401
from jaxrace.gui_worker import GuiUpdate, GuiWorker


class GuiBusy(RuntimeError):
    """An edit was requested while the optimiser or the polish is running."""


def with_n_control(config: Config, n: int) -> Config:
    """The config with ``optimizer.n_control = n`` (edits change the number of control points)."""
    return dataclasses.replace(config, optimizer=dataclasses.replace(config.optimizer, n_control=n))


# ----------------------------------------------------------------------------- the GUI

class RacelineGUI(GuiWorker, GuiFigure):
    """Raceline editor/optimiser window (all state and logic; the widgets only call methods).

    Args:
      track: jaxrace Track.
      config: Config (default ``Config()``); ``optimizer.generations`` is the budget of one
        Optimize press, ``optimizer.block`` its redraw period, ``polish_steps`` that of Polish.
      constraint_map: ConstraintMap (default: uniform, ``problem.nominal_map``).
      theta: initial parameters (4n,) (default ``optimize.initial_theta``).
      out_dir: folder of the Save button.
      fig: a matplotlib Figure to draw in (default: a new pyplot figure).
      widgets: create the buttons, mouse handler and drain timer (False: a bare figure).

    Attributes (read them on the main thread):
      theta (4n,), spec, config (n_control follows the edits), lap_time [s] and cost [s] at
      the optimiser's samples, initial_lap_time [s], generation (CMA-ES generations so far),
      history (list of (generation, lap time [s], source, time.monotonic() of the update)),
      status (str), busy (bool), stop_time (time.monotonic() of the last ``stop``, or None).
    """

    def __init__(self, track, config: Config | None = None,
                 constraint_map: ConstraintMap | None = None, *, theta=None,
                 out_dir="out/gui", fig=None, widgets: bool = True):
        self.track = track
        self.config0 = config or Config()
        self.cmap = constraint_map if constraint_map is not None else \
            nominal_map(track, self.config0)
        self._problems: dict = {}
        if theta is None:
            theta = optimize.initial_theta(self.problem(self.config0), self.cmap)
        self.theta0 = np.asarray(theta, dtype=np.float64)
        if self.theta0.shape != (4 * self.config0.optimizer.n_control,):
            raise ValueError(f"RacelineGUI: theta must have shape "
                             f"({4 * self.config0.optimizer.n_control},) for n_control = "
                             f"{self.config0.optimizer.n_control}, got {self.theta0.shape}")
        self.out_dir = Path(out_dir)
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._runs = 0
        self._set_curve(self.theta0, self.config0)
        self.initial_lap_time = self.lap_time
        self.generation = 0
        self.history: list[tuple[int, float, str, float]] = [
            (0, self.lap_time, "initial", time.monotonic())]
        self.stop_time: float | None = None
        self.status = (f"{self.config0.optimizer.n_control} control points; Optimize runs "
                       f"{self.config0.optimizer.generations} CMA-ES generations")
        self._build_figure(fig, widgets)
        self.redraw()

    # ------------------------------------------------------------------ state
    def problem(self, config: Config) -> RacelineProblem:
        """The RacelineProblem of ``config`` on this track (one per control-point count)."""
        if config not in self._problems:
            self._problems[config] = RacelineProblem.create(config, self.track)
        return self._problems[config]

    def _terms(self, theta, config: Config) -> dict:
        return problem_terms(self.problem(config), theta, self.cmap)

    def _set_curve(self, theta, config: Config) -> None:
        """Adopt parameters (main thread): theta, spec, config and their lap time/cost."""
        self.config = config
        self.spec = self.problem(config).spec
        self.theta = np.asarray(theta, dtype=np.float64)
        terms = self._terms(self.theta, config)
        self.lap_time, self.cost = terms["T"], terms["cost"]

    @property
    def n_control(self) -> int:
        """Number of control points of the current curve."""
        return self.spec.n_control

    @property
    def busy(self) -> bool:
        """Whether the optimiser or the polish runs in the background."""
        return self._thread is not None and self._thread.is_alive()

    def _check_idle(self, what: str) -> None:
        if self.busy:
            raise GuiBusy(f"{what}: the optimiser is running (press Stop first)")

    # ------------------------------------------------------------------ main-thread side
    def _apply(self, update: GuiUpdate) -> None:
        """Adopt one worker message (main thread)."""
        self.status = update.message
        if update.kind == "error":
            return
        # best-so-far of an elitist run: never worse than the curve it started from
        self.theta, self.lap_time, self.cost = update.theta, update.lap_time, update.cost
        self.generation = update.generation
        if update.kind == "progress":  # "done" repeats the last block's numbers
            self.history.append((update.generation, update.lap_time, update.source, update.time))

    def drain(self) -> int:
        """Apply all queued worker updates and redraw once (main thread; the timer calls it).

        Returns the number of updates applied.
        """
        count = 0
        while True:
            try:
                update = self._queue.get_nowait()
            except queue.Empty:
                break
            self._apply(update)
            count += 1
        if count:
            self.redraw()
        return count

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the background run to end, then ``drain``; True if it has ended."""
        if self._thread is not None:
            self._thread.join(timeout)
        ended = not self.busy
        self.drain()
        return ended

    # ------------------------------------------------------------------ commands
    def optimize(self, blocking: bool = False, generations: int | None = None) -> None:
        """Run CMA-ES from the current curve (``config.optimizer`` settings; the seed changes
        with every press). ``blocking``: in this thread, redrawing after each block;
        otherwise in the background (updates arrive through ``drain``)."""
        gens = self.config.optimizer.generations if generations is None else int(generations)
        seed = self.config.optimizer.seed + self._runs
        self._start("optimize", self._cma_work, (self.theta, self.config, gens, seed, self.generation),
                    blocking)
        self._runs += 1

    def polish(self, blocking: bool = False, steps: int | None = None) -> None:
        """optax Adam polish of the current curve (``optimizer.polish_steps`` in total)."""
        steps = self.config.optimizer.polish_steps if steps is None else int(steps)
        if steps <= 0:
            self.status = "polish: optimizer.polish_steps is 0"
            self.redraw()
            return
        self._start("polish", self._polish_work, (self.theta, self.config, steps, self.generation), blocking)

    def stop(self) -> None:
        """Ask the running optimiser to stop after its current block (polish: stage)."""
        self.stop_time = time.monotonic()
        self._stop.set()
        if self.busy:
            self.status = "stopping after the current block ..."
            self.redraw()

    def result(self) -> optimize.RacelineResult:
        """The current curve as an ``optimize.RacelineResult`` (dense-checked lap time)."""
        check = optimize.dense_check(self.problem(self.config), self.theta, self.cmap)
        terms = self._terms(self.theta, self.config)
        hist = np.array([h[1] for h in self.history if h[2] == "cma"], dtype=np.float64)
        return optimize.RacelineResult(
            theta=self.theta, spec=self.spec, lap_time=check.lap_time, check=check,
            cost=terms["cost"], phi_dist=terms["phi_dist"], phi_curv=terms["phi_curv"],
            initial_lap_time=self.initial_lap_time, cma_lap_time=terms["T"], history=hist, evaluations=0,
            generations=self.generation, wall_time=0.0, stop_reason="gui", cma_state=None,
            constraint_map=self.cmap, config=self.config)

    def save(self, out_dir=None) -> dict:
        """Write raceline.csv, nurbs.json, summary.json, config.toml (``export.write_raceline``)
        and a picture of the window, gui.png, to out_dir (default ``self.out_dir``).

        The files carry the dense-checked lap time. Returns the summary dict.
        """
        out = Path(out_dir) if out_dir is not None else self.out_dir
        result = self.result()
        info = export.raceline_summary(result, self.track)
        export.write_raceline(result, self.track, out, summary=info)
        ok = "feasible" if info["feasible"] else "INFEASIBLE: " + "; ".join(info["violations"])
        self.status = f"saved to {out}: lap {info['lap_time_s']:.3f} s (dense check), {ok}"
        self.redraw()
        self.fig.savefig(out / "gui.png", dpi=110)
        return info

    def add_point(self, x: float, y: float) -> None:
        """Insert a control point between the two control points nearest to (x, y) [m]."""
        self._check_idle("add point")
        theta, spec = insert_control_point(self.theta, self.spec, (x, y))
        self._set_curve(theta, with_n_control(self.config, spec.n_control))
        self.status = f"added a control point near ({x:.2f}, {y:.2f}): {spec.n_control} points"
        self.redraw()

    def remove_point(self, x: float, y: float) -> None:
        """Remove the control point nearest to (x, y) [m] and refit with one point fewer."""
        self._check_idle("remove point")
        theta, spec = remove_control_point(self.theta, self.spec, (x, y),
                                           min_control=self.spec.degree + 2)
        self._set_curve(theta, with_n_control(self.config, spec.n_control))
        self.status = f"removed the control point near ({x:.2f}, {y:.2f}): {spec.n_control} points"
        self.redraw()

    def reset(self) -> None:
        """Back to the initial curve (stops a running optimiser first)."""
        if self.busy:
            self.stop()
            self.wait()
        self._queue = queue.Queue()
        self._set_curve(self.theta0, self.config0)
        self.generation = 0
        self.history = [(0, self.lap_time, "initial", time.monotonic())]
        self.status = "reset to the initial curve"
        self.redraw()

    def close(self) -> None:
        """Stop a running worker, wait for it and close the figure."""
        self.stop()
        self.wait()
        if self._timer is not None:
            self._timer.stop()
        import matplotlib.pyplot as plt
        plt.close(self.fig)


def launch(track, config: Config | None = None, *, out_dir="out/gui", screenshot=None,
           run_optimizer: bool = False) -> int:
    """Open the GUI window (blocks until it is closed), or save a headless screenshot.

    Args:
      track, config: as for RacelineGUI; out_dir: folder of the Save button.
      screenshot: PNG path: draw on the Agg backend, save the window there and return.
      run_optimizer: run one blocking Optimize press before showing/saving.

    Returns:
      exit code (2 if no interactive backend is available).
    """
    import sys

    import matplotlib
    if screenshot is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if screenshot is None and matplotlib.get_backend().lower() in ("agg", "pdf", "svg", "ps",
                                                                    "cairo", "template"):
        print("jaxrace: error: no interactive matplotlib backend (no display?); set MPLBACKEND "
              "(e.g. TkAgg) or use --screenshot PNG", file=sys.stderr)
        return 2
    gui = RacelineGUI(track, config, out_dir=out_dir)
    if run_optimizer:
        gui.optimize(blocking=True)
    if screenshot is not None:
        gui.fig.savefig(screenshot, dpi=110)
        print(f"wrote {screenshot}")
        gui.close()
        return 0
    plt.show()
    gui.stop()
    return 0


def cmd_gui(args, config, track) -> int:
    """``jaxrace gui``: the CLI parsed the config and loaded the track; ``launch``."""
    return launch(track, config, out_dir=args.out, screenshot=args.screenshot,
                  run_optimizer=args.optimize)
