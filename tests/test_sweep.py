"""jaxrace sweep: batched cells equal single runs, resume, the Ray executor, groups, grids.

The runs share one small problem on the oval (one static compile, one batched step of 4
cells), so the module costs about three compiles (oval, the sequential step, kidney); keep
new runs on the same config and cell count.
"""
import dataclasses
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import config as config_mod
from jaxrace import loop, optimize, scenarios
from jaxrace.checkpoint import CheckpointError
from jaxrace.config import load
from jaxrace.grid import Grid, grid_lookup
from jaxrace.outputs import StopRequest, read_manifest
from jaxrace.sweep import (SweepError, SweepSpec, build_spec, dumps_sweep, engine, plan_sweep,
                           read_sweep_file, report, run_sweep, runner, settings)
from jaxrace.sweep.fields import common_fields
from jaxrace.track import Track

SMALL = {"optimizer": {"n_control": 16, "n_samples": 300, "generations": 10, "block": 5,
                       "polish_steps": 100},
         "adapt": {"generations_per_lap": 5, "polish_steps": 100}}
LAPS = 2
FIELDS = (("planned_lap_time_s", "planned_lap_time"), ("executed_lap_time_s", "executed_lap_time"),
          ("max_e_hat_m", "max_e_hat"), ("map_min", "map_min"), ("map_max", "map_max"))


@pytest.fixture(scope="module", autouse=True)
def compile_cache(tmp_path_factory):
    """A persistent compilation cache for this module only: the Ray workers load the programs
    the in-process runs compiled (same HLO) instead of compiling them again (~90 s here)."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    old = {k: getattr(jax.config, k) for k in keys}
    jax.config.update(keys[0], str(tmp_path_factory.mktemp("jax_cache")))
    jax.config.update(keys[1], 0.0)   # every program: many small ones add up
    cc.reset_cache()
    yield
    for k, v in old.items():
        jax.config.update(k, v)
    cc.reset_cache()


@pytest.fixture(scope="module")
def spec():
    """oval x (high, two_patches) x 2 seeds: 4 cells in one batch."""
    return SweepSpec(tracks=("oval",), scenarios=("high", "two_patches"), seeds=2, laps=LAPS,
                     config=load(None, SMALL), oracle=True)


@pytest.fixture(scope="module")
def reference(spec, tmp_path_factory):
    """The uninterrupted sweep (with figures and oracles)."""
    return run_sweep(spec, tmp_path_factory.mktemp("sweep") / "ref")


def _csv(path):
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    return [dict(zip(head, line.split(","))) for line in lines[1:]]


def test_sweep_writes_tables_exports_and_manifest(spec, reference):
    out = reference.out
    assert reference.complete and not reference.stopped
    rows = _csv(out / "laps.csv")
    assert len(rows) == 4 * LAPS
    assert [(r["scenario"], r["seed"], r["lap"]) for r in rows[:3]] == \
        [("high", "0", "1"), ("high", "0", "2"), ("high", "1", "1")]
    summary = _csv(out / "summary.csv")
    assert len(summary) == 4 and all(r["static_lap_s"] for r in summary)
    assert "| oval | high |" in (out / "summary.md").read_text()
    # the oracle: once per (track, scenario), cached, below every executed lap
    for scen in ("high", "two_patches"):
        data = json.loads((out / "oracle" / "oval" / f"{scen}.json").read_text())
        assert data["lap_time_s"] > 0 and data["identity"]["walls"] == "widths"
    high = [r for r in reference.laps if r["scenario"] == "high"]
    assert all(r["oracle_gap_pct"] > 0 for r in high)
    manifest = read_manifest(out)
    assert manifest["status"] == "complete" and manifest["kind"] == "sweep"
    for rel in ("laps.csv", "summary.csv", "summary.md", "config.toml", "sweep.toml",
                "lap_times.png", "gains.png", "maps.png", "cells/oval/complete.json",
                "cells/oval/two_patches/seed1/raceline.csv",
                "cells/oval/two_patches/seed1/constraint_map.npz",
                "cells/oval/high/seed0/nurbs.json", "checkpoints/oval/group0.npz",
                "static/oval/seed0.npz", "oracle/oval/high.json"):
        assert rel in manifest["files"] and (out / rel).is_file(), rel
    cfg = config_mod.load(out / "cells" / "oval" / "high" / "seed1" / "config.toml")
    assert cfg.optimizer.seed == 1 and cfg.adapt.scenario == "high"


def test_batched_sweep_equals_single_cell_runs(spec, reference):
    """Every cell of the batched sweep gives, lap by lap, what ``loop.run`` gives for it alone."""
    plan = plan_sweep(spec)[0]
    assert plan.groups == ((0, 1, 2, 3),)                   # one compiled batch
    assert [label for label, _ in plan.statics] == ["seed0", "seed1"]  # one static phase per seed
    problem = engine.group_problem(plan, 0)
    statics = {label: optimize.optimize(engine.cell_problem(problem, plan.configs[idx[0]]))
               for label, idx in plan.statics}
    assert statics["seed0"].lap_time != statics["seed1"].lap_time
    budget = problem.with_lap_budget(max(s.lap_time for s in statics.values()))
    rows = {(r["scenario"], r["seed"], r["lap"]): r for r in reference.laps}
    summary = {(r["scenario"], r["seed"]): r for r in reference.summary}
    for i, (cell, cfg) in enumerate(zip(plan.cells, plan.configs)):
        static = statics[plan.static_label(i)]
        assert summary[(cell.scenario, cell.seed)]["static_lap_s"] == pytest.approx(static.lap_time, rel=1e-12)
        state = loop.init_state(problem, static.theta, static.cma_state, seed=cfg.optimizer.seed,
                                gains=loop.loop_gains(cfg), generations=static.generations)
        friction = Grid(*(jnp.asarray(a) for a in plan.frictions[cell.scenario]))
        _, laps = loop.run(engine.cell_problem(budget, cfg), state, friction, LAPS)
        assert len(laps) == LAPS
        for lap in laps:
            row = rows[(cell.scenario, cell.seed, lap.lap)]
            for key, field in FIELDS:
                a, b = row[key], getattr(lap, field)
                assert a == pytest.approx(b, rel=1e-5, abs=1e-9), (cell, lap.lap, key, a, b)
            assert row["crashed"] == lap.crashed


class Interrupt(Exception):
    pass


def test_resume_after_the_first_lap_gives_the_same_tables(spec, reference, tmp_path, monkeypatch):
    compiled = loop.batch_step._cache_size()

    def boom(progress):
        raise Interrupt

    # a callback raising after the first finished lap (a crash of the driver)
    out = tmp_path / "raised"
    with pytest.raises(Interrupt):
        run_sweep(spec, out, on_lap=boom, plots=False)
    assert len(_csv(out / "laps.csv")) == 4 and read_manifest(out)["status"] == "failed"
    with monkeypatch.context() as m:  # the oracles are cached in the folder
        m.setattr(runner, "oracle_solve", lambda *a: pytest.fail("oracle solved again"))
        resumed = run_sweep(spec, out, resume=True, plots=False)
    assert resumed.complete and read_manifest(out)["status"] == "complete"
    for name in ("laps.csv", "summary.csv"):
        assert (out / name).read_text() == (reference.out / name).read_text()

    # a stop request (Ctrl-C) set during the first lap's callback
    out = tmp_path / "stopped"
    stop = StopRequest()
    first = run_sweep(spec, out, on_lap=lambda p: stop.request(), stop=stop, plots=False)
    assert first.stopped and not first.complete and len(first.laps) == 4
    assert read_manifest(out)["status"] == "stopped"
    assert run_sweep(spec, out, resume=True, plots=False).complete
    assert (out / "laps.csv").read_text() == (reference.out / "laps.csv").read_text()

    # a finished sweep resumed with more laps continues its cells from the last lap
    more = run_sweep(dataclasses.replace(spec, laps=LAPS + 1), out, resume=True, plots=False)
    assert len(more.laps) == 4 * (LAPS + 1)
    keep = [r for r in more.laps if r["lap"] <= LAPS]
    assert report.csv_text(keep, report.LAP_COLUMNS) == (reference.out / "laps.csv").read_text()
    # ... and another sweep is refused
    with pytest.raises(CheckpointError, match="another sweep"):
        run_sweep(dataclasses.replace(spec, seeds=1), out, resume=True, plots=False)
    assert loop.batch_step._cache_size() == compiled  # one compile per track and batch shape


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Ray starting its processes
def test_ray_executor_gives_the_local_rows(spec, tmp_path):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'jaxrace[ray]')")
    two = dataclasses.replace(spec, tracks=("oval", "kidney"))
    local = run_sweep(two, tmp_path / "local", plots=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = run_sweep(two, tmp_path / "ray", executor="ray", plots=False)
    finally:
        ray.shutdown()
    assert local.complete and not local.failures, local.failures
    assert remote.complete and not remote.failures, remote.failures
    assert {r["track"] for r in remote.laps} == {"oval", "kidney"}
    for name in ("laps.csv", "summary.csv"):
        assert (tmp_path / "ray" / name).read_text() == (tmp_path / "local" / name).read_text()


class FakeRay:
    """Just enough of Ray for ``executors.run_ray``: tasks run in this process (the compiled
    programs are shared); the first track task dies after its first lap, as a lost worker."""

    class exceptions:
        class RayTaskError(Exception):
            pass

    class Ref:
        def __init__(self, value):
            self.value = value

    def __init__(self):
        self.track_calls = 0

    def is_initialized(self):
        return True

    def remote(self, **options):
        fake = self

        def wrap(fn):
            class Task:
                @staticmethod
                def remote(*args):
                    if fn is engine.oracle_task:
                        return FakeRay.Ref(fn(*args))
                    plan, laps, payload, opts = args  # submitted: a copy, as Ray serialises it
                    payload = {k: dict(v) for k, v in payload.items()}
                    fake.track_calls += 1
                    gen = fn(plan, laps, payload, opts)
                    return fake.dying(gen) if fake.track_calls == 1 else gen
            return Task()
        return wrap

    @staticmethod
    def dying(gen):
        for event in gen:
            yield event
            if isinstance(event, engine.LapDone):
                raise ConnectionError("the worker died")

    def get(self, ref):
        return ref.value if isinstance(ref, FakeRay.Ref) else ref

    def wait(self, refs, num_returns, timeout):
        return list(refs), []

    def cancel(self, *args, **kwargs):
        pass


def test_a_lost_ray_worker_continues_from_its_last_lap(spec, reference, tmp_path, monkeypatch):
    from jaxrace.sweep import executors

    fake = FakeRay()
    monkeypatch.setattr(executors, "require_ray", lambda: fake)
    result = run_sweep(spec, tmp_path / "lost", executor="ray", plots=False)
    assert fake.track_calls == 2 and result.complete and not result.failures
    assert (tmp_path / "lost" / "laps.csv").read_text() == (reference.out / "laps.csv").read_text()


def test_cells_group_by_what_the_trace_reads(spec):
    """Gains share one batch; a map resolution needs its own problem; a NURBS size its own
    static phase too."""
    plan = plan_sweep(dataclasses.replace(spec, grid=(("adapt.e_th", (0.08, 0.12)),)))[0]
    assert len(plan.cells) == 8 and plan.groups == (tuple(range(8)),)
    assert [label for label, _ in plan.statics] == ["seed0", "seed1"]
    assert sorted({c.adapt.e_th for c in plan.configs}) == [0.08, 0.12]
    assert plan.cells[1].folder(True) == "cells/oval/high/seed0/e_th=0.12"
    plan = plan_sweep(dataclasses.replace(spec, grid=(("adapt.map_resolution", (0.25, 0.5)),)))[0]
    assert len(plan.groups) == 2 and [label for label, _ in plan.statics] == ["seed0", "seed1"]
    plan = plan_sweep(dataclasses.replace(spec, grid=(("optimizer.n_control", (16, 20)),)))[0]
    assert len(plan.groups) == 2
    assert [label for label, _ in plan.statics] == ["seed0_n_control=16", "seed0_n_control=20",
                                                    "seed1_n_control=16", "seed1_n_control=20"]


def test_friction_fields_share_the_finest_grid_and_keep_their_values():
    track = Track.builtin("oval")
    coarse = scenarios.friction_field(scenarios.parse_scenario(
        {"mu": 1.0, "resolution": 0.5,
         "patch": [{"shape": "corner", "rank": 1, "radius": 1.5, "factor": 0.3, "edge": 0.5}]}), track)
    fine = scenarios.load_scenario("two_patches", track)          # 0.1 m
    fields, grid, exact = common_fields({"coarse": coarse, "fine": fine})
    assert fields["fine"] is fine                                  # on the common grid already
    assert grid.resolution == pytest.approx(0.1) and exact == {"coarse": True, "fine": True}
    assert fields["coarse"].values.shape == fine.values.shape
    # at the coarse field's nodes the resampled field is the original, bit for bit
    v, r = np.asarray(coarse.values), np.asarray(fields["coarse"].values)[::5, ::5]
    n = tuple(min(a, b) for a, b in zip(v.shape, r.shape))
    np.testing.assert_array_equal(r[:n[0], :n[1]], v[:n[0], :n[1]])
    assert np.ptp(v) > 0.5                                         # not a trivial field
    # and it is the same function everywhere on the track
    rng = np.random.default_rng(0)
    pts = jnp.asarray(np.asarray(track.xy)[rng.integers(0, len(track.xy), 500)]
                      + rng.normal(0, 0.3, (500, 2)))
    np.testing.assert_allclose(grid_lookup(fields["coarse"], pts), grid_lookup(coarse, pts),
                               rtol=1e-12, atol=1e-12)
    other = scenarios.friction_field(scenarios.parse_scenario({"mu": 1.0, "resolution": 0.25}), track)
    assert common_fields({"a": other, "b": fine})[2]["a"] is False  # 0.25 is no multiple of 0.1


def test_sweep_file_flags_and_round_trip(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('tracks = ["oval"]\nscenarios = ["high", "low"]\nseeds = 2\nlaps = 3\n'
                 'oracle = false\noracle_margin = "plant"\n[set]\n"optimizer.generations" = 7\nadapt.R = 0.1\n'
                 '[grid]\n"adapt.e_th" = [0.08, 0.12]\n')
    spec = build_spec(read_sweep_file(f), set_items=["adapt.w_plus=0.5"],
                      grid_items=["adapt.w_minus=-2,-4"])
    assert (spec.config.optimizer.generations, spec.config.adapt.R, spec.config.adapt.w_plus) == (7, 0.1, 0.5)
    assert spec.grid == (("adapt.e_th", (0.08, 0.12)), ("adapt.w_minus", (-2, -4)))
    assert [s.label for s in settings(spec)][:2] == ["e_th=0.08_w_minus=-2", "e_th=0.08_w_minus=-4"]
    assert spec.n_laps == 3 and spec.seeds == 2 and not spec.oracle
    assert spec.oracle_margin == "plant"
    (tmp_path / "config.toml").write_text(config_mod.dumps(spec.config))
    (tmp_path / "sweep.toml").write_text(dumps_sweep(spec))
    assert build_spec(read_sweep_file(tmp_path / "sweep.toml")) == spec
    f.write_text('trakcs = ["oval"]\n')
    with pytest.raises(SweepError, match="unknown key"):
        read_sweep_file(f)
    with pytest.raises(SweepError, match="not a config key"):
        build_spec(None, grid_items=["adapt.nope=1,2"])
    with pytest.raises(SweepError, match="must be"):
        build_spec(None, grid_items=["adapt.e_th=-1,0.1"])


def test_cli_sweep_flags_and_errors(spec, tmp_path, capsys):
    from jaxrace import cli

    args = cli.build_parser().parse_args(
        ["sweep", "oval", "kidney", "--scenarios", "high,two_patches", "--seeds", "3", "--laps", "4",
         "--grid", "adapt.e_th=0.08,0.1", "--set", "optimizer.n_samples=300", "--generations", "20",
         "--no-oracle", "--oracle-margin", "plant", "--out", str(tmp_path / "o")])
    spec = cli._sweep_spec(args)
    assert spec.tracks == ("oval", "kidney") and spec.scenarios == ("high", "two_patches")
    assert (spec.seeds, spec.n_laps, spec.oracle, spec.oracle_margin) == (3, 4, False, "plant")
    from jaxrace.sweep.oracle import ORACLE_MARGINS
    sweep_parser = cli.build_parser()._subparsers._group_actions[0].choices["sweep"]
    margin = next(a for a in sweep_parser._actions if a.dest == "oracle_margin")
    assert tuple(margin.choices) == ORACLE_MARGINS
    assert spec.config.optimizer.generations == 20 and spec.config.optimizer.n_samples == 300
    assert spec.grid == (("adapt.e_th", (0.08, 0.1)),)
    # --resume without tracks or a sweep file: the folder's sweep.toml
    done = tmp_path / "done"
    done.mkdir()
    (done / "config.toml").write_text(config_mod.dumps(spec.config))
    (done / "sweep.toml").write_text(dumps_sweep(spec))
    args = cli.build_parser().parse_args(["sweep", "--resume", "--laps", "6", "--out", str(done)])
    assert cli._sweep_spec(args) == dataclasses.replace(spec, laps=6)
    code = cli.main(["sweep", "oval", "--scenarios", "nope", "--no-cache", "--out", str(tmp_path / "o")])
    assert code == 2 and "unknown scenario 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()            # nothing is created before the checks


def test_settled_lap_and_gap():
    assert report.settled_lap([8.0, 7.5, 7.2, 7.21, 7.2]) == 3
    assert report.settled_lap([8.0, math.inf, 7.2]) == 3
    assert report.settled_lap([7.0, 7.2, math.inf]) is None
    assert report.gap_pct(5.5, 5.0) == pytest.approx(10.0)
    assert math.isinf(report.gap_pct(math.inf, 5.0)) and math.isnan(report.gap_pct(5.0, None))


def test_plant_margin_oracle_is_the_ocp_with_half_the_cars_width():
    """``oracle_margin = "plant"``: the minimum-time OCP with the walls less half the car's
    width (where the simulated car crashes), i.e. ``baselines.mintime`` at margin 0.155 m, and
    faster than the planner's 0.3 m corridor."""
    from jaxrace.baselines.mintime import mintime
    from jaxrace.baselines.speed_profile import Limits
    from jaxrace.sweep.oracle import G, margin_of, solve

    track = Track.builtin("oval")
    config = load(None, SMALL)
    fr = scenarios.friction_field(scenarios.parse_scenario({"mu": 0.9}), track)
    assert margin_of(config, "plant") == pytest.approx(0.5 * config.sim.width)
    strict = solve(track, fr, config, step=0.4, margin="plant")
    limits = Limits(v_max=config.vehicle.v_max, a_par_max=G, a_perp_max=G, friction="ellipse")
    direct = mintime(track, limits, 0.5 * config.sim.width, step=0.4, scale=0.9,
                     kappa_max=config.vehicle.kappa_max)
    assert strict["lap_time_s"] == pytest.approx(float(direct.lap_time), rel=1e-6)
    assert strict["lap_time_s"] < solve(track, fr, config, step=0.4)["lap_time_s"]
    with pytest.raises(SweepError, match="oracle_margin"):
        SweepSpec(oracle_margin="tight").validate()


def test_a_sweep_plans_each_track_at_its_own_resolution_unless_told(tmp_path):
    """Without --n-control, n_control in the file, a base config or an optimizer.n_control /
    n_samples override, every track gets suggest_resolution's count: one control point per
    2 m of lap or per 30 deg of turning, 35 samples each (at least 1000)."""
    from jaxrace.sweep.spec import Setting, cell_config

    kidney = Track.load("kidney")
    spec = build_spec(None, tracks=["kidney"])
    assert spec.n_control_auto
    cfg = cell_config(spec, kidney, Setting("default", {}), 0, "high")
    ds = np.diff(np.asarray(kidney.s), append=float(kidney.length))
    turning = np.degrees(np.sum(np.abs(np.asarray(kidney.curvature)) * ds))
    expect = max(16, round(float(kidney.length) / 2.0), round(turning / 30.0))
    assert cfg.optimizer.n_control == expect != 24
    assert cfg.optimizer.n_samples == max(1000, math.ceil(35 * expect / 100) * 100)
    told = [build_spec(None, n_control=20), build_spec(None, set_items=["optimizer.n_control=20"]),
            build_spec(None, set_items=["optimizer.n_samples=300"]),
            build_spec({"n_control": 20, "source": "s.toml"}),
            build_spec(None, grid_items=["optimizer.n_control=16,20"]),
            build_spec({"grid": {"optimizer.n_samples": [500, 800]}, "source": "s.toml"})]
    assert not any(s.n_control_auto for s in told)
    assert [s.config.optimizer.n_control for s in told] == [20, 20, 24, 20, 24, 24]
    (tmp_path / "base.toml").write_text(config_mod.dumps(load(None, {"optimizer": {"n_control": 18}})))
    based = build_spec(None, config_path=str(tmp_path / "base.toml"))
    assert not based.n_control_auto and based.config.optimizer.n_control == 18
    assert build_spec(None, n_control="auto").n_control_auto
