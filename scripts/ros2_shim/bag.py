"""ros2 bag info | play | record, on oil_nodes' reader (rosbags) and its replay and record executables."""

from __future__ import annotations

import os
import time
from pathlib import Path

from ros2_shim.common import absolute_name, add_verbs, graph_node, wait_for
from ros2_shim.run import executable_path, run_executable


def add_commands(commands) -> None:
    verbs = add_verbs(commands, "bag", "Various rosbag related sub-commands")

    p = verbs.add_parser("info", help="Print information about a bag to the screen")
    p.add_argument("bag_path", help="Bag to open")
    p.set_defaults(main=info)

    p = verbs.add_parser("play", help="Play back ROS data from a bag")
    p.add_argument("bag_path", help="Bag to open")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="rate at which to play back messages")
    p.add_argument("-l", "--loop", action="store_true", help="enables loop playback when playing a bag file")
    p.add_argument("--topics", nargs="+", default=[], help="topics to replay (default: all)")
    p.add_argument("--clock", nargs="?", type=float, const=0.0, default=None, metavar="HZ",
                   help="publish /clock with the bag's time, as a message goes out "
                        "(each message's log time; a rate given here is accepted and not used)")
    p.set_defaults(main=play)

    p = verbs.add_parser("record", help="Record ROS data to a bag")
    p.add_argument("topics", nargs="*", help="List of topics to record")
    p.add_argument("-a", "--all", action="store_true", help="Record all (non-hidden) topics discovered at the start")
    p.add_argument("-o", "--output", help="Destination of the bagfile to create "
                                          "(default: rosbag2_year_month_day-hour_minute_second)")
    p.add_argument("-s", "--storage", choices=["mcap", "sqlite3"], default="mcap", help="Storage identifier")
    p.add_argument("--use-sim-time", action="store_true", help="Use simulation time for message timestamps "
                                                               "(subscribing to /clock)")
    p.set_defaults(main=record)


def info(args) -> int:
    """As `ros2 bag info`: files, size, storage, time span, and each topic's type and count."""
    from rosbags.highlevel import AnyReader

    from oil_nodes.bagread import storage_files

    bag = Path(args.bag_path)
    if not bag.exists():
        raise FileNotFoundError(f"bag {bag}: no such file or folder")
    storage, files = storage_files(bag)
    with AnyReader([bag]) as reader:
        connections = sorted(reader.connections, key=lambda c: c.topic)
        start, end, count = reader.start_time, reader.end_time, reader.message_count
    if not count:
        start = end = 0
    size = sum(f.stat().st_size for f in files)
    rows = [("Files", "\n                   ".join(f.name for f in files)),
            ("Bag size", _size(size)), ("Storage id", storage), ("ROS Distro", "jazzy"),
            ("Duration", f"{(end - start) / 1e9:.9f}s"), ("Start", _time(start)), ("End", _time(end)),
            ("Messages", str(count))]
    print()
    for label, value in rows:
        print(f"{label + ':':<19}{value}")
    topics = [f"Topic: {c.topic} | Type: {c.msgtype} | Count: {c.msgcount} | "
              f"Serialization Format: {getattr(c.ext, 'serialization_format', 'cdr')}" for c in connections]
    print("Topic information: " + "\n                   ".join(topics))
    print("Service:           0")
    print("Service information: ")
    return 0


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024


def _time(ns: int) -> str:
    sec, nsec = divmod(ns, 1_000_000_000)
    return f"{time.strftime('%b %e %Y %H:%M:%S', time.localtime(sec))}.{nsec:09d} ({sec}.{nsec:09d})"


def play(args) -> int:
    params = {"bag": args.bag_path, "rate": args.rate, "loop": args.loop, "clock": args.clock is not None}
    if args.topics:
        params["topics"] = args.topics
    return run_executable(executable_path("oil_nodes", "replay"), ros_args(params))


def record(args) -> int:
    """Waits until every named topic is published (its type is needed), then records them."""
    if args.all == bool(args.topics):
        raise ValueError("name the topics to record, or --all")
    from ros2_shim.topic import discover, hidden

    with graph_node("bag") as (node, executor):
        if args.all:  # what the graph has now, not just this node's own /rosout
            discover(node, executor, 1.0)

        def types():
            known = {name: kinds[0] for name, kinds in node.get_topic_names_and_types() if node.count_publishers(name)}
            if args.all:
                return {t: k for t, k in known.items() if not hidden(t)} or None
            wanted = {absolute_name(t) for t in args.topics}
            return {t: known[t] for t in wanted} if wanted <= known.keys() else None

        topics = wait_for(executor, types, None, "waiting for the topics to be published: " + " ".join(args.topics))
    output = args.output or time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")
    if os.path.exists(output):
        raise FileExistsError(f"Output folder '{output}' already exists.")
    params = {"output": output, "storage": args.storage, "extra_topics": [f"{t}:{k}" for t, k in sorted(topics.items())],
              "use_sim_time": args.use_sim_time}
    return run_executable(executable_path("oil_nodes", "record"), ros_args(params))


def ros_args(params: dict) -> list[str]:
    """``--ros-args -p name:=value`` for each, values as YAML (lists of strings quoted)."""
    import yaml

    out = ["--ros-args"]
    for name, value in params.items():
        text = yaml.safe_dump(value, default_flow_style=True, width=1 << 30).strip()
        out += ["-p", f"{name}:={text.removesuffix('...').strip()}"]
    return out
