"""The window of the raceline GUI (``jaxrace.gui``): the track with the raceline coloured by
speed and its control points, the lap time over the generations, the speed profile, the
status line and the buttons; drawing only, on the main thread."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import nurbs, timing
from jaxrace.constraint_map import ConstraintMap
from jaxrace.problem import map_limits

#: Samples of the drawn raceline and speed profile.
VIEW_SAMPLES = 1000


@functools.partial(jax.jit, static_argnums=(1, 2))
def _view(theta, spec: nurbs.NurbsSpec, n_samples: int, cmap: ConstraintMap, v_max, T):
    """Curve (S, 2), speed (S,) at lap time T, |c'| (S,) and control points (n, 2) of theta."""
    cs = nurbs.evaluate(theta, spec, n_samples)
    a_par, a_perp = map_limits(cmap, cs.c)
    prof = timing.profiles(cs.d1, cs.d2, a_par, a_perp, v_max, T=T)
    return cs.c, prof.v, jnp.linalg.norm(cs.d1, axis=-1), nurbs.control_net(theta, spec).P


class GuiFigure:
    """The drawing side of :class:`jaxrace.gui.RacelineGUI` (a mixin: it reads the GUI's
    state and calls its commands from the buttons and the mouse)."""

    def _build_figure(self, fig, widgets: bool) -> None:
        """The figure, its three axes, the texts and (``widgets``) buttons, mouse and timer."""
        from jaxrace.plots import plot_track

        if fig is None:
            import matplotlib.pyplot as plt
            fig = plt.figure(figsize=(15, 8.6))
        self.fig = fig
        fig.patch.set_facecolor("white")
        self.ax = fig.add_axes((0.045, 0.13, 0.53, 0.79))
        plot_track(self.track, self.ax, title="")
        self._build_raceline_artists(fig)
        self._build_history_axes(fig)
        self._build_speed_axes(fig)
        self._status_text = fig.text(0.56, 0.045, "", fontsize=9, va="center", color="0.2",
                                     wrap=True)
        fig.text(0.045, 0.965, "jaxrace raceline optimiser", fontsize=11, weight="bold",
                 color="0.25", va="center")
        fig.text(0.575, 0.965, "left click: add a control point    right click: remove the "
                 "nearest one", fontsize=8.5, color="0.4", va="center", ha="right")
        self._buttons, self._timer = {}, None
        if widgets:
            self._build_widgets(fig)

    def _build_raceline_artists(self, fig) -> None:
        """The raceline, the control net and the speed colour bar on the track's axes."""
        from matplotlib.collections import LineCollection

        self.ax.grid(alpha=0.15)
        self._lc = LineCollection([], cmap="turbo", linewidths=3.0, zorder=6, label="raceline")
        self.ax.add_collection(self._lc)
        (self._poly,) = self.ax.plot([], [], "--", color="tab:orange", lw=0.9, alpha=0.8, zorder=7)
        (self._pts,) = self.ax.plot([], [], "o", ms=6.5, mfc="white", mec="tab:orange", mew=1.8,
                                    zorder=8, label="control points")
        handles, labels = self.ax.get_legend_handles_labels()
        self.ax.legend(handles, labels, loc="best", fontsize=8, framealpha=0.85)
        from mpl_toolkits.axes_grid1 import make_axes_locatable

        # a divider keeps the colour bar beside the equal-aspect track box, whatever its shape
        self._cax = make_axes_locatable(self.ax).append_axes("right", size="2.5%", pad=0.12)
        self._cbar = fig.colorbar(self._lc, cax=self._cax)
        self._cbar.set_label("speed [m/s]")

    def _build_history_axes(self, fig) -> None:
        """The lap time over the generations (CMA-ES line, polish markers)."""
        self.ax_hist = fig.add_axes((0.68, 0.585, 0.3, 0.335))
        self.ax_hist.set_title("lap time over generations", fontsize=10)
        self.ax_hist.set_xlabel("generation")
        self.ax_hist.set_ylabel("lap time [s]")
        self.ax_hist.grid(alpha=0.3)
        self.ax_hist.axhline(self.initial_lap_time, color="0.5", ls=":", lw=1, label="initial")
        (self._h_cma,) = self.ax_hist.plot([], [], "-o", ms=3, color="tab:blue", label="CMA-ES")
        (self._h_pol,) = self.ax_hist.plot([], [], "D", ms=5, color="tab:red", label="polish")
        self.ax_hist.legend(loc="upper right", fontsize=8)

    def _build_speed_axes(self, fig) -> None:
        """The speed profile along s with the v_max line."""
        self.ax_v = fig.add_axes((0.68, 0.13, 0.3, 0.335))
        self.ax_v.set_title("speed profile", fontsize=10)
        self.ax_v.set_xlabel("s [m]")
        self.ax_v.set_ylabel("v [m/s]")
        self.ax_v.grid(alpha=0.3)
        self.ax_v.axhline(self.config0.vehicle.v_max, color="k", ls="--", lw=0.8, label="v_max")
        (self._v_line,) = self.ax_v.plot([], [], color="tab:blue", lw=1.5, label="v")
        self.ax_v.legend(loc="lower right", fontsize=8)

    def _build_widgets(self, fig) -> None:
        """The buttons, the mouse handler and the timer that drains the worker's updates."""
        from matplotlib.widgets import Button

        actions = (("Optimize", lambda: self.optimize()), ("Stop", self.stop),
                   ("Polish", lambda: self.polish()), ("Save", lambda: self.save()),
                   ("Reset", self.reset))
        colours = {"Optimize": "#cfe8cf", "Stop": "#f4cccc"}
        for k, (label, action) in enumerate(actions):
            bax = fig.add_axes((0.045 + k * 0.1, 0.02, 0.09, 0.05))
            b = Button(bax, label, color=colours.get(label, "0.9"), hovercolor="0.97")
            b.on_clicked(lambda _event, a=action: self._safely(a))
            self._buttons[label] = b
        fig.canvas.mpl_connect("button_press_event", self._on_click)
        self._timer = fig.canvas.new_timer(interval=150)
        self._timer.add_callback(self.drain)
        self._timer.start()

    def _safely(self, action) -> None:
        """Run a button/mouse action; errors go to the status line (never kill the event loop)."""
        try:
            action()
        except Exception as err:
            self.status = f"{type(err).__name__}: {err}"
            self.redraw()

    def _on_click(self, event) -> None:
        if event.inaxes is not self.ax or event.xdata is None or event.dblclick:
            return
        toolbar = getattr(self.fig.canvas, "toolbar", None)
        if toolbar is not None and str(getattr(toolbar, "mode", "")):
            return  # zoom/pan clicks are not edits
        if event.button == 1:
            self._safely(lambda: self.add_point(event.xdata, event.ydata))
        elif event.button == 3:
            self._safely(lambda: self.remove_point(event.xdata, event.ydata))

    def view(self) -> dict:
        """Numbers drawn by ``redraw`` (numpy): xy (S, 2), v (S,), s (S,) [m], P (n, 2)."""
        dt = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
        c, v, speed, P = (np.asarray(a, np.float64) for a in _view(
            jnp.asarray(self.theta, dt), self.spec, VIEW_SAMPLES, self.cmap,
            jnp.asarray(self.config.vehicle.v_max, dt), jnp.asarray(self.lap_time, dt)))
        ds = 0.5 * (speed + np.roll(speed, -1)) / VIEW_SAMPLES
        s = np.concatenate([[0.0], np.cumsum(ds[:-1])])
        return dict(xy=c, v=v, s=s, P=P)

    def title(self) -> str:
        """Title line: track, lap time at the optimiser's samples, its gain, generation, n."""
        gain = 100.0 * (1.0 - self.lap_time / self.initial_lap_time)
        penalty = self.cost - self.lap_time
        walls = "" if penalty <= 0 else f"   penalty {penalty:.2g} s"
        return (f"{self.track.name}: lap {self.lap_time:.3f} s  (initial "
                f"{self.initial_lap_time:.3f} s, {gain:+.1f} %)   generation {self.generation}   "
                f"{self.n_control} control points{walls}")

    def redraw(self) -> None:
        """Update every artist from the current state and request a draw."""
        d = self.view()
        xy = np.vstack([d["xy"], d["xy"][:1]])
        v = d["v"]
        self._lc.set_segments(np.stack([xy[:-1], xy[1:]], axis=1))
        self._lc.set_array(0.5 * (v + np.roll(v, -1)))
        lo, hi = float(v.min()), float(v.max())
        self._lc.set_clim(lo, max(hi, lo + 1e-6))
        P = np.vstack([d["P"], d["P"][:1]])
        self._poly.set_data(P[:, 0], P[:, 1])
        self._pts.set_data(d["P"][:, 0], d["P"][:, 1])
        self.ax.set_title(self.title(), fontsize=12, loc="left")
        cma = [(g, T) for g, T, src, _ in self.history if src in ("initial", "cma")]
        pol = [(g, T) for g, T, src, _ in self.history if src == "polish"]
        self._h_cma.set_data(*np.asarray(cma, dtype=float).reshape(-1, 2).T)
        self._h_pol.set_data(*np.asarray(pol, dtype=float).reshape(-1, 2).T)
        self.ax_hist.relim()
        self.ax_hist.autoscale_view()
        self._v_line.set_data(d["s"], v)
        self.ax_v.set_xlim(0.0, max(float(d["s"][-1]), 1e-6))
        self.ax_v.set_ylim(0.0, 1.08 * max(self.config.vehicle.v_max, hi))
        self._status_text.set_text(self.status)
        self.fig.canvas.draw_idle()

    def _flush(self) -> None:
        """Let an interactive backend paint now (blocking runs inside a button callback)."""
        try:
            self.fig.canvas.flush_events()
        except NotImplementedError:  # non-interactive canvases have no event loop
            pass
