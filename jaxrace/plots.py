"""Matplotlib figures of tracks and laps (I/O at the edge: the one jitted program here only
gathers the arrays a figure draws)."""
from __future__ import annotations


import numpy as np


def _axes(ax):
    """The given axes, or a new figure's axes (Agg-safe: pyplot is imported lazily)."""
    if ax is not None:
        return ax
    import matplotlib
    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        try:
            import matplotlib.pyplot as plt  # noqa: F401
        except Exception:  # pragma: no cover - headless fallback
            matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    _, ax = plt.subplots(figsize=(8, 8))
    return ax


def plot_track(track, ax=None, *, show_sdf: bool = False, show_normals: bool = False,
               title: str | None = None):
    """Draw a ``Track``: walls (boundaries), centerline, start point and driving direction.

    Args:
      track: a ``jaxrace.track.Track``.
      ax: matplotlib axes to draw on (a new figure if None).
      show_sdf: shade the signed-distance grid (drivable corridor positive) underneath.
      show_normals: draw every 10th width segment (centerline -> each wall).
      title: axes title; by default name, length and width range.
    Returns:
      the axes.
    """
    ax = _axes(ax)
    if show_sdf:
        sdf = np.asarray(track.sdf)
        nx, ny = sdf.shape
        r = track.sdf_resolution
        x0, y0 = track.sdf_origin
        lim = max(float(sdf.max()), 1e-9)  # colour scale set by the corridor, outside saturates
        ax.imshow(sdf.T, origin="lower", cmap="RdBu", vmin=-lim, vmax=lim,
                  extent=(x0 - r / 2, x0 + (nx - 0.5) * r, y0 - r / 2, y0 + (ny - 0.5) * r), alpha=0.5)

    def closed(a):
        return np.vstack([a, a[:1]])

    lb, rb, c = closed(track.left_boundary), closed(track.right_boundary), closed(track.xy)
    if not show_sdf:  # grey corridor; with the sdf shown underneath, leave it visible
        ax.fill(np.concatenate([lb[:, 0], rb[::-1, 0]]), np.concatenate([lb[:, 1], rb[::-1, 1]]),
                color="0.92", zorder=0, lw=0)
    ax.plot(lb[:, 0], lb[:, 1], color="tab:blue", lw=1.2, label="left wall")
    ax.plot(rb[:, 0], rb[:, 1], color="tab:red", lw=1.2, label="right wall")
    ax.plot(c[:, 0], c[:, 1], "--", color="0.35", lw=0.8, label="centerline")
    if show_normals:
        for i in range(0, track.n_points, 10):
            ax.plot([track.right_boundary[i, 0], track.left_boundary[i, 0]],
                    [track.right_boundary[i, 1], track.left_boundary[i, 1]], color="0.6", lw=0.5)
    # start: a bar across the corridor and an arrow along the driving direction
    ax.plot([track.right_boundary[0, 0], track.left_boundary[0, 0]],
            [track.right_boundary[0, 1], track.left_boundary[0, 1]], color="k", lw=2.5)
    span = float(np.ptp(track.xy, axis=0).max())
    step = 0.06 * span * track.tangent[0]
    ax.annotate("", xy=track.xy[0] + step, xytext=track.xy[0],
                arrowprops=dict(arrowstyle="-|>", color="k", lw=2))
    ax.plot(*track.xy[0], "o", color="k", ms=5, label="start")
    # smaller arrows every quarter lap show the direction all the way round
    for q in (0.25, 0.5, 0.75):
        i = int(np.searchsorted(track.s, q * track.length))
        ax.annotate("", xy=track.xy[i] + 0.03 * span * track.tangent[i],
                    xytext=track.xy[i], arrowprops=dict(arrowstyle="-|>", color="0.35", lw=1))
    w = track.width
    ax.set_title(title if title is not None else
                 f"{track.name}: {track.length:.1f} m, width {w.min():.2f}-{w.max():.2f} m")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=8)
    return ax


# ----------------------------------------------------------------------------- racelines

def _pyplot():
    import matplotlib
    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        try:
            import matplotlib.pyplot as plt  # noqa: F401
        except Exception:  # pragma: no cover - headless fallback
            matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_raceline(track, xy, speed, ax=None, *, title: str | None = None, cmap: str = "viridis",
                  label: str = "raceline"):
    """Walls and a raceline (N, 2) coloured by speed (N,) [m/s]; returns the axes."""
    from matplotlib.collections import LineCollection

    ax = plot_track(track, ax, title=title)
    xy = np.vstack([xy, xy[:1]])
    v = np.append(speed, speed[0])
    segs = np.stack([xy[:-1], xy[1:]], axis=1)
    lc = LineCollection(segs, cmap=cmap, linewidths=2.5, zorder=5, label=label)
    lc.set_array(0.5 * (v[:-1] + v[1:]))
    ax.add_collection(lc)
    ax.figure.colorbar(lc, ax=ax, shrink=0.7, label="speed [m/s]")
    return ax


def plot_profiles(s, v, a_par, a_perp, v_max, a_par_max, a_perp_max, axes=None, *,
                  title: str | None = None):
    """Speed and accelerations over arc length with their limits (limits may vary along s).

    Args:
      s: (N,) arc length [m]; v, a_par, a_perp: (N,) profiles;
      v_max: scalar; a_par_max, a_perp_max: scalar or (N,) limits [m/s^2].
    Returns:
      the three axes.
    """
    if axes is None:
        plt = _pyplot()
        _, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    a_par_max = np.broadcast_to(a_par_max, np.shape(s))
    a_perp_max = np.broadcast_to(a_perp_max, np.shape(s))
    ax = axes[0]
    ax.plot(s, v, color="tab:blue", label="v")
    ax.axhline(v_max, color="k", ls="--", lw=0.8, label="v_max")
    ax.set_ylabel("v [m/s]")
    for ax, a, lim, name in ((axes[1], a_par, a_par_max, "a_par"), (axes[2], a_perp, a_perp_max, "a_perp")):
        ax.plot(s, a, color="tab:red", label=name)
        ax.plot(s, lim, color="k", ls="--", lw=0.8, label="limit")
        ax.plot(s, -lim, color="k", ls="--", lw=0.8)
        ax.set_ylabel(f"{name} [m/s^2]")
    axes[2].set_xlabel("s [m]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    if title:
        axes[0].set_title(title)
    return axes


#: Samples drawn per figure curve at most (the dense check has up to 10x the optimiser's).
FIGURE_SAMPLES = 2000


def save_raceline_figures(result, track, out_dir) -> list:
    """``raceline.png`` (walls, raceline coloured by speed) and ``profiles.png`` for an
    ``optimize.RacelineResult``; returns the written paths. The curves are the dense check's
    samples (``result.check.profiles``), thinned to ``FIGURE_SAMPLES``."""
    from pathlib import Path

    plt = _pyplot()
    out = Path(out_dir)
    prof = result.check.profiles
    if prof is None:
        raise ValueError("save_raceline_figures: the result's DenseCheck has no profiles; "
                         "build it with dense_check.dense_check, which samples them")
    step = max(1, -(-len(prof.s) // FIGURE_SAMPLES))
    prof = prof._replace(**{k: a[::step] for k, a in prof._asdict().items() if k != "length"})
    fig, ax = plt.subplots(figsize=(9, 9))
    plot_raceline(track, prof.c, prof.v, ax,
                  title=f"{track.name}: lap {result.lap_time:.3f} s"
                        + ("" if result.check.feasible else " (violates the dense check)"))
    paths = [out / "raceline.png", out / "profiles.png"]
    fig.savefig(paths[0], dpi=120, bbox_inches="tight")   # crops the equal-aspect map's margins
    plt.close(fig)
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True, layout="constrained")
    plot_profiles(prof.s, prof.v, prof.a_par, prof.a_perp, result.config.vehicle.v_max,
                  prof.a_par_max, prof.a_perp_max, axes,
                  title=f"{track.name}: profiles at T = {result.lap_time:.3f} s")
    fig.savefig(paths[1], dpi=120)
    plt.close(fig)
    return paths


# ----------------------------------------------------------------------------- closed loop

def _finish(ax, xlabel: str, ylabel: str, title: str):
    """Labels, grid, legend and title of a line plot; returns ax."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    return ax


def plot_convergence(history, feedback_start: int, lap_ends=None, ax=None, *, title=None):
    """Best cost (~ lap time) over CMA-ES generations with the moment the feedback starts
    (the paper's convergence figure). lap_ends: generation at the end of each lap."""
    if ax is None:
        _, ax = _pyplot().subplots(figsize=(9, 4))
    h = np.asarray(history, dtype=float)
    ax.plot(np.arange(1, len(h) + 1), h, color="tab:blue", lw=1.2, label="best CMA-ES cost of the generation")
    ax.axvline(feedback_start, color="tab:red", ls="--", label="error feedback on")
    for g in (lap_ends or []):
        ax.axvline(g, color="0.7", lw=0.5)
    finite = h[np.isfinite(h)]
    if finite.size:
        lo, hi = finite.min(), np.percentile(finite, 90)
        ax.set_ylim(lo - 0.05 * (hi - lo + 1e-9), hi + 0.05 * (hi - lo + 1e-9))
    return _finish(ax, "CMA-ES generation", "best cost [s]", title or "optimiser convergence")


def plot_lap_times(laps, static_lap_time: float | None = None, ax=None, *, title=None):
    """Planned and executed lap time per lap (crashes marked; sighting laps, driven slower on
    purpose, hollow and left off the scale, their times written at the top)."""
    if ax is None:
        _, ax = _pyplot().subplots(figsize=(7, 4))
    n = np.array([r.lap for r in laps])
    planned = np.array([r.planned_lap_time for r in laps])
    executed = np.array([r.executed_lap_time for r in laps], dtype=float)
    crashed = np.array([r.crashed for r in laps], dtype=bool)
    sighting = np.array([getattr(r, "sighting", False) for r in laps], dtype=bool)
    ok = np.isfinite(executed)
    ax.plot(n[~sighting], planned[~sighting], "o--", color="tab:gray", label="planned")
    ax.plot(n[ok & ~sighting], executed[ok & ~sighting], "o-", color="tab:blue", label="executed")
    if sighting.any():
        ax.plot(n[sighting & ok], executed[sighting & ok], "o", mfc="none", color="tab:blue",
                label="sighting lap (slower on purpose)")
    if crashed.any():
        y = np.where(np.isfinite(executed), executed, planned)
        ax.plot(n[crashed], y[crashed], "x", color="tab:red", ms=10, mew=2, label="crash")
    if static_lap_time is not None:
        ax.axhline(static_lap_time, color="k", lw=0.8, ls=":", label="static plan")
    scale = np.concatenate([planned[~sighting], executed[ok & ~sighting],
                            [] if static_lap_time is None else [static_lap_time]])
    if sighting.any() and scale.size:    # the sighting lap's 1.8x would flatten the rest
        lo, hi = float(scale.min()), float(scale.max())
        pad = 0.08 * (hi - lo) + 1e-3 * hi
        ax.set_ylim(lo - pad, hi + 3 * pad)
        ax.set_xlim(n.min() - 0.5, n.max() + 0.5)
        for i in np.flatnonzero(sighting & ok & (executed > hi + 3 * pad)):
            ax.annotate(f"sighting lap {n[i]}: {executed[i]:.2f} s", (n[i], hi + 3 * pad),
                        xytext=(-6, -22), textcoords="offset points", ha="left", fontsize=8,
                        color="tab:blue", arrowprops=dict(arrowstyle="->", lw=0.9, color="tab:blue"))
    return _finish(ax, "lap", "lap time [s]", title or "lap times")


def plot_constraint_map(track, cmap, ax=None, *, title=None, vmin=0.0, vmax=2.0, channel=None):
    """The constraint map's scale factors over the track: below 1 blue, above 1 red.

    ``channel``: "M" or, on a split map, "M_perp" (its lateral factors; the default there,
    since corners show in it)."""
    from matplotlib.colors import TwoSlopeNorm

    channel = channel or ("M_perp" if cmap.split else "M")
    what, label = {("M", False): ("M", "M: scale of the acceleration limits"),
                   ("M", True): ("M (longitudinal)", "M: scale of the longitudinal limit"),
                   ("M_perp", True): ("M_perp (lateral)", "M_perp: scale of the lateral limit")}[
        (channel, cmap.split)]
    ax = plot_track(track, ax, title=title or f"{track.name}: constraint map {what}")
    M = np.asarray(getattr(cmap, channel))
    xs, ys = cmap.node_xy()
    r = float(cmap.resolution)
    norm = TwoSlopeNorm(vcenter=1.0, vmin=min(vmin, float(M.min()) - 1e-6),
                        vmax=max(vmax, float(M.max()) + 1e-6))
    im = ax.imshow(M.T, origin="lower", cmap="bwr", norm=norm, alpha=0.55,
                   extent=(xs[0] - r / 2, xs[-1] + r / 2, ys[0] - r / 2, ys[-1] + r / 2), zorder=1)
    ax.figure.colorbar(im, ax=ax, shrink=0.7, label=label)
    return ax


def plot_laps_on_track(track, references, paths, cmap=None, ax=None, *, laps=None, title=None,
                       friction=None):
    """Planned racelines (dotted) and executed paths (solid) of selected laps over the map
    (the paper's local-friction figure). friction: optional Grid of mu, shaded grey where low."""
    ax = plot_constraint_map(track, cmap, ax, title=title) if cmap is not None else plot_track(track, ax, title=title)
    if friction is not None:
        mu = np.asarray(friction.values)
        o = np.asarray(friction.origin)
        r = float(friction.resolution)
        low = np.ma.masked_where(mu >= 0.999 * mu.max(), mu)
        ax.imshow(low.T, origin="lower", cmap="Greys_r", alpha=0.35, zorder=2,
                  extent=(o[0] - r / 2, o[0] + (mu.shape[0] - 0.5) * r,
                          o[1] - r / 2, o[1] + (mu.shape[1] - 0.5) * r))
    idx = list(range(len(paths))) if laps is None else [i for i in laps if i < len(paths)]
    colors = _pyplot().cm.viridis(np.linspace(0, 1, max(len(idx), 1)))
    for c, i in zip(colors, idx):
        ref = np.vstack([references[i], references[i][:1]])
        ax.plot(ref[:, 0], ref[:, 1], ":", color=c, lw=1.2, zorder=6)
        if len(paths[i]):
            ax.plot(paths[i][:, 0], paths[i][:, 1], "-", color=c, lw=1.4, zorder=7,
                    label=f"lap {i + 1}")
    ax.legend(loc="best", fontsize=7)
    return ax


def save_adapt_figures(result, track, out_dir, friction=None) -> list:
    """convergence.png, lap_times.png, constraint_map.png, laps.png for an ``adapt.AdaptResult``."""
    from pathlib import Path

    plt = _pyplot()
    out = Path(out_dir)
    paths = []
    lap_ends = [r.generations for r in result.laps]
    for name, draw, size in (
            ("convergence.png", lambda ax: plot_convergence(result.history, result.feedback_start,
                                                             lap_ends, ax), (9, 4)),
            ("lap_times.png", lambda ax: plot_lap_times(result.laps, result.static_lap_time, ax), (7, 4)),
            ("constraint_map.png", lambda ax: plot_constraint_map(track, result.constraint_map, ax), (9, 9)),
            ("laps.png", lambda ax: plot_laps_on_track(track, result.references, result.paths,
                                                       result.constraint_map, ax, friction=friction,
                                                       laps=sorted({0, 1, 2, len(result.paths) - 1}),
                                                       title=f"{track.name}: planned (dotted) and "
                                                             f"executed laps"), (9, 9))):
        fig, ax = plt.subplots(figsize=size)
        draw(ax)
        fig.savefig(out / name, dpi=120, bbox_inches="tight")
        plt.close(fig)
        paths.append(out / name)
    return paths
