"""Offline ingest: the bundled bags, alignment, and every kind of bad input."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import yaml
from rosbags.typesys import Stores, get_typestore

from conftest import CONFIG, REPO
from oil_nodes.bagio import BagWriter, typestore_with
from oil_nodes.dataset import Dataset, DatasetError
from oil_nodes.ingest import IngestError, ingest, resolve_bags
from oil_nodes.sim.tasks import make_task
from oil_nodes.spec import TaskSpec

BAGS = REPO / "bags"
CORPORA = ["reacher_mixed", "reacher_history", "inverted_double_pendulum_mixed", "inverted_double_pendulum_history"]
OIL_MSGS = {"oil_msgs/msg/EpisodeEvent": REPO / "src" / "oil_msgs" / "msg" / "EpisodeEvent.msg"}
T = get_typestore(Stores.ROS2_JAZZY).types


def task_of(name):
    return name.rsplit("_", 1)[0]


@pytest.mark.parametrize("name", CORPORA)
def test_bundled_corpora_match_the_collectors_log(tmp_path, name):
    manifest = json.loads((BAGS / f"{name}.json").read_text())["episodes"]
    datasets = []
    for storage in ("mcap", "db3"):
        report = ingest([BAGS / f"{name}_{storage}"], CONFIG / f"{task_of(name)}.yaml", tmp_path / f"{storage}.oilds")
        ds = Dataset.load(tmp_path / f"{storage}.oilds")
        assert [e.length for e in ds.episodes] == [m["steps"] for m in manifest]
        np.testing.assert_allclose(ds.returns(), [m["return"] for m in manifest], rtol=0, atol=1e-9)
        assert ds.labels() == [m["label"] for m in manifest]
        assert [e.seed for e in ds.episodes] == [m["seed"] for m in manifest]
        assert report["transitions"] == sum(m["steps"] for m in manifest) == len(ds)
        assert not any(report["counts"].values()), report["counts"]
        datasets.append(ds)
    a, b = datasets
    for field in ("observations", "actions", "rewards", "terminals", "timeouts", "timestamps"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


def test_actions_replayed_open_loop_reproduce_the_returns(tmp_path):
    """The action paired with each observation is the one the simulator applied:
    replaying the dataset's actions from the episode's seed gives its return."""
    ingest([BAGS / "reacher_mixed_mcap"], CONFIG / "reacher.yaml", tmp_path / "d.oilds")
    ds = Dataset.load(tmp_path / "d.oilds")
    task = make_task("reacher")
    for ep in list(ds)[:6]:
        task.reset(ep.info.seed)
        obs = [task.observation()]
        total = 0.0
        for a in ep.actions:
            total += task.step(a).reward
            obs.append(task.observation())
        assert total == pytest.approx(ep.info.episode_return, abs=1e-9)
        np.testing.assert_allclose(np.array(obs[:-1]), ep.observations, atol=1e-12)


def test_dataset_is_memory_mapped_and_iterates_by_episode(tmp_path):
    ingest([BAGS / "inverted_double_pendulum_mixed_db3"], CONFIG / "inverted_double_pendulum.yaml", tmp_path / "p.oilds")
    ds = Dataset.load(tmp_path / "p.oilds")
    assert isinstance(ds.observations, np.memmap) and not ds.observations.flags.writeable
    eps = list(ds)
    assert sum(len(e) for e in eps) == len(ds) == len(ds.rewards)
    assert all(e.terminals[-1] != e.timeouts[-1] for e in eps)
    assert [bool(e.terminals[-1]) for e in eps] == [e.outcome == "terminated" for e in ds.episodes]
    assert ds.spec == TaskSpec.load(CONFIG / "inverted_double_pendulum.yaml")
    assert len(ds.stats["observations"]["mean"]) == ds.spec.obs_dim
    prov = ds.provenance[0]
    assert prov["message_counts"]["/joint_states"] > len(ds) and len(prov["files"][0]["sha256"]) == 64
    assert ds.meta["observation_names"] == ds.spec.observation_names()


def test_resolve_bags_folders_files_and_globs():
    assert resolve_bags([BAGS / "reacher_mixed_mcap"]) == [BAGS / "reacher_mixed_mcap"]
    assert resolve_bags([BAGS / "reacher_mixed_db3" / "reacher_mixed_db3.db3"]) == [BAGS / "reacher_mixed_db3"]
    # bags/ holds three tasks' mixed and history corpora, each in both storage formats, and the Panda's two (mcap)
    assert len(resolve_bags([BAGS])) == 14
    assert len(resolve_bags([str(BAGS / "reacher_*_mcap")])) == 4  # reacher's and reacher_camera's
    with pytest.raises(IngestError, match="no bag matches"):
        resolve_bags([str(BAGS / "nothing_*")])


# ---- crafted bags ----------------------------------------------------------------


def header(t_ns):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
                                    frame_id="")


def joint_state(t_ns, names=("joint0", "joint1"), pos=(0.1, 0.2), vel=(0.0, 0.0)):
    return T["sensor_msgs/msg/JointState"](header=header(t_ns), name=list(names), position=np.array(pos, float),
                                           velocity=np.array(vel, float), effort=np.array([], float))


def point(t_ns, x=0.1, y=0.1):
    return T["geometry_msgs/msg/PointStamped"](header=header(t_ns), point=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0))


def command(values):
    return T["std_msgs/msg/Float64MultiArray"](layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                                               data=np.array(values, float))


def reward(v):
    return T["std_msgs/msg/Float64"](data=v)


def synthetic_messages(steps=10, period=20_000_000, t0=1_000_000_000, start_event=True, end_event=True):
    """One reacher-shaped episode as a lock-step sim would log it: list of (topic, type, log time, msg)."""
    store = typestore_with(OIL_MSGS)
    Event = store.types["oil_msgs/msg/EpisodeEvent"]
    ev = lambda kind, t, **kw: Event(header=header(t), event=kind, episode=0, task="reacher", label=kw.get("label", "expert"),  # noqa: E731
                                     source="test", seed=3, outcome=kw.get("outcome", ""), steps=kw.get("steps", 0),
                                     episode_return=kw.get("ret", 0.0))
    out = []
    if start_event:
        out.append(("/episode", "oil_msgs/msg/EpisodeEvent", t0, ev(0, t0)))
    for k in range(steps + 1):
        t = t0 + k * period
        if k:
            out.append(("/reward", "std_msgs/msg/Float64", t, reward(-1.0)))
        out.append(("/target", "geometry_msgs/msg/PointStamped", t, point(t)))
        out.append(("/joint_states", "sensor_msgs/msg/JointState", t, joint_state(t, pos=(0.01 * k, 0.2))))
        out.append(("/reacher/commands", "std_msgs/msg/Float64MultiArray", t, command([0.1 * (k % 10), 0.0])))
    if end_event:
        out.append(("/episode", "oil_msgs/msg/EpisodeEvent", t0 + steps * period,
                    ev(1, t0 + steps * period, outcome="truncated", steps=steps, ret=-float(steps))))
    return out


def write_bag(path, messages, storage="mcap", topics=None):
    store = typestore_with(OIL_MSGS)
    bag = BagWriter(path, storage, store)
    declared = topics or {}
    for topic, msgtype, _, _ in messages:
        declared.setdefault(topic, msgtype)
    for topic, msgtype in declared.items():
        bag.add_topic(topic, msgtype)
    bag.open()
    for topic, msgtype, t, msg in messages:
        bag.write(topic, t, store.serialize_cdr(msg, msgtype))
    bag.close()
    return path


def spec_with(tmp_path, **changes):
    d = yaml.safe_load((CONFIG / "reacher.yaml").read_text())
    d.update(changes)
    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def test_synthetic_episode_alignment(tmp_path):
    bag = write_bag(tmp_path / "ok", synthetic_messages(steps=10))
    report = ingest([bag], CONFIG / "reacher.yaml", tmp_path / "d.oilds")
    ds = Dataset.load(tmp_path / "d.oilds")
    assert len(ds) == 10 and report["counts"]["samples_without_command"] == 0
    np.testing.assert_allclose(ds.observations[:, 0], 0.01 * np.arange(10))  # never a later observation
    np.testing.assert_allclose(ds.actions[:, 0], 0.1 * np.arange(10))  # the command issued at the sample
    assert ds.rewards.tolist() == [-1.0] * 10 and ds.timeouts[-1] and not ds.terminals.any()
    assert ds.episodes[0].label == "expert"


def test_omit_clip_and_order_read_the_same_from_a_bag_as_live(tmp_path):
    """Ingest's batch decoder applies a spec's omit, clip and observation_order
    exactly as the live path (TaskSpec.observation_vector) does."""
    messages = synthetic_messages(steps=10)
    for k, (topic, _mtype, _t, msg) in enumerate(messages):
        if topic == "/joint_states":
            msg.velocity = np.array([-40.0 + 8 * k, 0.3 * k])
    obs0 = yaml.safe_load((CONFIG / "reacher.yaml").read_text())["observation"]
    obs0[0]["omit"] = {"position": ["joint0"]}
    obs0[0]["clip"] = {"velocity": [-10.0, 10.0]}
    spec_path = spec_with(tmp_path, observation=obs0,
                          observation_order=["/target", "/joint_states/velocity", "/joint_states/position"])
    bag = write_bag(tmp_path / "ok", messages)
    ingest([bag], spec_path, tmp_path / "d.oilds")
    ds = Dataset.load(tmp_path / "d.oilds")
    spec = TaskSpec.load(spec_path)
    live = []
    for topic, _, t, msg in messages:
        if topic == "/joint_states":
            live.append(spec.observation_vector({"/joint_states": msg, "/target": point(t)}))
    assert ds.observations.shape == (10, 5)
    np.testing.assert_array_equal(ds.observations, np.array(live[:10]))
    assert np.abs(ds.observations[:, 2]).max() == 10.0  # clipped


def test_per_bag_and_gap_episodes(tmp_path):
    msgs = [m for m in synthetic_messages(steps=10) if m[0] != "/episode"]
    later = [(topic, mt, t + 5 * 10**9, type(msg)(**{**msg.__dict__, "header": header(t + 5 * 10**9)})
              if hasattr(msg, "header") else msg) for topic, mt, t, msg in msgs]
    bag = write_bag(tmp_path / "two", msgs + later)
    ingest([bag], spec_with(tmp_path, episodes={"from": "gap", "gap_s": 1.0}), tmp_path / "gap.oilds")
    assert [e.length for e in Dataset.load(tmp_path / "gap.oilds").episodes] == [11, 11]
    ingest([bag], spec_with(tmp_path, episodes={"from": "per_bag"}), tmp_path / "bag.oilds")
    assert Dataset.load(tmp_path / "bag.oilds").num_episodes == 1


def test_expert_bags_are_labelled_expert(tmp_path):
    from oil_nodes.procs import executable_path

    msgs = [m for m in synthetic_messages(steps=10) if m[0] != "/episode"]
    spec = spec_with(tmp_path, episodes={"from": "per_bag"})
    plain, vouched = write_bag(tmp_path / "plain", msgs), write_bag(tmp_path / "vouched", msgs)
    ingest([plain], spec, tmp_path / "d.oilds", expert=[vouched])
    assert [(e.bag.rsplit("/", 1)[-1], e.label) for e in Dataset.load(tmp_path / "d.oilds").episodes] == [
        ("plain", "unlabelled"), ("vouched", "expert")]
    run = subprocess.run([executable_path("ingest"), plain, "--expert", vouched, "--spec", spec, "-o",
                          tmp_path / "e.oilds"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and "labels expert 1, unlabelled 1" in run.stdout, run.stdout + run.stderr


def test_duplicates_and_out_of_order_are_counted(tmp_path):
    msgs = synthetic_messages(steps=10)
    js = [m for m in msgs if m[0] == "/joint_states"]
    topic, mt, t, msg = js[3]
    msgs = msgs + [(topic, mt, t + 100_000_000, msg)]  # an exact duplicate arriving late: out of order too
    report = ingest([write_bag(tmp_path / "dup", msgs)], CONFIG / "reacher.yaml", tmp_path / "d.oilds")
    assert report["counts"]["duplicates"] == 1 and report["counts"]["out_of_order"] >= 1
    assert len(Dataset.load(tmp_path / "d.oilds")) == 10


def assert_fails(tmp_path, bags, spec, *needles):
    out = tmp_path / "out.oilds"
    with pytest.raises(IngestError) as err:
        ingest(bags, spec, out)
    for needle in needles:
        assert needle in str(err.value), str(err.value)
    assert not out.exists() and not list(tmp_path.glob(".out.oilds*")), "a partial dataset was left behind"
    return str(err.value)


def test_truncated_and_corrupt_bags(tmp_path):
    src = BAGS / "reacher_mixed_mcap"
    for kind in ("truncated", "corrupt"):
        bag = tmp_path / kind
        shutil.copytree(src, bag)
        f = next(bag.glob("*.mcap"))
        data = bytearray(f.read_bytes())
        if kind == "truncated":
            data = data[: len(data) // 2]
        else:
            data[len(data) // 3: len(data) // 3 + 4096] = b"\xff" * 4096
        f.write_bytes(bytes(data))
        message = assert_fails(tmp_path, [bag], CONFIG / "reacher.yaml", f"bag {bag}: ")
        if kind == "truncated":  # its end is missing, as a killed recorder leaves a file
            assert "has no mcap footer" in message and "--recover" in message, message
        else:
            assert "cannot read" in message or "is corrupt" in message, message
    db3 = tmp_path / "truncated_db3"
    shutil.copytree(BAGS / "reacher_mixed_db3", db3)
    f = next(db3.glob("*.db3"))
    f.write_bytes(f.read_bytes()[:5000])
    assert_fails(tmp_path, [db3], CONFIG / "reacher.yaml", f"bag {db3}: cannot read")


def test_empty_bag(tmp_path):
    bag = write_bag(tmp_path / "empty", [], topics={"/joint_states": "sensor_msgs/msg/JointState"})
    assert_fails(tmp_path, [bag], CONFIG / "reacher.yaml", "the bag is empty")


def test_missing_topic_and_wrong_type(tmp_path):
    bag = write_bag(tmp_path / "b", synthetic_messages())
    d = yaml.safe_load((CONFIG / "reacher.yaml").read_text())
    d["observation"].append({"topic": "/imu", "type": "sensor_msgs/msg/Imu", "fields": ["angular_velocity.z"]})
    spec = tmp_path / "imu.yaml"
    spec.write_text(yaml.safe_dump(d))
    assert_fails(tmp_path, [bag], spec, "topic /imu (observation[2]) is not in the bag",
                 "/joint_states (sensor_msgs/msg/JointState)")
    d["observation"][2] = {"topic": "/target", "type": "geometry_msgs/msg/PoseStamped", "fields": ["pose.position.x"]}
    d["observation"].pop(1)
    spec.write_text(yaml.safe_dump(d))
    assert_fails(tmp_path, [bag], spec, "topic /target (observation[1]) has type geometry_msgs/msg/PointStamped, "
                                        "the spec says geometry_msgs/msg/PoseStamped")


def test_joint_names_that_do_not_match(tmp_path):
    msgs = [(t, mt, ts, joint_state(ts, names=("shoulder", "elbow")) if t == "/joint_states" else m)
            for t, mt, ts, m in synthetic_messages()]
    assert_fails(tmp_path, [write_bag(tmp_path / "b", msgs)], CONFIG / "reacher.yaml",
                 "topic /joint_states: joint(s) ['joint0', 'joint1'] not in the message's names ['shoulder', 'elbow']")


def test_action_size_that_changes_mid_bag(tmp_path):
    msgs = synthetic_messages()
    cmds = [i for i, m in enumerate(msgs) if m[0] == "/reacher/commands"]
    t, mt, ts, _ = msgs[cmds[5]]
    msgs[cmds[5]] = (t, mt, ts, command([0.1, 0.2, 0.3]))
    assert_fails(tmp_path, [write_bag(tmp_path / "b", msgs)], CONFIG / "reacher.yaml",
                 "message 5", "topic /reacher/commands: field data has 3 values, the spec expects 2")


def test_nonfinite_values_rejected_or_dropped(tmp_path):
    msgs = synthetic_messages()
    i = [k for k, m in enumerate(msgs) if m[0] == "/joint_states"][4]
    t, mt, ts, _ = msgs[i]
    msgs[i] = (t, mt, ts, joint_state(ts, pos=(float("nan"), 0.2)))
    bag = write_bag(tmp_path / "nan", msgs)
    assert_fails(tmp_path, [bag], CONFIG / "reacher.yaml", "topic /joint_states (observation[0]): 1 message(s) with NaN",
                 "/joint_states/position/joint0")
    report = ingest([bag], spec_with(tmp_path, on_nonfinite="drop"), tmp_path / "d.oilds")
    assert report["counts"]["nonfinite_dropped"] == 1
    assert np.all(np.isfinite(Dataset.load(tmp_path / "d.oilds").observations))


def test_no_episode_marker_when_the_spec_needs_one(tmp_path):
    msgs = [m for m in synthetic_messages() if m[0] != "/episode"]
    assert_fails(tmp_path, [write_bag(tmp_path / "a", msgs)], CONFIG / "reacher.yaml",
                 "topic /episode (episodes) is not in the bag")
    bag = write_bag(tmp_path / "b", msgs, topics={"/episode": "oil_msgs/msg/EpisodeEvent"})
    assert_fails(tmp_path, [bag], CONFIG / "reacher.yaml", "has no episode markers")


def test_corrupt_episode_marker_is_named(tmp_path):
    store = typestore_with(OIL_MSGS)
    msgs = synthetic_messages()
    bag = BagWriter(tmp_path / "b", "mcap", store)
    for topic, msgtype in {m[0]: m[1] for m in msgs}.items():
        bag.add_topic(topic, msgtype)
    bag.open()
    for topic, msgtype, t, msg in msgs:
        raw = store.serialize_cdr(msg, msgtype)
        if topic == "/episode" and msg.event == 1:
            raw = raw[:30]  # the END marker, cut inside its label string
        bag.write(topic, t, raw)
    bag.close()
    assert_fails(tmp_path, [tmp_path / "b"], CONFIG / "reacher.yaml", "topic /episode: message 1 is corrupt")


def test_cut_episode_is_kept_and_counted(tmp_path):
    bag = write_bag(tmp_path / "cut", synthetic_messages(end_event=False))
    report = ingest([bag], CONFIG / "reacher.yaml", tmp_path / "d.oilds")
    assert report["counts"]["incomplete_episodes"] == 1
    assert Dataset.load(tmp_path / "d.oilds").episodes[0].outcome == "unterminated"


def test_load_refuses_what_is_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="no meta.json"):
        Dataset.load(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"format": "oil-dataset", "version": 99}))
    with pytest.raises(DatasetError, match="version 99"):
        Dataset.load(tmp_path)


def test_ingest_executable_reports_and_fails_cleanly(tmp_path):
    from oil_nodes.procs import executable_path

    exe = executable_path("ingest")
    ok = subprocess.run([exe, BAGS / "reacher_history_mcap", "--task", "reacher", "-o", tmp_path / "h.oilds"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "30 episode(s), 1500 transition(s) from 1 bag(s); labels unlabelled 30" in ok.stdout
    assert "dropped/repaired: nothing" in ok.stdout and "/joint_states 50.0 Hz" in ok.stdout
    bad = subprocess.run([exe, BAGS / "reacher_history_mcap", "--task", "inverted_double_pendulum", "-o",
                          tmp_path / "x.oilds"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and "error: bag" in bad.stderr and not (tmp_path / "x.oilds").exists()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


def test_stale_samples_are_dropped_or_kept_flagged(tmp_path):
    # /target only once, at the start: with a freshness window of 3 periods
    # every later sample is stale.
    msgs = synthetic_messages(steps=10)
    first_target = next(i for i, m in enumerate(msgs) if m[0] == "/target")
    msgs = [m for i, m in enumerate(msgs) if m[0] != "/target" or i == first_target]
    bag = write_bag(tmp_path / "stale", msgs)
    d = yaml.safe_load((CONFIG / "reacher.yaml").read_text())
    d["observation"][1]["max_age_s"] = 0.06
    for policy, kept in (("drop", 4), ("keep", 10)):
        d["on_stale"] = policy
        spec = tmp_path / f"{policy}.yaml"
        spec.write_text(yaml.safe_dump(d))
        report = ingest([bag], spec, tmp_path / f"{policy}.oilds")
        ds = Dataset.load(tmp_path / f"{policy}.oilds")
        assert len(ds) == kept and report["counts"]["stale_samples"] == 6
        assert ds.stale.sum() == (6 if policy == "keep" else 0)


def test_mcap_pages_dropped_as_read_change_nothing(tmp_path, monkeypatch):
    """The reader hands back the mapping's pages every _RELEASE_BYTES (a big bag's memory stays
    about one chunk: benchmarks/ingest_bench.py's camera bag); with it every page, the same dataset."""
    from oil_nodes import bagread

    bag = BAGS / "reacher_mixed_mcap"
    ingest([bag], CONFIG / "reacher.yaml", tmp_path / "a.oilds")
    monkeypatch.setattr(bagread, "_RELEASE_BYTES", 1)
    ingest([bag], CONFIG / "reacher.yaml", tmp_path / "b.oilds")
    assert Dataset.load(tmp_path / "a.oilds").sha256 == Dataset.load(tmp_path / "b.oilds").sha256
