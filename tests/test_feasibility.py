"""The independent check of a raceline: exported CSV against the map's pixel edges and its own
finite differences, computed here without any of jaxrace's geometry."""
import json

import numpy as np
import pytest
import yaml
from PIL import Image
from scipy.spatial import cKDTree

from jaxrace.cli import main
from jaxrace.formats import read_tum_csv


def pixel_edge_clearance(points: np.ndarray, map_yaml) -> np.ndarray:
    """(N,) distance [m] of world points to the nearest non-free pixel square of a ROS map."""
    meta = yaml.safe_load(open(map_yaml))
    res = float(meta["resolution"])
    ox, oy = meta["origin"][:2]
    img = np.asarray(Image.open(map_yaml.parent / meta["image"]).convert("L"), float)
    occupancy = (255.0 - img) / 255.0 if not meta.get("negate", 0) else img / 255.0
    blocked = ~(occupancy < float(meta.get("free_thresh", 0.196)))
    h = blocked.shape[0]
    rows, cols = np.nonzero(blocked)
    cx, cy = ox + (cols + 0.5) * res, oy + (h - rows - 0.5) * res
    _, idx = cKDTree(np.c_[cx, cy]).query(points, k=16)
    ex = np.maximum(np.abs(points[:, :1] - cx[idx]) - res / 2, 0.0)
    ey = np.maximum(np.abs(points[:, 1:] - cy[idx]) - res / 2, 0.0)
    return np.hypot(ex, ey).min(axis=1)


def fd_ratios(rl, a_par=5.0, a_perp=7.0, v_max=10.0):
    """Largest limit ratios of a closed raceline table from finite differences of its points."""
    p = np.c_[rl.x, rl.y]
    prv, nxt = np.roll(p, 1, 0), np.roll(p, -1, 0)
    a, b, c = (np.linalg.norm(p - prv, axis=1), np.linalg.norm(nxt - p, axis=1),
               np.linalg.norm(nxt - prv, axis=1))
    cross = (p[:, 0] - prv[:, 0]) * (nxt[:, 1] - prv[:, 1]) - (p[:, 1] - prv[:, 1]) * (nxt[:, 0] - prv[:, 0])
    kappa = 2.0 * cross / (a * b * c)                                 # circle through 3 points
    v = rl.vx
    ax = (np.roll(v, -1) ** 2 - v ** 2) / (2.0 * b)
    return (np.max(np.abs(v * v * kappa)) / a_perp, np.max(np.abs(ax)) / a_par, np.max(v) / v_max)


@pytest.mark.parametrize("name,budget", [("Operngasse_9", ["--generations", "60"]),
                                          ("f1_aut", ["--generations", "30",
                                                      "--set", "optimizer.polish_steps=2000"])])
def test_exported_raceline_keeps_the_margin_to_pixel_edges(shared_tracks, tmp_path, name, budget):
    map_yaml = shared_tracks / f"{name}.yaml"
    assert main(["optimize", str(map_yaml), "--n-control", "auto", "--out", str(tmp_path),
                 "--no-plots", *budget]) == 0
    info = json.loads((tmp_path / "summary.json").read_text())
    assert info["feasible"], info["violations"]
    rl = read_tum_csv(tmp_path / "raceline.csv")
    clearance = pixel_edge_clearance(np.c_[rl.x, rl.y], map_yaml)
    assert round(float(clearance.min()), 3) >= 0.300, (float(clearance.min()), int((clearance < 0.3).sum()))
    # the summary's clearance is the one measured against the pixel edges (to a millimetre)
    assert abs(info["min_clearance_m"] - float(clearance.min())) < 2e-3
    for ratio in fd_ratios(rl):
        assert round(float(ratio), 3) <= 1.000, fd_ratios(rl)


def test_utm_origin_gives_the_same_lap_time(tmp_path):
    """float32 at any map origin: the demo track shifted to UTM-like coordinates has the same
    first curve and lap time as at the origin, and its export is back in world coordinates."""
    from jaxrace.track import Track

    kidney = Track.builtin("kidney")
    shift = np.array([600000.0, 5340000.0])

    def write(path, offset):  # the same file layout and digits at both origins
        path.write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n" + "\n".join(
            f"{x + offset[0]:.4f},{y + offset[1]:.4f},{wr:.4f},{wl:.4f}"
            for (x, y), wr, wl in zip(kidney.xy, kidney.w_right, kidney.w_left)) + "\n")
        return path

    far = write(tmp_path / "far.csv", shift)
    # the far track's local frame is its bounding-box centre rounded to whole metres; the
    # near copy sits where that frame puts it, so both runs see the same local numbers
    local = Track.from_csv(far).origin_world - shift
    assert np.all(np.abs(local) <= 1.0)
    near_csv = write(tmp_path / "near.csv", -local)
    budget = ["--generations", "30", "--set", "optimizer.polish_steps=500", "--no-plots"]
    assert main(["optimize", str(near_csv), "--out", str(tmp_path / "near"), *budget]) == 0
    assert main(["optimize", str(far), "--out", str(tmp_path / "far"), *budget]) == 0
    near = json.loads((tmp_path / "near" / "summary.json").read_text())
    away = json.loads((tmp_path / "far" / "summary.json").read_text())
    # the same first curve and the same time scaling of it (float32 on local coordinates) ...
    assert away["initial_lap_time_s"] == pytest.approx(near["initial_lap_time_s"], rel=1e-4)
    # ... and the optimised lines agree as closely as two runs on tracks 1e-9 m apart can:
    # CMA-ES amplifies such differences into another path of the search (after 30 generations
    # 0.6 % on earlier CI hosts, 1.4 % on an AMD EPYC host without AVX-512: the last bits
    # depend on the CPU); before the local frame the far run gave 381.6 s, clearance -1.04 m
    assert away["feasible"] and away["lap_time_s"] == pytest.approx(near["lap_time_s"], rel=0.03)
    rl = read_tum_csv(tmp_path / "far" / "raceline.csv")
    assert np.all(np.abs(np.c_[rl.x, rl.y] - shift).max(axis=0) < 50.0)   # world coordinates
