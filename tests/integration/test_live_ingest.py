"""Live ingest of a replayed bag gives the same transitions as offline ingest of the bag."""

import subprocess

import numpy as np

from conftest import CONFIG, REPO
from oil_nodes import procs
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest


def test_offline_and_live_ingest_agree(tmp_path, ros_domain):
    bag = REPO / "bags" / "reacher_mixed_mcap"
    ingest([bag], CONFIG / "reacher.yaml", tmp_path / "offline.oilds")
    offline = Dataset.load(tmp_path / "offline.oilds")

    live = subprocess.Popen([procs.executable_path("ingest"), "--live", "--task", "reacher", "--episodes",
                             str(offline.num_episodes), "-o", tmp_path / "live.oilds", "--keep-bag", tmp_path / "heard",
                             "--ros-args", "-p", "use_sim_time:=true"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # The recorder is a reliable reader that only stores: once replay's writers have
    # matched it (wait_for_subscribers), it gets every message.
    replay = procs.start("replay", {"bag": str(bag), "rate": 5.0, "clock": True, "wait_for_subscribers": True},
                         tmp_path / "replay.log")
    try:
        out, _ = live.communicate(timeout=120)
    finally:
        procs.stop(replay, live)
    assert live.returncode == 0, out
    assert f"{offline.num_episodes} episode(s), {len(offline)} transition(s)" in out, out
    on = Dataset.load(tmp_path / "live.oilds")
    # Timing tolerance: none. Replay carries the bag's time on /clock and live
    # ingest orders what it hears by publication time, so every sample lands
    # on the same control step.
    for field in ("observations", "actions", "rewards", "terminals", "timeouts", "timestamps"):
        np.testing.assert_array_equal(getattr(on, field), getattr(offline, field), err_msg=field)
    assert on.labels() == offline.labels()
    assert (tmp_path / "heard" / "metadata.yaml").is_file()
