"""``exdyn import``: machine logs (MCAP, ROS 1/2 bags, HDF5, CSV) into recorded digs.

The logs are written here by each library's own writer (tests/log_writers.py)
from the shipped example dig, at several rates; importing them must give back
that dig: the samples on the clock exactly, the others as the interpolation
(measured signals) or the hold (commands) of what was logged.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from exdyn_jax import cli
from exdyn_jax.records import read_record
from identification.examples import EXAMPLE_DIR
from log_writers import Topic, write_csv, write_hdf5, write_mcap, write_mcap_ros1, write_ros1_bag, write_ros2_bag

pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")
pytest.importorskip("h5py")

DIG = EXAMPLE_DIR / "dig_h30" / "record.csv"
PRESSURES = ("p_head_boom", "p_rod_boom", "p_head_arm", "p_rod_arm", "p_head_bucket", "p_rod_bucket")
JOINT_NAMES = ("boom_joint", "arm_joint", "bucket_joint")
WRITERS = {"mcap": (write_mcap, "log.mcap"), "mcap_ros1": (write_mcap_ros1, "log.mcap"), "ros2": (write_ros2_bag, "log_bag"), "ros1": (write_ros1_bag, "log.bag"),
           "hdf5": (write_hdf5, "log.h5"), "csv": (write_csv, "log.csv")}


def run_main(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def dig():
    return read_record(DIG)


def pressure_table(rec) -> np.ndarray:
    return np.stack([getattr(rec, f"pressure_{s}")[:, "boom arm bucket".split().index(r)]
                     for s, r in (n.split("_")[1:] for n in PRESSURES)], axis=1)


def example_topics(rec) -> list[Topic]:
    """The dig as a machine would log it: joint states at 200 Hz in degrees,
    pressures at 100 Hz in bar, the swing angle at 50 Hz, a spool command at 20 Hz."""
    t = rec.t
    return [
        Topic("/joint_states", "joint_state", t, np.degrees(rec.q), JOINT_NAMES),
        Topic("/pressures", "multi", t[::2], pressure_table(rec)[::2] / 1e5),
        Topic("/swing", "float64", t[::4], np.sin(t[::4])[:, None]),
        Topic("/spool", "multi", t[::20], np.cos(3 * t[::20])[:, None].repeat(3, 1)),
    ]


def address(fmt: str, topic: str, k: int, *, name: str | None = None, field: str = "data") -> str:
    """The mapping keys of value ``k`` of ``topic`` in a log of format ``fmt``."""
    if fmt in ("mcap", "mcap_ros1", "ros2", "ros1"):
        el = f'name = "{name}"' if name else f"index = {k}"
        return f'topic = "{topic}"\nfield = "{field}"\n{el}\n'
    if fmt == "hdf5":
        return f'dataset = "{topic}/values"\ntime = "{topic}/t"\nindex = {k}\n'
    return f'column = "{topic.strip("/")}_{k}"\n'


def mapping_text(fmt: str, *, extra: str = "", clock: str = "rate_hz = 200\n", theta_unit: str = "deg",
                 signals: dict[str, str] | None = None) -> str:
    machine = (EXAMPLE_DIR / "dig_h30" / "true_machine.toml").resolve()
    csv_time = 'time = "Time_ms"\ntime_unit = "ms"\n' if fmt == "csv" else ""
    text = (f'[record]\nmachine = "{machine}"\nground_height = -1.5\nnotes = "imported"\n'
            f"[record.sidecar]\ncut_depth_m = 0.3\ncut_width_m = 0.61\nbucket_volume_m3 = 0.58\n"
            f"[clock]\n{clock}{csv_time}")
    sig = {j: address(fmt, "/joint_states", k, name=JOINT_NAMES[k], field="position") + f'unit = "{theta_unit}"\n'
           for k, j in enumerate(("theta2", "theta3", "theta4"))}
    sig.update({p: address(fmt, "/pressures", k) + 'unit = "bar"\n' for k, p in enumerate(PRESSURES)})
    sig["swing"] = (address(fmt, "/swing", 0).replace("index = 0\n", "") if fmt in ("mcap", "mcap_ros1", "ros2", "ros1")
                    else address(fmt, "/swing", 0)) + 'unit = "rad"\ndescription = "swing angle"\n'
    sig["spool_boom"] = address(fmt, "/spool", 0) + "hold = true\n"
    sig.update(signals or {})
    return text + extra + "".join(f"[signals.{n}]\n{body}" for n, body in sig.items() if body)


def write_log(tmp_path: Path, fmt: str, topics, **map_options) -> tuple[Path, Path]:
    writer, name = WRITERS[fmt]
    log = writer(tmp_path / name, topics)
    map_path = tmp_path / f"map_{fmt}.toml"
    map_path.write_text(mapping_text(fmt, **map_options))
    return log, map_path


@pytest.mark.parametrize("fmt", list(WRITERS))
def test_round_trip_through_each_format(tmp_path, dig, fmt):
    log, map_path = write_log(tmp_path, fmt, example_topics(dig))
    out = tmp_path / "out"
    code, stdout, stderr = run_main(["import", log, "--map", map_path, "--out", out, "--no-progress"])
    assert code == 0, stderr
    rec = read_record(out / f"{log.stem if log.suffix else log.name}.csv")
    t = dig.t
    np.testing.assert_allclose(rec.t, t, rtol=0, atol=1e-9)  # the clock: 200 Hz from the first stamp
    np.testing.assert_allclose(rec.q, dig.q, rtol=0, atol=1e-12)  # logged on the clock: exact (deg -> rad)
    logged = pressure_table(dig)
    got = pressure_table(rec)
    # the samples that were logged (to the nanosecond stamps' rounding of the clock)
    np.testing.assert_allclose(got[::2], logged[::2], rtol=1e-10)
    for k in range(6):  # the others: the linear interpolation of the logged ones
        np.testing.assert_allclose(got[:, k], np.interp(t, t[::2], logged[::2, k]), rtol=1e-9)
    np.testing.assert_allclose(rec.extra["swing"], np.interp(t, t[::4], np.sin(t[::4])), atol=1e-12)
    held = np.cos(3 * t[::20])[np.minimum(np.arange(t.size) // 20, t[::20].size - 1)]
    np.testing.assert_allclose(rec.extra["spool_boom"], held, atol=1e-12)  # a command: held, not interpolated
    assert rec.machine == str((EXAMPLE_DIR / "dig_h30" / "true_machine.toml").resolve())
    assert rec.ground_height == -1.5 and rec.sample_rate == 200.0 and rec.notes == "imported"
    side = json.loads((out / f"{rec.path.stem}.json").read_text())
    assert side["cut_depth_m"] == 0.3 and side["source"] == "import"
    assert side["units"]["swing"] == "rad" and side["extra_columns"]["swing"] == "swing angle"
    assert side["imported_from"]["format"] == fmt.replace("mcap_ros1", "mcap")
    report = json.loads((out / "import_report.json").read_text())["logs"][0]
    assert report["signals"]["p_head_boom"]["rate_hz"] == 100.0 and report["signals"]["swing"]["rate_hz"] == 50.0
    assert report["findings"] == []


def test_batch_decoding_follows_each_message_layout(tmp_path, dig):
    """MCAP's ROS 2 messages are decoded a chunk at a time by layout; a message
    whose joint names come in another order, or with another number of joints,
    has another layout and must still give each joint its own angle. A second
    publisher on the topic, with only the swing joint, gives no sample of the
    three joints."""
    t, q = dig.t, np.degrees(dig.q)
    order = np.array([1, 0, 2])
    names = [JOINT_NAMES] * t.size
    values = [row for row in q]
    for k in range(300, 400):  # the boom and arm swapped in the message
        names[k], values[k] = tuple(JOINT_NAMES[i] for i in order), q[k, order]
    for k in range(500, 520):  # a fourth joint reported too
        names[k], values[k] = (*JOINT_NAMES, "swing_joint"), np.append(q[k], 12.0)
    topics = [Topic("/pressures", "multi", t, pressure_table(dig) / 1e5)]
    log_topics = []
    for k in range(t.size):
        log_topics.append(Topic("/joint_states", "joint_state", t[k:k + 1], np.asarray(values[k])[None], names[k]))
    # one topic, messages of three layouts: merge them into one MCAP channel
    from mcap_ros2.writer import Writer

    import log_writers

    with open(tmp_path / "log.mcap", "wb") as fh:
        w = Writer(fh)
        js = w.register_msgdef("sensor_msgs/msg/JointState", log_writers.MSGDEFS["sensor_msgs/msg/JointState"])
        ma = w.register_msgdef("std_msgs/msg/Float64MultiArray", log_writers.MSGDEFS["std_msgs/msg/Float64MultiArray"])
        for k, tp in enumerate(log_topics):
            ns = tp.ns(tp.stamps)[0]
            w.write_message("/joint_states", js, log_writers.message_dict(tp, 0, ns), log_time=ns, publish_time=ns)
            w.write_message("/pressures", ma, log_writers.message_dict(topics[0], k, ns), log_time=ns, publish_time=ns)
            if k % 10 == 0:
                swing = Topic("/joint_states", "joint_state", tp.stamps + 0.001, np.array([[12.0]]), ("swing_joint",))
                ns2 = swing.ns(swing.stamps)[0]
                w.write_message("/joint_states", js, log_writers.message_dict(swing, 0, ns2), log_time=ns2, publish_time=ns2)
        w.finish()
    map_path = tmp_path / "map.toml"
    map_path.write_text(mapping_text("mcap", signals={"swing": "", "spool_boom": ""}))
    code, _, stderr = run_main(["import", tmp_path / "log.mcap", "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    rec = read_record(tmp_path / "out" / "log.csv")
    np.testing.assert_allclose(rec.q, dig.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pressure_table(rec), pressure_table(dig), rtol=1e-10)


@pytest.mark.slow
def test_fit_from_an_imported_mcap_log_equals_the_fit_from_its_csv(tmp_path, dig):
    topics = [Topic("/joint_states", "joint_state", dig.t, np.degrees(dig.q), JOINT_NAMES),
              Topic("/pressures", "multi", dig.t, pressure_table(dig) / 1e5)]
    log, map_path = write_log(tmp_path, "mcap", topics, signals={"swing": "", "spool_boom": ""},
                              extra="")
    # the original's sidecar says how its forces were held between samples
    map_path.write_text(map_path.read_text().replace("bucket_volume_m3 = 0.58\n",
                                                     'bucket_volume_m3 = 0.58\nforce_hold = "linear-held"\n'
                                                     "controller_rate_hz = 1000.0\n"))
    fit = ["--method", "ls", "--soil", "dry_sand", "--no-figures", "--no-progress"]
    code, _, stderr = run_main(["identify", DIG, *fit, "--out", tmp_path / "from_csv"])
    assert code == 0, stderr
    code, _, stderr = run_main(["identify", log, "--map", map_path, *fit, "--out", tmp_path / "from_mcap"])
    assert code == 0, stderr
    assert (tmp_path / "from_mcap" / "imported" / "log.csv").is_file()
    a = json.loads((tmp_path / "from_csv" / "report.json").read_text())["base_parameters"]
    b = json.loads((tmp_path / "from_mcap" / "report.json").read_text())["base_parameters"]
    assert [p["name"] for p in a] == [p["name"] for p in b]
    np.testing.assert_allclose([p["estimate"] for p in b], [p["estimate"] for p in a], rtol=1e-7)


# ----------------------------------------------------------------------------- clocks and cutting


def test_gap_splits_the_log_and_is_reported(tmp_path, dig):
    topics = example_topics(dig)
    keep = (dig.t < 2.0) | (dig.t > 2.5)  # the joint states are silent for half a second
    topics[0] = Topic("/joint_states", "joint_state", dig.t[keep], np.degrees(dig.q[keep]), JOINT_NAMES)
    log, map_path = write_log(tmp_path, "mcap", topics)
    code, stdout, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    assert "theta2: gap of 0.51 s at t = 1.9950 s" in stderr
    a, b = read_record(tmp_path / "out" / "log_01.csv"), read_record(tmp_path / "out" / "log_02.csv")
    assert a.t[-1] == pytest.approx(1.995) and b.t[0] == pytest.approx(2.505)  # nothing interpolated over the gap
    np.testing.assert_allclose(b.q, dig.q[dig.t > 2.5 + 1e-9], atol=1e-12)
    report = json.loads((tmp_path / "out" / "import_report.json").read_text())["logs"][0]
    gaps = [f for f in report["findings"] if f["kind"] == "gap"]
    assert {f["signal"] for f in gaps} == {"theta2", "theta3", "theta4"}


def test_clock_jump_is_an_error_naming_the_topic(tmp_path, dig):
    topics = example_topics(dig)
    stamps = dig.t.copy()
    stamps[600:] += 3.0  # the sensor's clock jumps 3 s ahead; its messages keep arriving at 200 Hz
    topics[0] = Topic("/joint_states", "joint_state", stamps, np.degrees(dig.q), JOINT_NAMES, receive=dig.t)
    log, map_path = write_log(tmp_path, "mcap", topics)
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 2
    assert stderr.startswith("exdyn import: error: ") and stderr.count("\n") == 1
    assert f"{log}: signal theta2 (topic /joint_states, field position[boom_joint]): clock jump" in stderr
    assert not (tmp_path / "out").exists()
    # with the receive times as the clock, the same log imports
    map_path.write_text(map_path.read_text().replace("rate_hz = 200\n", 'rate_hz = 200\nstamp = "log"\n'))
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    np.testing.assert_allclose(read_record(tmp_path / "out" / "log.csv").q, dig.q, atol=1e-12)


def test_out_of_order_messages_are_sorted_and_reported(tmp_path, dig):
    topics = example_topics(dig)
    receive = dig.t.copy()
    receive[[100, 101]] = receive[[101, 100]]  # two messages arrive swapped
    receive[[700, 701]] = receive[[701, 700]]
    topics[0] = Topic("/joint_states", "joint_state", dig.t, np.degrees(dig.q), JOINT_NAMES, receive=receive)
    log, map_path = write_log(tmp_path, "mcap", topics)
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    assert "theta2: 2 messages out of order (first at t = 0.5000 s)" in stderr
    np.testing.assert_allclose(read_record(tmp_path / "out" / "log.csv").q, dig.q, atol=1e-12)


def test_cut_by_time_ranges(tmp_path, dig):
    log, map_path = write_log(tmp_path, "csv", example_topics(dig), extra="[cut]\nranges = [[0.5, 1.5], [3, 4.25]]\n")
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    a, b = read_record(tmp_path / "out" / "log_01.csv"), read_record(tmp_path / "out" / "log_02.csv")
    assert (a.t[0], a.t[-1], len(a)) == (pytest.approx(0.5), pytest.approx(1.5), 201)
    assert (b.t[0], b.t[-1], len(b)) == (pytest.approx(3.0), pytest.approx(4.25), 251)
    np.testing.assert_allclose(b.q, dig.q[600:851], atol=1e-12)


def test_cut_where_the_bucket_is_below_the_ground(tmp_path, dig):
    import jax

    from exdyn_jax.kinematics import tip_position

    machine = dig.load_machine()
    z = np.asarray(jax.vmap(lambda q: tip_position(machine, q))(dig.q))[:, 1]
    below = np.flatnonzero(z < -1.5)
    assert 0 < below[0] and below[-1] < len(z) - 1  # the example enters and leaves the soil
    log, map_path = write_log(tmp_path, "hdf5", example_topics(dig),
                              extra='[cut]\nby = "below_ground"\npad_s = 0.25\nmin_duration_s = 0.5\n')
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    rec = read_record(tmp_path / "out" / "log.csv")
    assert rec.t[0] == pytest.approx(max(0.0, dig.t[below[0]] - 0.25))
    assert rec.t[-1] == pytest.approx(min(dig.t[-1], dig.t[below[-1]] + 0.25))


def test_cut_by_a_signal(tmp_path, dig):
    log, map_path = write_log(tmp_path, "ros2", example_topics(dig),
                              extra='[cut]\nby = "signal"\nsignal = "swing"\nabove = 0.5\npad_s = 0\nmin_duration_s = 0.1\n')
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    rec = read_record(tmp_path / "out" / f"{log.name}.csv")
    assert np.all(rec.extra["swing"] > 0.5) and rec.t[0] == pytest.approx(np.arcsin(0.5), abs=0.01)


def test_joint_angles_from_ram_lengths_and_inclinations(tmp_path, dig):
    """theta2 from the boom ram's stroke (mm from its retracted length), theta3
    from the arm's inclination (IMU, deg from x0), theta4 from the bucket ram."""
    import jax

    from exdyn_jax.rams import ram_lengths

    machine = dig.load_machine()
    L = np.asarray(jax.vmap(lambda q: ram_lengths(machine, q))(dig.q))
    retracted = 1.9
    phi_arm = np.degrees(dig.q[:, 0] + dig.q[:, 1])
    topics = [Topic("/strokes", "multi", dig.t, np.stack([(L[:, 0] - retracted) * 1e3, L[:, 2]], 1)),
              Topic("/imu_arm", "float64", dig.t, phi_arm[:, None]),
              Topic("/pressures", "multi", dig.t, pressure_table(dig) / 1e5)]
    signals = {
        "theta2": f'from = "stroke"\ntopic = "/strokes"\nindex = 0\nunit = "mm"\noffset = {retracted * 1e3}\n',
        "theta3": 'from = "inclination"\ntopic = "/imu_arm"\nunit = "deg"\n',
        "theta4": 'from = "stroke"\ntopic = "/strokes"\nindex = 1\nunit = "m"\n',
        "swing": "", "spool_boom": "",
    }
    log, map_path = write_log(tmp_path, "ros1", topics, signals=signals)
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    rec = read_record(tmp_path / "out" / "log.csv")
    np.testing.assert_allclose(rec.q, dig.q, atol=1e-9)


def test_named_fields_offset_and_sign(tmp_path, dig):
    """Pressures in a message with one named field per chamber; a boom encoder
    that counts the other way from 10 degrees; a compound HDF5 dataset."""
    names = tuple(p.replace("p_", "") for p in PRESSURES)
    topics = example_topics(dig)
    topics[0] = Topic("/joint_states", "joint_state", dig.t,
                      np.degrees(dig.q) * [-1, 1, 1] + [10, 0, 0], JOINT_NAMES)  # raw = 10 - theta2 (deg)
    topics[1] = Topic("/pressures", "named", dig.t[::2], pressure_table(dig)[::2] / 1e6, names)  # MPa
    signals = {p: f'topic = "/pressures"\nfield = "{n}"\nunit = "MPa"\n' for p, n in zip(PRESSURES, names)}
    signals["theta2"] = 'topic = "/joint_states"\nfield = "position"\nname = "boom_joint"\nunit = "deg"\nsign = -1\noffset = 10\n'
    log, map_path = write_log(tmp_path, "mcap", topics, signals=signals)
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    rec = read_record(tmp_path / "out" / "log.csv")
    np.testing.assert_allclose(rec.q, dig.q, atol=1e-12)
    np.testing.assert_allclose(pressure_table(rec)[::2], pressure_table(dig)[::2], rtol=1e-10)

    import h5py

    table = np.zeros(dig.t.size, dtype=[("time", "f8"), *((n, "f8") for n in names)])
    table["time"] = dig.t
    for k, n in enumerate(names):
        table[n] = pressure_table(dig)[:, k] / 1e5
    with h5py.File(tmp_path / "rig.h5", "w") as f:
        f["angles"] = np.degrees(dig.q)
        f["t"] = dig.t
        f["hydraulics"] = table
    text = mapping_text("hdf5", signals={"swing": "", "spool_boom": "",
                                         **{j: f'dataset = "angles"\nindex = {k}\nunit = "deg"\n'
                                            for k, j in enumerate(("theta2", "theta3", "theta4"))},
                                         **{p: f'dataset = "hydraulics"\nfield = "{n}"\ntime = "hydraulics"\nunit = "bar"\n'
                                            for p, n in zip(PRESSURES, names)}})
    (tmp_path / "rig.toml").write_text(text.replace("rate_hz = 200\n", 'rate_hz = 200\ntime = "t"\n'))
    code, _, stderr = run_main(["import", tmp_path / "rig.h5", "--map", tmp_path / "rig.toml", "--out", tmp_path / "rig"])
    assert code == 2 and "time dataset 'hydraulics' must be a 1-D array of numbers (got a compound dataset)" in stderr
    (tmp_path / "rig.toml").write_text(text.replace("rate_hz = 200\n", 'rate_hz = 200\ntime = "t"\n')
                                       .replace('time = "hydraulics"\n', ""))
    code, _, stderr = run_main(["import", tmp_path / "rig.h5", "--map", tmp_path / "rig.toml", "--out", tmp_path / "rig"])
    assert code == 0, stderr
    rec = read_record(tmp_path / "rig" / "rig.csv")
    np.testing.assert_allclose(rec.q, dig.q, atol=1e-12)
    np.testing.assert_allclose(pressure_table(rec), pressure_table(dig), rtol=1e-12)


# ----------------------------------------------------------------------------- bad input


def edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


BAD_MAPS = {
    "missing topic": (lambda m: edit(m, 'topic = "/swing"', 'topic = "/swing_angle"'),
                      "signal swing (topic /swing_angle, field data): no such topic"),
    "missing field": (lambda m: edit(m, 'field = "position"\nname = "arm_joint"', 'field = "angle"\nname = "arm_joint"'),
                      "signal theta3 (topic /joint_states, field angle[arm_joint]): no field 'angle'"),
    "missing joint name": (lambda m: edit(m, 'name = "bucket_joint"', 'name = "tilt_joint"'),
                           "signal theta4 (topic /joint_states, field position[tilt_joint]): no message has an element named 'tilt_joint' "
                           "(names: arm_joint, boom_joint, bucket_joint)"),
    "unknown unit": (lambda m: edit(m, 'unit = "rad"\ndescription', 'unit = "grad"\ndescription'),
                     "signals.swing.unit: cannot convert 'grad'"),
    "unit of the wrong kind": (lambda m: edit(m, 'index = 0\nunit = "bar"', 'index = 0\nunit = "kN"'),
                               "signals.p_head_boom.unit: p_head_boom needs a unit of pressure, got 'kN' (force)"),
    "degrees given as radians": (lambda m: edit(m, 'name = "boom_joint"\nunit = "deg"', 'name = "boom_joint"\nunit = "rad"'),
                                 "signal theta2 (topic /joint_states, field position[boom_joint]): the angle reaches "),
    "too few samples": (lambda m: edit(m, "rate_hz = 200\n", "rate_hz = 200\nmin_samples = 5000\n"),
                        "too few samples: the signals overlap for 1001 ticks at 200 Hz (at least 5000 needed"),
    "reserved sidecar key": (lambda m: edit(m, "cut_depth_m = 0.3\n", 'cut_depth_m = 0.3\nmachine = "other.toml"\n'),
                             "record.sidecar.machine: the import writes this key itself (give it in [record])"),
    "unknown key": (lambda m: edit(m, 'index = 0\nunit = "bar"', 'index = 0\nunits = "bar"'),
                    "signals.p_head_boom: unknown key 'units'"),
    "missing joint": (lambda m: m.replace("[signals.theta4]", "[signals.theta4_unused]"),
                      "missing [signals.theta4] (the three joint angles are required)"),
    "incomplete pressures": (lambda m: m.replace("[signals.p_rod_bucket]", "[signals.p_rod_bucket_x]"),
                             "missing [signals.p_rod_bucket] (the group"),
}


@pytest.fixture(scope="module")
def mcap_log(tmp_path_factory, dig):
    d = tmp_path_factory.mktemp("bad")
    return write_log(d, "mcap", example_topics(dig))


@pytest.mark.parametrize("case", list(BAD_MAPS))
def test_bad_mapping_or_log_is_a_one_line_error(tmp_path, mcap_log, case):
    log, good = mcap_log
    change, message = BAD_MAPS[case]
    map_path = tmp_path / "map.toml"
    map_path.write_text(change(good.read_text()))
    out = tmp_path / "out"
    code, stdout, stderr = run_main(["import", log, "--map", map_path, "--out", out])
    assert code == 2
    assert stderr.startswith("exdyn import: error: ") and stderr.count("\n") == 1, stderr
    assert message in stderr
    if case == "degrees given as radians":
        assert "beyond a full turn: degrees given as radians? (set unit = \"deg\")" in stderr
    assert str(map_path) in stderr or str(log) in stderr  # the file is named
    assert not out.exists()


@pytest.mark.parametrize("case", ["nan", "constant"])
def test_nan_or_constant_signal_is_an_error(tmp_path, dig, case):
    topics = example_topics(dig)
    p = topics[1].values.copy()
    if case == "nan":
        p[40, 3] = np.nan
    else:
        p[:, 3] = 5.0
    topics[1] = Topic("/pressures", "multi", topics[1].stamps, p)
    log, map_path = write_log(tmp_path, "csv", topics)
    out = tmp_path / "out"
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", out])
    assert code == 2 and stderr.count("\n") == 1
    assert f"{log}: signal p_rod_arm (column pressures_3): " in stderr
    assert ("not finite at t = 0.4 s" if case == "nan" else "constant signal") in stderr
    assert not out.exists()


def test_stroke_outside_the_ram_range_is_an_error(tmp_path, dig):
    """A stroke in mm mapped as m (and no offset) is far outside the ram's range."""
    import jax

    from exdyn_jax.rams import ram_lengths

    L = np.asarray(jax.vmap(lambda q: ram_lengths(dig.load_machine(), q))(dig.q))
    topics = [Topic("/strokes", "multi", dig.t, L[:, :1] * 1e3), example_topics(dig)[0], example_topics(dig)[1]]
    signals = {"theta2": 'from = "stroke"\ntopic = "/strokes"\nindex = 0\nunit = "m"\n', "swing": "", "spool_boom": ""}
    log, map_path = write_log(tmp_path, "mcap", topics, signals=signals)
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 2 and stderr.count("\n") == 1
    assert f"{log}: signal theta2 (topic /strokes, field data[0]): ram length " in stderr
    assert "covers over its joint range (wrong unit or offset?)" in stderr
    assert not (tmp_path / "out").exists()


def test_an_existing_output_folder_keeps_its_files_on_error(tmp_path, mcap_log):
    log, good = mcap_log
    out = tmp_path / "out"
    code, _, stderr = run_main(["import", log, "--map", good, "--out", out])
    assert code == 0, stderr
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    bad = tmp_path / "bad.toml"
    bad.write_text(good.read_text().replace('topic = "/swing"', 'topic = "/nothing"'))
    code, _, _ = run_main(["import", log, "--map", bad, "--out", out])
    assert code == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]  # no temporary folder left


def test_missing_logs_extra_names_the_extra(tmp_path, mcap_log, monkeypatch):
    import importlib.util

    log, good = mcap_log
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mcap" else real(name, *a))
    code, _, stderr = run_main(["import", log, "--map", good, "--out", tmp_path / "out"])
    assert code == 2 and stderr.count("\n") == 1
    assert "install the optional extra 'logs' (pip install 'exdyn-jax[logs]')" in stderr


def test_help_and_usage_errors(tmp_path):
    code, stdout, _ = run_main(["import", "--help"])
    assert code == 0 and "--map FILE" in stdout and "docs/importing-logs.md" in stdout
    code, _, stderr = run_main(["import", tmp_path / "x.mcap", "--out", tmp_path / "o"])
    assert code == 2 and "--map" in stderr
    (tmp_path / "m.toml").write_text("[record]\n")
    code, _, stderr = run_main(["import", tmp_path / "x.mcap", "--map", tmp_path / "m.toml"])
    assert code == 2 and f"LOG {tmp_path / 'x.mcap'}: no such file" in stderr
    (tmp_path / "x.mcap").write_bytes(b"")
    code, _, stderr = run_main(["import", tmp_path / "x.mcap", "--map", tmp_path / "m.toml"])
    assert code == 2 and "record.ground_height: missing" in stderr


def test_the_documented_mapping_imports_a_log_of_its_machine(tmp_path, dig):
    """The complete example of docs/importing-logs.md, on a log with its topics:
    a boom encoder 1.25 deg off, an arm encoder counting the other way, an IMU
    on the bucket, pressures in bar, the swing in degrees, valve commands in %."""
    import re

    doc = (Path(__file__).resolve().parents[1] / "docs" / "importing-logs.md").read_text()
    (block,) = [b for b in re.findall(r"```toml\n(.*?)```", doc, flags=re.S) if b.startswith("# machine.toml")]
    map_path = tmp_path / "machine.toml"
    map_path.write_text(block)
    deg = np.degrees(dig.q)
    t = dig.t
    topics = [
        Topic("/joint_states", "joint_state", t, np.stack([deg[:, 0] + 1.25, -deg[:, 1]], 1), JOINT_NAMES[:2]),
        Topic("/imu/bucket/angle", "float64", t, deg.sum(axis=1)[:, None]),
        Topic("/hydraulics/pressures", "multi", t[::2], pressure_table(dig)[::2] / 1e5),
        Topic("/swing/angle", "float64", t[::4], 30 * np.sin(t[::4])[:, None]),
        Topic("/valves/command", "named", t[::20], np.full((t[::20].size, 1), 40.0), ("boom",)),
    ]
    log = write_mcap(tmp_path / "run_0412.mcap", topics)
    code, stdout, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 0, stderr
    rec = read_record(tmp_path / "out" / "run_0412.csv")
    k0 = int(round(rec.t[0] * 200))
    assert 0 < k0 and k0 + len(rec) < len(t)  # cut to the stretch in the soil, with a second around it
    np.testing.assert_allclose(rec.q, dig.q[k0:k0 + len(rec)], atol=1e-9)
    np.testing.assert_allclose(rec.extra["swing"], np.radians(np.interp(rec.t, t[::4], 30 * np.sin(t[::4]))), atol=1e-12)
    np.testing.assert_allclose(rec.extra["spool_boom"], 0.4)
    side = json.loads((tmp_path / "out" / "run_0412.json").read_text())
    assert side["cut_width_m"] == 0.61 and side["units"]["spool_boom"] == "1"
    assert side["extra_columns"]["swing"] == "swing angle, from the slew encoder"


def test_message_layout_reads_what_rosbags_decodes():
    """The batch decoder's layout of a JointState: every number where rosbags'
    deserializer finds it; a message with other names has another layout."""
    from rosbags.typesys import Stores, get_typestore

    from identification.log_import.cdr_batch import decode_batch, field_values, message_layout, same_layout

    ts = get_typestore(Stores.ROS2_HUMBLE)
    mt = "sensor_msgs/msg/JointState"
    T, H, JS = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"], ts.types[mt]

    def message(names, position, sec):
        return bytes(ts.serialize_cdr(JS(header=H(stamp=T(sec=sec, nanosec=5), frame_id="base"), name=list(names),
                                         position=np.asarray(position, float), velocity=np.zeros(0),
                                         effort=np.asarray([7.5])), mt))

    first = message(("boom", "arm", "bucket"), [0.1, 0.2, 0.3], 10)
    layout = message_layout(ts, mt, first)
    assert layout is not None and same_layout(layout, ts.deserialize_cdr(first, mt), first)
    assert layout.strings == {"header.frame_id": "base", "name[0]": "boom", "name[1]": "arm", "name[2]": "bucket"}
    assert set(layout.leaves) == {"header.stamp.sec", "header.stamp.nanosec", "position[0]", "position[1]",
                                  "position[2]", "effort[0]"}
    others = [message(("boom", "arm", "bucket"), [1.1, 1.2, 1.3], 11), message(("arm", "boom", "bucket"), [2.1, 2.2, 2.3], 12)]
    assert all(len(m) == len(first) for m in others)  # same size, so only the names tell them apart
    raw = first + b"".join(others)
    rows, ok = decode_batch(np.frombuffer(raw, np.uint8), np.arange(3) * len(first), layout)
    assert ok.tolist() == [True, True, False]
    np.testing.assert_array_equal(field_values(rows[ok], layout, "position[1]"), [0.2, 1.2])
    np.testing.assert_array_equal(field_values(rows[ok], layout, "header.stamp.sec"), [10, 11])
    np.testing.assert_array_equal(field_values(rows[ok], layout, "effort[0]"), [7.5, 7.5])


def test_identify_with_a_bad_mapping_is_identifys_one_line_error(tmp_path, mcap_log):
    log, good = mcap_log
    code, _, stderr = run_main(["identify", "--map", good, "--out", tmp_path / "id"])
    assert code == 2 and "exdyn identify: error: --map: give the machine logs (LOG...) to import" in stderr
    bad = tmp_path / "bad.toml"
    bad.write_text(good.read_text().replace('unit = "bar"', 'unit = "bars"', 1))
    code, _, stderr = run_main(["identify", log, "--map", bad, "--method", "ls", "--out", tmp_path / "id"])
    assert code == 2 and stderr.startswith("exdyn identify: error: --map: ") and stderr.count("\n") == 1
    assert "signals.p_head_boom.unit: cannot convert 'bars'" in stderr
    assert not (tmp_path / "id").exists()
    # an identify option that is wrong for the imported digs: nothing imported either
    code, _, stderr = run_main(["identify", log, "--map", good, "--holdout", "1", "--out", tmp_path / "id"])
    assert code == 2 and "--holdout 1: must leave at least one of the 1 logs to fit" in stderr
    assert not (tmp_path / "id").exists()


def test_a_csv_cell_that_is_not_a_number_names_its_row(tmp_path, dig):
    log, map_path = write_log(tmp_path, "csv", example_topics(dig))
    lines = log.read_text().splitlines()
    cells = lines[11].split(",")
    cells[4] = "12.5bar"  # the pressures_0 column of row 12 (t = 50 ms)
    lines[11] = ",".join(cells)
    log.write_text("\n".join(lines) + "\n")
    code, _, stderr = run_main(["import", log, "--map", map_path, "--out", tmp_path / "out"])
    assert code == 2 and stderr.count("\n") == 1
    assert f"{log}: row 12, column 'pressures_0': not a number: '12.5bar'" in stderr


def test_identify_map_keeps_the_import_only_with_the_fit(tmp_path, mcap_log):
    """``identify --map`` writes the imported digs before it loads them; a
    check that fails after that leaves ``--out`` as it was, and a fit that
    succeeds keeps them beside its outputs without calling them an earlier run's."""
    log, good = mcap_log
    out = tmp_path / "runs" / "id"
    code, _, stderr = run_main(["identify", log, "--map", good, "--method", "ls", "--window", "1000", "--out", out])
    assert code == 2 and "--window 1000: longer than every log" in stderr
    assert "imported 1 digs" in stderr  # the import had been written when the check failed ...
    assert not (tmp_path / "runs").exists()  # ... and was removed with the folders it made
    code, _, stderr = run_main(["identify", log, "--map", good, "--method", "ls", "--no-figures", "--no-progress",
                                "--out", out])
    assert code == 0, stderr
    assert (out / "imported" / "import_report.json").is_file() and (out / "fitted_machine.toml").is_file()
    assert "left as they were" not in stderr and "replaced" not in stderr
