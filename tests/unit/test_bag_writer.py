"""BagWriter: a recorder's flushes leave whole chunks on disk, and every chunk in the finished file's index."""

from mcap.reader import make_reader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from oil_nodes.bagio import BagWriter


def test_every_flushed_and_every_full_chunk_is_indexed_in_file_order(tmp_path):
    writer = BagWriter(tmp_path / "run", "mcap", get_typestore(Stores.ROS2_JAZZY))
    writer.add_topic("/small", "std_msgs/msg/Float64")
    writer.add_topic("/big", "std_msgs/msg/UInt8MultiArray")
    writer.open()
    stamp, written = 0, []
    for flush in range(1000):  # enough chunk indexes for more than one compressed block
        for i in range(3):
            # 1.5 MiB: rosbags closes the chunk itself, and the next message starts another.
            topic, size = ("/big", 1_500_000) if flush % 200 == 100 and i == 1 else ("/small", 12)
            stamp += 1000
            writer.write(topic, stamp, bytes(size))
            written.append((topic, stamp))
        writer.flush()
        assert not writer.writer.storage.chunks  # held compactly until close
    assert writer._chunk_index_blocks  # some compressed already
    path = writer.close()
    with open(next(path.glob("*.mcap")), "rb") as f:
        summary = make_reader(f).get_summary()
    starts = [c.chunk_start_offset for c in summary.chunk_indexes]
    assert len(starts) == 1000 + 5 and starts == sorted(starts)
    with Reader(path) as reader:
        assert [(c.topic, t) for c, t, _ in reader.messages()] == written
