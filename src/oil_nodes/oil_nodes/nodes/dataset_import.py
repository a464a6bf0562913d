"""import: a LeRobot v3 or Minari dataset as an oil dataset that trainer, rank and policy_server take.

    ros2 run oil_nodes import out/reacher_lerobot --format lerobot --spec reacher.yaml -o data/r.oilds
    ros2 run oil_nodes import out/minari --format minari --task reacher -o data/r.oilds --expert-episodes 0,3,5

The spec says what the vectors are: the source's observation and action
dimensions (and names, fps and cameras where it records them) must be the
spec's. Labels: ``--expert-episodes`` lists the expert episodes (the rest are
unlabelled); without it, each episode's ``--label-field`` (``label``, as
oil's export writes it), else the spec's default label. The dataset is
written atomically; exit 1 with a message naming the source and field.
"""

import argparse
import sys
from pathlib import Path

from oil_nodes.dataset import DatasetError
from oil_nodes.interop import FORMATS, InteropError, import_dataset
from oil_nodes.sim.tasks import config_path
from oil_nodes.spec import SpecError


def episode_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: episode indices separated by commas, e.g. 0,3,5") from None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="import", description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="LeRobot dataset directory, or Minari dataset (or datasets root)")
    parser.add_argument("--format", choices=FORMATS, required=True)
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--spec", type=Path, help="task spec YAML describing the vectors")
    which.add_argument("--task", help="a bundled task's spec (reacher, inverted_double_pendulum)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="dataset directory to write (*.oilds)")
    parser.add_argument("--expert-episodes", type=episode_list, help="e.g. 0,3,5: these are expert, the rest not")
    parser.add_argument("--label-field", default="label", help="the per-episode field holding the label")
    args = parser.parse_args(argv)
    try:
        ds = import_dataset(args.source, args.format, args.spec or config_path(args.task), args.output,
                            expert_episodes=args.expert_episodes, label_field=args.label_field)
    except (InteropError, SpecError, DatasetError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    labels = ds.labels()
    print(f"wrote {args.output}: {ds.num_episodes} episodes, {len(ds)} transitions, "
          f"{labels.count('expert')} expert")
    return 0


if __name__ == "__main__":
    sys.exit(main())
