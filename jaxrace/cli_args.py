"""Arguments the ``jaxrace`` commands share: the track source, the config flags, the
output folder, argparse types, and the track and config they resolve to."""
from __future__ import annotations

import argparse

from jaxrace.run_options import parse_start
from jaxrace.track import DEFAULT_TRACK, Track, TrackError, builtin_names

_STRICT = [False]   # set by main() from --strict


def load_track(path: str, reverse: bool = False, start: str | None = None,
               strict: bool | None = None) -> Track:
    """Track from a CSV, a map YAML or a built-in name (CLI helper; ``--reverse``/``--start``
    apply to maps only; ``strict``: refuse widths that fold over instead of narrowing them,
    default the ``--strict`` flag of the command being run)."""
    strict = _STRICT[0] if strict is None else strict
    is_map = path.lower().endswith((".yaml", ".yml"))
    if (reverse or start is not None) and not is_map:
        raise TrackError(f"{path}: --reverse and --start apply to map YAML files only")
    if is_map:
        return Track.from_map(path, reverse=reverse, start=parse_start(start), strict=strict)
    return Track.load(path, strict=strict)


def _add_track_source(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", nargs="?", default=DEFAULT_TRACK,
                   help=f"centerline CSV, map_server YAML or built-in name "
                        f"({', '.join(builtin_names())}; default {DEFAULT_TRACK})")
    p.add_argument("--reverse", action="store_true",
                   help="map only: drive clockwise (default counter-clockwise)")
    p.add_argument("--start", default=None,
                   help="map only: start index or 'x,y' [m] (default: nearest to the origin)")
    p.add_argument("--strict", action="store_true",
                   help="refuse a track whose widths fold over (default: narrow them and warn)")


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="TOML or YAML config file (see config.toml of any run)")
    p.add_argument("--generations", type=int, default=None, help="CMA-ES generations")
    p.add_argument("--n-control", type=_n_control, default=None,
                   help="NURBS control points, or 'auto': from the track's length and turning "
                        "(also sets the samples; see problem.suggest_resolution)")
    p.add_argument("--seed", type=int, default=None, help="random seed")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override any config value, e.g. --set vehicle.a_perp=6.5 (repeatable)")
    p.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache (~/.cache/jaxrace)")


def _add_out_args(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument("--out", default=default, help=f"output folder (default {default})")
    p.add_argument("--resume", action="store_true", help="continue the stopped run in OUT")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in an OUT that holds an earlier run (its results are removed)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


#: Flags that are config keys: (attribute of args, section, key). They land in the config
#: (and so in the run's config.toml) with the same validation as ``--set``.
FLAG_KEYS = (("generations", "optimizer", "generations"), ("n_control", "optimizer", "n_control"),
             ("seed", "optimizer", "seed"), ("laps", "adapt", "laps"),
             ("explore", "adapt", "explore"), ("scenario", "adapt", "scenario"))


def config_from_args(args):
    """Config from ``--config``, then ``--set``, then the flags (ConfigError on bad values)."""
    from jaxrace import config as config_mod

    overrides = config_mod.parse_overrides(args.set)
    for flag, section, key in FLAG_KEYS:
        value = getattr(args, flag, None)
        if value is not None and value != "auto":
            overrides.setdefault(section, {})[key] = value
    config = config_mod.load(args.config, overrides)
    if config.optimizer.dtype == "float64":
        import jax
        jax.config.update("jax_enable_x64", True)  # the run is what its config says
    return config


def _print_written(out, paths) -> None:
    """One line naming the files a command wrote to ``out``."""
    print(f"wrote {', '.join(sorted(p.name for p in paths))} to {out}")


def _n_control(text: str):
    """argparse type of --n-control: a positive integer or 'auto'."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or 'auto', got {text!r}") from None


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _finite_nonnegative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value >= 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value
