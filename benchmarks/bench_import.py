"""Benchmark: importing a long MCAP log with ``exdyn import``'s pipeline.

Writes (once, kept with ``--log``) an MCAP file of ROS 2 messages as an
excavator's automation stack would record it, then times
:func:`identification.log_import.import_logs` on it: reading, decoding,
clock checks, resampling onto the sample clock and building the digs
(writing the CSVs is left out: it is the recorded-dig writer's cost, not the
import's). The topics, all at ``--rate`` (200 Hz by default), 10 signals:

* ``/joint_states`` (``sensor_msgs/JointState``): boom, arm, bucket positions, deg;
* ``/pressures`` (``std_msgs/Float64MultiArray``): six chamber pressures, bar;
* ``/swing`` (``std_msgs/Float64``): the swing angle, rad (an extra column).

With ``--compare-minutes M`` it also times, on an M-minute log of the same
topics, the message-by-message decoding: the same import with the batch
decoder switched off (rosbags' deserializer for every message), and
``mcap_ros2``'s own decoder iterating over the messages (decoding only).

Run: ``python benchmarks/bench_import.py [--hours 1] [--rate 200] [--log /tmp/bench_import.mcap]
[--compare-minutes 3]``.
Prints the time, samples, signals, messages per second and the CPU model;
results are recorded in ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

MAP = """
[record]
machine = "koivo1996"
ground_height = -1.5
[clock]
rate_hz = {rate}
max_gap_s = 0.1
"""
JOINTS = ("boom_joint", "arm_joint", "bucket_joint")
PRESSURES = ("p_head_boom", "p_rod_boom", "p_head_arm", "p_rod_arm", "p_head_bucket", "p_rod_bucket")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f", {os.cpu_count()} cores"
    except OSError:
        pass
    return platform.processor() or "unknown"


def write_log(path: Path, seconds: float, rate: float) -> int:
    """The benchmark's MCAP log; returns the number of messages."""
    from mcap_ros2.writer import Writer
    from tqdm import tqdm

    header = ("std_msgs/Header header\n" + "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
              + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
    js_def = "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n" + header.split("\n", 1)[1]
    ma_def = ("std_msgs/MultiArrayLayout layout\nfloat64[] data\n" + "=" * 80 + "\nMSG: std_msgs/MultiArrayLayout\n"
              "std_msgs/MultiArrayDimension[] dim\nuint32 data_offset\n" + "=" * 80 + "\nMSG: std_msgs/MultiArrayDimension\n"
              "string label\nuint32 size\nuint32 stride\n")
    n = int(seconds * rate)
    t = np.arange(n) / rate
    epoch = 1_766_000_000_000_000_000
    # a slow digging cycle with sensor noise, so that no signal is constant
    rng = np.random.default_rng(0)
    q = np.stack([25 + 10 * np.sin(0.2 * t), -80 + 15 * np.sin(0.3 * t), -60 + 30 * np.sin(0.25 * t)], 1)
    q += 0.01 * rng.standard_normal(q.shape)
    p = 50 + 40 * np.abs(np.sin(np.outer(t, [0.2, 0.21, 0.3, 0.31, 0.25, 0.26]))) + rng.standard_normal((n, 6))
    swing = 0.5 * np.sin(0.05 * t)
    with open(path, "wb") as fh:
        w = Writer(fh)
        js = w.register_msgdef("sensor_msgs/msg/JointState", js_def)
        ma = w.register_msgdef("std_msgs/msg/Float64MultiArray", ma_def)
        f64 = w.register_msgdef("std_msgs/msg/Float64", "float64 data\n")
        for k in tqdm(range(n), desc="writing the log", unit="tick", unit_scale=True, mininterval=1.0):
            ns = epoch + k * int(round(1e9 / rate))
            stamp = {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}
            w.write_message("/joint_states", js, {"header": {"stamp": stamp, "frame_id": "base"}, "name": list(JOINTS),
                                                  "position": q[k].tolist(), "velocity": [], "effort": []},
                            log_time=ns, publish_time=ns)
            w.write_message("/pressures", ma, {"layout": {"dim": [], "data_offset": 0}, "data": p[k].tolist()},
                            log_time=ns + 100_000, publish_time=ns + 100_000)
            w.write_message("/swing", f64, {"data": float(swing[k])}, log_time=ns + 200_000, publish_time=ns + 200_000)
        w.finish()
    return 3 * n


def mapping_text(rate: float) -> str:
    text = MAP.format(rate=rate)
    for j, name in zip(("theta2", "theta3", "theta4"), JOINTS):
        text += f'[signals.{j}]\ntopic = "/joint_states"\nfield = "position"\nname = "{name}"\nunit = "deg"\n'
    for k, name in enumerate(PRESSURES):
        text += f'[signals.{name}]\ntopic = "/pressures"\nfield = "data"\nindex = {k}\nunit = "bar"\n'
    text += '[signals.swing]\ntopic = "/swing"\nunit = "rad"\n'
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=1.0, help="length of the log, h")
    ap.add_argument("--rate", type=float, default=200.0, help="message rate of every topic, Hz")
    ap.add_argument("--log", default=None, help="MCAP file to use (written when missing; default: a temporary file)")
    ap.add_argument("--compare-minutes", type=float, default=0.0,
                    help="also time message-by-message decoding on a log this long, min (0: skip)")
    args = ap.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)
    with tempfile.TemporaryDirectory(prefix="bench_import.") as folder:  # the generated files go with it
        run(args, Path(folder))


def run(args, tmp: Path) -> None:
    """Write the log (unless ``--log`` names one that exists) and time its import."""
    from identification.log_import import import_logs, load_mapping

    log = Path(args.log) if args.log else tmp / "log.mcap"
    seconds = args.hours * 3600.0
    if not log.exists():
        t0 = time.perf_counter()
        write_log(log, seconds, args.rate)
        print(f"wrote {log} ({log.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - t0:.1f} s")
    map_path = tmp / "map.toml"
    map_path.write_text(mapping_text(args.rate))
    mapping = load_mapping(map_path)
    t0 = time.perf_counter()
    (imported,) = import_logs([log], mapping)
    wall = time.perf_counter() - t0
    # messages per topic (every signal of a topic counts its topic's messages)
    per_topic = {s["address"].split(",")[0]: s["messages"] for s in imported.report["signals"].values()}
    messages = sum(per_topic.values())
    samples = sum(len(d.record) for d in imported.digs)
    print(f"log: {args.hours:g} h at {args.rate:g} Hz, topics: /joint_states (JointState, 3), /pressures "
          f"(Float64MultiArray, 6), /swing (Float64, 1)")
    print(f"import: {wall:.2f} s, {samples} samples, {len(mapping.signals)} signals, {messages} messages, "
          f"{messages / wall:,.0f} messages/s")
    print(f"CPU: {cpu_model()}")
    if args.compare_minutes > 0:
        compare(tmp, args.compare_minutes * 60.0, args.rate, mapping)


def compare(tmp: Path, seconds: float, rate: float, mapping) -> None:
    """Message-by-message decoding on a shorter log: our pipeline without the
    batch decoder, and mcap_ros2's decoder alone."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    import identification.log_import.cdr_batch as cdr_batch
    from identification.log_import import import_logs

    log = tmp / "compare.mcap"
    n = write_log(log, seconds, rate)
    t0 = time.perf_counter()
    import_logs([log], mapping)
    batch = time.perf_counter() - t0
    walk = cdr_batch.message_layout
    cdr_batch.message_layout = lambda *a: None  # no layout: every message through rosbags' deserializer
    try:
        t0 = time.perf_counter()
        import_logs([log], mapping)
        one_by_one = time.perf_counter() - t0
    finally:
        cdr_batch.message_layout = walk
    t0 = time.perf_counter()
    with open(log, "rb") as fh:
        for _ in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(log_time_order=False):
            pass
    mcap_ros2 = time.perf_counter() - t0
    print(f"compare on {seconds / 60:g} min ({n} messages):")
    for label, wall in (("import, batch decoding", batch), ("import, rosbags per message", one_by_one),
                        ("mcap_ros2 decoder alone (no import)", mcap_ros2)):
        print(f"  {label:38s} {wall:7.2f} s  {n / wall:>10,.0f} messages/s")


if __name__ == "__main__":
    main()
