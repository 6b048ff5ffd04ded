"""``jaxrace app``'s server without a browser (Starlette's TestClient): uploads that try to
leave the workspace, oversized uploads, malformed scenarios, two jobs at once, the guards,
the control-point edits, and a real stop + resume of an optimisation."""
import io
import json
import threading
import time
from pathlib import Path

import warnings

import numpy as np
import pytest

with warnings.catch_warnings():  # Starlette >= 1.0 prefers httpx2 but works with httpx
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

from jaxrace import edit, nurbs, scenarios
from jaxrace.app import server as srv
from jaxrace.app.studio import AppError, safe_name

H = {"X-Jaxrace": "1"}
REPO = Path(__file__).resolve().parents[1]
OVAL_CSV = (REPO / "tracks" / "oval.csv").read_bytes()
TINY = {"optimizer": {"n_control": 12, "n_samples": 200, "init": "centerline", "block": 2,
                      "polish_steps": 0}}


def _client(tmp_path, **kwargs):
    app = srv.create_app(tmp_path / "ws", tracks=["oval"], allowed_hosts=["testserver"], **kwargs)
    return TestClient(app), app.state.studio


@pytest.fixture
def client(tmp_path):
    c, studio = _client(tmp_path)
    with c:
        c.studio = studio
        yield c


def _ring_png(outer=4.0, inner=2.5, res=0.05) -> bytes:
    """A map_server image of a ring-shaped corridor (white free, black walls)."""
    from PIL import Image

    n = int(2 * (outer + 1.0) / res)
    c = (np.arange(n) + 0.5) * res - (outer + 1.0)
    X, Y = np.meshgrid(c, c[::-1])
    r = np.hypot(X, Y)
    img = np.where((r > inner) & (r < outer), 254, 0).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "PNG")
    return buf.getvalue()


def _uploads(studio) -> list:
    return sorted(p.name for p in (studio.workspace.root / "uploads").iterdir())


def _wait(client, jid, states=("complete", "stopped", "failed"), timeout=240.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        snap = client.get(f"/api/jobs/{jid}").json()
        if snap["status"] in states:
            return snap
        assert time.monotonic() < deadline, snap["message"]
        time.sleep(0.1)


# ----------------------------------------------------------------------------- uploads

@pytest.mark.parametrize("name, kept", [
    ("../../evil.csv", "evil.csv"), ("..\\..\\evil.csv", "evil.csv"), ("/etc/evil.csv", "evil.csv"),
    ("a/../../../evil.csv", "evil.csv"), ("....//evil.csv", "evil.csv"),
    ("%2e%2e%2fevil.csv", "_2e_2e_2fevil.csv"), ("ev il;rm -rf.csv", "ev_il_rm_-rf.csv")])
def test_upload_names_never_leave_the_workspace(tmp_path, client, name, kept):
    r = client.post("/api/tracks/upload", headers=H, files={"files": (name, OVAL_CSV, "text/csv")})
    assert r.status_code == 200, r.json()
    slot = client.studio.slots[r.json()["id"]]
    root = client.studio.workspace.root
    assert slot.path.parent.parent == root / "uploads" and slot.path.name == kept
    assert slot.track.length == pytest.approx(43.5587, abs=1e-3)
    for p in tmp_path.rglob("*"):  # nothing written anywhere but the upload folder
        if p.is_file():
            assert root / "uploads" in p.parents, p


@pytest.mark.parametrize("name", ["", "..", ".csv", "../.csv", "run.py", "track.csv.exe", "x/"])
def test_unusable_upload_names_are_refused(client, name):
    r = client.post("/api/tracks/upload", headers=H, files={"files": (name, OVAL_CSV, "text/csv")})
    assert r.status_code == 400, r.json()
    assert _uploads(client.studio) == []
    with pytest.raises(AppError):
        safe_name(name, (".csv",))


def test_a_map_yaml_cannot_point_at_files_outside_the_upload(client):
    yaml_text = ("image: ../../../../etc/passwd\nresolution: 0.05\norigin: [-5.0, -5.0, 0.0]\n"
                 "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    r = client.post("/api/tracks/upload", headers=H, data={"reverse": "1"}, files=[
        ("files", ("../ring.yaml", yaml_text.encode(), "text/yaml")),
        ("files", ("ring.png", _ring_png(), "image/png"))])
    assert r.status_code == 200, r.json()
    out = r.json()
    slot = client.studio.slots[out["id"]]
    assert slot.kind == "map" and out["summary"]["direction"] == "clockwise"
    import yaml
    assert yaml.safe_load(slot.path.read_text())["image"] == "ring.png"
    assert out["summary"]["length_m"] == pytest.approx(2 * np.pi * 3.25, rel=0.03)
    # a YAML alone never opens the file it names
    r = client.post("/api/tracks/upload", headers=H,
                    files={"files": ("m.yaml", b"image: /etc/hostname\nresolution: 0.05\n", "text/yaml")})
    assert r.status_code == 400 and "one map YAML with its one PNG/PGM image" in r.json()["error"]


def test_a_broken_csv_gives_the_track_error_without_workspace_paths(client):
    r = client.post("/api/tracks/upload", headers=H,
                    files={"files": ("broken.csv", b"# x_m,y_m,w_tr_right_m,w_tr_left_m\n0,0,1,1\n1,0,1\n",
                                     "text/csv")})
    assert r.status_code == 400
    msg = r.json()["error"]
    assert msg.startswith("broken.csv") and str(client.studio.workspace.root) not in msg, msg
    assert _uploads(client.studio) == []  # the failed upload's folder is removed


def test_an_oversized_upload_is_refused_while_it_streams(tmp_path):
    c, studio = _client(tmp_path, max_upload=64 * 1024)
    with c:
        big = OVAL_CSV * (64 * 1024 // len(OVAL_CSV) + 2)
        r = c.post("/api/tracks/upload", headers=H, files={"files": ("big.csv", big, "text/csv")})
        assert r.status_code == 413 and "at most" in r.json()["error"]
        # no Content-Length (chunked): counted as it arrives
        boundary = "jaxraceboundary"
        body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"files\"; "
                f"filename=\"big.csv\"\r\nContent-Type: text/csv\r\n\r\n").encode() + big + \
            f"\r\n--{boundary}--\r\n".encode()

        def chunks():
            for i in range(0, len(body), 8192):
                yield body[i:i + 8192]

        r = c.post("/api/tracks/upload", content=chunks(),
                   headers={**H, "Content-Type": f"multipart/form-data; boundary={boundary}"})
        assert r.status_code == 413, r.text
        assert _uploads(studio) == []
        # a small one still works
        r = c.post("/api/tracks/upload", headers=H, files={"files": ("ok.csv", OVAL_CSV, "text/csv")})
        assert r.status_code == 200


# ----------------------------------------------------------------------------- scenarios

@pytest.mark.parametrize("data, message", [
    ({"mu": -1.0}, "mu must be > 0"),
    ({"mu": 1.0, "patch": [{"shape": "hexagon", "factor": 0.5}]}, "shape must be one of"),
    ({"mu": 1.0, "patch": [{"shape": "circle", "center": [0, 0], "factor": 0.5}]}, "needs 'radius'"),
    ({"mu": 1.0, "patch": [{"shape": "polygon", "points": [[0, 0], [1, 1]], "factor": 0.5}]},
     "at least 3"),
    ({"mu": 1.0, "run": "__import__('os')"}, "unknown key"),
    ("mu = 1", "expected a table"),
])
def test_a_malformed_scenario_is_refused_with_its_reason(client, data, message):
    r = client.post("/api/tracks/oval/scenario", headers=H, json={"data": data})
    assert r.status_code == 400 and message in r.json()["error"], r.json()
    # and no closed-loop job starts on it (no folder either)
    r = client.post("/api/jobs", headers=H, json={"track": "oval", "kind": "adapt", "settings": TINY,
                                                  "scenario": {"data": data}})
    assert r.status_code == 400 and message in r.json()["error"]
    assert client.studio.jobs.jobs == {}
    assert not any(p.name.startswith("adapt-") for p in client.studio.workspace.root.iterdir())


def test_scenario_files_parse_errors_and_the_toml_round_trip(client, tmp_path):
    r = client.post("/api/tracks/oval/scenario/upload", headers=H,
                    files={"file": ("bad.toml", b"mu = [1,\n", "application/toml")})
    assert r.status_code == 400 and "cannot parse scenario" in r.json()["error"]
    r = client.post("/api/tracks/oval/scenario/upload", headers=H,
                    files={"file": ("bad.yaml", b"mu: !!python/object/apply:os.system ['true']\n", "text/yaml")})
    assert r.status_code == 400 and "cannot parse scenario" in r.json()["error"]
    data = {"name": "mine", "description": "drawn \"on\" the page", "mu": 1.05, "patch": [
        {"shape": "circle", "center": [7.2, 3.3], "radius": 1.2, "factor": 0.3, "edge": 0.2},
        {"shape": "polygon", "points": [[-8, -1], [-6, -1], [-6, 1], [-8, 1]], "factor": 0.6},
        {"shape": "corner", "rank": 2, "radius": 1.0, "factor": 0.5}]}
    r = client.post("/api/tracks/oval/scenario", headers=H, json={"data": data})
    assert r.status_code == 200, r.json()
    shown = r.json()
    assert shown["mu_min"] == pytest.approx(1.05 * 0.3, rel=1e-5)
    assert shown["patches"][2]["shape"] == "corner" and len(shown["patches"][2]["center"]) == 2
    r = client.post("/api/tracks/oval/scenario/toml", headers=H, json={"data": data})
    assert r.status_code == 200 and 'filename="mine.toml"' in r.headers["content-disposition"]
    path = tmp_path / "mine.toml"
    path.write_text(r.text)
    assert scenarios.read_scenario(path) == scenarios.parse_scenario(data, str(path))
    # the file opens in the page again
    r = client.post("/api/tracks/oval/scenario/upload", headers=H,
                    files={"file": ("mine.toml", path.read_bytes(), "application/toml")})
    assert r.status_code == 200 and r.json()["data"] == shown["data"]
    r = client.get("/api/tracks/oval/scenarios/..%2f..%2fetc%2fpasswd")
    assert r.status_code in (400, 404)


# ----------------------------------------------------------------------------- jobs

def test_two_jobs_at_once_one_per_track(client, monkeypatch):
    running = []
    cond = threading.Condition()

    def fake_runner(job, manager):  # a job that works until stopped
        manager.set_phase(job, "cma", f"working on {job.track.name}")
        with cond:
            running.append(job.id)
            cond.notify_all()
        while not job.stop_event.wait(0.01):
            pass

    monkeypatch.setattr(srv, "run_optimize", fake_runner)
    assert client.post("/api/tracks", headers=H, json={"source": "kidney"}).status_code == 200
    a = client.post("/api/jobs", headers=H, json={"track": "oval", "kind": "optimize", "settings": TINY})
    assert a.status_code == 200, a.json()
    b = client.post("/api/jobs", headers=H, json={"track": "kidney", "kind": "optimize", "settings": TINY})
    assert b.status_code == 200, b.json()
    with cond:  # both run at the same time
        assert cond.wait_for(lambda: len(running) == 2, timeout=30)
    a, b = a.json()["id"], b.json()["id"]
    assert {j["id"]: j["status"] for j in client.get("/api/state").json()["jobs"]} == \
        {a: "running", b: "running"}
    # a second job, an edit or a new direction on a busy track: a clear message
    for url, body in (("/api/jobs", {"track": "oval", "kind": "optimize", "settings": TINY}),
                      ("/api/jobs", {"track": "oval", "kind": "adapt", "settings": TINY}),
                      ("/api/tracks/oval/curve", {"op": "first", "settings": TINY}),
                      ("/api/tracks/oval/options", {"reverse": True})):
        r = client.post(url, headers=H, json=body)
        assert r.status_code == 409, (url, r.json())
        assert a in r.json()["error"] and "stop it or wait" in r.json()["error"]
    assert client.post(f"/api/jobs/{a}/stop", headers=H).status_code == 200
    assert _wait(client, a)["status"] == "stopped"
    assert client.get(f"/api/jobs/{b}").json()["status"] == "running"
    c = client.post("/api/jobs", headers=H, json={"track": "oval", "kind": "optimize", "settings": TINY})
    assert c.status_code == 200
    for jid in (b, c.json()["id"]):
        client.post(f"/api/jobs/{jid}/stop", headers=H)
        assert _wait(client, jid)["status"] == "stopped"


def test_stop_and_resume_a_real_optimisation(client):
    settings = {"optimizer": {**TINY["optimizer"], "generations": 1000}}
    jid = client.post("/api/jobs", headers=H, json={"track": "oval", "kind": "optimize",
                                                    "settings": settings}).json()["id"]
    deadline = time.monotonic() + 180
    while client.get(f"/api/jobs/{jid}").json()["updates"] < 2:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    client.post(f"/api/jobs/{jid}/stop", headers=H)
    snap = _wait(client, jid)
    assert snap["status"] == "stopped" and snap["can_resume"], snap["message"]
    stopped_at = snap["result"]["generations"]
    assert 0 < stopped_at < 1000
    folder = client.studio.jobs.get(jid).folder
    assert json.loads((folder / "manifest.json").read_text())["status"] == "stopped"
    assert not (folder / "raceline.csv").exists()
    r = client.post(f"/api/jobs/{jid}/resume", headers=H)
    assert r.status_code == 200, r.json()
    snap = _wait(client, jid)
    assert snap["status"] == "complete", snap["message"]
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["generations"] == 1000 and len(snap["history"]) == 1000
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["status"] == "complete" and len(manifest["sessions"]) == 2
    r = client.get(f"/api/jobs/{jid}/files/raceline.csv")
    assert r.status_code == 200 and r.content == (folder / "raceline.csv").read_bytes()
    assert client.post(f"/api/jobs/{jid}/resume", headers=H).status_code == 409
    # the finished raceline is the track's curve now, on the IPOPT polish's refined spec
    curve = client.get("/api/tracks/oval").json()["curve"]
    assert curve["origin"] == jid
    assert curve["n_control"] == summary["n_control"] == summary["ipopt_polish"]["n_control"] > 12
    assert curve["lap_time"] == pytest.approx(summary["lap_time_s"], rel=0.01)


def test_files_are_served_only_from_the_manifest(client):
    studio = client.studio
    assert client.get("/api/jobs/nope/files/raceline.csv").status_code == 404
    # a job folder with a manifest listing one file, and a file that is not listed
    from jaxrace.app.jobs import Job
    job_id, folder = studio.workspace.new_job_dir("optimize", "oval")
    job = Job(job_id, "optimize", studio.slots["oval"], folder, studio.config)
    job.status = "complete"
    studio.jobs.jobs[job_id] = job
    from jaxrace.outputs import prepare_out_dir
    with prepare_out_dir(folder, kind="optimize") as run:
        run.write_text("notes.csv", "a,b\n")
        run.finish({})
    (folder / "secret.csv").write_text("not yours\n")
    assert client.get(f"/api/jobs/{job_id}/files/notes.csv").text == "a,b\n"
    for name in ("secret.csv", "..%2f..%2fetc%2fpasswd", "%2e%2e", ".jaxrace.lock"):
        assert client.get(f"/api/jobs/{job_id}/files/{name}").status_code == 404, name


# ----------------------------------------------------------------------------- guards

def test_requests_that_change_anything_need_the_page_header_and_a_local_host(client):
    r = client.post("/api/tracks", json={"source": "kidney"})
    assert r.status_code == 403 and "X-Jaxrace" in r.json()["error"]
    r = client.post("/api/tracks/upload", files={"files": ("a.csv", OVAL_CSV, "text/csv")})
    assert r.status_code == 403
    assert "kidney" not in client.studio.slots
    r = client.get("/api/state", headers={"Host": "evil.example"})
    assert r.status_code == 400
    page = client.get("/")
    assert page.status_code == 200 and "script-src 'self'" in page.headers["content-security-policy"]
    assert client.get("/static/app.js").status_code == 200
    r = client.post("/api/jobs", headers=H, json={"track": "oval", "kind": "optimize",
                                                  "settings": {"sim": {"dt": 1.0}}})
    assert r.status_code == 400 and "cannot be set from the page" in r.json()["error"]
    r = client.post("/api/jobs", headers=H, json={"track": "oval", "kind": "optimize",
                                                  "settings": {"optimizer": {"n_control": -3}}})
    assert r.status_code == 400


def test_the_cli_serves_gui_as_an_alias_and_reports_a_busy_port(tmp_path, capsys):
    import socket

    from jaxrace import cli

    args = cli.build_parser().parse_args(["gui", "oval", "--port", "9"])
    assert args.func is cli.cmd_app and args.host == "127.0.0.1" and args.out == "out/app"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        code = cli.main(["app", "oval", "--port", str(port), "--out", str(tmp_path / "ws"),
                         "--no-cache"])
    assert code == 2 and "cannot listen on 127.0.0.1" in capsys.readouterr().err


# ----------------------------------------------------------------------------- edits

def test_control_point_edits(client):
    theta = np.arange(48, dtype=float)
    spec = nurbs.NurbsSpec(12)
    moved = edit.move_control_point(theta, spec, 3, (100.0, -1.0))
    assert np.flatnonzero(moved != theta).tolist() == [6, 7] and moved[6:8].tolist() == [100.0, -1.0]
    with pytest.raises(ValueError):
        edit.move_control_point(theta, spec, 12, (0.0, 0.0))
    r = client.post("/api/tracks/oval/curve", headers=H, json={"op": "move", "index": 0, "xy": [0, 0]})
    assert r.status_code == 400 and "no raceline to edit" in r.json()["error"]
    first = client.post("/api/tracks/oval/curve", headers=H, json={"op": "first", "settings": TINY}).json()
    assert first["n_control"] == 12 and first["origin"] == "first curve"
    P = np.asarray(first["P"])
    ins = client.post("/api/tracks/oval/curve", headers=H,
                      json={"op": "insert", "xy": (0.5 * (P[3] + P[4])).tolist()}).json()
    assert ins["n_control"] == 13 and ins["lap_time"] == pytest.approx(first["lap_time"], rel=1e-6)
    r = client.post("/api/tracks/oval/curve", headers=H, json={"op": "move", "index": 2,
                                                              "xy": (P[2] + [0.3, 0.0]).tolist()})
    assert r.status_code == 200 and r.json()["P"][2] == pytest.approx((P[2] + [0.3, 0.0]).tolist(), abs=1e-4)
    rem = client.post("/api/tracks/oval/curve", headers=H, json={"op": "remove", "xy": P[7].tolist()}).json()
    assert rem["n_control"] == 12 and rem["origin"] == "edited"
    for body in ({"op": "move", "index": 99, "xy": [0, 0]}, {"op": "move", "index": "1", "xy": [0, 0]},
                 {"op": "move", "index": 1, "xy": [0, "nan"]}, {"op": "explode", "xy": [0, 0]}):
        assert client.post("/api/tracks/oval/curve", headers=H, json=body).status_code == 400, body


def test_the_event_buffer_is_bounded_and_a_reader_that_fell_behind_is_told():
    from jaxrace.app.jobs import EventBus

    bus = EventBus(maxlen=100, maxbytes=2000)
    first = bus.publish("job", {"n": 0})
    assert bus.since(0) == [(first, '{"type": "job", "n": 0}')]
    for i in range(1, 200):
        bus.publish("job", {"n": i, "pad": "x" * 50})
    assert bus.since(0) is None  # dropped: the page reloads its state
    recent = bus.since(bus.seq - 3)
    assert [s for s, _ in recent] == [bus.seq - 2, bus.seq - 1, bus.seq]
    assert sum(len(t) for _, t in bus.since(bus.seq - 20)) <= 2000
    assert bus.publish("job", {"x": float("nan")}) and '"x": null' in bus.since(bus.seq - 1)[0][1]
