"""Config: defaults, TOML/YAML round trips, overrides and clear errors for bad values."""
import math

import pytest

from jaxrace import config as cfg


def test_defaults_and_kappa_max():
    c = cfg.Config()
    # kappa_max = tan(delta_max) / L with the F1TENTH figures of NOTES.md section 3
    assert c.vehicle.kappa_max == pytest.approx(math.tan(0.4189) / 0.3302, rel=1e-12)
    assert c.vehicle.kappa_steer == c.vehicle.kappa_max
    assert cfg.validate(c) is c
    # a steering reserve lowers the planner's curvature, not the car's own limit
    r = cfg.load(None, {"vehicle": {"steer_reserve": 0.03}})
    assert r.vehicle.kappa_max == pytest.approx(math.tan(0.4189 - 0.03) / 0.3302, rel=1e-12)
    assert r.vehicle.kappa_steer == c.vehicle.kappa_max
    with pytest.raises(cfg.ConfigError, match=r"\[vehicle\] steer_reserve must be in \[0, delta_max\)"):
        cfg.load(None, {"vehicle": {"steer_reserve": 0.5}})


def test_toml_round_trip(tmp_path):
    c = cfg.load(None, {"vehicle": {"v_max": 8.5}, "optimizer": {"n_control": 30, "seed": 7}})
    path = tmp_path / "config.toml"
    cfg.save(c, path)
    assert cfg.load(path) == c


def test_yaml_and_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("vehicle:\n  a_perp: 6.0\noptimizer:\n  generations: 10\n")
    c = cfg.load(path, {"optimizer": {"generations": 20}})
    assert c.vehicle.a_perp == 6.0 and c.optimizer.generations == 20


@pytest.mark.parametrize("section,key,value,match", [
    ("vehicle", "a_par", -1.0, "a_par must be > 0"),
    ("vehicle", "v_max", 0.0, "v_max must be > 0"),
    ("optimizer", "n_control", 0, "n_control must be at least"),
    ("optimizer", "generations", 2.5, "must be an integer"),
    ("optimizer", "dtype", "float16", "dtype must be"),
    ("adapt", "w_minus", 1.0, "w_minus must be negative"),
    ("adapt", "e_max", 0.05, "e_max must be >= e_th"),
    ("adapt", "spread", "disc", "spread must be"),
    ("adapt", "limit_map", "both", "limit_map must be 'single' or 'split'"),
    ("adapt", "error_point", "cog", "error_point must be 'rear' or 'footprint'"),
    ("adapt", "identify_slip", "yes", "identify_slip"),
    ("adapt", "friction_start", 1.2, r"friction_start must be in \[0, 1\]"),
    ("adapt", "cap_share", 0.0, r"cap_share must be in \(0, 1\]"),
    ("adapt", "par_share", 1.5, r"par_share must be in \(0, 1\]"),
    ("adapt", "crash_cut", -0.1, r"crash_cut must be in \[0, 5\] s"),
    ("sim", "mpc_slip_heading", 2.0, r"mpc_slip_heading must be in \[0, 1\]"),
    ("vehicle", "margin", float("nan"), "must be finite"),
])
def test_bad_values(section, key, value, match):
    with pytest.raises(cfg.ConfigError, match=match):
        cfg.load(None, {section: {key: value}})


def test_unknown_key_and_section_name_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[vehicle]\nvmax = 3\n")
    with pytest.raises(cfg.ConfigError, match=r"bad.toml.*unknown key 'vmax'"):
        cfg.load(path)
    path.write_text("[car]\nv_max = 3\n")
    with pytest.raises(cfg.ConfigError, match=r"unknown section \[car\]"):
        cfg.load(path)
    path.write_text("[vehicle\n")
    with pytest.raises(cfg.ConfigError, match="cannot parse"):
        cfg.load(path)
    with pytest.raises(cfg.ConfigError, match="not found"):
        cfg.load(tmp_path / "missing.toml")


def test_extend_below_is_a_share_and_needs_the_utilisation_gate():
    """[adapt] extend_below: in [0, 1), and only with gate_by_utilisation (the shares it reads)."""
    assert cfg.load(None, {}).adapt.extend_below == 0.8
    with pytest.raises(cfg.ConfigError, match=r"\[adapt\] extend_below must be in \[0, 1\)"):
        cfg.load(None, {"adapt": {"extend_below": 1.0}})
    with pytest.raises(cfg.ConfigError, match=r"extend_below needs gate_by_utilisation"):
        cfg.load(None, {"adapt": {"gate_by_utilisation": False}})
    assert not cfg.load(None, {"adapt": {"gate_by_utilisation": False, "extend_below": 0.0}}).adapt.gate_by_utilisation
