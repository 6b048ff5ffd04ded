"""``jaxrace track info|plot``: inspect and plot a track."""
from __future__ import annotations

import json

from jaxrace.cli_args import _add_track_source, load_track
from jaxrace.track import TrackError


def cmd_track_info(args) -> int:
    """Print length, widths and tightest turn radius of a track."""
    track = load_track(args.path, args.reverse, args.start)
    info = track.summary()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"track:        {info['name']}  ({info['source']})")
    print(f"points:       {info['points']} (mean spacing {track.length / track.n_points:.3f} m)")
    print(f"length:       {info['length_m']:.2f} m")
    print(f"width:        min {info['width_min_m']:.2f} m, median {info['width_median_m']:.2f} m, "
          f"max {info['width_max_m']:.2f} m")
    print(f"tightest turn radius: {info['min_turn_radius_m']:.2f} m")
    print(f"direction:    {info['direction']}")
    if any(info.get("origin_world_m") or []):
        x, y = info["origin_world_m"]
        print(f"local frame:  origin at world ({x:.1f}, {y:.1f}) m (exports are in world coordinates)")
    rep = info.get("repairs") or {}
    if rep.get("count"):
        print(f"repaired:     {rep['count']} widths narrowed, largest {rep.get('max_change_m', 0):.3f} m "
              f"near s = {rep.get('s_m', 0):.1f} m (--strict refuses instead)")
    return 0


def cmd_track_plot(args) -> int:
    """Save a plot of the track (walls, centerline, start, direction)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxrace.plots import plot_track

    track = load_track(args.path, args.reverse, args.start)
    fig, ax = plt.subplots(figsize=(9, 9))
    plot_track(track, ax, show_sdf=args.sdf)
    try:
        fig.savefig(args.output, dpi=args.dpi, bbox_inches="tight")
    except (OSError, ValueError) as exc:
        raise TrackError(f"{args.output}: cannot write the plot ({exc})") from None
    finally:
        plt.close(fig)
    print(f"wrote {args.output}")
    return 0


def add_track_commands(sub) -> None:
    """``jaxrace track info|plot``."""
    track = sub.add_parser("track", help="inspect and plot tracks")
    tsub = track.add_subparsers(dest="track_command", metavar="{info,plot}", required=True)
    info = tsub.add_parser("info", help="length, widths and tightest turn of a track")
    _add_track_source(info)
    info.add_argument("--json", action="store_true", help="print the figures as JSON")
    info.set_defaults(func=cmd_track_info)
    plot = tsub.add_parser("plot", help="plot a track to an image file")
    _add_track_source(plot)
    plot.add_argument("-o", "--output", required=True, help="output image (e.g. out.png)")
    plot.add_argument("--sdf", action="store_true", help="shade the signed-distance grid")
    plot.add_argument("--dpi", type=int, default=120)
    plot.set_defaults(func=cmd_track_plot)
