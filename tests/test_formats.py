"""Exports other F1TENTH stacks read as they are: TUM CSV, f1tenth_gym, ForzaETH JSON, map PNG.

Every round trip is checked twice: with jaxrace's own readers and with a reader that
parses the file the way the other stack does (``np.loadtxt(..., delimiter=';',
skiprows=3)`` for TUM and f1tenth_gym, the JSON keys ForzaETH's planner reads).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from jaxrace import config as config_mod
from jaxrace import formats, io, nurbs
from jaxrace.cli_export import build_parser
from jaxrace.evaluate import (ExportError, export_run, lap_time_of_samples, sample_nurbs,
                              to_local)
from jaxrace.grid import bilinear
from jaxrace.io import FileFormatError
from jaxrace.track import Track


# ----------------------------------------------------------------------------- a run folder

def _lap_time(theta, spec, n=4000):
    """Lap time of the curve's own timing at the box limits 5 / 7 / 10 (numpy, exact c', c'')."""
    import jax.numpy as jnp

    from jaxrace import timing

    cs = nurbs.evaluate(jnp.asarray(theta), spec, n)
    return float(timing.lap_time(cs.d1, cs.d2, 5.0, 7.0, 10.0))


def make_run(folder, track, *, shift=None, cmap=True):
    """A small run folder: a NURBS fitted to the centerline (no optimisation), its config,
    summary, track.csv (world) and a constraint map with a low-grip half (x > 2 in world).

    ``shift``: the curve and the map are stored in a local frame ``world - shift``."""
    folder.mkdir(parents=True, exist_ok=True)
    spec = nurbs.NurbsSpec(24)
    xy = np.asarray(track.xy)
    theta = np.asarray(nurbs.fit_to_centerline(xy, spec), np.float64)
    T = _lap_time(theta, spec)
    if shift is not None:
        theta = theta.copy()
        theta[:48] = (theta[:48].reshape(-1, 2) - shift).reshape(-1)
    nurbs.to_json(folder / "nurbs.json", theta, spec, T)
    config_mod.save(config_mod.Config(), folder / "config.toml")
    (folder / "summary.json").write_text(json.dumps({"track": "oval", "lap_time_s": T}))
    io.write_centerline_csv(folder / "track.csv", xy, track.w_right, track.w_left)
    if cmap:
        res = 0.25
        origin = xy.min(axis=0) - 2.0
        nx, ny = (np.ceil((xy.max(axis=0) + 2.0 - origin) / res).astype(int) + 1)
        X = origin[0] + res * np.arange(nx)[:, None] + 0 * np.arange(ny)[None, :]
        M = np.where(X > 2.0, 0.6, 1.0)
        o = origin - shift if shift is not None else origin
        np.savez(folder / "constraint_map.npz", M=M, V=np.full_like(M, 0.1), origin=o,
                 resolution=np.asarray(res))
    return theta, spec, T


@pytest.fixture(scope="module")
def oval():
    return Track.builtin("oval")


@pytest.fixture(scope="module")
def exported(tmp_path_factory, oval):
    run = tmp_path_factory.mktemp("run")
    theta, spec, T = make_run(run, oval)
    res = export_run(run, "all", 0.1, run / "out")
    return run, res, theta, spec, T


def _fd_heading(x, y):
    return np.arctan2(np.roll(y, -1) - np.roll(y, 1), np.roll(x, -1) - np.roll(x, 1))


def _fd_curvature(x, y):
    """Signed Menger curvature of consecutive point triplets of a closed polyline."""
    a = np.column_stack([np.roll(x, 1), np.roll(y, 1)])
    b = np.column_stack([x, y])
    c = np.column_stack([np.roll(x, -1), np.roll(y, -1)])
    u, v = b - a, c - b
    cross = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    return 2.0 * cross / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
                          * np.linalg.norm(c - a, axis=1))


# ----------------------------------------------------------------------------- TUM / f1tenth_gym

def test_tum_csv_roundtrip_own_reader_and_loadtxt(exported):
    run, res, theta, spec, T = exported
    out = run / "out"
    path = out / "raceline_tum.csv"
    lines = path.read_text().splitlines()
    assert [ln[:1] for ln in lines[:3]] == ["#", "#", "#"] and lines[3][0] != "#"
    assert lines[2] == formats.TUM_HEADER
    assert "a_par=5" in lines[1] and "a_perp=7" in lines[1] and "v_max=10" in lines[1]
    ref = sample_nurbs(theta, spec, T, 0.1)
    n = len(ref.s)
    assert res.info["points"] == n
    # the stack's reader: np.loadtxt(delimiter=';', skiprows=3) gets every point
    a = np.loadtxt(path, delimiter=";", skiprows=3)
    assert a.shape == (n, 7)
    np.testing.assert_allclose(a[:, 1], ref.x, atol=1e-6)
    np.testing.assert_allclose(a[:, 2], ref.y, atol=1e-6)
    np.testing.assert_allclose(a[:, 5], ref.vx, rtol=1e-12)
    # jaxrace's reader: psi back to the heading, everything exact
    back = formats.read_tum_csv(path)
    np.testing.assert_allclose(back.x, ref.x, atol=1e-9)
    np.testing.assert_allclose(np.cos(back.psi - ref.psi), 1.0, atol=1e-12)
    # same lap time from the file as from the export, and ~ the run's T
    length = res.info["length_m"]
    lap_file = lap_time_of_samples(a[:, 0], a[:, 5], length)
    assert lap_file == pytest.approx(res.info["lap_time_samples_s"], rel=1e-12)
    assert lap_file == pytest.approx(T, rel=1e-3)
    # TUM psi: [-pi, pi), 0 = north: psi + pi/2 is the heading of the points
    psi = a[:, 3]
    assert np.all(psi >= -np.pi) and np.all(psi < np.pi)
    h_fd = _fd_heading(a[:, 1], a[:, 2])
    err = np.abs(formats.wrap_angle(psi + np.pi / 2 - h_fd))
    assert err.max() < 2e-3
    # kappa agrees with the curvature of consecutive exported points
    k_fd = _fd_curvature(a[:, 1], a[:, 2])
    assert np.abs(a[:, 4] - k_fd).max() < 0.02 * np.abs(a[:, 4]).max() + 1e-3
    # ax = v dv/ds of the exported speeds (central differences)
    ds = length / n
    ax_fd = a[:, 5] * (np.roll(a[:, 5], -1) - np.roll(a[:, 5], 1)) / (2 * ds)
    assert np.abs(a[:, 6] - ax_fd).max() < 0.1 * np.abs(a[:, 6]).max() + 1e-3


def test_f1tenth_gym_file_is_the_tum_file_under_its_name(exported):
    run, res, theta, spec, T = exported
    out = run / "out"
    gym = out / "oval_raceline.csv"       # Track.from_track_name looks for <track>_raceline.csv
    assert gym.read_bytes() == (out / "raceline_tum.csv").read_bytes()
    # Raceline.from_raceline_file: np.loadtxt(delimiter=";", skiprows=3).astype(np.float32)
    w = np.loadtxt(gym, delimiter=";", skiprows=3).astype(np.float32)
    assert w.shape[1] == 7
    ref = sample_nurbs(theta, spec, T, 0.1)
    np.testing.assert_allclose(w[:, 1], ref.x, atol=1e-5)
    np.testing.assert_allclose(w[:, 2], ref.y, atol=1e-5)
    # the older example config: wpt_rowskip 3, wpt_delim ';', x/y/theta/v in columns 1/2/3/5
    conf = dict(wpt_delim=";", wpt_rowskip=3, wpt_xind=1, wpt_yind=2, wpt_vind=5)
    wp = np.loadtxt(gym, delimiter=conf["wpt_delim"], skiprows=conf["wpt_rowskip"])
    assert len(wp) == len(ref.s)
    np.testing.assert_allclose(wp[:, conf["wpt_vind"]], ref.vx, rtol=1e-12)


def test_write_tum_csv_rejects_bad_tables(tmp_path):
    n = 20
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    good = formats.RacelineSamples(t, np.cos(t), np.sin(t), t, np.ones(n), np.ones(n), np.zeros(n))
    formats.write_tum_csv(tmp_path / "ok.csv", good, "id\nwith newline", "ggv")
    assert len((tmp_path / "ok.csv").read_text().splitlines()) == n + 3
    with pytest.raises(ValueError, match="non-finite"):
        formats.write_tum_csv(tmp_path / "bad.csv", good._replace(vx=np.full(n, np.nan)), "a", "b")
    with pytest.raises(ValueError, match="lengths"):
        formats.write_tum_csv(tmp_path / "bad.csv", good._replace(vx=np.ones(3)), "a", "b")
    assert not (tmp_path / "bad.csv").exists()
    assert not list(tmp_path.glob(".*.tmp"))        # no temporary left behind


# ----------------------------------------------------------------------------- ForzaETH

def test_forzaeth_json_roundtrip_and_stack_keys(exported, oval):
    run, res, theta, spec, T = exported
    path = run / "out" / "global_waypoints.json"
    doc = json.loads(path.read_text())
    assert set(doc) == set(formats.FORZAETH_KEYS)          # read_global_waypoints needs all nine
    wp = doc["global_traj_wpnts_iqp"]["wpnts"]             # what ForzaETH's nodes read
    assert all(set(w) == set(formats.WPNT_FIELDS) for w in wp)
    assert [w["id"] for w in wp] == list(range(len(wp)))
    assert doc["global_traj_wpnts_iqp"]["header"] == {"stamp": {"sec": 0, "nanosec": 0},
                                                     "frame_id": "map"}
    ref = sample_nurbs(theta, spec, T, 0.1)
    xy = np.array([(w["x_m"], w["y_m"]) for w in wp])
    np.testing.assert_allclose(xy[:, 0], ref.x, atol=1e-6)
    np.testing.assert_allclose(xy[:, 1], ref.y, atol=1e-6)
    assert doc["est_lap_time"]["data"] == pytest.approx(T, rel=1e-12)
    s = np.array([w["s_m"] for w in wp])
    vx = np.array([w["vx_mps"] for w in wp])
    assert lap_time_of_samples(s, vx, res.info["length_m"]) == pytest.approx(
        res.info["lap_time_samples_s"], rel=1e-12)
    # psi_rad: heading from +x (TUM psi + pi/2), kappa positive left
    psi = np.array([w["psi_rad"] for w in wp])
    assert np.abs(formats.wrap_angle(psi - _fd_heading(xy[:, 0], xy[:, 1]))).max() < 2e-3
    kap = np.array([w["kappa_radpm"] for w in wp])
    assert np.abs(kap - _fd_curvature(xy[:, 0], xy[:, 1])).max() < 0.02 * np.abs(kap).max() + 1e-3
    tum = np.loadtxt(run / "out" / "raceline_tum.csv", delimiter=";", skiprows=3)
    np.testing.assert_allclose(np.cos(psi - (tum[:, 3] + np.pi / 2)), 1.0, atol=1e-12)
    # the raceline was fitted to the centerline: walls at about the widths, offset about 0
    d_r = np.array([w["d_right"] for w in wp])
    d_l = np.array([w["d_left"] for w in wp])
    d_m = np.array([w["d_m"] for w in wp])
    assert np.abs(d_m).max() < 0.1
    near = np.argmin(np.linalg.norm(xy[:, None, :] - np.asarray(oval.xy)[None], axis=2), axis=1)
    np.testing.assert_allclose(d_r + d_l, oval.width[near], atol=0.05)
    np.testing.assert_allclose(d_r, oval.w_right[near] + d_m, atol=0.05)
    assert np.all(d_r > 0) and np.all(d_l > 0)
    # markers: one per point, spheres for the centerline and bounds, cylinders for the raceline
    assert len(doc["global_traj_markers_iqp"]["markers"]) == len(wp)
    assert {m["type"] for m in doc["global_traj_markers_iqp"]["markers"]} == {formats.MARKER_CYLINDER}
    assert len(doc["centerline_markers"]["markers"]) == oval.n_points
    # jaxrace's reader
    data = formats.read_forzaeth_json(path)
    np.testing.assert_allclose(data.raceline.x_m, ref.x, atol=1e-12)
    np.testing.assert_allclose(data.raceline.d_right, d_r)
    np.testing.assert_allclose(data.centerline.d_right, oval.w_right)
    np.testing.assert_allclose(data.bound_right, oval.right_boundary, atol=1e-12)
    np.testing.assert_allclose(data.bound_left, oval.left_boundary, atol=1e-12)
    assert data.est_lap_time == pytest.approx(T)
    assert "jaxrace" in data.map_info


def test_speed_scaling_yaml_sectors_follow_the_map(exported):
    run, res, *_ = exported
    limit, sectors = formats.read_speed_scaling_yaml(run / "out" / "speed_scaling.yaml")
    n = res.info["points"]
    assert sectors[0][0] == 0 and sectors[-1][1] == n - 1
    assert all(b[0] == a[1] + 1 for a, b in zip(sectors[:-1], sectors[1:]))
    assert limit == 1.0 and all(s[2] == 1.0 for s in sectors)     # "planned": speeds have the map
    # the map's low-grip half (x > 2) is where the sectors say it departs
    xy = np.loadtxt(run / "out" / "raceline_tum.csv", delimiter=";", skiprows=3)[:, 1:3]
    with np.load(run / "constraint_map.npz") as z:
        m = np.asarray(bilinear(z["M"], z["origin"], float(z["resolution"]), xy))
    for sec in res.info["sectors"]:
        seg = m[sec["start"]:sec["end"] + 1]
        assert np.all(np.abs(seg - 1) > 0.05) or np.all(np.abs(seg - 1) <= 0.05)
    assert len(sectors) == 3            # departed / nominal / departed from the start line (x = 8)
    text = (run / "out" / "speed_scaling.yaml").read_text()
    assert text.splitlines()[-1].strip() != "" and "/**/sector_tuner:" in text
    # "map" scaling: sqrt of the sector's M
    res2 = export_run(run, "forzaeth", 0.1, run / "out_map", sector_scaling="map")
    _, sec2 = formats.read_speed_scaling_yaml(run / "out_map" / "speed_scaling.yaml")
    assert sorted({round(s[2], 6) for s in sec2}) == [round(math.sqrt(0.6), 6), 1.0]
    assert res2.info["format"] == "forzaeth"


def test_speed_scaling_sectors_rules():
    s = np.arange(200) * 0.1
    m = np.ones(200)
    m[50:120] = 0.5
    m[80:83] = 1.0         # a 0.3 m gap inside the dip is closed
    m[160:163] = 0.5       # a 0.3 m blip is dropped
    sec = formats.speed_scaling_sectors(m, s, tol=0.05, min_length=1.0, scaling="map")
    assert [(x.start, x.end) for x in sec] == [(0, 49), (50, 119), (120, 199)]
    assert sec[1].scaling == pytest.approx(math.sqrt(0.5)) and sec[0].scaling == 1.0
    assert formats.speed_scaling_sectors(np.ones(10), np.arange(10.0))[0][:2] == (0, 9)
    with pytest.raises(ValueError):
        formats.speed_scaling_sectors(m, s, scaling="bogus")


# ----------------------------------------------------------------------------- constraint map

def test_constraint_map_png_roundtrip(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(3)
    M = rng.uniform(0.2, 1.8, (37, 23))
    V = rng.uniform(0.0, 0.1, M.shape)
    origin, res = np.array([-3.25, 12.5]), 0.25
    w = formats.write_constraint_map(tmp_path, M, V, origin, res)
    with Image.open(w["png"]) as im:
        assert im.mode == "I;16" and im.size == (37, 23)       # width NX, height NY
        img = np.asarray(im)
    back = formats.read_constraint_map_png(w["yaml"])
    assert np.abs(back.M - M).max() <= 0.5 * w["scale"] + 1e-12
    assert w["scale"] == pytest.approx((M.max() - M.min()) / 65535)
    np.testing.assert_allclose(back.origin, origin)
    assert back.resolution == res
    # map_server semantics: row 0 is the top (largest y); origin is the lower-left pixel corner
    import yaml

    meta = yaml.safe_load(w["yaml"].read_text())
    np.testing.assert_allclose(meta["origin"][:2], origin - res / 2)
    assert img[0, 0] * meta["value_scale"] + meta["value_offset"] == pytest.approx(M[0, -1], abs=w["scale"])
    assert img[-1, -1] * meta["value_scale"] + meta["value_offset"] == pytest.approx(M[-1, 0], abs=w["scale"])
    # CSV x_m,y_m,M,V: exact
    c = np.loadtxt(w["csv"], delimiter=",", skiprows=1)
    assert c.shape == (37 * 23, 4)
    np.testing.assert_array_equal(c[:, 2], M.reshape(-1))
    np.testing.assert_array_equal(c[:, 3], V.reshape(-1))
    np.testing.assert_allclose(c[:23, 1], origin[1] + res * np.arange(23))
    # a uniform map is exact
    w1 = formats.write_constraint_map(tmp_path, np.ones((4, 5)), np.zeros((4, 5)), origin, res, name="u")
    np.testing.assert_array_equal(formats.read_constraint_map_png(w1["yaml"]).M, 1.0)
    with pytest.raises(ValueError):
        formats.write_constraint_map(tmp_path, np.full((3, 3), np.nan), np.zeros((3, 3)), origin, res)


def test_export_writes_the_constraint_map_in_world(exported):
    run, res, *_ = exported
    back = formats.read_constraint_map_png(run / "out" / "constraint_map.yaml")
    with np.load(run / "constraint_map.npz") as z:
        np.testing.assert_allclose(back.origin, z["origin"])
        assert np.abs(back.M - z["M"]).max() <= 0.5 * back.scale + 1e-12
    assert res.info["constraint_map"]["M_along_min"] == pytest.approx(0.6)


# ----------------------------------------------------------------------------- frames

class LocalFrameTrack:
    """A Track in a local frame (``world - origin_world``), with to_world / to_local."""

    def __init__(self, world_track, origin):
        self.origin_world = np.asarray(origin, np.float64)
        self._t = Track.from_arrays(np.asarray(world_track.xy) - self.origin_world,
                                    world_track.w_right, world_track.w_left, name=world_track.name)

    def __getattr__(self, name):
        return getattr(self._t, name)

    def to_world(self, xy):
        return np.asarray(xy) + self.origin_world

    def to_local(self, xy):
        return np.asarray(xy) - self.origin_world


def test_export_from_a_local_frame_run_is_in_world(tmp_path, oval, exported, monkeypatch):
    origin = np.array([100.0, -50.0])
    local_track = LocalFrameTrack(oval, origin)
    run = tmp_path / "run_local"
    make_run(run, oval, shift=origin)
    monkeypatch.setattr(Track, "from_csv", classmethod(lambda cls, path, name=None: local_track))
    res = export_run(run, "all", 0.1, run / "out")
    assert res.info["frame"] == "local"
    ref_run, ref_res, *_ = exported            # the same run in world coordinates
    a = np.loadtxt(run / "out" / "raceline_tum.csv", delimiter=";", skiprows=3)
    b = np.loadtxt(ref_run / "out" / "raceline_tum.csv", delimiter=";", skiprows=3)
    np.testing.assert_allclose(a[:, 1:3], b[:, 1:3], atol=1e-6)
    np.testing.assert_allclose(a[:, [0, 3, 4, 5, 6]], b[:, [0, 3, 4, 5, 6]], atol=1e-6)
    fa = formats.read_forzaeth_json(run / "out" / "global_waypoints.json")
    fb = formats.read_forzaeth_json(ref_run / "out" / "global_waypoints.json")
    np.testing.assert_allclose(fa.raceline.d_right, fb.raceline.d_right, atol=1e-9)
    np.testing.assert_allclose(fa.bound_left, fb.bound_left, atol=1e-9)
    np.testing.assert_allclose(fa.centerline.x_m, fb.centerline.x_m, atol=1e-9)
    ma = formats.read_constraint_map_png(run / "out" / "constraint_map.yaml")
    np.testing.assert_allclose(ma.origin, formats.read_constraint_map_png(
        ref_run / "out" / "constraint_map.yaml").origin, atol=1e-9)
    assert [(x["start"], x["end"]) for x in res.info["sectors"]] == [
        (x["start"], x["end"]) for x in ref_res.info["sectors"]]
    np.testing.assert_allclose(to_local(local_track, a[:, 1:3]) + origin, a[:, 1:3])
    # nurbs.json may declare its frame: "local" gives the same files, "world" does not shift
    doc = json.loads((run / "nurbs.json").read_text())
    for frame, expect in (("local", b[:, 1:3]), ("world", b[:, 1:3] - origin)):
        (run / "nurbs.json").write_text(json.dumps(dict(doc, frame=frame)))
        r = export_run(run, "tum", 0.1, run / f"out_{frame}")
        assert r.info["frame"] == frame
        c = np.loadtxt(run / f"out_{frame}" / "raceline_tum.csv", delimiter=";", skiprows=3)
        np.testing.assert_allclose(c[:, 1:3], expect, atol=1e-6)


# ----------------------------------------------------------------------------- read_any_raceline

def _circle_rows(n=40, r=3.0, v=2.0):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, y = r * np.cos(t), r * np.sin(t)
    s = r * t
    psi = formats.heading_to_tum(t + np.pi / 2)
    return np.column_stack([s, x, y, psi, np.full(n, 1 / r), np.full(n, v), np.zeros(n)])


def _write(path, header_lines, rows, sep="; "):
    body = [sep.join(repr(float(v)) for v in row) for row in rows]
    path.write_text("\n".join(list(header_lines) + body) + "\n")
    return path


def test_read_any_raceline_layouts(tmp_path, exported):
    run, res, theta, spec, T = exported
    rows = _circle_rows()
    n = len(rows)
    cases = {
        "tum": _write(tmp_path / "a.csv", ["# id", "# ggv", formats.TUM_HEADER], rows),
        "jaxrace": tmp_path / "b.csv",
        "f1tenth_racetracks": _write(tmp_path / "c.csv", ["s_m;x_m;y_m;psi_rad;kappa_radpm;vx_mps;ax_mps2"],
                                     rows, ";"),
    }
    io.write_raceline_csv(cases["jaxrace"], rows[:, 0], rows[:, 1:3], rows[:, 3], rows[:, 4],
                          rows[:, 5], rows[:, 6])
    for layout, path in cases.items():
        xy, vx, got = formats.read_any_raceline(path)
        assert got == layout
        np.testing.assert_allclose(xy, rows[:, 1:3])
        np.testing.assert_allclose(vx, rows[:, 5])
    # unnamed seven columns with a repeated closing point, comma separated
    closed = np.vstack([rows, rows[:1]])
    xy, vx, got = formats.read_any_raceline(_write(tmp_path / "d.csv", [], closed, ", "))
    assert got == "f1tenth_racetracks" and len(xy) == n
    # plain x, y (and x, y, v with names)
    xy, vx, got = formats.read_any_raceline(_write(tmp_path / "e.csv", ["x_m, y_m"], rows[:, 1:3], ", "))
    assert got == "xy" and vx is None and len(xy) == n
    xy, vx, got = formats.read_any_raceline(_write(tmp_path / "f.csv", ["# x_m,y_m,v_mps"],
                                                   np.column_stack([rows[:, 1:3], rows[:, 5]]), ","))
    assert got == "xy" and np.allclose(vx, 2.0)
    xy, vx, got = formats.read_any_raceline(_write(tmp_path / "g.txt", [], rows[:, 1:3], " "))
    assert got == "xy" and vx is None
    # ForzaETH: the exported file, a bare WpntArray, a list of waypoints
    xy, vx, got = formats.read_any_raceline(run / "out" / "global_waypoints.json")
    assert got == "forzaeth" and len(xy) == res.info["points"]
    wp = json.loads((run / "out" / "global_waypoints.json").read_text())["global_traj_wpnts_iqp"]
    (tmp_path / "w.json").write_text(json.dumps(wp))
    (tmp_path / "l.json").write_text(json.dumps([{"x_m": p[0], "y_m": p[1]} for p in rows[:, 1:3]]))
    assert formats.read_any_raceline(tmp_path / "w.json")[2] == "forzaeth"
    xy, vx, got = formats.read_any_raceline(tmp_path / "l.json")
    assert got == "forzaeth" and vx is None
    # jaxrace nurbs.json
    xy, vx, got = formats.read_any_raceline(run / "nurbs.json")
    assert got == "nurbs" and lap_time_of_samples(
        np.r_[0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))], vx,
        float(np.sum(np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1)))) == pytest.approx(T, rel=2e-3)


BAD = {
    "wrong_columns.csv": ("# a; b; c\n" + "\n".join("1; 2; 3" for _ in range(20)) + "\n", "x_m and y_m"),
    "one_column.csv": ("\n".join(str(i) for i in range(20)) + "\n", "1 column"),
    "nan.csv": (formats.TUM_HEADER + "\n" + "\n".join(
        "; ".join(["nan" if (i == 5 and j == 2) else str(i + j) for j in range(7)])
        for i in range(20)) + "\n", ":7: non-finite"),
    "few.csv": (formats.TUM_HEADER + "\n" + "\n".join("; ".join(str(i * 7 + j) for j in range(7))
                                                      for i in range(3)) + "\n", "at least 8"),
    "notjson.json": ("{'global_traj_wpnts_iqp': oops", "not valid JSON"),
    "keys.json": ('{"foo": 1}', "global_traj_wpnts_iqp"),
    "empty.csv": ("", "no data rows"),
    "ragged.csv": ("x_m, y_m\n" + "\n".join(f"{i}, {i * i}" for i in range(10)) + "\n1, 2, 3\n", "3 columns"),
    "words.csv": ("x_m, y_m\n" + "\n".join(f"{i}, {i * i}" for i in range(10)) + "\nfoo, bar\n",
                  "non-numeric"),
    "dup.csv": ("x_m, y_m\n" + "\n".join(f"{math.cos(i / 3)}, {math.sin(i / 3)}" for i in range(12))
                + f"\n{math.cos(11 / 3)}, {math.sin(11 / 3)}\n", "coincide"),
    "zero_speed.csv": ("# x_m, y_m, vx_mps\n" + "\n".join(f"{math.cos(i / 3)}, {math.sin(i / 3)}, {i % 3}"
                                                        for i in range(12)) + "\n", "speed must be > 0"),
    "badwpnt.json": ('{"global_traj_wpnts_iqp": {"wpnts": [{"x_m": 1}]}}', "x_m and y_m"),
    "badnurbs.json": ('{"P": [[0, 0]], "W": [1], "U": [0, 1], "p": 3, "T": 1}', "nurbs.json"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_raceline_files_give_a_clear_error(tmp_path, name):
    text, expect = BAD[name]
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(formats.RacelineFormatError) as info:
        formats.read_any_raceline(path)
    assert isinstance(info.value, FileFormatError)
    msg = str(info.value)
    assert name in msg
    if name != "badnurbs.json":
        assert expect in msg
    else:
        assert "must" in msg or "need" in msg or "knots" in msg


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(formats.RacelineFormatError, match="not found"):
        formats.read_any_raceline(tmp_path / "nope.csv")
    (tmp_path / "b.csv").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00")
    with pytest.raises(formats.RacelineFormatError, match="not a text file"):
        formats.read_any_raceline(tmp_path / "b.csv")
    with pytest.raises(formats.RacelineFormatError, match="TUM raceline columns"):
        formats.read_tum_csv(_write(tmp_path / "xy.csv", ["x_m, y_m"], _circle_rows()[:, 1:3], ", "))


# ----------------------------------------------------------------------------- export errors, CLI

def test_export_errors(tmp_path, oval):
    with pytest.raises(ExportError, match="not a run folder"):
        export_run(tmp_path / "missing")
    run = tmp_path / "run"
    make_run(run, oval, cmap=False)
    with pytest.raises(ExportError, match="--format"):
        export_run(run, "gpx")
    with pytest.raises(ExportError, match="--ds"):
        export_run(run, "tum", ds=0.0)
    (run / "track.csv").unlink()
    with pytest.raises(ExportError, match="track.csv"):
        export_run(run, "tum")
    io.write_centerline_csv(run / "track.csv", oval.xy, oval.w_right, oval.w_left)
    (run / "nurbs.json").write_text('{"P": [], "W": [], "U": [], "p": 3, "T": 1.0}')
    with pytest.raises(ExportError, match="nurbs.json"):
        export_run(run, "tum")


def test_cli_export(tmp_path, oval, capsys):
    run = tmp_path / "run"
    make_run(run, oval, cmap=False)
    parser = build_parser()
    args = parser.parse_args(["export", str(run), "--format", "forzaeth", "--ds", "0.2"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "global_waypoints.json" in out and "speed_scaling.yaml" in out and "lap time" in out
    _, sectors = formats.read_speed_scaling_yaml(run / "export" / "speed_scaling.yaml")
    assert len(sectors) == 1            # no constraint map: one sector over the whole lap
    assert not (run / "export" / "raceline_tum.csv").exists()
    args = parser.parse_args(["export", str(tmp_path / "nothing"), "--format", "tum"])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxrace: error: ") and "nothing" in err


def test_export_of_a_split_map_takes_the_lower_channel(tmp_path, oval):
    """A split map's constraint_map.npz (``export.write_constraint_map`` with M_perp, V_perp)
    exports one scale per node: the lower of the two channels."""
    from jaxrace import export
    from jaxrace.constraint_map import ConstraintMap, split_map

    run = tmp_path / "run"
    make_run(run, oval)
    cmap = split_map(ConstraintMap.create(oval, resolution=0.25))
    xs, _ = cmap.node_xy()
    M = np.where(xs[:, None] > 2.0, 1.3, 0.9) + 0 * cmap.M      # longitudinal: low at x <= 2
    M_perp = np.where(xs[:, None] > 2.0, 0.7, 1.2) + 0 * cmap.M  # lateral: low at x > 2
    cmap = cmap._replace(M=M, M_perp=M_perp)
    export.write_constraint_map(cmap, run)
    with np.load(run / "constraint_map.npz") as z:
        assert {"M", "V", "M_perp", "V_perp"} <= set(z.files)
        np.testing.assert_array_equal(z["M_perp"], M_perp)
    res = export_run(run, "tum", 0.1, run / "out")
    back = formats.read_constraint_map_png(run / "out" / "constraint_map.yaml")
    assert np.abs(back.M - np.minimum(M, M_perp)).max() <= 0.5 * back.scale + 1e-12
    assert res.info["constraint_map"]["M_along_min"] == pytest.approx(0.7)
    assert res.info["constraint_map"]["M_along_max"] == pytest.approx(0.9)
