"""ros2 topic list | echo | hz | info."""

from __future__ import annotations

import math
import time

from ros2_shim.common import absolute_name, add_verbs, graph_node, wait_for
from ros2_shim.msgyaml import to_yaml

DEFAULT_TRUNCATE_LENGTH = 128


def add_commands(commands) -> None:
    verbs = add_verbs(commands, "topic", "Various topic related sub-commands")

    p = verbs.add_parser("list", help="Output a list of available topics")
    p.add_argument("-t", "--show-types", action="store_true", help="Additionally show the topic type")
    p.add_argument("-c", "--count-topics", action="store_true", help="Only display the number of topics discovered")
    p.add_argument("--include-hidden-topics", action="store_true", help="Consider hidden topics as well")
    p.add_argument("--spin-time", type=float, default=1.0,
                   help="Seconds to discover the graph (no daemon here; default: 1.0)")
    p.set_defaults(main=list_topics)

    p = verbs.add_parser("echo", help="Output messages from a topic")
    p.add_argument("topic_name", help="Name of the ROS topic to listen to (e.g. '/chatter')")
    p.add_argument("message_type", nargs="?", help="Type of the ROS message (e.g. 'std_msgs/msg/String')")
    add_qos_arguments(p)
    p.add_argument("--field", help="Echo a selected field of a message; '.' selects sub-fields (e.g. 'pose.position')")
    p.add_argument("--full-length", "-f", action="store_true", help="Output all elements of arrays and strings")
    p.add_argument("--truncate-length", "-l", type=int, default=DEFAULT_TRUNCATE_LENGTH,
                   help=f"The length to truncate arrays, bytes, and strings to (default: {DEFAULT_TRUNCATE_LENGTH})")
    p.add_argument("--no-arr", action="store_true", help="Don't print array fields of messages")
    p.add_argument("--no-str", action="store_true", help="Don't print string fields of messages")
    p.add_argument("--flow-style", action="store_true", help="Print collections in the flow style")
    p.add_argument("--once", action="store_true", help="Print the first message received and then exit.")
    p.add_argument("--timeout", type=float, help="Set a timeout in seconds for waiting")
    p.set_defaults(main=echo)

    p = verbs.add_parser("hz", help="Print the average receiving rate to screen")
    p.add_argument("topic_name", help="Name of the ROS topic to listen to (e.g. '/chatter')")
    p.add_argument("--window", "-w", type=int, default=10000, help="window size, in # of messages, for the stats")
    p.set_defaults(main=hz)

    p = verbs.add_parser("info", help="Print information about a topic")
    p.add_argument("topic_name", help="Name of the ROS topic to get info (e.g. '/chatter')")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="Prints detailed information like the node name, node namespace, topic type, "
                        "GUID and QoS Profile of the publishers and subscribers to this topic")
    p.add_argument("--spin-time", type=float, default=1.0, help="Seconds to discover the graph (default: 1.0)")
    p.set_defaults(main=info)


def add_qos_arguments(parser) -> None:
    parser.add_argument("--qos-profile", choices=["system_default", "sensor_data", "services_default", "parameters",
                                                  "parameter_events", "action_status_default"],
                        default="sensor_data", help="Quality of service preset profile to subscribe with")
    parser.add_argument("--qos-depth", type=int, help="Queue size setting to subscribe with (overrides the profile)")
    parser.add_argument("--qos-history", choices=["system_default", "keep_last", "keep_all"])
    parser.add_argument("--qos-reliability", choices=["system_default", "reliable", "best_effort"],
                        help="Quality of service reliability setting to subscribe with (overrides the publishers')")
    parser.add_argument("--qos-durability", choices=["system_default", "transient_local", "volatile"],
                        help="Quality of service durability setting to subscribe with (overrides the publishers')")


def choose_qos(node, topic: str, args):
    """As ros2cli: the profile, made reliable or transient local where every publisher offers it."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSPresetProfiles, ReliabilityPolicy

    qos = QoSPresetProfiles.get_from_short_key(args.qos_profile)
    publishers = node.get_publishers_info_by_topic(topic)
    if publishers:
        offered = [p.qos_profile for p in publishers]
        if all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered):
            qos.reliability = ReliabilityPolicy.RELIABLE
        else:
            qos.reliability = ReliabilityPolicy.BEST_EFFORT
        if all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered):
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
        else:
            qos.durability = DurabilityPolicy.VOLATILE
    if args.qos_reliability:
        qos.reliability = ReliabilityPolicy.get_from_short_key(args.qos_reliability)
    if args.qos_durability:
        qos.durability = DurabilityPolicy.get_from_short_key(args.qos_durability)
    if args.qos_history:
        qos.history = HistoryPolicy.get_from_short_key(args.qos_history)
    if args.qos_depth is not None:
        qos.depth = args.qos_depth
    return qos


def topic_types(node, topic: str) -> list[str] | None:
    return next((types for name, types in node.get_topic_names_and_types() if name == topic), None)


def topic_class(node, executor, topic: str, timeout_s: float | None = None):
    """The message class of a topic that has a publisher: waits for it to be discovered."""
    from oil_nodes.nodes.rosmsg import message_class

    def published_type():
        types = topic_types(node, topic)
        return types[0] if types and node.count_publishers(topic) else None

    found = wait_for(executor, published_type, timeout_s,
                     f"WARNING: topic [{topic}] does not appear to be published yet; waiting for it")
    if found is None:
        raise TimeoutError(f"topic [{topic}]: no publisher within {timeout_s:g} s")
    return message_class(found)


def discover(node, executor, spin_time: float) -> None:
    """Spin for ``spin_time``, and on while the topic set still changes (discovery comes in bursts)."""
    start = last_change = time.monotonic()
    seen = None
    while True:
        now_seen = node.get_topic_names_and_types()
        if now_seen != seen:
            seen, last_change = now_seen, time.monotonic()
        if time.monotonic() - start >= spin_time and time.monotonic() - last_change >= 0.5:
            return
        executor.spin_once(timeout_sec=0.05)


def hidden(name: str) -> bool:
    return any(part.startswith("_") for part in name.split("/"))


def list_topics(args) -> int:
    with graph_node("topic") as (node, executor):
        discover(node, executor, args.spin_time)
        topics = [(n, t) for n, t in node.get_topic_names_and_types() if args.include_hidden_topics or not hidden(n)]
    if args.count_topics:
        print(len(topics))
    else:
        for name, types in topics:
            print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


def echo(args) -> int:
    from rclpy.task import Future

    from oil_nodes.nodes.rosmsg import message_class

    topic = absolute_name(args.topic_name)
    field = [f for f in (args.field or "").split(".") if f]
    if args.field is not None and not field:
        raise ValueError(f"Invalid field value '{args.field}'")
    truncate = None if args.full_length else args.truncate_length
    with graph_node("echo") as (node, executor):
        if args.message_type:
            try:
                msg_class = message_class(args.message_type)
            except (LookupError, ValueError):
                raise ValueError("The passed message type is invalid") from None
            discover(node, executor, 0.5)  # the publishers' QoS, if there are any yet
        else:
            msg_class = topic_class(node, executor, topic, args.timeout)
        done = Future()

        def on_message(msg):
            for name in field:
                if not hasattr(msg, name):
                    raise ValueError(f"Invalid field '{'.'.join(field)}': {type(msg).__name__} has no field '{name}'")
                msg = getattr(msg, name)
            if hasattr(msg, "get_fields_and_field_types"):
                text = to_yaml(msg, truncate, args.no_arr, args.no_str, args.flow_style)
            else:
                text = f"{msg}\n"
            print(text, end="---\n", flush=True)
            if args.once:
                done.set_result(True)

        node.create_subscription(msg_class, topic, on_message, choose_qos(node, topic, args))
        deadline = None if args.timeout is None else time.monotonic() + args.timeout
        while not done.done() and (deadline is None or time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.1)
    return 0


def hz(args) -> int:
    """Every second: the rate over the last ``window`` arrivals (node clock), as ros2cli prints it."""
    from rclpy.qos import qos_profile_sensor_data

    topic = absolute_name(args.topic_name)
    arrivals: list[int] = []
    with graph_node("hz") as (node, executor):
        msg_class = topic_class(node, executor, topic)
        node.create_subscription(msg_class, topic, lambda _: arrivals.append(node.get_clock().now().nanoseconds),
                                 qos_profile_sensor_data, raw=True)
        printed = 0
        next_print = time.monotonic() + 1.0
        while True:
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() < next_print:
                continue
            next_print += 1.0
            del arrivals[:-(args.window + 1)]
            if len(arrivals) < 2 or arrivals[-1] == printed:  # nothing new: nothing printed, as ros2cli
                continue
            printed = arrivals[-1]
            gaps = [(b - a) / 1e9 for a, b in zip(arrivals, arrivals[1:])]
            mean = sum(gaps) / len(gaps)
            std_dev = math.sqrt(sum((g - mean) ** 2 for g in gaps) / len(gaps))
            rate = 1.0 / mean if mean > 0 else 0.0
            print(f"average rate: {rate:.3f}\n\tmin: {min(gaps):.3f}s max: {max(gaps):.3f}s std dev: {std_dev:.5f}s "
                  f"window: {len(gaps)}", flush=True)


def info(args) -> int:
    topic = absolute_name(args.topic_name)
    with graph_node("topic") as (node, executor):
        discover(node, executor, args.spin_time)
        types = topic_types(node, topic)
        if types is None:
            raise LookupError(f"Unknown topic '{topic}'")
        end = "\n\n" if args.verbose else "\n"
        print(f"Type: {types[0] if len(types) == 1 else types}", end=end)
        print(f"Publisher count: {node.count_publishers(topic)}", end=end)
        for endpoint in node.get_publishers_info_by_topic(topic) if args.verbose else []:
            print(endpoint, end=end)
        print(f"Subscription count: {node.count_subscribers(topic)}", end=end)
        for endpoint in node.get_subscriptions_info_by_topic(topic) if args.verbose else []:
            print(endpoint, end=end)
    return 0
