"""Camera bags for the tests: JointState, a raw Image and a PNG CompressedImage, and a command, in rosbag2 files
written with rosbags (shared by unit and integration tests)."""

import numpy as np

from oil_nodes import msgtypes
from oil_nodes.bagio import BagWriter
from oil_nodes.camera import compressed_fields, image_fields

T0, PERIOD_NS, STEPS = 2_000_000_000, 100_000_000, 12
H, W = 12, 16

CAMERA_SPEC = """
version: 1
task: camera_arm
rate_hz: 10
observation:
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [a, b]
  - image:
      name: front
      topic: /camera/front/image_raw
      type: sensor_msgs/msg/Image
      height: 12
      width: 16
      channels: rgb
      max_age_s: 0.15
      rate_hz: 10
  - image:
      name: wrist
      topic: /camera/wrist/compressed
      type: sensor_msgs/msg/CompressedImage
      height: 4
      width: 6
      channels: mono
      crop: [2, 2, 8, 12]
      max_age_s: 0.15
action:
  topic: /cmd
  type: std_msgs/msg/Float64MultiArray
  size: 2
  low: [-10, -10]
  high: [10, 10]
episodes: {from: per_bag}
"""


def frame(k, h=H, w=W):
    """Frame ``k``: every pixel tells the frame, the row and the column apart."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([np.full((h, w), k * 7 % 256), y * 16 % 256, x * 12 % 256], -1).astype(np.uint8)


def write_camera_bag(path, storage="mcap", steps=STEPS, skip=(), late_ns=None, sizes=None, bad_data=()):
    """A camera arm at 10 Hz. Frame k is stamped T0 + k*period (+2 ms); ``skip``: frames never sent;
    ``late_ns``: {k: how long after its stamp frame k is logged}; ``sizes``: {k: (h, w)} of frame k;
    ``bad_data``: frames whose raw data is cut short."""
    store = msgtypes.typestore()
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    JS, Img, Comp = (store.types[n] for n in ("sensor_msgs/msg/JointState", "sensor_msgs/msg/Image",
                                              "sensor_msgs/msg/CompressedImage"))
    Cmd, Layout = store.types["std_msgs/msg/Float64MultiArray"], store.types["std_msgs/msg/MultiArrayLayout"]
    bag = BagWriter(path, storage, store)
    for topic, t in (("/joint_states", "sensor_msgs/msg/JointState"), ("/camera/front/image_raw", "sensor_msgs/msg/Image"),
                     ("/camera/wrist/compressed", "sensor_msgs/msg/CompressedImage"),
                     ("/cmd", "std_msgs/msg/Float64MultiArray")):
        bag.add_topic(topic, t)
    bag.open()
    late_ns, sizes = late_ns or {}, sizes or {}
    records = []
    for k in range(steps):
        ns = T0 + k * PERIOD_NS
        stamp = lambda t: Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="")  # noqa: E731
        records.append((ns, "/joint_states", store.serialize_cdr(JS(
            header=stamp(ns), name=["b", "a"], position=np.array([-k, k], float), velocity=np.zeros(2),
            effort=np.zeros(0)), "sensor_msgs/msg/JointState")))
        if k not in skip:
            cam_ns = ns + 2_000_000
            f = frame(k, *sizes.get(k, (H, W)))
            raw = image_fields(f, "bgr8")
            data = np.frombuffer(raw["data"], np.uint8)
            if k in bad_data:
                data = data[:-7]
            log = cam_ns + late_ns.get(k, 1_000_000)
            records.append((log, "/camera/front/image_raw", store.serialize_cdr(
                Img(header=stamp(cam_ns), **{**raw, "data": data}), "sensor_msgs/msg/Image")))
            png = compressed_fields(f, "png")
            records.append((log, "/camera/wrist/compressed", store.serialize_cdr(
                Comp(header=stamp(cam_ns), format=png["format"], data=np.frombuffer(png["data"], np.uint8)),
                "sensor_msgs/msg/CompressedImage")))
        records.append((ns + 5_000_000, "/cmd", store.serialize_cdr(
            Cmd(layout=Layout(dim=[], data_offset=0), data=np.array([k * 0.1, -k * 0.1])),
            "std_msgs/msg/Float64MultiArray")))
    for log, topic, cdr in sorted(records, key=lambda r: r[0]):
        bag.write(topic, log, cdr)
    bag.close()
    return path


IMAGE_TASK_SPEC = """
version: 1
task: blob_reacher
rate_hz: 10
observation:
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [a, b]
  - image: {name: front, topic: /camera/front, type: sensor_msgs/msg/Image, height: 12, width: 12, channels: rgb}
action:
  topic: /cmd
  type: std_msgs/msg/Float64MultiArray
  size: 2
  low: [-1, -1]
  high: [1, 1]
episodes: {from: per_bag}
"""


def image_dataset(path, episodes=6, length=30, labelled=2, seed=0):
    """A dataset (written and loaded like ingest's) where only the image tells the action: a bright
    blob at a random place; the expert's action is its column and row in [-0.8, 0.8], the others'
    random; the vector is noise. (Two action dimensions: with one, stacked.StackedLinear takes another
    kernel for a single seed than for several, and seeds differ in the last bits.)"""
    from oil_nodes.dataset import Dataset, EpisodeInfo, write_dataset
    from oil_nodes.spec import TaskSpec

    spec = TaskSpec.from_yaml(IMAGE_TASK_SPEC)
    rng = np.random.default_rng(seed)
    n = episodes * length
    cols, rows = rng.integers(1, 11, n), rng.integers(1, 11, n)
    frames = np.full((n, 12, 12, 3), 20, np.uint8)
    for i, (c, r) in enumerate(zip(cols, rows)):
        frames[i, r - 1:r + 2, c - 1:c + 2] = (250, 200, 50)
    expert = np.repeat(np.arange(episodes) < episodes // 2, length)
    place = 0.8 * (np.stack([cols, rows], 1) - 5.5) / 4.5
    actions = np.where(expert[:, None], place, rng.uniform(-1, 1, (n, 2)))
    arrays = dict(observations=rng.normal(size=(n, 2)), actions=actions, rewards=np.where(expert, 1.0, 0.0),
                  terminals=np.zeros(n, bool), timeouts=np.tile(np.r_[np.zeros(length - 1, bool), True], episodes),
                  stale=np.zeros(n, bool), timestamps=np.arange(n, dtype=np.int64) * 100_000_000)
    eps = [EpisodeInfo(i, i * length, length, "expert" if i < labelled else "unlabelled",
                       float(arrays["rewards"][i * length:(i + 1) * length].sum()), "truncated")
           for i in range(episodes)]
    write_dataset(path, spec, arrays, eps, frames={"front": frames})
    return Dataset.load(path)
