"""Which stage of the static optimiser earns its place: CMA-ES, the optax polish, the IPOPT polish (issue 17).

On each shared map at ``--n-control auto`` (the settings of ``static_maps.py``: a_par 5, a_perp 7
m/s^2 box limits, v_max 10 m/s, 0.3 m margin), the static optimiser with the budgets below, each
from the same minimum-curvature first curve, dense-checked; wall time per variant after a
warm-up run on the same map (the compiled programs are then cached, so the times compare the
stages, not the compiles). The gap is to the CasADi minimum-time OCP of ``static_maps.json``
(same walls, limits and steering limit). Writes benchmarks/results/stage_ablation.json and .md.

    python benchmarks/stage_ablation.py [--maps f1_aut wall1 ...] [--variants default cma_only ...]
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from jaxrace import optimize
from jaxrace.config import load
from jaxrace.problem import RacelineProblem, suggest_resolution
from jaxrace.track import Track

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("JAXRACE_SHARED_TRACKS", ROOT.parent / "shared" / "tracks"))
RESULTS = ROOT / "benchmarks" / "results"
MAPS = ("f1_aut", "wall1", "Operngasse_9", "levine", "JFR_racingv5")
#: name: (CMA-ES generations, optax polish steps, ``optimizer.nlp_refine`` (0: no IPOPT
#: polish), ``optimizer.nlp_rounds``). generations >= 1 (the config's minimum): one generation of
#: CMA-ES is "no CMA-ES" (it keeps the first curve unless a sample beats it).
VARIANTS = {
    "default": (300, 5000, 4, 1),
    "default_2rounds": (300, 5000, 4, 2),
    "no_ipopt": (300, 5000, 0, 0),
    "polish_ipopt": (1, 5000, 4, 2),
    "polish_1500_ipopt": (300, 1500, 4, 2),
    "cma_ipopt": (300, 0, 4, 2),
    "cma_ipopt_1round": (300, 0, 4, 1),
    "cma_100_ipopt": (100, 0, 4, 2),
    "ipopt_only": (1, 0, 4, 2),
    "cma_only": (300, 0, 0, 0),
    "cma_only_1000": (1000, 0, 0, 0),
    "polish_only": (1, 5000, 0, 0),
    "polish_only_15000": (1, 15000, 0, 0),
    "cma_100_polish": (100, 5000, 0, 0),
    "cma_300_polish_15000": (300, 15000, 0, 0),
}


def config_for(track: Track, generations: int, polish_steps: int, nlp_refine: int,
               nlp_rounds: int):
    """The static_maps.py configuration with the given stage budgets."""
    n_control, n_samples = suggest_resolution(track)
    return load(None, {"vehicle": {"v_max": 10.0, "a_par": 5.0, "a_perp": 7.0, "margin": 0.3},
                       "optimizer": {"generations": generations, "polish_steps": polish_steps,
                                     "n_control": n_control, "n_samples": n_samples,
                                     "nlp_refine": nlp_refine, "nlp_rounds": nlp_rounds}})


def run_variant(track: Track, generations: int, polish_steps: int, nlp_refine: int,
                nlp_rounds: int) -> dict:
    """One static optimisation: lap time, feasibility, wall time [s]."""
    t0 = time.perf_counter()
    config = config_for(track, generations, polish_steps, nlp_refine, nlp_rounds)
    result = optimize.optimize(RacelineProblem.create(config, track))
    wall = time.perf_counter() - t0
    return dict(lap_time_s=float(result.lap_time), feasible=bool(result.check.feasible),
                min_clearance_m=float(result.check.min_clearance),
                cma_lap_time_s=float(result.cma_lap_time), wall_s=wall)


def markdown(rows: list, variants: list) -> str:
    lines = ["| map | " + " | ".join(variants) + " |", "| --- |" + " --- |" * len(variants)]
    for name in dict.fromkeys(r["map"] for r in rows):
        cells = []
        for v in variants:
            r = next((r for r in rows if r["map"] == name and r["variant"] == v), None)
            if r is None:
                cells.append("-")
                continue
            gap = f" ({r['gap_to_ocp_pct']:+.1f} %)" if r.get("gap_to_ocp_pct") is not None else ""
            cells.append(f"{r['lap_time_s']:.3f} s{gap}, {r['wall_s']:.0f} s"
                         + ("" if r["feasible"] else ", infeasible"))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="*", default=list(MAPS))
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args()
    ocp = {}
    static = RESULTS / "static_maps.json"
    if static.is_file():
        data = json.loads(static.read_text())
        for r in (data["rows"] if isinstance(data, dict) and "rows" in data else data):
            ocp[r["map"]] = r.get("ocp_lap_time_s")
    rows = []
    for name in args.maps:
        track = Track.from_map(SHARED / f"{name}.yaml")
        t0 = time.perf_counter()
        run_variant(track, 2, 20, 4, 1)    # warm-up: compiles every program the variants use
        print(f"{name}: warm-up {time.perf_counter() - t0:.1f} s", flush=True)
        for v in args.variants:
            row = dict(map=name, variant=v, generations=VARIANTS[v][0], polish_steps=VARIANTS[v][1],
                       nlp_refine=VARIANTS[v][2], nlp_rounds=VARIANTS[v][3],
                       **run_variant(track, *VARIANTS[v]))
            if ocp.get(name):
                row["ocp_lap_time_s"] = ocp[name]
                row["gap_to_ocp_pct"] = 100.0 * (row["lap_time_s"] / ocp[name] - 1.0)
            rows.append(row)
            print(json.dumps(row), flush=True)
        _save(rows)
    print(markdown(rows, args.variants))


def _save(rows: list) -> None:
    """Write the rows into stage_ablation.json/.md: a rerun replaces its (map, variant) rows
    only, and the table shows every variant measured so far."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "stage_ablation.json"
    mine = {(r["map"], r["variant"]) for r in rows}
    old = json.loads(path.read_text()) if path.is_file() else []
    merged = [r for r in old if (r["map"], r["variant"]) not in mine] + rows
    path.write_text(json.dumps(merged, indent=2))
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in merged)]
    (RESULTS / "stage_ablation.md").write_text(markdown(merged, variants))


if __name__ == "__main__":
    main()
