"""Quick probe: oil_nodes.cdr.BatchDecoder against a rosbags deserialize_cdr loop.

    python benchmarks/cdr_probe.py [--n 100000] [--repeat 3]

Messages are serialized with rosbags (random values, a fixed layout per topic,
as a robot publishes them). Both sides start from the same list of bytes; the
rosbags side only deserializes (no extraction into arrays), the decoder side
returns the numpy columns ingest uses. Prints messages per second and the
ratio. Not part of `make bench` (it is not an ingest measurement).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from rosbags.typesys import Stores, get_typestore

from oil_nodes import cdr
from oil_nodes.cdr import BatchDecoder

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]


def header(i, frame="base_link"):
    stamp = T["builtin_interfaces/msg/Time"](sec=i // 100, nanosec=(i % 100) * 10_000_000)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def make(msgtype, i, rng):
    if msgtype == "sensor_msgs/msg/JointState":
        return T[msgtype](header=header(i), name=JOINTS, position=rng.standard_normal(7),
                          velocity=rng.standard_normal(7), effort=rng.standard_normal(7))
    if msgtype == "std_msgs/msg/Float64MultiArray":
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        return T[msgtype](layout=layout, data=rng.standard_normal(7))
    if msgtype == "geometry_msgs/msg/PointStamped":
        x, y, z = rng.standard_normal(3).tolist()
        return T[msgtype](header=header(i, "map"), point=T["geometry_msgs/msg/Point"](x=x, y=y, z=z))
    if msgtype == "std_msgs/msg/Float64":
        return T[msgtype](data=float(rng.standard_normal()))
    raise KeyError(msgtype)


CASES = {
    "sensor_msgs/msg/JointState": ["name", "position", "velocity", "effort"],
    "std_msgs/msg/Float64MultiArray": ["data"],
    "geometry_msgs/msg/PointStamped": ["header.frame_id", "point.x", "point.y", "point.z"],
    "std_msgs/msg/Float64": ["data"],
}


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--unique", type=int, default=5000, help="distinct messages serialized, tiled to --n")
    ap.add_argument("--slow", action="store_true", help="also time the per-message fallback path")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"{'type':34s} {'rosbags msg/s':>14s} {'BatchDecoder msg/s':>19s} {'ratio':>7s}  stats")
    slow_rows = []
    for msgtype, fields in CASES.items():
        uniq = [bytes(TS.serialize_cdr(make(msgtype, i, rng), msgtype)) for i in range(min(args.unique, args.n))]
        raws = (uniq * (args.n // len(uniq) + 1))[: args.n]
        deser = TS.deserialize_cdr
        t_ros = best(lambda: [deser(r, msgtype) for r in raws], args.repeat)
        dec = BatchDecoder(TS, msgtype, fields)
        t_dec = best(lambda: dec.decode(raws), args.repeat)
        out = dec.decode(raws)
        # spot check against rosbags
        m = deser(raws[-1], msgtype)
        if msgtype.endswith("JointState"):
            assert np.array_equal(out["position"][-1], m.position) and out["name"][-1] == tuple(m.name)
        n = args.n
        print(f"{msgtype:34s} {n / t_ros:14,.0f} {n / t_dec:19,.0f} {t_ros / t_dec:6.1f}x  {dec.stats}")
        if args.slow:
            saved, cdr.MIN_GROUP = cdr.MIN_GROUP, 1 << 62
            try:
                t_slow = best(lambda: BatchDecoder(TS, msgtype, fields).decode(raws), 1)
            finally:
                cdr.MIN_GROUP = saved
            slow_rows.append(f"{msgtype:34s} {n / t_ros:14,.0f} {n / t_slow:19,.0f} {t_ros / t_slow:6.1f}x  (per-message path)")
    for row in slow_rows:
        print(row)


if __name__ == "__main__":
    main()
