"""The commands of the README and the docs pages, run literally in a shell with the environment sourced.

Every `ros2 ...` line of the bash blocks of README.md and docs/*.md is run
here as written (a line ending in `&` is started in the background, as the
shell would; "Ctrl-C to stop" is a SIGINT to its process group, as a terminal
sends), and checked for doing what its page says it does. Each test takes its
lines from the page they live on (the walkthrough's from docs/walkthrough.md,
the executables' from docs/executables.md, ...). The last test fails if a
line of any page was not run, so a new line needs a check here.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader

from conftest import CONFIG, REPO
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest

DOCS = REPO / "docs"
HANG_S = 600.0  # only a guard against a hung command: nothing here asserts how fast anything is
RAN: set[str] = set()
BACKGROUND = re.compile(r"\s*&(\s*#.*)?$")  # a trailing "&" (before a comment): this test runs it in the background


def pages() -> list[Path]:
    """README.md and every docs page: all the pages whose command lines must run."""
    return [REPO / "README.md", *sorted(DOCS.glob("*.md"))]


def page_path(page: str) -> Path:
    """``"README"`` or a docs page's name (``"walkthrough"`` for docs/walkthrough.md)."""
    return REPO / "README.md" if page == "README" else DOCS / f"{page}.md"


def page_commands(path: Path) -> list[str]:
    """Every command line of a page's bash blocks that starts with `ros2 ` (continued lines joined).
    A bash block is commands to copy as they stand; templates with placeholders (a cluster's
    address) go in sh blocks."""
    commands, block, pending = [], False, ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if line.startswith("```"):
            block, pending = line == "```bash", ""
            continue
        if not block:
            continue
        pending = f"{pending}\n{raw}" if pending else line
        if line.endswith("\\"):
            continue
        if pending.startswith("ros2 "):
            commands.append(pending)
        pending = ""
    return commands


def page_line(page: str, start: str) -> str:
    """The command line of ``page`` that is ``start``, else the one that starts with it."""
    path = page_path(page)
    commands = page_commands(path)
    found = [c for c in commands if c == start] or [c for c in commands if c.startswith(start)]
    assert len(found) == 1, f"{path.relative_to(REPO)}: {len(found)} command lines start with {start!r}: {found}"
    return found[0]


class Shell:
    """Runs the pages' lines in ``cwd`` under bash with scripts/env.sh sourced."""

    def __init__(self, cwd: Path, logs: Path):
        self.cwd, self.logs = cwd, logs
        self.background: list[tuple[subprocess.Popen, Path]] = []
        logs.mkdir(parents=True, exist_ok=True)

    def _popen(self, line: str, log: Path) -> subprocess.Popen:
        RAN.add(line)
        command = BACKGROUND.sub(r"\1", line)
        script = f". {REPO}/scripts/env.sh && {command}"
        return subprocess.Popen(["bash", "-c", script], cwd=self.cwd, stdout=log.open("w"), stderr=subprocess.STDOUT,
                                start_new_session=True, env=os.environ.copy())

    def run(self, line: str, ok: bool = True) -> str:
        """Run to its end; its output (exit status 0 asserted unless ``ok`` is False)."""
        log = self.logs / f"run{len(list(self.logs.iterdir()))}.log"
        proc = self._popen(line, log)
        try:
            proc.wait(timeout=HANG_S)
        except subprocess.TimeoutExpired:
            self.interrupt(proc)
            raise AssertionError(f"{line}: still running after {HANG_S:g} s\n{log.read_text()}") from None
        out = log.read_text()
        if ok:
            assert proc.returncode == 0, f"{line}: exit {proc.returncode}\n{out}"
        return out

    def start(self, line: str) -> tuple[subprocess.Popen, Path]:
        log = self.logs / f"bg{len(list(self.logs.iterdir()))}.log"
        entry = (self._popen(line, log), log)
        self.background.append(entry)
        return entry

    def wait_output(self, entry, pattern: str, count: int = 1) -> str:
        """Until the process has printed ``pattern`` (a regex) ``count`` times; its output."""
        proc, log = entry
        deadline = time.monotonic() + HANG_S
        while len(re.findall(pattern, text := log.read_text())) < count:
            assert proc.poll() is None, f"exited ({proc.returncode}) before printing {pattern!r}:\n{text}"
            assert time.monotonic() < deadline, f"no {pattern!r} after {HANG_S:g} s:\n{text}"
            time.sleep(0.1)
        return text

    def interrupt(self, proc_or_entry, expect_ok: bool = True, status: int = 0) -> str:
        """Ctrl-C: SIGINT to the process group, as a terminal sends; its exit status (``status``) asserted."""
        proc, log = proc_or_entry if isinstance(proc_or_entry, tuple) else (proc_or_entry, None)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        out = log.read_text() if log else ""
        if expect_ok:
            assert proc.returncode == status, f"exit {proc.returncode} after Ctrl-C:\n{out}"
        return out

    def close(self) -> None:
        for proc, _ in self.background:
            self.interrupt(proc, expect_ok=False)


def wait_served_last_state(domain: int, bag: Path) -> None:
    """Until the policy server has taken the bag's last joint state (it may lag behind the replay)."""
    from oil_msgs.msg import PolicyDiagnostics
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosutil import ros_node, spin_until

    with AnyReader([bag]) as reader:
        stamp = [reader.deserialize(raw, c.msgtype).header.stamp for c, _, raw in reader.messages()
                 if c.topic == "/joint_states"][-1]
    last = (stamp.sec, stamp.nanosec)
    seen = set()
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    with ros_node("probe", domain) as (node, executor):
        node.create_subscription(PolicyDiagnostics, "/policy_server/diagnostics",
                                 lambda d: seen.add((d.observation_stamp.sec, d.observation_stamp.nanosec)), qos)
        assert spin_until(executor, lambda: last in seen, HANG_S), f"the server never took the state of {last}"


def first_yaml_document(text: str):
    """The first message `ros2 topic echo` printed (YAML ended by '---')."""
    body = text.split("\n---\n")[0]
    return yaml.safe_load("\n".join(line for line in body.splitlines() if not line.startswith("WARNING")))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A user's folder: the repo's src/ (specs), a copy of its bags, and the rest made by the commands."""
    work = tmp_path_factory.mktemp("readme")
    (work / "src").symlink_to(REPO / "src")
    shutil.copytree(REPO / "bags", work / "bags")
    return work


@pytest.fixture
def shell(workdir, tmp_path, ros_domain):
    sh = Shell(workdir, tmp_path / "logs")
    yield sh
    sh.close()


def test_the_ros2_command_hands_over_to_a_real_one(tmp_path):
    """On a machine with a real `ros2` on the PATH the shim is never the one that runs."""
    real = tmp_path / "ros2"
    real.write_text("#!/bin/sh\necho \"real ros2: $*\"\n")
    real.chmod(0o755)
    shim = shutil.which("ros2")
    assert shim and "ros2_shim" in Path(shim).read_text(), shim
    env = dict(os.environ, PATH=f"{Path(shim).parent}{os.pathsep}{tmp_path}{os.pathsep}{os.environ['PATH']}")
    out = subprocess.run([shim, "topic", "list"], env=env, capture_output=True, text=True, timeout=60)
    assert out.stdout == "real ros2: topic list\n", out


def test_walkthrough(shell, workdir, ros_domain):
    """The walkthrough, top to bottom: the simulator as the robot, record, ingest, train, rank, serve, shadow."""
    sim = shell.start(page_line("walkthrough", "ros2 run oil_nodes sim_bridge --ros-args -p task:=reacher -p mode:=realtime"))
    demonstrator = shell.start(page_line("walkthrough", "ros2 run oil_nodes demonstrator --ros-args -p task:=reacher -p level:=expert &"))
    shell.wait_output(demonstrator, r"demonstrator at level expert")
    assert "success=True" in shell.run(page_line("walkthrough", "ros2 service call /sim_bridge/reset"))
    shell.wait_output(sim, r"episode \d+ .* after 50 steps")
    # No daemon holds the graph: a fresh command discovers it, and on a loaded
    # machine the demonstrator's writer may come in later than one listing.
    for _ in range(10):
        listed = shell.run(page_line("walkthrough", "ros2 topic list"))
        if "/reacher/commands [std_msgs/msg/Float64MultiArray]" in listed:
            break
    for topic in ("/joint_states [sensor_msgs/msg/JointState]", "/target [geometry_msgs/msg/PointStamped]",
                  "/reacher/commands [std_msgs/msg/Float64MultiArray]", "/episode [oil_msgs/msg/EpisodeEvent]"):
        assert topic in listed, listed

    # 1. The spec.
    subprocess.run(["bash", "-c", "cp src/oil_nodes/config/reacher.yaml my_robot.yaml"], cwd=workdir, check=True)
    assert "observation" in shell.run(page_line("walkthrough", "ros2 run oil_nodes spec_check my_robot.yaml"))

    # 2. Two recordings of a few episodes each, stopped with Ctrl-C.
    def record(line: str) -> None:
        recorder = shell.start(line)
        shell.wait_output(recorder, r"recording \d+ topic")
        ended = len(re.findall(r"episode \d+ .* after", sim[1].read_text()))
        shell.wait_output(sim, r"episode \d+ .* after", count=ended + 6)
        shell.interrupt(recorder)

    record(page_line("walkthrough", "ros2 bag record /joint_states /target /reacher/commands /reward /episode -o logs/expert_1"))
    assert "Set parameter successful" in shell.run(page_line("walkthrough", "ros2 param set /demonstrator level noisy"))
    record(page_line("walkthrough", "ros2 run oil_nodes record --ros-args -p spec:=my_robot.yaml -p output:=logs/session1"))
    assert (workdir / "logs" / "expert_1" / "metadata.yaml").is_file()
    assert (workdir / "logs" / "session1" / "metadata.yaml").is_file()

    # 3. Ingest: the expert recording's episodes labelled expert, the other's not.
    out = shell.run(page_line("walkthrough", "ros2 run oil_nodes ingest logs/ --expert logs/expert_*"))
    assert "wrote data/robot.oilds" in out
    labels = Dataset.load(workdir / "data" / "robot.oilds").labels()
    assert labels.count("expert") >= 1 and len(labels) > labels.count("expert"), labels

    # 4. Train the three.
    for algorithm in ("coil", "dwbc", "bc"):
        shell.run(page_line("walkthrough", f"ros2 run oil_nodes trainer --ros-args -p dataset:=data/robot.oilds -p algorithm:={algorithm}"))
        assert Checkpoint.load(workdir / "policies" / f"{algorithm}.safetensors").algorithm == algorithm

    # 5. Rank: a table with every candidate.
    out = shell.run(page_line("walkthrough", "ros2 run oil_nodes rank --ros-args -p dataset:=data/robot.oilds -p judge:=policies/dwbc.safetensors -p candidates:=\"['"))
    for name in ("bc", "coil", "dwbc"):
        assert f"| {name} |" in out, out

    # 6. Serve, with the demonstrator stopped.
    shell.interrupt(demonstrator)
    server = shell.start(page_line("walkthrough", "ros2 run oil_nodes policy_server --ros-args -p checkpoint:=policies/coil.safetensors -p spec:=my_robot.yaml"))
    shell.wait_output(server, r"active: commanding")
    command = first_yaml_document(shell.run(page_line("walkthrough", "ros2 topic echo /reacher/commands --once")))
    assert len(command["data"]) == 2 and all(-1.0 <= v <= 1.0 for v in command["data"]), command
    diagnostics = first_yaml_document(shell.run(page_line("walkthrough", "ros2 topic echo /policy_server/diagnostics --once")))
    assert diagnostics["policy_id"] == Checkpoint.load(workdir / "policies" / "coil.safetensors").policy_id
    hz = shell.start(page_line("walkthrough", "ros2 topic hz /reacher/commands"))
    rates = [float(r) for r in re.findall(r"average rate: ([0-9.]+)", shell.wait_output(hz, r"average rate"))]
    shell.interrupt(hz, status=signal.SIGINT)  # ros2cli's status for a verb ended by Ctrl-C
    assert rates and rates[0] > 0
    out = shell.run(page_line("walkthrough", "ros2 service call /policy_server/load oil_msgs/srv/LoadPolicy"))
    assert "response:" in out and "success=True" in out, out
    assert shell.run(page_line("walkthrough", "ros2 lifecycle get /policy_server")) == "active [3]\n"
    assert "Transitioning successful" in shell.run(page_line("walkthrough", "ros2 lifecycle set /policy_server deactivate"))
    shell.interrupt(server)
    shell.interrupt(sim)

    # 7. Shadow mode against the recorded session.
    shadow = shell.start(page_line("walkthrough", "ros2 run oil_nodes policy_server --ros-args -p checkpoint:=policies/coil.safetensors -p shadow:=true"))
    shell.wait_output(shadow, r"active: commanding")
    shell.run(page_line("walkthrough", "ros2 bag play logs/session1 --clock"))
    wait_served_last_state(ros_domain, workdir / "logs" / "session1")  # "Ctrl-C after the replay"
    table = shell.interrupt(shadow)
    compared = re.search(r"(\d+) recorded commands compared", table)
    assert compared and int(compared.group(1)) > 0, table


def test_camera_lines(shell, workdir):
    out = shell.run(page_line("cameras", "ros2 run oil_nodes spec_check src/oil_nodes/config/reacher_camera.yaml"))
    assert "top: 84x84x3 uint8 rgb from /camera/top/image_raw/compressed" in out, out
    out = shell.run(page_line("cameras", "ros2 run oil_nodes ingest bags/reacher_camera_mixed_mcap"))
    ds = Dataset.load(workdir / "data" / "camera.oilds")
    assert ds.frames("top").shape == (len(ds), 84, 84, 3) and "top" in out
    shell.run(page_line("cameras", "ros2 run oil_nodes trainer --ros-args -p dataset:=data/camera.oilds"))
    policy = Checkpoint.load(workdir / "policies" / "camera_bc.safetensors")
    frame = np.asarray(ds.frames("top")[0])
    action = policy.act(np.asarray(ds.observations[0]), {"top": frame})
    assert action.shape == (2,) and np.all(np.isfinite(action))


def test_interoperability_lines(shell, workdir):
    """Out to LeRobot and Minari and back in, through the libraries' own writers and readers."""
    shell.run(page_line("interop", "ros2 run oil_nodes ingest bags/reacher_mixed_db3 --task reacher -o data/reacher.oilds"))
    source = Dataset.load(workdir / "data" / "reacher.oilds")
    shell.run(page_line("interop", "ros2 run oil_nodes export data/reacher.oilds --format lerobot"))
    shell.run(page_line("interop", "ros2 run oil_nodes export data/reacher.oilds --format minari"))
    info = json.loads((workdir / "out" / "reacher_lerobot" / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"], info["fps"]) == (source.num_episodes, len(source), 50)
    shell.run(page_line("interop", "ros2 run oil_nodes import out/reacher_lerobot --format lerobot"))
    shell.run(page_line("interop", "ros2 run oil_nodes import out/minari --format minari"))
    for name in ("back", "back_minari"):
        back = Dataset.load(workdir / "data" / f"{name}.oilds")
        assert [e.length for e in back.episodes] == [e.length for e in source.episodes], name
        np.testing.assert_allclose(back.actions, source.actions, rtol=1e-6, atol=1e-6, err_msg=name)
    assert [i for i, label in enumerate(Dataset.load(workdir / "data" / "back_minari.oilds").labels())
            if label == "expert"] == [0, 3, 5]


def test_simulator_demonstrator_and_recorder_lines(shell, workdir):
    assert "observation" in shell.run(page_line("executables", "ros2 run oil_nodes spec_check src/oil_nodes/config/example_arm.yaml"))
    sim = shell.start(page_line("executables", "ros2 run oil_nodes sim_bridge --ros-args -p task:=reacher -p mode:=lockstep"))
    shell.wait_output(sim, r"task reacher .* in lockstep mode")
    demonstrator = shell.start(page_line("executables", "ros2 run oil_nodes demonstrator --ros-args -p task:=reacher -p level:=expert"))
    shell.wait_output(demonstrator, r"demonstrator at level expert")
    assert "Set parameter successful" in shell.run(page_line("executables", "ros2 param set /demonstrator level delayed"))
    recorder = shell.start(page_line("executables", "ros2 run oil_nodes record --ros-args -p task:=reacher -p output:=bags/run1"))
    shell.wait_output(recorder, r"recording \d+ topic")
    # Lock-step: the demonstrator answers each state, so the episodes go into the bag. Two of
    # them: a writer that has not yet discovered the new recorder (a loaded machine) misses
    # the start of the first, as a recorder started just before a robot moves would.
    for episode in (0, 1):
        assert "success=True" in shell.run("ros2 service call /sim_bridge/reset oil_msgs/srv/ResetSim \"{seed: 3}\"")
        shell.wait_output(sim, rf"episode {episode} .* after 50 steps")
    assert "wrote bags/run1" in shell.interrupt(recorder)
    shell.interrupt(demonstrator)
    shell.interrupt(sim)
    with AnyReader([workdir / "bags" / "run1"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts["/joint_states"] >= 51 and counts["/reacher/commands"] >= 50, counts


def test_collect_ingest_and_replay_lines(shell, workdir, ros_domain):
    shell.run(page_line("executables", "ros2 run oil_nodes collect --task reacher --corpus mixed"))
    bag = workdir / "bags" / "reacher_mixed_mcap"
    out = shell.run(page_line("executables", "ros2 run oil_nodes ingest bags/reacher_mixed_mcap --task reacher"))
    offline = Dataset.load(workdir / "data" / "reacher_mixed.oilds")
    assert f"{offline.num_episodes} episode(s), {len(offline)} transition(s)" in out

    # A user's logs: loose .mcap files, an old sqlite3 bag folder, an operator's sessions.
    logs = workdir / "logs"
    logs.mkdir(exist_ok=True)
    if not (workdir / "my_robot.yaml").exists():
        shutil.copy(CONFIG / "reacher.yaml", workdir / "my_robot.yaml")
    shutil.copy(bag / "reacher_mixed_mcap.mcap", logs / "run_a.mcap")
    shutil.copy(workdir / "bags" / "reacher_history_mcap" / "reacher_history_mcap.mcap", logs / "alice_1.mcap")
    shutil.copytree(workdir / "bags" / "reacher_history_db3", logs / "old_run", dirs_exist_ok=True)
    out = shell.run(page_line("executables", "ros2 run oil_nodes ingest 'logs/*.mcap' logs/old_run/"))
    assert "from 3 bag(s)" in out, out
    out = shell.run(page_line("executables", "ros2 run oil_nodes ingest logs/ --expert logs/alice_*.mcap"))
    alice_episodes = len(json.loads((workdir / "bags" / "reacher_history.json").read_text())["episodes"])
    assert Dataset.load(workdir / "data" / "robot.oilds").labels().count("expert") >= alice_episodes, out

    # Live ingest of `ros2 bag play --clock`: the offline dataset again, to the bit.
    live = shell.start(page_line("executables", "ros2 run oil_nodes ingest --live --task reacher --episodes 30"))
    wait_subscribed(ros_domain, ["/joint_states", "/target", "/reacher/commands", "/reward", "/episode"])
    shell.run(page_line("executables", "ros2 bag play bags/reacher_mixed_mcap --clock"))
    live[0].wait(timeout=HANG_S)
    assert live[0].returncode == 0 and "wrote data/live.oilds" in live[1].read_text(), live[1].read_text()
    on = Dataset.load(workdir / "data" / "live.oilds")
    for field in ("observations", "actions", "rewards", "terminals", "timeouts", "timestamps"):
        np.testing.assert_array_equal(getattr(on, field), getattr(offline, field), err_msg=field)

    # Every message of the bag collect wrote (6150, or a few more where a loaded machine made the
    # lock-step bridge resend a state that its command had not yet answered).
    with AnyReader([bag]) as reader:
        messages = sum(c.msgcount for c in reader.connections)
    assert messages >= 6150
    assert f"replayed {messages} message(s)" in shell.run(page_line("executables", "ros2 run oil_nodes replay --ros-args -p bag:=bags/reacher_mixed_mcap -p clock:=true -p rate:=5.0"))


def wait_subscribed(domain: int, topics: list[str]) -> None:
    """Until each topic has a subscriber in the graph (live ingest is listening)."""
    from rosutil import ros_node, spin_until

    with ros_node("probe", domain) as (node, executor):
        assert spin_until(executor, lambda: all(node.count_subscribers(t) for t in topics), HANG_S), topics


def test_trainer_lines(shell, workdir):
    if not (workdir / "data" / "reacher_mixed.oilds").exists():
        ingest([workdir / "bags" / "reacher_mixed_mcap"], CONFIG / "reacher.yaml", workdir / "data" / "reacher_mixed.oilds")
    policies = workdir / "policies"
    shell.run(page_line("executables", "ros2 run oil_nodes trainer --ros-args -p dataset:=data/reacher_mixed.oilds -p algorithm:=dwbc"))
    first = Checkpoint.load(policies / "reacher_dwbc.safetensors")
    shell.run(page_line("executables", "ros2 run oil_nodes trainer --ros-args --params-file"))
    again = Checkpoint.load(policies / "reacher_dwbc.safetensors")
    assert again.algorithm == "dwbc" and again.policy_id != first.policy_id
    shell.run(page_line("executables", "ros2 run oil_nodes trainer --ros-args -p dataset:=data/reacher_mixed.oilds -p algorithm:=bc"))
    assert sorted(p.name for p in policies.glob("bc.seed*.safetensors")) == [f"bc.seed{k}.safetensors" for k in range(5)]
    shell.run(page_line("executables", "ros2 run oil_nodes trainer --ros-args -p dataset:=data/reacher_mixed.oilds -p holdout_episodes"))
    judge = Checkpoint.load(policies / "judge.safetensors")
    assert judge.algorithm == "dwbc" and judge.holdout_episodes == [1]
    server = shell.start(page_line("executables", "ros2 run oil_nodes trainer --ros-args -p serve:=true"))
    shell.wait_output(server, r"serving")
    out = shell.run(page_line("executables", "ros2 action send_goal /trainer/train"))
    assert "Feedback:" in out and "Goal finished with status: SUCCEEDED" in out, out
    assert Checkpoint.load(policies / "goal.safetensors").algorithm == "bc"
    shell.interrupt(server)


def test_policy_server_lines(shell, workdir, ros_domain):
    if not (workdir / "policies" / "reacher_dwbc.safetensors").exists():
        pytest.fail("needs test_trainer_lines' checkpoint")
    for start in ("ros2 run oil_nodes policy_server --ros-args -p checkpoint:=policies/reacher_dwbc.safetensors",
                  "ros2 run oil_nodes policy_server --ros-args -p checkpoint:=policies/reacher_dwbc.safetensors -p use_sim_time:=true"):
        server = shell.start(page_line("executables", start))
        shell.wait_output(server, r"active: commanding")
        assert "inactive (shutting down)" in shell.interrupt(server)
    shadow = shell.start(page_line("executables", "ros2 run oil_nodes policy_server --ros-args -p checkpoint:=policies/reacher_dwbc.safetensors -p shadow:=true"))
    shell.wait_output(shadow, r"active: commanding")
    # Only the topics the server reads: wait_for_subscribers waits until each has a subscriber.
    shell.run(page_line("executables", "ros2 run oil_nodes replay --ros-args -p bag:=bags/reacher_mixed_mcap -p clock:=true -p wait_for_subscribers:=true"))
    wait_served_last_state(ros_domain, workdir / "bags" / "reacher_mixed_mcap")
    table = shell.interrupt(shadow)
    assert re.search(r"[1-9]\d* recorded commands compared", table), table


def test_rank_lines(shell, workdir):
    for name in ("bc", "coil", "dwbc"):
        if not (workdir / "policies" / f"{name}.safetensors").exists():
            pytest.fail("needs the walkthrough's checkpoints")
    offline_line, evaluate_line = [c for c in page_commands(page_path("executables"))
                                   if c.startswith("ros2 run oil_nodes rank") and "\\\n" in c]
    out = shell.run(offline_line)
    assert "| coil |" in out and "Spearman" not in out, out
    sim = shell.start(page_line("executables", "ros2 run oil_nodes sim_bridge --ros-args -p task:=reacher &"))
    server = shell.start(page_line("executables", "ros2 run oil_nodes policy_server --ros-args -p checkpoint:=policies/dwbc.safetensors -p use_sim_time:=true &"))
    shell.wait_output(sim, r"in lockstep mode")
    shell.wait_output(server, r"active: commanding")
    assert "evaluate_episodes:=10" in evaluate_line
    out = shell.run(evaluate_line)
    assert "Spearman" in out, out
    assert len(re.findall(r"episode \d+ .* after", sim[1].read_text())) >= 30  # 10 per candidate
    shell.interrupt(server)
    shell.interrupt(sim)


def test_normal_install_line(tmp_path, ros_domain):
    """The ROS 2 install section's check, from its workspace layout (src/oil is the repo)."""
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "oil").symlink_to(REPO)
    shell = Shell(tmp_path, tmp_path / "logs")
    assert "observation" in shell.run(page_line("ros2-without-ros", "ros2 run oil_nodes spec_check src/oil/src/oil_nodes/config/example_arm.yaml"))


def test_your_robot_worked_example(shell):
    """docs/your-robot.md: the Panda in sim_bridge, its expert, its joint states and /tf as the MJCF names them."""
    shell.start(page_line("your-robot", "ros2 run oil_nodes sim_bridge --ros-args -p task:=panda_push"))
    shell.start(page_line("your-robot", "ros2 run oil_nodes demonstrator --ros-args -p task:=panda_push"))
    state = first_yaml_document(shell.run(page_line("your-robot", "ros2 topic echo /joint_states --once")))
    assert state["name"] == [f"robot:panda0_joint{i}" for i in range(1, 8)] + [
        "robot:panda0_finger_joint1", "robot:panda0_finger_joint2"], state["name"]
    tf = first_yaml_document(shell.run(page_line("your-robot", "ros2 topic echo /tf --once")))
    frames = {t["child_frame_id"] for t in tf["transforms"]}
    assert {"panda0_link0", "panda0_link7"} <= frames, frames


def test_every_page_command_ran():
    """Last: each command line of the README and the docs pages was run by a test above."""
    missing = [f"{path.relative_to(REPO)}: {c}" for path in pages() for c in page_commands(path) if c not in RAN]
    assert not missing, "command lines no test ran:\n" + "\n".join(missing)
