#!/usr/bin/env python3
"""Ingest speed against a plain rosbags read + deserialize_cdr loop, both storage formats.

A reacher-shaped bag (JointState of 2 joints, PointStamped, Float64MultiArray
command, Float64 reward, episode markers every 50 steps) is written once per
format; then, in the same run, (a) a plain loop reads every message of the
spec's topics with rosbags and deserializes it, and (b) `ingest` turns the
same bag into a dataset, alternately, three times each. Messages per second
of each (from the median time), their ratio, and the
peak memory of ingest (tracemalloc, Python and NumPy allocations, measured
in a second, untimed run) against the size of the dataset it wrote and of
the bag, for this bag and (full run) one four times larger: a peak that
grows with the dataset, not with the bag, is the target. The full run also
ingests a camera robot's bag of ``--camera-gb`` GB (default 2): the same
topics plus 640x480 RGB images at 30 Hz that the spec does not read, in a
process of its own, and reports its peak resident memory and Python peak
against the bag and the dataset. Writes benchmarks/results/ingest.json, prints one JSON line.

Cameras (``camera_jpeg``): a bag of 640x480 JPEG ``CompressedImage`` frames at
30 Hz plus joint states and commands (``--camera-gb``, quick: 300 frames),
ingested through a spec with an 84x84 RGB camera in a process of its own
(frames per second, peak resident memory growth; quick: the medians of two
runs of each), against, in the same run,
a loop of rosbags' reader and deserialize plus the same decoder: OpenCV's
full decode, resize and colour conversion (what a converter does), and, to
show what comes of threads alone, oil's own ``camera.preprocess``.

    python benchmarks/ingest_bench.py [--quick] [--out PATH] [--only-cameras]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from common import RESULTS as RESULTS_DIR, emit
from oil_nodes.bagio import BagWriter, typestore_with
from oil_nodes.ingest import ingest
from oil_nodes.sim.tasks import config_path

REPO = Path(__file__).resolve().parents[1]
RESULTS = RESULTS_DIR / "ingest.json"
EVENT_MSG = REPO / "src" / "oil_msgs" / "msg" / "EpisodeEvent.msg"
REPEATS = 3


def write_bag(path: Path, storage: str, steps: int) -> int:
    store = typestore_with({"oil_msgs/msg/EpisodeEvent": EVENT_MSG})
    T = store.types
    topics = {"/joint_states": "sensor_msgs/msg/JointState", "/target": "geometry_msgs/msg/PointStamped",
              "/reacher/commands": "std_msgs/msg/Float64MultiArray", "/reward": "std_msgs/msg/Float64",
              "/episode": "oil_msgs/msg/EpisodeEvent"}
    bag = BagWriter(path, storage, store)
    for t, mt in topics.items():
        bag.add_topic(t, mt)
    bag.open()
    rng = np.random.default_rng(0)
    period, n = 20_000_000, 0
    def header(t):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9), frame_id="")
    def put(topic, t, msg):
        nonlocal n
        bag.write(topic, t, store.serialize_cdr(msg, topics[topic]))
        n += 1
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    for k in range(steps + 1):
        t = 10**9 + k * period
        ep, step = divmod(k, 50)
        if step == 0:
            if k:
                put("/episode", t, T["oil_msgs/msg/EpisodeEvent"](header=header(t), event=1, episode=ep - 1, task="reacher",
                    label="", source="bench", seed=ep - 1, outcome="truncated", steps=50, episode_return=0.0))
            if k < steps:
                put("/episode", t, T["oil_msgs/msg/EpisodeEvent"](header=header(t), event=0, episode=ep, task="reacher",
                    label="expert", source="bench", seed=ep, outcome="", steps=0, episode_return=0.0))
        if k:
            put("/reward", t, T["std_msgs/msg/Float64"](data=float(-rng.random())))
        put("/target", t, T["geometry_msgs/msg/PointStamped"](header=header(t),
                                                              point=T["geometry_msgs/msg/Point"](x=0.1, y=-0.1, z=0.0)))
        put("/joint_states", t, T["sensor_msgs/msg/JointState"](header=header(t), name=["joint0", "joint1"],
            position=rng.standard_normal(2), velocity=rng.standard_normal(2), effort=np.zeros(2)))
        put("/reacher/commands", t, T["std_msgs/msg/Float64MultiArray"](layout=layout, data=rng.uniform(-1, 1, 2)))
    bag.close()
    return n


def write_camera_bag(path: Path, gigabytes: float) -> int:
    """A reacher-shaped log plus /camera/image_raw (sensor_msgs/Image, 640x480 rgb8, 30 Hz) the
    spec does not read, until the bag holds ``gigabytes``; mcap, chunks uncompressed (images do
    not compress). Returns the control steps written."""
    store = typestore_with({"oil_msgs/msg/EpisodeEvent": EVENT_MSG})
    T = store.types
    topics = {"/joint_states": "sensor_msgs/msg/JointState", "/target": "geometry_msgs/msg/PointStamped",
              "/reacher/commands": "std_msgs/msg/Float64MultiArray", "/reward": "std_msgs/msg/Float64",
              "/episode": "oil_msgs/msg/EpisodeEvent", "/camera/image_raw": "sensor_msgs/msg/Image"}
    bag = BagWriter(path, "mcap", store)
    for t, mt in topics.items():
        bag.add_topic(t, mt)
    bag.open()
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 255, 640 * 480 * 3, dtype=np.uint8)
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    written, k, period = 0, 0, 20_000_000

    def header(t):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                                        frame_id="")

    def event(t, kind, ep):
        return T["oil_msgs/msg/EpisodeEvent"](header=header(t), event=kind, episode=ep, task="reacher", label="",
                                              source="bench", seed=ep, outcome="truncated" if kind else "", steps=50,
                                              episode_return=0.0)

    while written < gigabytes * 1e9:
        t = 10**9 + k * period
        ep, step = divmod(k, 50)
        if step == 0:
            if k:
                bag.write("/episode", t, store.serialize_cdr(event(t, 1, ep - 1), topics["/episode"]))
            bag.write("/episode", t, store.serialize_cdr(event(t, 0, ep), topics["/episode"]))
        if k:
            bag.write("/reward", t, store.serialize_cdr(T["std_msgs/msg/Float64"](data=-0.5), topics["/reward"]))
        for topic, msg in (
                ("/target", T["geometry_msgs/msg/PointStamped"](header=header(t),
                                                                point=T["geometry_msgs/msg/Point"](x=0.1, y=0.1, z=0.0))),
                ("/joint_states", T["sensor_msgs/msg/JointState"](header=header(t), name=["joint0", "joint1"],
                                                                  position=rng.standard_normal(2),
                                                                  velocity=rng.standard_normal(2), effort=np.zeros(2))),
                ("/reacher/commands", T["std_msgs/msg/Float64MultiArray"](layout=layout, data=rng.uniform(-1, 1, 2)))):
            bag.write(topic, t, store.serialize_cdr(msg, topics[topic]))
        if k % 5 in (0, 2, 3):  # 30 of the 50 steps per second: 30 Hz
            raw = store.serialize_cdr(T["sensor_msgs/msg/Image"](header=header(t), height=480, width=640,
                                                                 encoding="rgb8", is_bigendian=0, step=640 * 3,
                                                                 data=pixels), topics["/camera/image_raw"])
            bag.write("/camera/image_raw", t, raw)
            written += len(raw)
        k += 1
    bag.write("/episode", 10**9 + k * period, store.serialize_cdr(event(10**9 + k * period, 1, k // 50), topics["/episode"]))
    bag.close()
    return k


CAMERA_SPEC = """
version: 1
task: camera_arm
rate_hz: 30
observation:
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [joint0, joint1]
    fields: [position, velocity]
  - image: {name: front, topic: /camera/front/compressed, type: sensor_msgs/msg/CompressedImage,
            height: 84, width: 84, channels: rgb, rate_hz: 30}
action:
  topic: /arm/commands
  type: std_msgs/msg/Float64MultiArray
  size: 2
  low: [-1, -1]
  high: [1, 1]
episodes: {from: per_bag}
"""


def jpeg_frames(count: int = 16) -> list[bytes]:
    """640x480 JPEGs (quality 90) of a scene that moves: gradients, a bright disc, sensor noise."""
    import cv2

    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:480, 0:640]
    out = []
    for k in range(count):
        img = np.stack([(x + 8 * k) % 256, (y * 255) // 480, np.full_like(x, 90)], -1).astype(np.float32)
        cx, cy = 320 + 200 * np.cos(k / count * 2 * np.pi), 240 + 150 * np.sin(k / count * 2 * np.pi)
        img[(x - cx) ** 2 + (y - cy) ** 2 < 50 ** 2] = (250, 240, 60)
        img = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
        out.append(cv2.imencode(".jpg", img[..., ::-1].copy(), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return out


def write_jpeg_camera_bag(path: Path, gigabytes: float | None = None, frames: int | None = None) -> int:
    """Joint states and commands at 30 Hz and a 640x480 JPEG camera at 30 Hz (stamped 5 ms after
    the state), until the bag holds ``gigabytes`` or ``frames`` frames; mcap. Returns the frames."""
    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types
    topics = {"/joint_states": "sensor_msgs/msg/JointState", "/arm/commands": "std_msgs/msg/Float64MultiArray",
              "/camera/front/compressed": "sensor_msgs/msg/CompressedImage"}
    bag = BagWriter(path, "mcap", store)
    for t, mt in topics.items():
        bag.add_topic(t, mt)
    bag.open()
    rng = np.random.default_rng(0)
    jpegs = [np.frombuffer(j, np.uint8) for j in jpeg_frames()]
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    period, written, k = 33_333_333, 0, 0

    def header(t):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                                        frame_id="camera")

    while (frames is not None and k < frames) or (gigabytes is not None and written < gigabytes * 1e9):
        t = 10**9 + k * period
        bag.write("/joint_states", t, store.serialize_cdr(T["sensor_msgs/msg/JointState"](
            header=header(t), name=["joint0", "joint1"], position=rng.standard_normal(2),
            velocity=rng.standard_normal(2), effort=np.zeros(2)), topics["/joint_states"]))
        raw = store.serialize_cdr(T["sensor_msgs/msg/CompressedImage"](
            header=header(t + 5_000_000), format="rgb8; jpeg compressed bgr8", data=jpegs[k % len(jpegs)]),
            topics["/camera/front/compressed"])
        bag.write("/camera/front/compressed", t + 8_000_000, raw)
        bag.write("/arm/commands", t + 10_000_000, store.serialize_cdr(T["std_msgs/msg/Float64MultiArray"](
            layout=layout, data=rng.uniform(-1, 1, 2)), topics["/arm/commands"]))
        written += len(raw)
        k += 1
    bag.close()
    return k


def camera_baseline(path: Path, decoder: str) -> tuple[float, int]:
    """Seconds and frames of a loop of rosbags' reader and deserialize over the spec's topics, each
    image decoded to 84x84 RGB by ``decoder``: "cv2" (full decode, INTER_AREA, BGR to RGB) or
    "preprocess" (oil's camera.preprocess, one thread)."""
    import cv2

    from oil_nodes.camera import preprocess
    from oil_nodes.spec import TaskSpec

    cam = TaskSpec.from_yaml(CAMERA_SPEC).cameras[0]
    t0 = time.perf_counter()
    n = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == cam.topic:
                if decoder == "cv2":
                    bgr = cv2.imdecode(np.asarray(msg.data), cv2.IMREAD_COLOR)
                    cv2.cvtColor(cv2.resize(bgr, (84, 84), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
                else:
                    preprocess(cam, msg)
                n += 1
    return time.perf_counter() - t0, n


def measure_camera_ingest(bag: str, spec_path: str, out: str) -> dict:
    """One camera ingest in a fresh process: seconds, peak resident growth (ru_maxrss, after
    its modules were imported), and the report's camera figures."""
    import resource

    import oil_nodes.ingest  # noqa: F401

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    report = ingest([Path(bag)], spec_path, Path(out))
    seconds = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"seconds": seconds, "resident_growth_bytes": rss - before, "camera": report["cameras"]["front"],
            "transitions": report["transitions"]}


def camera_case(work: Path, quick: bool, gigabytes: float) -> dict:
    import multiprocessing
    import shutil
    from concurrent.futures import ProcessPoolExecutor

    bag = work / "camera_jpeg"
    t0 = time.perf_counter()
    frames = write_jpeg_camera_bag(bag, None if quick else gigabytes, 300 if quick else None)
    write_s = time.perf_counter() - t0
    spec_path = work / "camera_spec.yaml"
    spec_path.write_text(CAMERA_SPEC)
    repeats = 2 if quick else 1
    runs, cv2_s, pre_s = [], [], []
    ctx = multiprocessing.get_context("spawn")
    for r in range(repeats):  # alternated: this machine is shared and noisy
        cv2_s.append(camera_baseline(bag, "cv2")[0])
        pre_s.append(camera_baseline(bag, "preprocess")[0])
        with ProcessPoolExecutor(1, mp_context=ctx) as pool:
            runs.append(pool.submit(measure_camera_ingest, str(bag), str(spec_path), str(work / "camera.oilds")).result())
        if r < repeats - 1:
            shutil.rmtree(work / "camera.oilds", ignore_errors=True)
    ingest_s = float(np.median([r["seconds"] for r in runs]))
    base_cv2, base_pre = float(np.median(cv2_s)), float(np.median(pre_s))
    bag_bytes = dir_bytes(bag)
    growth = max(r["resident_growth_bytes"] for r in runs)
    out = {"frames": frames, "bag_bytes": bag_bytes, "dataset_bytes": dir_bytes(work / "camera.oilds"),
           "transitions": runs[0]["transitions"], "write_s": round(write_s, 1),
           "ingest_frames_per_s": round(frames / ingest_s, 1),
           "rosbags_cv2_frames_per_s": round(frames / base_cv2, 1),
           "rosbags_preprocess_frames_per_s": round(frames / base_pre, 1),
           "ratio_vs_rosbags_cv2": round(base_cv2 / ingest_s, 2),
           "ratio_vs_rosbags_preprocess": round(base_pre / ingest_s, 2),
           "peak_resident_growth_bytes": growth, "peak_growth_over_bag": round(growth / bag_bytes, 4),
           "decode_ms_per_frame": runs[0]["camera"]["decode_ms_per_frame"], "repeats": repeats,
           "note": "640x480 JPEG CompressedImage 30 Hz + JointState + command, spec camera 84x84 rgb; ingest in a "
                   "spawned process (ru_maxrss growth after imports), baselines in this one, medians"}
    shutil.rmtree(bag, ignore_errors=True)
    shutil.rmtree(work / "camera.oilds", ignore_errors=True)
    return out


def measure_ingest(bag: str, out: str) -> tuple[int, int, int]:
    """(Python peak bytes, peak resident bytes, resident bytes before it) of one ingest, in a fresh
    process (the modules it needs imported first, so that the difference is the ingest's own)."""
    import resource

    import oil_nodes.ingest  # noqa: F401

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    tracemalloc.start()
    ingest([Path(bag)], config_path("reacher"), Path(out))
    _, peak = tracemalloc.get_traced_memory()
    return peak, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, before


def rosbags_loop(path: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return time.perf_counter() - t0, n


def dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--camera-gb", type=float, default=2.0, help="full run: the camera bags' size (0: none)")
    ap.add_argument("--only-cameras", action="store_true", help="only the JPEG camera case")
    args = ap.parse_args()
    if args.only_cameras:
        work = Path(tempfile.mkdtemp(prefix="oil_ingest_bench_"))
        record = {"benchmark": "ingest", "quick": args.quick,
                  "camera_jpeg": camera_case(work, args.quick, args.camera_gb)}
        import shutil

        shutil.rmtree(work, ignore_errors=True)
        emit(record, args.out.with_name("ingest_cameras.json") if args.out == RESULTS else args.out)
        return 0
    steps = 2_000 if args.quick else 40_000
    # Memory against size: the same ingest of a bag four times larger.
    big_steps = None if args.quick else 4 * steps
    work = Path(tempfile.mkdtemp(prefix="oil_ingest_bench_"))
    spec = config_path("reacher")
    results = {}
    for storage in ("mcap", "sqlite3"):
        bag = work / f"bench_{storage}"
        n = write_bag(bag, storage, steps)
        # Alternated, median of REPEATS each: this machine is shared and noisy.
        base_times, ingest_times = [], []
        for _ in range(REPEATS):
            base_s, base_n = rosbags_loop(bag)
            base_times.append(base_s)
            t0 = time.perf_counter()
            report = ingest([bag], spec, work / f"{storage}.oilds")
            ingest_times.append(time.perf_counter() - t0)
        base_s, ingest_s = float(np.median(base_times)), float(np.median(ingest_times))
        # Memory in a second run: tracemalloc slows allocation-heavy code, so not in the timed one.
        tracemalloc.start()
        ingest([bag], spec, work / f"{storage}_mem.oilds")
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        results[storage] = {
            "messages": n, "transitions": report["transitions"],
            "rosbags_read_deserialize_msgs_per_s": round(base_n / base_s),
            "ingest_msgs_per_s": round(n / ingest_s),
            "ratio": round((n / ingest_s) / (base_n / base_s), 3),
            "bag_bytes": dir_bytes(bag),
            "dataset_bytes": dir_bytes(work / f"{storage}.oilds"),
            "ingest_peak_python_bytes": peak,
            "peak_over_dataset": round(peak / dir_bytes(work / f"{storage}.oilds"), 2),
            "peak_over_bag": round(peak / dir_bytes(bag), 2),
        }
        if big_steps:
            big = work / f"big_{storage}"
            write_bag(big, storage, big_steps)
            tracemalloc.start()
            ingest([big], spec, work / f"big_{storage}.oilds")
            _, big_peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            results[storage].update({"big_bag_bytes": dir_bytes(big),
                                     "big_dataset_bytes": dir_bytes(work / f"big_{storage}.oilds"),
                                     "big_ingest_peak_python_bytes": big_peak,
                                     "big_peak_over_bag": round(big_peak / dir_bytes(big), 2)})
    record = {"benchmark": "ingest", "quick": args.quick, "storage": results}
    if args.quick or args.camera_gb > 0:
        record["camera_jpeg"] = camera_case(work, args.quick, args.camera_gb)
    if not args.quick and args.camera_gb > 0:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        bag = work / "camera_mcap"
        t0 = time.perf_counter()
        steps = write_camera_bag(bag, args.camera_gb)
        write_s = time.perf_counter() - t0
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            t0 = time.perf_counter()
            peak, rss, before = pool.submit(measure_ingest, str(bag), str(work / "camera.oilds")).result()
            ingest_s = time.perf_counter() - t0
        bag_bytes, ds_bytes = dir_bytes(bag), dir_bytes(work / "camera.oilds")
        record["camera_bag"] = {
            "bag_bytes": bag_bytes, "control_steps": steps, "dataset_bytes": ds_bytes,
            "ingest_peak_python_bytes": peak, "ingest_peak_resident_bytes": rss, "resident_before_bytes": before,
            "resident_growth_bytes": rss - before, "resident_growth_over_bag": round((rss - before) / bag_bytes, 4),
            "peak_python_over_dataset": round(peak / ds_bytes, 2), "write_s": round(write_s, 1),
            "ingest_s": round(ingest_s, 1),
            "note": "images the spec does not read, 30 Hz 640x480 rgb8; resident = ru_maxrss of the ingest's own "
                    "process, before (its modules imported) and at the end"}
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    emit(record, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
