"""Static raceline on the five shared F1TENTH maps against the minimum-time optimum (issue 5).

For each map: ``jaxrace optimize --n-control auto`` (``jaxrace.problem.suggest_resolution``:
a control point per 2 m or per 30 deg of turning, 35 samples per point) (a_par 5, a_perp 7 m/s^2 separate bounds, v_max 10 m/s, 0.3 m margin), the
dense-checked lap time, feasibility, generations and wall time, beside the CasADi
minimum-time OCP of a point mass with the same limits, the same walls (the map's signed
distance) and the same steering limit kappa_max (computed here, in the same process),
and the reference figures of the issue. Writes
benchmarks/results/static_maps.json and .md.

    python benchmarks/static_maps.py [--maps f1_aut wall1 ...] [--generations N]
        [--generated wiggle lobes] [--length 350]

``--generated SHAPE ...`` adds closed tracks made here (``generated_track``: a radius
``r(phi)`` of a few harmonics scaled to ``--length`` m, 0.9 m either side; no file) with the
OCP on the same width corridor; their rows replace rows of the same name in the results
(``--maps`` with no name runs only the generated tracks).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from jaxrace import export, optimize, plots
from jaxrace.baselines.mintime import mintime
from jaxrace.baselines.speed_profile import centerline_result
from jaxrace.config import load
from jaxrace.problem import RacelineProblem, suggest_resolution
from jaxrace.track import Track

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("JAXRACE_SHARED_TRACKS", ROOT.parent / "shared" / "tracks"))
#: Issue 5's independently computed optimum and centerline figures [s].
REFERENCE = {"f1_aut": (13.92, 17.60), "wall1": (12.65, 17.26), "Operngasse_9": (6.05, 8.06),
             "levine": (9.57, 11.63), "JFR_racingv5": (12.04, 16.38)}


#: Generated shapes: harmonics (k, cos amplitude, sin amplitude) of r(phi) / R0.
SHAPES = {
    "lobes": [(3, 0.22, 0.0), (5, 0.0, 0.08), (7, 0.04, 0.0)],     # tightest radius 6.9 m at 350 m
    "wiggle": [(2, 0.25, 0.05), (6, 0.0, 0.07), (9, 0.03, 0.02)],  # tightest radius 3.7 m at 350 m
}


def generated_track(shape: str, length: float, half_width: float = 0.9, n: int = 2000) -> Track:
    """A closed track of ``length`` m: centerline r(phi) (``SHAPES``), constant widths."""
    phi = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    r = np.ones_like(phi)
    for k, a, b in SHAPES[shape]:
        r += a * np.cos(k * phi) + b * np.sin(k * phi)
    xy = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
    xy *= length / np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1).sum()
    w = np.full(n, half_width)
    return Track.from_arrays(xy, w, w, name=f"gen_{shape}_{int(round(length))}")


def _num(value, fmt: str, unit: str = "") -> str:
    """A table cell: the number formatted, or "-" where there is none."""
    return "-" if value is None else f"{value:{fmt}}{unit}"


def markdown(rows: list) -> list:
    """The table of static_maps.md (one line per row)."""
    lines = ["| map | length [m] | ours [s] | before the IPOPT polish [s] | control points | feasible | "
             "OCP (kappa_max) here [s] | gap | issue optimum [s] | gap | centerline [s] | "
             "generations | wall [s] (IPOPT) | wall per m [s] |",
             "| --- |" + " --- |" * 13]
    for r in rows:
        nlp = r.get("nlp_start_lap_time_s")
        lines.append(f"| {r['map']} | {r['length_m']:.0f} | {r['lap_time_s']:.3f} | "
                     f"{_num(nlp, '.3f')} | {r['n_control']} -> {r.get('nlp_n_control') or r['n_control']} | "
                     f"{r['feasible']} | {r['ocp_lap_time_s']:.3f} ({r.get('ocp_walls', 'sdf')}) | "
                     f"{r['gap_to_ocp_pct']:+.2f} % | {_num(r['issue_optimum_s'], '.2f')} | "
                     f"{_num(r['gap_to_issue_optimum_pct'], '+.1f', ' %')} | "
                     f"{r['centerline_lap_time_s']:.2f} | {r['generations']} | {r['wall_s']:.0f} "
                     f"({_num(r.get('nlp_wall_s'), '.0f')}) | {r['wall_s'] / r['length_m']:.2f} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="*", default=list(REFERENCE))
    ap.add_argument("--generations", type=int, default=300)
    ap.add_argument("--polish-steps", type=int, default=5000)
    ap.add_argument("--nlp-refine", type=int, default=4, help="optimizer.nlp_refine (0: no IPOPT polish)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "static_maps"))
    ap.add_argument("--generated", nargs="*", default=[], choices=list(SHAPES))
    ap.add_argument("--length", type=float, default=350.0, help="length of generated tracks [m]")
    args = ap.parse_args()
    rows = []
    tracks = [(name, lambda name=name: Track.from_map(SHARED / f"{name}.yaml"), "sdf")
              for name in args.maps]
    tracks += [(f"gen_{s}_{int(round(args.length))}", lambda s=s: generated_track(s, args.length),
                "widths") for s in args.generated]
    for name, make, walls in tracks:
        track = make()
        n_control, n_samples = suggest_resolution(track)
        config = load(None, {"vehicle": {"v_max": 10.0, "a_par": 5.0, "a_perp": 7.0, "margin": 0.3},
                             "optimizer": {"generations": args.generations,
                                           "polish_steps": args.polish_steps,
                                           "nlp_refine": args.nlp_refine,
                                           "n_control": n_control, "n_samples": n_samples}})
        t0 = time.perf_counter()
        problem = RacelineProblem.create(config, track)
        result = optimize.optimize(problem)
        wall = time.perf_counter() - t0
        run_dir = Path(args.out) / name
        export.write_raceline(result, track, run_dir)
        plots.save_raceline_figures(result, track, run_dir)
        t0 = time.perf_counter()
        # a generated track's sdf is its width corridor; "widths" gives the OCP the same walls
        # without a CasADi interpolant over a 100 m x 100 m grid (minutes to build)
        ocp = mintime(track, margin=0.3, walls=walls, kappa_max=config.vehicle.kappa_max)
        ocp_wall = time.perf_counter() - t0
        centre = centerline_result(track).lap_time
        print(f"{name}: ours {result.lap_time:.3f} s in {wall:.1f} s, OCP {ocp.lap_time:.3f} s",
              flush=True)
        ref_opt, ref_centre = REFERENCE.get(name, (None, None))
        row = dict(map=name, length_m=track.length, wall_per_metre_s=wall / track.length,
                   ocp_walls=walls, n_control=config.optimizer.n_control,
                   n_samples=config.optimizer.n_samples,
                   lap_time_s=result.lap_time, feasible=result.check.feasible,
                   min_clearance_m=result.check.min_clearance, initial_lap_time_s=result.initial_lap_time,
                   best_cost_after_cmaes=float(result.history.min()) if result.history.size else None,
                   generations=result.generations, evaluations=result.evaluations, wall_s=wall,
                   nlp_n_control=None if result.nlp is None else result.nlp.spec.n_control,
                   nlp_start_lap_time_s=None if result.nlp is None else result.nlp.start_lap_time,
                   nlp_wall_s=None if result.nlp is None else result.nlp.wall_time,
                   ocp_lap_time_s=ocp.lap_time, ocp_wall_s=ocp_wall, centerline_lap_time_s=centre,
                   issue_optimum_s=ref_opt, issue_centerline_s=ref_centre,
                   gap_to_ocp_pct=100 * (result.lap_time / ocp.lap_time - 1),
                   gap_to_issue_optimum_pct=None if ref_opt is None else 100 * (result.lap_time / ref_opt - 1))
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    old = json.loads((out / "static_maps.json").read_text()) if (out / "static_maps.json").is_file() else []
    names = {r["map"] for r in rows}
    rows = [r for r in old if r["map"] not in names] + rows   # a rerun replaces its rows only
    (out / "static_maps.json").write_text(json.dumps(rows, indent=2))
    lines = markdown(rows)
    (out / "static_maps.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
