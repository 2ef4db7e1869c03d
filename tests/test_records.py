"""The recorded-dig format: write/read round trips, pressures, synthetic records, every error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from exdyn_jax.machine import koivo1996, save_machine
from exdyn_jax.records import (
    RETURN_PRESSURE,
    DigRecord,
    RecordError,
    forces_to_pressures,
    pressures_to_forces,
    read_record,
    record_from_simulation,
    sidecar_path,
    write_record,
)
from exdyn_jax.simulation import SimResult

N = 201  # samples of the fake 1 kHz run


@pytest.fixture(scope="module")
def fake_result():
    """A SimResult with smooth made-up signals (no simulation needed), 1 kHz, 0.2 s."""
    t = np.arange(N) / 1000.0
    w = 2 * np.pi * np.array([1.0, 1.5, 2.0])
    q = np.array([0.45, -1.07, -1.03]) + 0.1 * np.sin(w * t[:, None])
    qd = 0.1 * w * np.cos(w * t[:, None])
    # forces crossing zero, pushing and pulling, up to the limits
    F = np.array([6e5, 3.3e5, 2.5e5]) * np.sin(2 * np.pi * 3 * t[:, None] + np.array([0.0, 1.0, 2.0]))
    L = 2.5 + 0.1 * np.sin(t[:, None] + np.arange(3))
    f_tip = np.stack([-2e4 * t, 5e3 * t], axis=1)
    return SimResult(
        t=t, q=q, qd=qd, q_des=q, qd_des=qd, tip=np.zeros((N, 2)), tip_des=np.zeros((N, 2)), ram_length=L,
        ram_force=F, ram_force_cmd=F, f_tip=f_tip, fill=np.zeros(N), saturated=np.zeros((N, 3), bool), summary=None,
    )


def test_pressure_conversion_inverts_and_is_continuous():
    m = koivo1996()
    a_head, a_rod = np.asarray(m.rams.head_area), np.asarray(m.rams.rod_area)
    switch = RETURN_PRESSURE * (a_head - a_rod)
    F = np.stack([np.linspace(-3e5, 6e5, 1001)] * 3, axis=1)
    ph, pr = forces_to_pressures(m, F)
    np.testing.assert_allclose(pressures_to_forces(m, ph, pr), F, rtol=0, atol=1e-8 * 6e5)
    # the low-pressure chamber is at the return pressure; pushing loads the head side
    assert np.all(np.minimum(ph, pr) >= RETURN_PRESSURE * (1 - 1e-12))
    push = F >= switch
    np.testing.assert_array_equal(pr[push], RETURN_PRESSURE)
    np.testing.assert_array_equal(ph[~push], RETURN_PRESSURE)
    # continuous: both chambers at p0 at the switch point
    ph0, pr0 = forces_to_pressures(m, switch[None, :])
    np.testing.assert_allclose(ph0, RETURN_PRESSURE)
    np.testing.assert_allclose(pr0, RETURN_PRESSURE)
    assert np.max(np.abs(np.diff(ph, axis=0))) < 1e6 and np.max(np.abs(np.diff(pr, axis=0))) < 2e6


def test_round_trip_forces(tmp_path, fake_result):
    r = fake_result
    data = {"t": r.t, "q": r.q, "qd": r.qd, "ram_force": r.ram_force, "ram_length": r.ram_length, "f_tip": r.f_tip,
            "my_channel": np.arange(N, dtype=float)}
    p = write_record(tmp_path / "dig.csv", data, "koivo1996", -1.5, 1000.0, "forces variant", meta={"operator": "test"})
    assert sidecar_path(p).exists()
    assert [x.name for x in tmp_path.iterdir() if x.name.endswith(".tmp")] == []
    rec = read_record(p)
    for attr in ("t", "q", "qd", "ram_force", "ram_length", "f_tip"):
        np.testing.assert_array_equal(getattr(rec, attr), np.asarray(getattr(r, attr)), err_msg=attr)  # exact: repr floats
    assert rec.pressure_head is None and not rec.has_pressures
    np.testing.assert_array_equal(rec.forces(), r.ram_force)
    assert (rec.machine, rec.ground_height, rec.sample_rate, rec.notes, rec.version) == ("koivo1996", -1.5, 1000.0, "forces variant", 1)
    assert rec.meta["operator"] == "test" and rec.meta["units"]["F_boom"] == "N"
    np.testing.assert_array_equal(rec.extra["my_channel"], np.arange(N))
    assert len(rec) == N
    # a read record writes back to the same CSV
    write_record(tmp_path / "again.csv", rec)
    assert (tmp_path / "again.csv").read_text() == p.read_text()
    assert json.loads(sidecar_path(tmp_path / "again.csv").read_text())["operator"] == "test"


def test_round_trip_sim_result(tmp_path, fake_result):
    p = write_record(tmp_path / "run.csv", fake_result, "koivo1996", -1.5)
    rec = read_record(p)
    assert rec.sample_rate == pytest.approx(1000.0)
    np.testing.assert_array_equal(rec.ram_force, fake_result.ram_force)
    np.testing.assert_array_equal(rec.qd, fake_result.qd)


def test_pressures_variant_recovers_forces(tmp_path, fake_result):
    m = koivo1996()
    save_machine(m, tmp_path / "true_machine.toml")
    rec = record_from_simulation(m, fake_result, 1000.0, 0.0, 0.0, None, machine_ref="true_machine.toml", ground_height=-1.5)
    assert rec.ram_force is None and rec.has_pressures
    p = write_record(tmp_path / "rec.csv", rec)
    back = read_record(p)
    assert back.machine_path() == tmp_path / "true_machine.toml"
    np.testing.assert_array_equal(back.q, fake_result.q)
    # pressure -> force recovers the forces to rounding, with the sidecar's machine
    np.testing.assert_allclose(back.forces(), fake_result.ram_force, rtol=1e-12, atol=1e-7)
    np.testing.assert_allclose(back.forces(m), fake_result.ram_force, rtol=1e-12, atol=1e-7)
    assert back.meta["source"] == "simulation" and back.meta["synthetic"]["return_pressure_pa"] == RETURN_PRESSURE


def test_synthetic_downsampling_noise_and_quantisation(fake_result):
    m = koivo1996()
    rec = record_from_simulation(m, fake_result, 200.0, 1e-4, 0.005, None, seed=1, use_pressures=False)
    idx = np.arange(0, N, 5)
    np.testing.assert_array_equal(rec.t, fake_result.t[idx])
    assert rec.sample_rate == 200.0 and rec.qd is None
    dq = rec.q - fake_result.q[idx]
    assert 0.6e-4 < dq.std() < 1.4e-4 and abs(dq.mean()) < 3e-5
    f_true = fake_result.ram_force[idx]
    big = np.abs(f_true) > 1e3
    rel = rec.ram_force[big] / f_true[big] - 1
    assert 0.003 < rel.std() < 0.007
    # reproducible by seed, different with another seed, and with a JAX key
    again = record_from_simulation(m, fake_result, 200.0, 1e-4, 0.005, None, seed=1, use_pressures=False)
    np.testing.assert_array_equal(again.q, rec.q)
    other = record_from_simulation(m, fake_result, 200.0, 1e-4, 0.005, None, seed=2, use_pressures=False)
    assert not np.array_equal(other.q, rec.q)
    import jax

    k1 = record_from_simulation(m, fake_result, 200.0, key=jax.random.PRNGKey(3))
    k2 = record_from_simulation(m, fake_result, 200.0, key=jax.random.PRNGKey(3))
    np.testing.assert_array_equal(k1.pressure_head, k2.pressure_head)
    # quantisation: every angle a multiple of the resolution
    res = 2 * np.pi / 2**16
    qz = record_from_simulation(m, fake_result, 100.0, 1e-4, 0.0, res, include_rates=True)
    np.testing.assert_allclose(qz.q / res, np.round(qz.q / res), atol=1e-6)
    np.testing.assert_array_equal(qz.qd, fake_result.qd[::10])


@pytest.mark.parametrize("rate", [300.0, 2000.0, 0.0, -5.0])
def test_synthetic_rate_must_divide(fake_result, rate):
    with pytest.raises(RecordError, match="sample rate"):
        record_from_simulation(koivo1996(), fake_result, rate)


def test_synthetic_rejects_bad_noise_and_unrecorded(fake_result):
    with pytest.raises(RecordError, match="noise_q_std"):
        record_from_simulation(koivo1996(), fake_result, 200.0, -1e-4)
    with pytest.raises(RecordError, match="no recorded signals"):
        record_from_simulation(koivo1996(), fake_result._replace(t=None), 200.0)


# ----------------------------------------------------------------------------- read errors


def make(tmp_path, header, rows, meta=None, name="dig"):
    csv_path = tmp_path / f"{name}.csv"
    csv_path.write_text(",".join(header) + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
    side = {"format": "exdyn-dig-record", "version": 1, "machine": "koivo1996", "ground_height": -1.5, "sample_rate_hz": 100.0}
    if meta is not None:
        side = meta(side) if callable(meta) else meta
    if side is not False:
        sidecar_path(csv_path).write_text(json.dumps(side))
    return csv_path


HEADER = ["t", "theta2", "theta3", "theta4", "F_boom", "F_arm", "F_bucket"]


def rows(n=5):
    return [[k / 100, 0.4, -1.0, -1.0, 1e5, 2e4, 3e3] for k in range(n)]


def test_minimal_record_reads(tmp_path):
    rec = read_record(make(tmp_path, HEADER, rows()))
    assert rec.q.shape == (5, 3) and rec.qd is None and rec.notes == ""


def check_error(path, *words):
    with pytest.raises(RecordError) as exc:
        read_record(path)
    msg = str(exc.value)
    for w in words:
        assert w in msg, msg
    return msg


def test_error_missing_and_duplicate_columns(tmp_path):
    check_error(make(tmp_path, [h for h in HEADER if h != "theta3"], [r[:2] + r[3:] for r in rows()]), "dig.csv", "missing column 'theta3'")
    check_error(make(tmp_path, HEADER + ["theta2"], [r + [0.4] for r in rows()]), "dig.csv", "duplicate column 'theta2'")
    check_error(make(tmp_path, HEADER[:4], [r[:4] for r in rows()]), "missing ram-force columns")
    check_error(make(tmp_path, HEADER[:6], [r[:6] for r in rows()]), "missing column 'F_bucket'")
    check_error(make(tmp_path, HEADER + ["theta2_dot"], [r + [0.0] for r in rows()]), "missing column 'theta3_dot'")
    p_cols = ["p_head_boom", "p_rod_boom", "p_head_arm", "p_rod_arm", "p_head_bucket"]
    check_error(make(tmp_path, HEADER[:4] + p_cols, [r[:4] + [1e6] * 5 for r in rows()]), "missing column 'p_rod_bucket'")
    check_error(make(tmp_path, HEADER + ["p_head_boom"], [r + [1e6] for r in rows()]), "pressures come as all six")
    check_error(make(tmp_path, HEADER + [""], [r + [1.0] for r in rows()]), "empty column name")


@pytest.mark.parametrize(
    "cell, words",
    [("abc", ("not a number", "'abc'")), ("", ("not a number",)), ("nan", ("not finite",)), ("-inf", ("not finite",))],
)
def test_error_bad_value_names_row_and_column(tmp_path, cell, words):
    rs = rows()
    rs[2][5] = cell  # third data row = file row 4, column F_arm
    check_error(make(tmp_path, HEADER, rs), "dig.csv", "row 4", "column 'F_arm'", *words)


def test_error_row_length_and_empty(tmp_path):
    rs = rows()
    rs[1] = rs[1][:-1]
    check_error(make(tmp_path, HEADER, rs), "row 3", "6 values for 7 columns")
    p = tmp_path / "empty.csv"
    p.write_text("")
    sidecar_path(p).write_text(json.dumps({}))
    check_error(p, "empty")
    check_error(make(tmp_path, HEADER, rows(1)), "at least two samples")


@pytest.mark.parametrize("bad_t", [0.01, 0.005])
def test_error_time_not_increasing(tmp_path, bad_t):
    rs = rows()
    rs[2][0] = bad_t  # equal to / before the previous sample
    # plain numbers, not NumPy's repr (np.float64(...)) of the parsed column
    check_error(make(tmp_path, HEADER, rs), "row 4", "column 't'", "increase strictly",
                f"t = {float(bad_t)!r} s follows t = {float(rs[1][0])!r} s")


def test_error_sidecar(tmp_path):
    check_error(make(tmp_path, HEADER, rows(), meta=False), "missing sidecar dig.json")
    p = make(tmp_path, HEADER, rows())
    sidecar_path(p).write_text("{not json")
    check_error(p, "dig.json", "cannot parse JSON")
    for key in ("format", "version", "machine", "ground_height", "sample_rate_hz"):
        check_error(make(tmp_path, HEADER, rows(), meta=lambda d: {k: v for k, v in d.items() if k != key}), f"missing key '{key}'")
    check_error(make(tmp_path, HEADER, rows(), meta=lambda d: {**d, "format": "csv"}), "format")
    check_error(make(tmp_path, HEADER, rows(), meta=lambda d: {**d, "version": 2}), "version")
    check_error(make(tmp_path, HEADER, rows(), meta=lambda d: {**d, "ground_height": "low"}), "ground_height")
    check_error(make(tmp_path, HEADER, rows(), meta=lambda d: {**d, "sample_rate_hz": 0}), "sample_rate_hz")
    check_error(make(tmp_path, HEADER, rows(), meta=lambda d: {**d, "sample_rate_hz": 200.0}), "disagrees with the time column")
    check_error(make(tmp_path, HEADER, rows(), meta=lambda d: {**d, "notes": 5}), "notes")
    check_error(make(tmp_path, HEADER, rows(), meta=[1, 2]), "JSON object")
    check_error(tmp_path / "nothing.csv", "no such record file")


def test_write_refuses_bad_data(tmp_path, fake_result):
    r = fake_result
    base = {"t": r.t, "q": r.q, "ram_force": r.ram_force}
    bad_q = np.array(r.q)
    bad_q[7, 1] = np.nan
    with pytest.raises(RecordError, match=r"row 9, column 'theta3': not finite"):
        write_record(tmp_path / "a.csv", {**base, "q": bad_q}, "koivo1996", -1.5)
    t = np.array(r.t)
    t[3] = t[2]
    with pytest.raises(RecordError, match="increase strictly"):
        write_record(tmp_path / "a.csv", {**base, "t": t}, "koivo1996", -1.5)
    with pytest.raises(RecordError, match="missing ram-force"):
        write_record(tmp_path / "a.csv", {"t": r.t, "q": r.q}, "koivo1996", -1.5)
    with pytest.raises(RecordError, match="machine_ref"):
        write_record(tmp_path / "a.csv", base)
    with pytest.raises(RecordError, match="ground_height"):
        write_record(tmp_path / "a.csv", base, "koivo1996")
    with pytest.raises(RecordError, match=r"\.csv"):
        write_record(tmp_path / "a.txt", base, "koivo1996", -1.5)
    with pytest.raises(RecordError, match=r"shape \(N, 3\)"):
        write_record(tmp_path / "a.csv", {**base, "q": r.q[:, :2]}, "koivo1996", -1.5)
    with pytest.raises(RecordError, match="disagrees"):
        write_record(tmp_path / "a.csv", base, "koivo1996", -1.5, sample_rate=50.0)
    assert list(tmp_path.iterdir()) == []


def test_forces_need_forces_or_pressures():
    rec = DigRecord(t=np.arange(3.0), q=np.zeros((3, 3)))
    with pytest.raises(RecordError, match="neither ram forces nor pressures"):
        rec.forces()
