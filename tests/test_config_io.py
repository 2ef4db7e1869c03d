"""Gains, soil and dig-plan TOML files: round trips and every validation error."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from exdyn_jax.config_io import (
    ConfigError,
    GainsConfig,
    load_gains,
    load_plan,
    load_soil,
    save_gains,
    save_plan,
    save_soil,
)
from exdyn_jax.controller import Gains, paper_gains, second_order_gains
from exdyn_jax.reference import default_dig_plan
from exdyn_jax.soil import SoilContact, silty_clay_1996

GAINS_OK = """
[gains]
space = "torque"
kp = [1.0, 2, 3.5]
kd = [4.0, 5.0, 6.0]
kf = [0.1, 0.2, 0.3]
mass_offset = 0.05
"""

SOIL_OK = """
[soil]
model = "alekseeva"
k_p = 1.0005
k_s = 5500.0
b = 0.61
h = 0.5
mu = 0.1
N = 1.0
eps = 55000.0
V_b = 0.58
density = 1921.8
direction_offset = 0.1
"""


def write(tmp_path, text, name="f.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def no_temp_files(folder):
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")] == []


# ----------------------------------------------------------------------------- gains


def test_gains_round_trip(tmp_path):
    g = second_order_gains(0.1, 0.2, kf=0.3)
    p = save_gains(tmp_path / "gains.toml", g, mass_offset=0.1, meta={"source": "exdyn tune", "loss": 1.5e-6})
    cfg = load_gains(p)
    assert isinstance(cfg, GainsConfig)
    assert cfg.gains.space == "acceleration"
    np.testing.assert_array_equal(cfg.gains.kp, np.asarray(g.kp))
    np.testing.assert_array_equal(cfg.gains.kd, np.asarray(g.kd))
    np.testing.assert_array_equal(cfg.gains.kf, np.full(3, 0.3))
    assert cfg.mass_offset == 0.1
    assert cfg.meta == {"source": "exdyn tune", "loss": 1.5e-6}
    assert no_temp_files(tmp_path)
    # a GainsConfig saves back unchanged
    save_gains(tmp_path / "again.toml", cfg)
    assert (tmp_path / "again.toml").read_text() == p.read_text()


def test_gains_file_as_written_by_hand(tmp_path):
    cfg = load_gains(write(tmp_path, GAINS_OK))
    assert cfg.gains.space == "torque"
    np.testing.assert_array_equal(cfg.gains.kp, [1.0, 2.0, 3.5])
    assert cfg.mass_offset == 0.05 and cfg.meta == {}


def test_gains_optional_keys(tmp_path):
    cfg = load_gains(write(tmp_path, '[gains]\nspace = "acceleration"\nkp = [1, 1, 1]\nkd = [2, 2, 2]\n'))
    np.testing.assert_array_equal(cfg.gains.kf, np.zeros(3))
    assert cfg.mass_offset is None


def test_paper_gains_round_trip_without_offset(tmp_path):
    p = save_gains(tmp_path / "g.toml", paper_gains("torque"))
    cfg = load_gains(p)
    assert cfg.gains.space == "torque" and cfg.mass_offset is None
    np.testing.assert_array_equal(cfg.gains.kp, np.full(3, 638863.0))


@pytest.mark.parametrize(
    "text, field, words",
    [
        ('[gains]\nspace = "joint"\nkp = [1,1,1]\nkd = [1,1,1]\n', "gains.space", "must be one of"),
        ('[gains]\nkp = [1,1,1]\nkd = [1,1,1]\n', "gains.space", "missing key"),
        ('[gains]\nspace = "torque"\nkd = [1,1,1]\n', "gains.kp", "missing key"),
        ('[gains]\nspace = "torque"\nkp = [1,1,1]\nkd = [1,1,1]\nki = [1,1,1]\n', "gains.ki", "unknown key"),
        ('[gains]\nspace = "torque"\nkp = [1,"a",1]\nkd = [1,1,1]\n', "gains.kp[1]", "not a number"),
        ('[gains]\nspace = "torque"\nkp = [1,true,1]\nkd = [1,1,1]\n', "gains.kp[1]", "not a number"),
        ('[gains]\nspace = "torque"\nkp = [1,1,1]\nkd = [1,nan,1]\n', "gains.kd[1]", "finite"),
        ('[gains]\nspace = "torque"\nkp = [1,1,inf]\nkd = [1,1,1]\n', "gains.kp[2]", "finite"),
        ('[gains]\nspace = "torque"\nkp = [1,-2,1]\nkd = [1,1,1]\n', "gains.kp[1]", "non-negative"),
        ('[gains]\nspace = "torque"\nkp = [1,1,1]\nkd = [1,1,1]\nkf = [0,0,-1]\n', "gains.kf[2]", "non-negative"),
        ('[gains]\nspace = "torque"\nkp = [1,1]\nkd = [1,1,1]\n', "gains.kp", "3 entries"),
        ('[gains]\nspace = "torque"\nkp = 5.0\nkd = [1,1,1]\n', "gains.kp", "list of 3"),
        ('[gains]\nspace = "torque"\nkp = [1,1,1]\nkd = [1,1,1]\nmass_offset = -1.0\n', "gains.mass_offset", "greater than -1"),
        ('[gains]\nspace = "torque"\nkp = [1,1,1]\nkd = [1,1,1]\nmass_offset = "ten"\n', "gains.mass_offset", "not a number"),
        ('[gain]\nspace = "torque"\n', "gain", "unknown key"),
        ('gains = 3\n', "gains", "must be a table"),
    ],
)
def test_gains_errors_name_file_and_field(tmp_path, text, field, words):
    p = write(tmp_path, text, "bad_gains.toml")
    with pytest.raises(ConfigError) as exc:
        load_gains(p)
    msg = str(exc.value)
    assert str(p) in msg and f"{field}:" in msg and words in msg, msg


def test_gains_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such gains file"):
        load_gains(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="cannot parse TOML"):
        load_gains(write(tmp_path, "[gains\nspace = 1", "broken.toml"))
    with pytest.raises(ConfigError, match="not a file"):
        load_gains(tmp_path)


def test_save_refuses_invalid_gains(tmp_path):
    bad = Gains(kp=np.array([1.0, -1.0, 1.0]), kd=np.ones(3), kf=np.zeros(3), space="torque")
    with pytest.raises(ConfigError, match=r"gains.kp\[1\]"):
        save_gains(tmp_path / "g.toml", bad)
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- soil


def test_soil_round_trip_with_contact(tmp_path):
    soil = silty_clay_1996()
    contact = SoilContact(ground_height=-1.2, sharpness=80.0, velocity_scale=0.02, mode="hard", payload=True)
    cfg = load_soil(save_soil(tmp_path / "soil.toml", soil, contact))
    for f in dataclasses.fields(soil):
        assert float(getattr(cfg.soil, f.name)) == float(getattr(soil, f.name)), f.name
    c = cfg.make_contact()
    assert (float(c.ground_height), float(c.sharpness), float(c.velocity_scale), c.mode, c.payload) == (-1.2, 80.0, 0.02, "hard", True)
    assert no_temp_files(tmp_path)


def test_soil_without_contact_uses_given_ground(tmp_path):
    cfg = load_soil(write(tmp_path, SOIL_OK))
    assert cfg.contact == {}
    c = cfg.make_contact(ground_height=-1.7)
    assert float(c.ground_height) == -1.7 and c.mode == "smooth"
    cfg2 = load_soil(write(tmp_path, SOIL_OK + "[contact]\nsharpness = 20.0\n", "s2.toml"))
    c2 = cfg2.make_contact(ground_height=-1.7)
    assert float(c2.sharpness) == 20.0 and float(c2.ground_height) == -1.7


@pytest.mark.parametrize(
    "edit, field, words",
    [
        (('model = "alekseeva"', 'model = "mohr"'), "soil.model", "only 'alekseeva'"),
        (("k_s = 5500.0\n", ""), "soil.k_s", "missing key"),
        (("mu = 0.1\n", "mu = 0.1\nphi = 0.3\n"), "soil.phi", "unknown key"),
        (("eps = 55000.0", "eps = -1.0"), "soil.eps", "non-negative"),
        (("b = 0.61", "b = 0.0"), "soil.b", "positive"),
        (("h = 0.5", 'h = "deep"'), "soil.h", "not a number"),
        (("V_b = 0.58", "V_b = nan"), "soil.V_b", "finite"),
        (("direction_offset = 0.1", "direction_offset = 2.0"), "soil.direction_offset", "pi/2"),
    ],
)
def test_soil_errors(tmp_path, edit, field, words):
    text = SOIL_OK.replace(*edit)
    assert text != SOIL_OK
    p = write(tmp_path, text, "bad_soil.toml")
    with pytest.raises(ConfigError) as exc:
        load_soil(p)
    msg = str(exc.value)
    assert str(p) in msg and f"{field}:" in msg and words in msg, msg


@pytest.mark.parametrize(
    "contact, field, words",
    [
        ('mode = "soft"', "contact.mode", "must be one of"),
        ("payload = 1", "contact.payload", "true or false"),
        ("sharpness = 0.0", "contact.sharpness", "positive"),
        ("velocity_scale = -0.01", "contact.velocity_scale", "positive"),
        ("ground_height = inf", "contact.ground_height", "finite"),
        ("depth = 1.0", "contact.depth", "unknown key"),
    ],
)
def test_contact_errors(tmp_path, contact, field, words):
    p = write(tmp_path, SOIL_OK + "[contact]\n" + contact + "\n", "bad_contact.toml")
    with pytest.raises(ConfigError) as exc:
        load_soil(p)
    msg = str(exc.value)
    assert str(p) in msg and f"{field}:" in msg and words in msg, msg


def test_soil_missing_table(tmp_path):
    with pytest.raises(ConfigError, match="soil: missing key"):
        load_soil(write(tmp_path, "[contact]\nmode = 'hard'\n"))
    with pytest.raises(ConfigError, match="no such soil file"):
        load_soil(tmp_path / "nope.toml")


# ----------------------------------------------------------------------------- plan


def test_plan_round_trip(tmp_path):
    plan = default_dig_plan(silty_clay_1996())
    back = load_plan(save_plan(tmp_path / "plan.toml", plan))
    for f in dataclasses.fields(plan):
        np.testing.assert_array_equal(np.asarray(getattr(back, f.name)), np.asarray(getattr(plan, f.name)), err_msg=f.name)
    assert float(back.drag_length) == pytest.approx(float(plan.drag_length))
    assert no_temp_files(tmp_path)


def _plan_text(tmp_path):
    return save_plan(tmp_path / "ok.toml", default_dig_plan()).read_text()


@pytest.mark.parametrize(
    "mutate, field, words",
    [
        (lambda d: d.update(durations=[0.75, 0.75, 1.75, 1.0]), "plan.durations", "5 entries"),
        (lambda d: d.update(durations=[0.75, -0.75, 1.75, 1.0, 0.75]), "plan.durations[1]", "positive"),
        (lambda d: d.update(start=[6.7, -0.6]), "plan.start", "3 entries"),
        (lambda d: d.pop("cut_depth"), "plan.cut_depth", "missing key"),
        (lambda d: d.update(cut_depth=0.0), "plan.cut_depth", "positive"),
        (lambda d: d.update(speed=1.0), "plan.speed", "unknown key"),
        (lambda d: d.update(entry_x="far"), "plan.entry_x", "not a number"),
        (lambda d: d.update(lift=[3.9, float("nan")]), "plan.lift[1]", "finite"),
        (lambda d: d.update(clearance=-0.1), "plan.clearance", "non-negative"),
    ],
)
def test_plan_errors(tmp_path, mutate, field, words):
    import tomllib

    import tomli_w

    data = tomllib.loads(_plan_text(tmp_path))
    mutate(data["plan"])
    p = write(tmp_path, tomli_w.dumps(data), "bad_plan.toml")
    with pytest.raises(ConfigError) as exc:
        load_plan(p)
    msg = str(exc.value)
    assert str(p) in msg and f"{field}:" in msg and words in msg, msg
