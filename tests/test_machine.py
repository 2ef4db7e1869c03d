"""The Machine pytree: the koivo1996 preset, file round trips, pytree behaviour
and every validation error (each must name the offending field, and the file)."""

from __future__ import annotations

import copy
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w

from exdyn_jax import dynamics as dyn
from exdyn_jax.machine import (
    Hydraulics,
    Machine,
    MachineError,
    koivo1996,
    koivo1996_centroidal,
    koivo1996_hydraulics,
    load_machine,
    machine_to_dict,
    preset,
    save_machine,
    validate_machine,
)

# ----------------------------------------------------------------------------- preset values


def _eq(x, want):
    np.testing.assert_array_equal(np.asarray(x, dtype=float), np.asarray(want, dtype=float))


def test_koivo1996_links_section(machine):
    lk = machine.links
    _eq(lk.a1, 0.05)
    _eq(lk.length, [5.16, 2.59, 1.33])
    _eq(lk.mass, [1566.0, 735.0, 432.0])
    _eq(lk.inertia_zz, [14250.6, 727.7, 224.6])
    # 3-D moments (doc section 5): I_yy = I_zz, I_xx = 0.1 I_zz
    _eq(lk.inertia_yy, [14250.6, 727.7, 224.6])
    np.testing.assert_allclose(lk.inertia_xx, [1425.06, 72.77, 22.46], rtol=1e-15)
    # reinterpreted d_AP -> L_O1G2 = 2.50 m; d_CQ, d_DR
    _eq(lk.com_distance, [2.50, 0.37, 0.65])
    # sigma9 (assumed 0.20), sigma5, sigma4
    _eq(lk.com_angle, [0.20, 0.3316, 0.3933])
    assert machine.name == "koivo1996"
    _eq(machine.gravity, 9.81)


def test_koivo1996_linkage_section(machine):
    g = machine.linkage
    want = dict(
        d_AB=2.71, sigma11=0.4957, d_AH=0.56, d_EH=0.42, d_AI=2.60, sigma10=0.4782,
        d_CF=0.77, sigma8=2.7105, d_CJ=0.63, sigma7=1.4661,
        d_CL=2.23,  # App. IV's d_DI reinterpreted
        sigma6=0.1536, d_DP=0.50,
        phi_P=1.10, l_LK=0.70, l_PK=0.80,  # assumed
    )
    for name, v in want.items():
        _eq(getattr(g, name), v)
    assert {f.name for f in dataclasses.fields(g)} == set(want)


def test_koivo1996_rams_section(machine):
    r = machine.rams
    _eq(r.bore, [0.110, 0.115, 0.100])
    _eq(r.rod, [0.075, 0.080, 0.070])
    _eq(r.count, [2, 1, 1])
    _eq(r.relief_pressure, 32e6)
    _eq(r.length_min, [2.132, 2.461, 1.913])
    _eq(r.length_max, [3.270, 3.812, 2.843])


def test_koivo1996_derived_ram_force_limits(machine):
    """Doc: push / pull boom 608.2 / 325.5, arm 332.4 / 171.5, bucket 251.3 / 128.2 kN."""
    push = np.asarray(machine.rams.force_push) / 1e3
    pull = np.asarray(machine.rams.force_pull) / 1e3
    np.testing.assert_allclose(push, [608.2, 332.4, 251.3], atol=0.05)
    np.testing.assert_allclose(pull, [325.5, 171.5, 128.2], atol=0.05)
    # areas are consistent with the forces
    np.testing.assert_allclose(machine.rams.head_area * 32e6, machine.rams.force_push, rtol=1e-15)
    np.testing.assert_allclose(machine.rams.rod_area * 32e6, machine.rams.force_pull, rtol=1e-15)


def test_koivo1996_joints_friction_swing(machine):
    _eq(machine.joints.lower, [-0.90, -2.70, -2.00])
    _eq(machine.joints.upper, [1.00, -0.50, 0.50])
    _eq(machine.friction.viscous, [2000.0, 1200.0, 300.0])
    _eq(machine.friction.coulomb, [1200.0, 800.0, 200.0])
    _eq(machine.friction.velocity_scale, 0.01)
    _eq(machine.swing.inertia, 40000.0)
    _eq(machine.swing.mass, 7000.0)
    _eq(machine.swing.torque_limit, 45e3)
    _eq(machine.swing.viscous, 8000.0)


def test_koivo1996_is_valid_and_fresh():
    m = koivo1996()
    assert validate_machine(m) is m
    # each call builds new arrays: mutating one preset cannot leak into another
    other = koivo1996()
    assert other.links.mass is not m.links.mass
    m.links.mass[0] = 1.0
    assert other.links.mass[0] == 1566.0 and koivo1996().links.mass[0] == 1566.0


def test_centroidal_preset():
    """I_G = I_printed - m L^2: boom 4463.1, arm 627.1, bucket 42.1 kg m^2."""
    c = koivo1996_centroidal()
    base = koivo1996()
    assert c.name == "koivo1996_centroidal"
    np.testing.assert_allclose(c.links.inertia_zz, [4463.1, 627.1, 42.1], atol=0.05)
    np.testing.assert_allclose(
        c.links.inertia_zz, base.links.inertia_zz - base.links.mass * base.links.com_distance**2, rtol=1e-14
    )
    np.testing.assert_allclose(c.links.inertia_xx, 0.1 * c.links.inertia_zz, rtol=1e-15)
    np.testing.assert_allclose(c.links.inertia_yy, c.links.inertia_zz, rtol=1e-15)
    # everything else is the default machine
    _eq(c.links.mass, base.links.mass)
    _eq(c.links.com_distance, base.links.com_distance)
    _eq(c.linkage.d_CL, base.linkage.d_CL)
    validate_machine(c)


def test_presets_by_name():
    assert preset("koivo1996").name == "koivo1996"
    assert load_machine("koivo1996_centroidal").name == "koivo1996_centroidal"


# ----------------------------------------------------------------------------- file round trips


def _assert_same_machine(a: Machine, b: Machine):
    assert a.name == b.name
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    assert len(la) == len(lb) == 57  # every number of the machine (40, and 17 of the drive)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("suffix", [".toml", ".json"])
@pytest.mark.parametrize("make", [koivo1996, koivo1996_centroidal])
def test_round_trip(tmp_path, suffix, make):
    m = make()
    path = save_machine(m, tmp_path / f"machine{suffix}")
    assert path.exists()
    text = path.read_text()
    if suffix == ".json":
        assert json.loads(text)["links"]["mass"] == [1566.0, 735.0, 432.0]
    else:
        assert "[links]" in text
    back = load_machine(path)
    _assert_same_machine(m, back)


def test_round_trip_modified_machine(tmp_path):
    m = koivo1996()
    m2 = dataclasses.replace(
        m, links=dataclasses.replace(m.links, mass=np.array([1600.5, 700.25, 400.125])), name="heavy"
    )
    back = load_machine(save_machine(m2, tmp_path / "heavy.toml"))
    _assert_same_machine(m2, back)
    assert back.name == "heavy"


def test_save_refuses_invalid_machine(tmp_path):
    m = koivo1996()
    bad = dataclasses.replace(m, links=dataclasses.replace(m.links, mass=np.array([1566.0, -1.0, 432.0])))
    with pytest.raises(MachineError, match=r"links\.mass\[1\]"):
        save_machine(bad, tmp_path / "bad.toml")
    assert not (tmp_path / "bad.toml").exists()


# ----------------------------------------------------------------------------- pytree


def test_machine_is_a_pytree_vmap_over_masses(machine):
    q = jnp.array([0.2, -1.5, -1.0])
    masses = jnp.array([[1566.0, 735.0, 432.0], [1000.0, 500.0, 300.0], [2000.0, 900.0, 600.0]])

    def with_mass(mass):
        return dataclasses.replace(machine, links=dataclasses.replace(machine.links, mass=mass))

    one = jax.jit(lambda mass: dyn.gravity_torques(with_mass(mass), q))
    got = jax.vmap(one)(masses)
    want = np.stack([np.asarray(one(mm)) for mm in masses])
    np.testing.assert_allclose(got, want, rtol=1e-13)
    # G is linear in the masses: different masses give different torques
    assert not np.allclose(got[0], got[1])

    # a batched Machine (every leaf with a leading axis) works under vmap directly
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (3,) + jnp.shape(x)), machine)
    batch = dataclasses.replace(batch, links=dataclasses.replace(batch.links, mass=masses))
    got2 = jax.vmap(lambda mm: dyn.gravity_torques(mm, q))(batch)
    np.testing.assert_allclose(got2, want, rtol=1e-13)


def test_machine_grad_wrt_masses(machine):
    q = jnp.array([0.2, -1.5, -1.0])
    # dV/dm_i = g z_Gi
    grad = jax.jit(jax.grad(lambda mm: dyn.potential_energy(mm, q)))(machine)
    assert isinstance(grad, Machine)
    z = np.asarray(dyn.com_positions(machine, q))[:, 1]
    np.testing.assert_allclose(grad.links.mass, 9.81 * z, rtol=1e-13)
    # dV/dg = sum m z
    np.testing.assert_allclose(grad.gravity, np.sum(np.asarray(machine.links.mass) * z), rtol=1e-13)

    # grad of a torque w.r.t. masses matches central differences
    @jax.jit
    def f(mass):
        m = dataclasses.replace(machine, links=dataclasses.replace(machine.links, mass=mass))
        return dyn.gravity_torques(m, q)[0]

    m0 = jnp.asarray(machine.links.mass)
    g = jax.grad(f)(m0)
    h = 1e-3
    fd = np.array([(f(m0.at[i].add(h)) - f(m0.at[i].add(-h))) / (2 * h) for i in range(3)])
    np.testing.assert_allclose(g, fd, rtol=1e-8)


def test_astype_float32(machine):
    m32 = machine.astype(jnp.float32)
    assert all(jnp.asarray(x).dtype == jnp.float32 for x in jax.tree_util.tree_leaves(m32))
    assert m32.name == machine.name


# ----------------------------------------------------------------------------- validation errors


def _data():
    return copy.deepcopy(machine_to_dict(koivo1996()))


def _set(path_value):
    """Mutation: set data[sec][key] (or data[sec][key][i]) = value."""
    path, value = path_value

    def mutate(d):
        ref = d
        for k in path[:-1]:
            ref = ref[k]
        ref[path[-1]] = value

    return mutate


def _del(*path):
    def mutate(d):
        ref = d
        for k in path[:-1]:
            ref = ref[k]
        del ref[path[-1]]

    return mutate


# (id, mutation, fragments the message must contain)
CASES = [
    ("zero-mass", _set((("links", "mass", 1), 0.0)), ["links.mass[1]", "positive"]),
    ("negative-mass", _set((("links", "mass", 2), -432.0)), ["links.mass[2]", "positive"]),
    ("nan-inertia", _set((("links", "inertia_zz", 0), float("nan"))), ["links.inertia_zz[0]", "finite"]),
    ("inf-inertia", _set((("links", "inertia_xx", 2), float("inf"))), ["links.inertia_xx[2]", "finite"]),
    ("zero-inertia", _set((("links", "inertia_yy", 2), 0.0)), ["links.inertia_yy[2]", "positive"]),
    ("negative-inertia", _set((("links", "inertia_zz", 1), -727.7)), ["links.inertia_zz[1]", "positive"]),
    ("triangle", _set((("links", "inertia_xx", 0), 30000.0)), ["links.inertia_xx/inertia_yy/inertia_zz[0]", "triangle"]),
    ("unknown-top-key", _set((("colour",), "red")), ["unknown key", "colour"]),
    ("unknown-section-key", _set((("links", "colour"), 1.0)), ["links.colour", "unknown key"]),
    ("missing-key", _del("links", "mass"), ["links.mass", "missing key"]),
    ("missing-gravity", _del("gravity"), ["missing key", "gravity"]),
    ("missing-section", _del("rams"), ["missing key", "rams"]),
    ("section-not-table", _set((("swing",), 3.0)), ["swing", "table"]),
    ("wrong-shape-vector", _set((("links", "mass"), [1566.0, 735.0])), ["links.mass", "shape", "(3,)", "(2,)"]),
    ("wrong-shape-scalar", _set((("links", "a1"), [0.05, 0.05])), ["links.a1", "shape", "scalar"]),
    ("non-numeric", _set((("links", "mass"), "heavy")), ["links.mass", "not a number", "heavy"]),
    ("non-numeric-element", _set((("rams", "bore"), ["big", 0.115, 0.1])), ["rams.bore", "not a number"]),
    ("non-numeric-gravity", _set((("gravity",), "down")), ["gravity", "not a number"]),
    ("negative-gravity", _set((("gravity",), -9.81)), ["gravity", "positive"]),
    ("inverted-joint-limits", _set((("joints", "lower", 1), 0.0)), ["joints.lower[1]", "inverted"]),
    ("inverted-ram-limits", _set((("rams", "length_min", 2), 3.0)), ["rams.length_min[2]", "inverted"]),
    ("rod-equals-bore", _set((("rams", "rod", 0), 0.110)), ["rams.rod[0]", "bore"]),
    ("rod-exceeds-bore", _set((("rams", "rod", 2), 0.2)), ["rams.rod[2]", "bore"]),
    ("four-bar", _set((("linkage", "l_LK"), 0.05)), ["linkage.l_LK", "four-bar", "assemble"]),
    ("non-positive-pin-distance", _set((("linkage", "d_AB"), 0.0)), ["linkage.d_AB", "positive"]),
    ("zero-velocity-scale", _set((("friction", "velocity_scale"), 0.0)), ["friction.velocity_scale", "positive"]),
    ("hydraulics-nan", _set((("hydraulics", "bulk_modulus"), float("nan"))), ["hydraulics.bulk_modulus", "finite"]),
    ("hydraulics-inf-element", _set((("hydraulics", "dead_volume_rod", 2), float("inf"))),
     ["hydraulics.dead_volume_rod[2]", "finite"]),
    ("hydraulics-zero-flow", _set((("hydraulics", "valve_rated_flow", 1), 0.0)), ["hydraulics.valve_rated_flow[1]", "positive"]),
    ("hydraulics-zero-volume", _set((("hydraulics", "dead_volume_head", 0), 0.0)), ["hydraulics.dead_volume_head[0]", "positive"]),
    ("hydraulics-zero-time-constant", _set((("hydraulics", "spool_time_constant", 2), 0.0)),
     ["hydraulics.spool_time_constant[2]", "positive"]),
    ("hydraulics-negative-supply", _set((("hydraulics", "supply_pressure"), -30e6)), ["hydraulics.supply_pressure", "positive"]),
    ("hydraulics-zero-laminar-drop", _set((("hydraulics", "laminar_drop"), 0.0)), ["hydraulics.laminar_drop", "positive"]),
    ("hydraulics-zero-ramp", _set((("hydraulics", "ramp_smoothing"), 0.0)), ["hydraulics.ramp_smoothing", "positive"]),
    ("hydraulics-negative-leakage", _set((("hydraulics", "leakage", 0), -1e-12)), ["hydraulics.leakage[0]", "non-negative"]),
    ("hydraulics-negative-damping", _set((("hydraulics", "end_stop_damping", 1), -1.0)),
     ["hydraulics.end_stop_damping[1]", "non-negative"]),
    ("hydraulics-tank-above-supply", _set((("hydraulics", "tank_pressure"), 40e6)), ["hydraulics.tank_pressure", "supply"]),
    ("hydraulics-wrong-shape-vector", _set((("hydraulics", "end_stop_stiffness"), [2e8, 1e8])),
     ["hydraulics.end_stop_stiffness", "shape", "(3,)", "(2,)"]),
    ("hydraulics-wrong-shape-scalar", _set((("hydraulics", "bulk_modulus"), [1e9, 1e9, 1e9])),
     ["hydraulics.bulk_modulus", "shape", "scalar"]),
    ("hydraulics-non-numeric", _set((("hydraulics", "bulk_modulus"), "stiff")), ["hydraulics.bulk_modulus", "not a number"]),
    ("hydraulics-unknown-key", _set((("hydraulics", "pump_speed"), 1.0)), ["hydraulics.pump_speed", "unknown key"]),
    ("hydraulics-missing-key", _del("hydraulics", "bulk_modulus"), ["hydraulics.bulk_modulus", "missing key"]),
    ("hydraulics-not-table", _set((("hydraulics",), 1.0)), ["hydraulics", "table"]),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("fmt", ["toml", "json"])
def test_validation_error_names_field_and_file(tmp_path, case, fmt):
    _, mutate, fragments = case
    data = _data()
    mutate(data)
    path = tmp_path / f"bad_{case[0]}.{fmt}"
    if fmt == "toml":
        path.write_text(tomli_w.dumps(data))
    else:
        path.write_text(json.dumps(data))  # NaN / Infinity are written as JSON extensions
    with pytest.raises(MachineError) as exc:
        load_machine(path)
    msg = str(exc.value)
    assert str(path) in msg, msg
    for frag in fragments:
        assert frag in msg, (frag, msg)


def test_unmodified_dict_loads(tmp_path):
    """Control for the cases above: the unmutated description is valid."""
    path = tmp_path / "ok.toml"
    path.write_text(tomli_w.dumps(_data()))
    _assert_same_machine(load_machine(path), koivo1996())


@pytest.mark.parametrize("fmt", ["toml", "json"])
def test_a_file_without_hydraulics_gets_the_defaults_and_says_so(tmp_path, fmt):
    data = _data()
    del data["hydraulics"]
    path = tmp_path / f"old.{fmt}"
    path.write_text(tomli_w.dumps(data) if fmt == "toml" else json.dumps(data))
    with pytest.warns(UserWarning, match=r"no \[hydraulics\] table: using the koivo1996 defaults") as record:
        m = load_machine(path)
    assert str(path) in str(record[0].message)
    _assert_same_machine(m, koivo1996())


def test_hydraulics_defaults_and_round_trip(tmp_path):
    m = koivo1996()
    h = m.hydraulics
    assert isinstance(h, Hydraulics)
    np.testing.assert_array_equal(h.valve_rated_flow, [1.5e-3, 1.25e-3, 0.85e-3])
    assert float(h.supply_pressure) == 30e6 and float(h.tank_pressure) == 0.5e6 and float(h.bulk_modulus) == 1e9
    _assert_same_machine(koivo1996_centroidal(), dataclasses.replace(
        koivo1996_centroidal(), hydraulics=koivo1996_hydraulics()))
    text = save_machine(m, tmp_path / "m.toml").read_text()
    assert "[hydraulics]" in text
    changed = dataclasses.replace(m, hydraulics=dataclasses.replace(h, bulk_modulus=np.array(1.4e9),
                                                                    leakage=np.array([1e-12, 0.0, 2e-12])))
    for suffix in (".toml", ".json"):
        _assert_same_machine(changed, load_machine(save_machine(changed, tmp_path / f"changed{suffix}")))


def test_validate_machine_object_names_field_and_source(machine):
    bad = dataclasses.replace(
        machine, links=dataclasses.replace(machine.links, inertia_zz=np.array([14250.6, np.nan, 224.6]))
    )
    with pytest.raises(MachineError, match=r"^my\.toml: links\.inertia_zz\[1\]: must be finite"):
        validate_machine(bad, source="my.toml")
    with pytest.raises(MachineError, match=r"^links\.inertia_zz\[1\]"):
        validate_machine(bad)
    # scalar fields carry no index
    bad2 = dataclasses.replace(machine, rams=dataclasses.replace(machine.rams, relief_pressure=np.array(0.0)))
    with pytest.raises(MachineError, match=r"^rams\.relief_pressure: must be positive"):
        validate_machine(bad2)


def test_unknown_preset():
    with pytest.raises(MachineError, match=r"unknown machine preset 'koivo2000'.*koivo1996"):
        preset("koivo2000")
    # load_machine treats an unknown name as a path
    with pytest.raises(MachineError, match=r"koivo2000: no such file.*not a preset"):
        load_machine("koivo2000")


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere" / "machine.toml"
    with pytest.raises(MachineError) as exc:
        load_machine(path)
    assert str(path) in str(exc.value) and "no such file" in str(exc.value)


@pytest.mark.parametrize("fmt,text", [("toml", "[links\nmass = [1, 2"), ("json", '{"links": ')])
def test_unparsable_file(tmp_path, fmt, text):
    path = tmp_path / f"broken.{fmt}"
    path.write_text(text)
    with pytest.raises(MachineError) as exc:
        load_machine(path)
    assert str(path) in str(exc.value) and "cannot parse" in str(exc.value)


def test_machine_error_is_value_error():
    assert issubclass(MachineError, ValueError)


def test_load_machine_directory_and_binary_file_are_named_errors(tmp_path):
    from exdyn_jax.machine import MachineError, load_machine

    with pytest.raises(MachineError, match="no such file"):
        load_machine(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(MachineError, match=r"bad\.toml: cannot (read|parse)"):
        load_machine(bad)
