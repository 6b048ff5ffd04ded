"""The figure of ``jaxrace evaluate`` (``evaluation.png``): the path over the track coloured
by speed, the speed along s, and the limit use along s."""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxrace import formats
from jaxrace.raceline_geometry import to_world

if TYPE_CHECKING:  # annotations only: jaxrace.evaluate imports this module
    from jaxrace.evaluate import Evaluation


def plot_evaluation(evaluation: "Evaluation", track, path) -> Path:
    """Figure: the path over the track coloured by speed, speed along s, limit use along s."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    p = evaluation.profiles
    lim = evaluation.limits
    fig = Figure(figsize=(14, 5.5), layout="constrained")
    ax_map, ax_v, ax_u = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.2, 1, 1]})
    for poly, color in ((track.left_boundary, "tab:blue"), (track.right_boundary, "tab:red")):
        w = to_world(track, np.vstack([poly, poly[:1]]))
        ax_map.plot(w[:, 0], w[:, 1], color=color, lw=1.0)
    c = to_world(track, np.vstack([track.xy, track.xy[:1]]))
    ax_map.plot(c[:, 0], c[:, 1], "--", color="0.6", lw=0.7)
    speed = p["v_own"] if p["v_own"] is not None else p["v_opt"]
    xy = p["xy"]
    sc = ax_map.scatter(xy[:, 0], xy[:, 1], c=speed, s=4, cmap="viridis")
    fig.colorbar(sc, ax=ax_map, label="speed [m/s]" + ("" if p["v_own"] is not None else " (optimal)"))
    ax_map.plot(*xy[0], "ko", ms=4)
    ax_map.set_aspect("equal")
    ax_map.set_xlabel("x [m]")
    ax_map.set_ylabel("y [m]")
    own = evaluation.lap_time_own_s
    ax_map.set_title(f"{getattr(track, 'name', '')}: own {own:.3f} s, optimal "
                     f"{evaluation.lap_time_optimal_s:.3f} s" if math.isfinite(own) else
                     f"{getattr(track, 'name', '')}: optimal {evaluation.lap_time_optimal_s:.3f} s")
    s = p["s"]
    if p["v_own"] is not None:
        ax_v.plot(s, p["v_own"], label="own profile")
    ax_v.plot(s, p["v_opt"], label=f"time-optimal ({lim['friction']} limits)")
    ax_v.axhline(lim["v_max"], color="0.5", ls=":", lw=0.8, label="v_max")
    ax_v.set_xlabel("s [m]")
    ax_v.set_ylabel("speed [m/s]")
    ax_v.legend(fontsize=8)
    if p["v_own"] is not None:
        ax_u.plot(s, np.abs(p["a_par_own"]) / lim["a_par"], label="|a_par| / a_par")
        ax_u.plot(s, np.abs(p["a_perp_own"]) / lim["a_perp"], label="|a_perp| / a_perp")
        ax_u.plot(s, p["v_own"] / lim["v_max"], label="v / v_max")
        ax_u.set_title("limit use of the own profile")
    else:
        ax_u.plot(s, p["v_opt"] ** 2 * np.abs(p["kappa"]) / lim["a_perp"], label="|a_perp| / a_perp")
        ax_u.plot(s, p["v_opt"] / lim["v_max"], label="v / v_max")
        ax_u.set_title("limit use of the time-optimal profile")
    ax_u.axhline(1.0, color="k", lw=0.8)
    ax_u.set_xlabel("s [m]")
    ax_u.set_ylabel("ratio")
    ax_u.legend(fontsize=8)
    path = Path(path)
    with formats.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path
