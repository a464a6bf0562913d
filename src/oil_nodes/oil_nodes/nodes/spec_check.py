"""spec_check: validate task specs and print the vectors they define.

    ros2 run oil_nodes spec_check config/example_arm.yaml [more.yaml ...] [--json] [--bag BAG]

Exits 1 with a message naming the file and key when a spec is invalid. With
``--bag``, the spec is checked against that bag: custom message types it
names are taken from the bag's definitions (as ingest takes them), and every
topic it reads must be in the bag with the spec's type; a recording that did
not finish is checked from the records it holds, with a note that
``ingest --recover`` reads it. The .msg files under the spec's ``types`` must
be inside its folder unless ``--allow-outside-types``. Needs no ROS graph:
it is a plain command-line tool.
"""

import argparse
import json
import sys
from pathlib import Path

from oil_nodes.spec import EPISODE_EVENT, SpecError, TaskSpec


def bag_problems(spec: TaskSpec, bag: Path) -> list[str]:
    """What of the spec the bag does not have: topics missing or of another type."""
    from rosbags.highlevel import AnyReader

    from oil_nodes import bagread, msgtypes

    try:  # as ingest reads it (an unfinished recording too: its records tell its topics)
        have = {c.topic: c.msgtype for c in bagread.open_bag(bag, msgtypes.store_with({})).connections}
    except bagread.UnsupportedBag:
        with AnyReader([bag]) as reader:
            have = {c.topic: c.msgtype for c in reader.connections}
    wanted = [(s.topic, s.type, f"observation[{i}]") for i, s in enumerate(spec.observation)]
    wanted += [(c.topic, c.type, f"camera {c.name}") for c in spec.cameras]
    wanted.append((spec.action.topic, spec.action.type, "action"))
    if spec.reward:
        wanted.append((spec.reward.topic, spec.reward.type, "reward"))
    if spec.episodes.source == "episode_events":
        wanted.append((spec.episodes.topic, EPISODE_EVENT, "episodes"))
    out = []
    for topic, msgtype, key in wanted:
        if topic not in have:
            out.append(f"{key}: topic {topic} is not in the bag (it has: {', '.join(sorted(have)) or 'none'})")
        elif have[topic] != msgtype:
            out.append(f"{key}: topic {topic} has type {have[topic]} in the bag, the spec says {msgtype}")
    return out


def describe(spec: TaskSpec) -> str:
    lines = [f"task {spec.task}: {spec.rate_hz:g} Hz, observation {spec.obs_dim}, action {spec.action_dim}"]
    lines.append("  observation:")
    offset = 0
    for src in spec.observation:
        age = "never stale" if src.max_age_s is None else f"stale after {src.max_age_s:g} s"
        lines.append(f"    [{offset}:{offset + src.dim}] {src.topic} ({src.type}, {age})")
        for i, name in enumerate(src.names()):
            lines.append(f"      {offset + i:3d} {name}")
        offset += src.dim
    if spec.cameras:
        lines.append("  cameras:")
        lines += [f"    {cam.describe()}" for cam in spec.cameras]
    a = spec.action
    lines.append(f"  action: {a.topic} ({a.type})")
    for i, (name, lo, hi) in enumerate(zip(a.names(), a.low, a.high)):
        lines.append(f"      {i:3d} {name}  [{lo:g}, {hi:g}]")
    reward = f"{spec.reward.topic} {spec.reward.field}" if spec.reward else "none (rewards are 0)"
    lines.append(f"  reward: {reward}")
    ep = spec.episodes
    lines.append(f"  episodes: from {ep.source}" + (f" on {ep.topic}" if ep.topic else "") +
                 (f", gap {ep.gap_s:g} s" if ep.gap_s else ""))
    lines.append(f"  labels: default {spec.default_label}; stale samples: {spec.on_stale}; "
                 f"non-finite values: {spec.on_nonfinite}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="spec_check", description=__doc__.split("\n\n")[0])
    parser.add_argument("specs", nargs="+", help="task spec YAML files")
    parser.add_argument("--json", action="store_true", help="print one JSON line per spec")
    parser.add_argument("--bag", type=Path, help="check the spec against this bag (its types and topics)")
    parser.add_argument("--allow-outside-types", action="store_true",
                        help="read .msg files under 'types' from outside the spec's folder too")
    args = parser.parse_args(argv)
    status = 0
    definitions = {}
    if args.bag:
        from oil_nodes.bagread import unfinished
        from oil_nodes.ingest import IngestError, bag_definitions, resolve_bags

        try:
            bags = resolve_bags([args.bag])
            definitions = bag_definitions(bags)
        except IngestError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        for bag in bags:  # checked all the same, from the records it holds
            if why := unfinished(bag):
                print(f"note: bag {bag}: {why}; `ingest --recover` reads what it holds", file=sys.stderr)
    for path in args.specs:
        try:
            spec = TaskSpec.load(path, bag_definitions=definitions, allow_outside_types=args.allow_outside_types)
        except SpecError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = 1
            continue
        if args.bag:
            problems = [p for bag in bags for p in bag_problems(spec, bag)]
            for problem in problems:
                print(f"error: task spec {path} against bag {args.bag}: {problem}", file=sys.stderr)
            if problems:
                status = 1
                continue
        if args.json:
            print(json.dumps({
                "spec": path, "task": spec.task, "rate_hz": spec.rate_hz,
                "observation": spec.observation_names(), "action": spec.action.names(),
                "low": list(spec.action.low), "high": list(spec.action.high),
                "cameras": [{"name": c.name, "shape": list(c.shape), "dtype": c.dtype.name, "topic": c.topic,
                             "type": c.type} for c in spec.cameras],
            }))
        else:
            print(describe(spec))
            if args.bag:
                print(f"  bag {args.bag}: every topic of the spec is there, with the spec's type")
    return status


if __name__ == "__main__":
    sys.exit(main())
