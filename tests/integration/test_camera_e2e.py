"""A camera task end to end over real DDS: record it (Image and CompressedImage), ingest, train a
short policy with the image encoder, serve it in closed loop against sim_bridge, and check the
pixels the server acted on against the frames ingest wrote for the same steps."""

import zlib

import numpy as np
import yaml
from oil_msgs.msg import PolicyDiagnostics
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosutil import spin_until
from simsys import logs, sim_system

from conftest import CONFIG
from oil_nodes import procs
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.nodes.collect import collect
from oil_nodes.sim.corpora import PlannedEpisode
from oil_nodes.train import train

TASK, RAW = "reacher_camera", "/camera/top/image_raw"
DIAGNOSTICS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def raw_spec(tmp_path):
    """The task's spec reading the raw twin (sensor_msgs/Image) instead of the JPEG topic."""
    doc = yaml.safe_load((CONFIG / f"{TASK}.yaml").read_text())
    for item in doc["observation"]:
        if "image" in item:
            item["image"].update(topic=RAW, type="sensor_msgs/msg/Image")
    path = tmp_path / "raw.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_record_ingest_train_serve_and_the_server_saw_what_ingest_wrote(tmp_path, ros_domain):
    # 1. Record three expert episodes over DDS: the JPEG topic (the spec's) and the raw twin.
    plan = [PlannedEpisode(500 + i, "expert", "expert") for i in range(3)]
    collect(TASK, plan, tmp_path / "bags", "rec", storages=("mcap",), log=lambda *_: None,
            record_topics={RAW: "sensor_msgs/msg/Image"})
    bag = tmp_path / "bags" / "rec_mcap"
    # 2. Ingest it both ways: the same steps, the same picture (JPEG is lossy, a little).
    jpeg_ds, raw_ds = tmp_path / "jpeg.oilds", tmp_path / "raw.oilds"
    ingest([bag], CONFIG / f"{TASK}.yaml", jpeg_ds)
    ingest([bag], raw_spec(tmp_path), raw_ds)
    jpeg, raw = Dataset.load(jpeg_ds), Dataset.load(raw_ds)
    assert len(jpeg) == len(raw) == 150 and np.array_equal(jpeg.timestamps, raw.timestamps)
    a, b = np.asarray(jpeg.frames("top")), np.asarray(raw.frames("top"))
    assert a.shape == (150, 84, 84, 3) and a.dtype == np.uint8
    assert np.abs(a.astype(int) - b.astype(int)).mean() < 3
    assert len({zlib.crc32(f) for f in b}) == 3 * 25  # a new frame every second of the 50 steps an episode
    # 3. A short BC policy on pixels and joints.
    checkpoint_path = train(jpeg_ds, "bc", tmp_path / "policy.safetensors", {"steps": 20, "batch_size": 32})["checkpoint"]
    checkpoint = Checkpoint.load(checkpoint_path)
    assert [c.name for c in checkpoint.spec.cameras] == ["top"]
    # 4. Serve it in closed loop, recording what goes over the wire.
    served = tmp_path / "bags" / "served_mcap"
    with sim_system(tmp_path, ros_domain, TASK, level=None) as (node, executor, client, running):
        running["record"] = procs.start("record", {"task": TASK, "output": str(served), "storage": "mcap",
                                                   "use_sim_time": True}, tmp_path / "record.log")
        # Commanding starts once both the simulator and the recorder read the commands.
        running["policy_server"] = procs.start("policy_server", {"checkpoint": str(checkpoint_path),
                                                                 "use_sim_time": True, "wait_for_subscribers": 2},
                                               tmp_path / "policy_server.log")
        diagnostics = []
        reader = node.create_subscription(PolicyDiagnostics, "/policy_server/diagnostics", diagnostics.append,
                                          DIAGNOSTICS)
        # The server publishes nothing before its first cycle; matched by then, this reader misses none.
        assert spin_until(executor, lambda: reader.get_publisher_count() > 0, 60), logs(tmp_path)
        res = client.evaluate(2, first_seed=600, policy_id=checkpoint.policy_id, command_timeout_s=30.0)
        spin_until(executor, lambda: diagnostics and diagnostics[-1].commands_published >= sum(res.result.lengths), 30)
        spin_until(executor, lambda: False, 1.0)  # the recorder's last messages
        procs.stop(running.pop("record"))
    assert res.success, res.message + logs(tmp_path)
    ok = [d for d in diagnostics if d.status == "ok"]
    assert len(ok) >= sum(res.result.lengths), ({d.reason for d in diagnostics}, logs(tmp_path))
    # Ages on the sim clock: a frame may come before the /clock tick of its own step.
    assert all(list(d.camera_names) == ["top"] and d.camera_decode_ms[0] > 0 and -40 <= d.camera_age_ms[0] <= 100
               for d in ok), [(d.camera_age_ms[0], d.camera_decode_ms[0]) for d in ok][:10]
    # 5. The served episodes ingested: for every step the dataset has, the server acted on that very frame.
    served_ds = tmp_path / "served.oilds"
    ingest([served], CONFIG / f"{TASK}.yaml", served_ds)
    ds = Dataset.load(served_ds)
    wrote = {int(t): zlib.crc32(f) for t, f in zip(ds.timestamps, np.asarray(ds.frames("top")))}
    saw = {d.observation_stamp.sec * 10**9 + d.observation_stamp.nanosec: d.camera_crc32[0] for d in ok}
    common = wrote.keys() & saw.keys()
    assert len(common) >= 0.95 * len(wrote), (len(common), len(wrote))
    mismatched = [t for t in common if wrote[t] != saw[t]]
    assert not mismatched, f"{len(mismatched)} of {len(common)} steps acted on other pixels than ingest wrote"
