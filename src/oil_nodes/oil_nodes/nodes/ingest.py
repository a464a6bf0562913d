"""ingest: rosbag2 bags (.mcap, .db3), or live topics, through a task spec into an oil dataset.

    ros2 run oil_nodes ingest bags/reacher_mixed_mcap --task reacher -o data/reacher_mixed.oilds
    ros2 run oil_nodes ingest 'logs/*.mcap' --spec my_robot.yaml -o data/run.oilds
    ros2 run oil_nodes ingest --live --task reacher -o data/live.oilds [--episodes 10] \
        [--ros-args -p use_sim_time:=true]

Offline: bags may be folders (split bags included), single .mcap or .db3
files, or globs. Live: subscribes to the spec's topics (a robot, or a bag
being replayed) until Ctrl-C, SIGTERM or ``--episodes`` episodes have ended,
then writes the dataset. Live ingest records what it hears into a bag (kept
with ``--keep-bag``) and ingests that bag with the offline code, so both give
the same transitions for the same messages. Prints a progress line per bag
and the report (episodes, transitions, labels, returns, what was dropped or
repaired, topic rates). Exit 1 with a message naming the bag, topic or field
on bad input; the dataset is then not written at all. A recording that did
not finish (a killed recorder: an mcap without its footer, a rosbag2 folder
without metadata.yaml) is refused unless ``--recover``, which reads every
intact record and reports what was lost.
"""

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from oil_nodes.compute import CLUSTER_HELP, ComputeError, connect
from oil_nodes.dataset import DatasetError
from oil_nodes.ingest import IngestError, format_report, ingest
from oil_nodes.nodes.record import Recorder
from oil_nodes.nodes.runner import run_node
from oil_nodes.sim.tasks import config_path
from oil_nodes.spec import EPISODE_EVENT, MessageError, SpecError, TaskSpec


class LiveIngest(Recorder):
    """Records the spec's topics into a bag; the dataset is made from it at the end."""

    def __init__(self, spec_path: str, bag: Path, episodes: int, allow_outside_types: bool = False):
        super().__init__("ingest", {"spec": spec_path, "output": str(bag), "storage": "mcap",
                                    "allow_outside_types": allow_outside_types})
        self.episodes_wanted, self.episodes_ended = episodes, 0
        self.finished = False
        self.event_topic = TaskSpec.load(spec_path, allow_outside_types=allow_outside_types).episodes.topic

    def on_message(self, topic, stamped, cdr, info) -> None:
        super().on_message(topic, stamped, cdr, info)
        if topic is not None and topic == self.event_topic and self.episodes_wanted:
            if self.bag.typestore.deserialize_cdr(cdr, EPISODE_EVENT).event == 1:
                self.episodes_ended += 1
                self.get_logger().info(f"episode {self.episodes_ended} ended")
                self.finished = self.episodes_ended >= self.episodes_wanted


def live(spec_path: Path, output: Path, episodes: int, keep_bag: Path | None, ros_args,
         allow_outside_types: bool = False) -> int:
    work = Path(tempfile.mkdtemp(prefix="oil_live_ingest_"))
    bag = keep_bag or work / "live"
    status = run_node(lambda: LiveIngest(str(spec_path), bag, episodes, allow_outside_types), ros_args)
    if status != 0:
        return status
    try:
        report = ingest([bag], spec_path, output, progress=lambda line: print(line, flush=True),
                        allow_outside_types=allow_outside_types)
    except (IngestError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        if keep_bag is None:
            shutil.rmtree(work, ignore_errors=True)
    print(format_report(report))
    print(f"wrote {output}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="ingest", description=__doc__.split("\n\n")[0])
    parser.add_argument("bags", nargs="*", help="bag folders, .mcap/.db3 files or globs")
    parser.add_argument("--live", action="store_true", help="ingest the spec's live topics instead of bags")
    parser.add_argument("--episodes", type=int, default=0, help="live: stop after this many episodes end")
    parser.add_argument("--keep-bag", type=Path, help="live: keep the recording as this bag")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--spec", type=Path, help="task spec YAML")
    which.add_argument("--task", help="a bundled task's spec (reacher, inverted_double_pendulum)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="dataset directory to write (*.oilds)")
    parser.add_argument("--expert", nargs="+", default=[], metavar="BAG",
                        help="bags whose episodes are all expert demonstrations (labelled expert)")
    parser.add_argument("--recover", action="store_true",
                        help="read recordings that did not finish (a killed recorder): every intact record")
    parser.add_argument("--allow-outside-types", action="store_true",
                        help="read .msg files under the spec's 'types' from outside its folder too")
    parser.add_argument("--cluster", help="bags: one task per bag there, merged here; " + CLUSTER_HELP)
    argv = list(sys.argv[1:] if argv is None else argv)
    cut = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    args, ros_args = parser.parse_args(argv[:cut]), ["ingest"] + argv[cut:]
    if bool(args.bags or args.expert) == args.live:
        parser.error("give bags, or --live (not both)")
    try:
        spec = args.spec or config_path(args.task)
        if args.live:
            TaskSpec.load(spec, allow_outside_types=args.allow_outside_types)  # a bad spec fails before any ROS set-up
            return live(spec, args.output, args.episodes, args.keep_bag, ros_args, args.allow_outside_types)
        with connect(args.cluster) as backend:
            report = ingest(args.bags, spec, args.output, progress=lambda line: print(line, flush=True),
                            expert=args.expert, recover=args.recover, allow_outside_types=args.allow_outside_types,
                            backend=backend if backend.name == "ray" else None)
    except (IngestError, SpecError, MessageError, DatasetError, FileNotFoundError, ComputeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(format_report(report))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
