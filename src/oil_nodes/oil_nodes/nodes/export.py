"""export: an oil dataset as a LeRobot v3 or Minari dataset, through their own writers.

    ros2 run oil_nodes export data/reacher.oilds --format lerobot -o out/reacher_lerobot
    ros2 run oil_nodes export data/reacher.oilds --format minari -o out/minari   # MINARI_DATASETS_PATH root

Runs the libraries in .venv-lerobot (``make setup-interop``); see
oil_nodes.interop. Exit 1 with a message naming the dataset or field on bad
input; nothing is then left under the output name.
"""

import argparse
import sys
from pathlib import Path

from oil_nodes.dataset import DatasetError
from oil_nodes.interop import FORMATS, InteropError, describe, export_dataset


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="export", description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", type=Path, help="oil dataset directory (*.oilds)")
    parser.add_argument("--format", choices=FORMATS, required=True)
    parser.add_argument("-o", "--output", type=Path, required=True,
                        help="lerobot: the dataset directory; minari: the datasets root (MINARI_DATASETS_PATH)")
    parser.add_argument("--images", action="store_true", help="lerobot: cameras as PNG images, not video")
    parser.add_argument("--id", dest="dataset_id", help="minari: the dataset id (default <task>-v0)")
    args = parser.parse_args(argv)
    try:
        out = export_dataset(args.dataset, args.format, args.output, video=not args.images,
                             dataset_id=args.dataset_id)
    except (InteropError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {out}; load it with {describe(args.format, out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
