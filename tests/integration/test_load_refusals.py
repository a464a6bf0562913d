"""policy_server's ~/load over real DDS, asked for by another node (any node on the domain may):
only checkpoints in the configured directories, no symlink out of them, none over the size limit."""

import os
import shutil

from oil_msgs.srv import LoadPolicy
from rosutil import ros_node, spin_until

from conftest import CONFIG, REPO
from oil_nodes import procs
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.ingest import ingest
from oil_nodes.nodes.clients import call
from oil_nodes.train import train


def test_load_refuses_paths_outside_links_out_and_large_files(tmp_path, ros_domain):
    ingest([REPO / "bags" / "reacher_mixed_mcap"], CONFIG / "reacher.yaml", tmp_path / "r.oilds")
    served, extra, elsewhere = (tmp_path / d for d in ("served", "extra", "elsewhere"))
    for d in (served, extra, elsewhere):
        d.mkdir()
    first = train(tmp_path / "r.oilds", "bc", served / "first.safetensors", {"steps": 20})["checkpoint"]
    other = train(tmp_path / "r.oilds", "bc", elsewhere / "other.safetensors", {"steps": 20}, seed=1)["checkpoint"]
    shutil.copy(other, extra / "other.safetensors")
    os.symlink(other, served / "link.safetensors")
    size = os.path.getsize(other)
    (served / "big.safetensors").write_bytes(b"\0" * (size + 4096))
    server = procs.start("policy_server", {"checkpoint": str(first), "load_directories": [str(extra)],
                                           "load_max_mb": (size + 1024) / 2**20}, tmp_path / "policy_server.log")
    try:
        with ros_node("stranger", ros_domain) as (node, executor):
            load = node.create_client(LoadPolicy, "/policy_server/load")
            assert spin_until(executor, load.service_is_ready, 60.0), (tmp_path / "policy_server.log").read_text()
            serving = Checkpoint.load(first).policy_id
            for path, words in ((other, "outside the directories checkpoints load from ("
                                        f"{served}, {extra}); parameter load_directories adds more"),
                                (served / "link.safetensors", f"a symlink to {other}, outside the directories"),
                                (served / "big.safetensors", f"{size + 4096} bytes, over the")):
                res = call(executor, load, LoadPolicy.Request(checkpoint_path=str(path)), "load")
                assert not res.success and f"checkpoint {path}: " in res.message and words in res.message, res.message
                assert res.policy_id == serving  # still serving the first
            res = call(executor, load, LoadPolicy.Request(checkpoint_path=str(extra / "other.safetensors")), "load")
            assert res.success and res.policy_id == Checkpoint.load(other).policy_id, res.message
    finally:
        procs.stop(server)
