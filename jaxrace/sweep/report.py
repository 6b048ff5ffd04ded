"""The tables and figures of a sweep: ``laps.csv``, ``summary.csv``, ``summary.md``, plots.

Definitions (per cell):

- ``static_lap_s``: the static raceline's dense-checked planned lap time (the reference of
  the gains, finite even where the static raceline crashes on the scenario);
- ``best_lap_s`` / ``last_lap_s``: the fastest completed lap / the last lap (inf: not
  completed); ``gain_pct = 100 (static - best) / static``;
- ``oracle_gap_pct = 100 (executed - oracle) / oracle`` per lap (the summary: of the best
  lap); NaN where there is no oracle (``--no-oracle`` or a failed solve);
- ``settled_lap``: the first lap from which every lap is completed and within 1 % of the
  last lap (empty if the last lap did not complete).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

LAP_COLUMNS = ("track", "scenario", "seed", "setting", "lap", "planned_lap_time_s",
               "executed_lap_time_s", "max_e_hat_m", "crashed", "spun", "map_min", "map_max",
               "mpc_slip_mu", "sighting", "oracle_gap_pct")
SUMMARY_COLUMNS = ("track", "scenario", "seed", "setting", "laps", "static_lap_s", "best_lap_s",
                   "last_lap_s", "gain_pct", "oracle_lap_s", "oracle_gap_pct", "crashes",
                   "settled_lap")
SETTLE_TOL = 0.01


def csv_value(v) -> str:
    """One CSV field: bools lower case, floats with 6 decimals, inf/nan spelled out, None empty."""
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v)).lower()
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, str):
        return v
    v = float(v)
    if math.isfinite(v):
        return f"{v:.6f}"
    return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")


def csv_text(rows: Sequence[dict], columns: Sequence[str]) -> str:
    """CSV text of ``rows`` (dicts) with a header line."""
    lines = [",".join(columns)] + [",".join(csv_value(r.get(c)) for c in columns) for r in rows]
    return "\n".join(lines) + "\n"


def gap_pct(lap_time: float, oracle: float | None) -> float:
    """Gap of a lap time to the oracle [%] (inf for a lap not completed, NaN without oracle)."""
    if oracle is None or not math.isfinite(oracle) or oracle <= 0:
        return math.nan
    return 100.0 * (lap_time - oracle) / oracle


def lap_rows(cells, laps: dict, oracles: dict) -> list[dict]:
    """The rows of ``laps.csv``: one per cell and lap, cells in sweep order.

    Args:
      cells: the Cells; laps: ``{cell.id: [lap dict (RECORD_FIELDS)]}``;
      oracles: ``{(track, scenario): lap time or None}``.
    """
    rows = []
    for c in cells:
        oracle = oracles.get((c.track, c.scenario))
        for r in laps.get(c.id, []):
            rows.append({"track": c.track, "scenario": c.scenario, "seed": c.seed,
                         "setting": c.setting, "lap": int(r["lap"]),
                         "planned_lap_time_s": float(r["planned_lap_time"]),
                         "executed_lap_time_s": float(r["executed_lap_time"]),
                         "max_e_hat_m": float(r["max_e_hat"]), "crashed": bool(r["crashed"]),
                         "spun": bool(r.get("spun", False)),
                         "map_min": float(r["map_min"]), "map_max": float(r["map_max"]),
                         "mpc_slip_mu": float(r.get("mpc_slip_mu", math.nan)),
                         "sighting": bool(r.get("sighting", False)),
                         "oracle_gap_pct": gap_pct(float(r["executed_lap_time"]), oracle)})
    return rows


def settled_lap(executed: Sequence[float], tol: float = SETTLE_TOL):
    """First lap (1-based) from which every lap is completed and within ``tol`` of the last."""
    ex = [float(x) for x in executed]
    if not ex or not math.isfinite(ex[-1]):
        return None
    last, first = ex[-1], len(ex)
    for i in range(len(ex) - 1, -1, -1):
        if math.isfinite(ex[i]) and abs(ex[i] - last) <= tol * last:
            first = i + 1
        else:
            break
    return first


def summary_row(cell, laps: list, static: float | None, oracle: float | None) -> dict:
    """One row of ``summary.csv`` (see the module docstring)."""
    ex = [float(r["executed_lap_time"]) for r in laps]
    done = [x for x in ex if math.isfinite(x)]
    best = min(done) if done else math.inf
    static = math.nan if static is None else float(static)
    return {"track": cell.track, "scenario": cell.scenario, "seed": cell.seed,
            "setting": cell.setting, "laps": len(laps), "static_lap_s": static,
            "best_lap_s": best if laps else math.nan, "last_lap_s": ex[-1] if ex else math.nan,
            "gain_pct": 100.0 * (static - best) / static if done and static > 0 else math.nan,
            "oracle_lap_s": math.nan if oracle is None else float(oracle),
            "oracle_gap_pct": gap_pct(best, oracle) if laps else math.nan,
            "crashes": int(sum(bool(r["crashed"]) for r in laps)), "settled_lap": settled_lap(ex)}


def summary_rows(cells, laps: dict, statics: dict, oracles: dict) -> list[dict]:
    """``summary.csv`` rows, one per cell (``statics``: {cell.id: static lap time})."""
    return [summary_row(c, laps.get(c.id, []), statics.get(c.id), oracles.get((c.track, c.scenario)))
            for c in cells]


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "-"
    v = float(v)
    if math.isnan(v):
        return "-"
    if math.isinf(v):
        return "no lap"
    return f"{v:.{digits}f}"


def _spread(values, digits: int = 3) -> str:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return "-" if not values else "no lap"
    mean = float(np.mean(finite))
    if len(values) == 1:
        return _fmt(mean, digits)
    return f"{_fmt(mean, digits)} ({_fmt(min(finite), digits)}-{_fmt(max(finite), digits)})"


def summary_markdown(rows: Sequence[dict], title: str = "jaxrace sweep",
                     oracle_walls: str = "the planner's margin, from the track's widths") -> str:
    """A short Markdown table: one line per (track, scenario, setting), mean over the seeds
    (min-max in brackets where there are several); ``oracle_walls`` says in the footnote
    which corridor the oracle had (``sweep.oracle.describe``)."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["track"], r["scenario"], r["setting"]), []).append(r)
    with_setting = len({k[2] for k in groups}) > 1
    head = ["track", "scenario"] + (["setting"] if with_setting else []) + \
        ["seeds", "laps", "static [s]", "best [s]", "last [s]", "gain %", "oracle [s]", "gap %",
         "crashes", "settled lap"]
    lines = [f"# {title}", "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for (track, scen, setting), rs in groups.items():
        settled = [r["settled_lap"] for r in rs if r["settled_lap"] is not None]
        cells = [track, scen] + ([setting] if with_setting else []) + [
            str(len(rs)), str(max(r["laps"] for r in rs)), _spread([r["static_lap_s"] for r in rs]),
            _spread([r["best_lap_s"] for r in rs]), _spread([r["last_lap_s"] for r in rs]),
            _spread([r["gain_pct"] for r in rs], 1), _fmt(rs[0]["oracle_lap_s"]),
            _spread([r["oracle_gap_pct"] for r in rs], 1), str(sum(r["crashes"] for r in rs)),
            (str(max(settled)) if settled else "-")]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "gain: static planned lap -> best executed lap; gap: best lap to the minimum-time "
              f"OCP on the true friction (walls less {oracle_walls}); settled: first lap within 1 % "
              "of the last for good (the worst seed)."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- figures

def _series(cells, laps: dict):
    """{(track, scenario, setting): (lap numbers, (seeds, L) executed times, NaN for none)}."""
    out: dict = {}
    for c in cells:
        rs = laps.get(c.id, [])
        out.setdefault((c.track, c.scenario, c.setting), []).append(
            [float(r["executed_lap_time"]) for r in rs])
    series = {}
    for key, runs in out.items():
        n = max((len(r) for r in runs), default=0)
        arr = np.full((len(runs), n), np.nan)
        for i, r in enumerate(runs):
            arr[i, :len(r)] = np.where(np.isfinite(r), r, np.nan)
        series[key] = (np.arange(1, n + 1), arr)
    return series


def plot_lap_times(cells, laps: dict, oracles: dict, tracks: Sequence[str]):
    """Executed lap time over laps: one panel per track, a line per scenario (and setting),
    the mean over the seeds with their min-max band; the oracle dashed."""
    from jaxrace.plots import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, len(tracks), figsize=(6 * len(tracks), 4.2), squeeze=False)
    series = _series(cells, laps)
    settings = sorted({k[2] for k in series})
    for ax, track in zip(axes[0], tracks):
        colors = iter(plt.cm.tab10(np.linspace(0, 1, 10)))
        for (t, scen, setting), (x, arr) in series.items():
            if t != track or arr.size == 0:
                continue
            color = next(colors, "k")
            label = scen if len(settings) == 1 else f"{scen} / {setting}"
            with np.errstate(all="ignore"):
                import warnings
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mean, lo, hi = np.nanmean(arr, 0), np.nanmin(arr, 0), np.nanmax(arr, 0)
            ax.plot(x, mean, "o-", ms=3, color=color, label=label)
            if arr.shape[0] > 1:
                ax.fill_between(x, lo, hi, color=color, alpha=0.2, lw=0)
            oracle = oracles.get((t, scen))
            if oracle is not None and math.isfinite(oracle):
                ax.axhline(oracle, color=color, ls="--", lw=0.8)
        ax.set_title(f"{track} (dashed: oracle; gaps: no seed completed the lap)", fontsize=10)
        ax.set_xlabel("lap")
        ax.set_ylabel("executed lap time [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_gains(rows: Sequence[dict], tracks: Sequence[str]):
    """Gain % (static -> best lap) per track and scenario as bars (mean over the seeds,
    min-max as error bars)."""
    from jaxrace.plots import _pyplot

    plt = _pyplot()
    keys = []
    for r in rows:
        k = (r["scenario"], r["setting"])
        if k not in keys:
            keys.append(k)
    settings = {k[1] for k in keys}
    fig, ax = plt.subplots(figsize=(max(6, 1.8 * len(tracks) * max(len(keys), 1) ** 0.5), 4.2))
    width = 0.8 / max(len(keys), 1)
    for j, (scen, setting) in enumerate(keys):
        means, err = [], [[], []]
        for track in tracks:
            g = [r["gain_pct"] for r in rows if r["track"] == track and r["scenario"] == scen
                 and r["setting"] == setting and math.isfinite(r["gain_pct"])]
            m = float(np.mean(g)) if g else np.nan
            means.append(m)
            err[0].append(m - min(g) if g else 0.0)
            err[1].append(max(g) - m if g else 0.0)
        x = np.arange(len(tracks)) + (j - (len(keys) - 1) / 2) * width
        ax.bar(x, means, width, yerr=err, capsize=3,
               label=scen if len(settings) == 1 else f"{scen} / {setting}")
    ax.set_xticks(np.arange(len(tracks)), tracks)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("gain over the static raceline [%]")
    ax.set_title("closed-loop gain (best lap)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_maps(maps: dict, tracks: dict, scenarios: Sequence[str]):
    """The final constraint maps side by side: a row per track, a column per scenario
    (``maps``: {(track, scenario): ConstraintMap}, seed 0 of the first setting)."""
    from jaxrace.plots import _pyplot, plot_constraint_map

    plt = _pyplot()
    names = list(tracks)
    fig, axes = plt.subplots(len(names), len(scenarios), figsize=(5 * len(scenarios), 5 * len(names)),
                             squeeze=False)
    for i, t in enumerate(names):
        for j, s in enumerate(scenarios):
            ax = axes[i][j]
            cmap = maps.get((t, s))
            if cmap is None:
                ax.set_axis_off()
                continue
            plot_constraint_map(tracks[t], cmap, ax, title=f"{t} / {s}: {'M_perp' if cmap.split else 'M'}")
            if ax.get_legend() is not None:
                ax.get_legend().remove()
    fig.tight_layout()
    return fig
