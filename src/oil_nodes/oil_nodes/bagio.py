"""rosbag2 files, written with rosbags (rosbag2 itself is not on PyPI).

``BagWriter`` writes serialized (CDR) messages as they came off the wire into
a rosbag2 directory in either storage format, ``mcap`` or ``sqlite3`` (.db3),
with each topic's message definition embedded, custom types (oil_msgs)
included, so a reader needs no installed package. The bag is written inside
``.<name>.partial/`` next to its final place and moved there when closed: a
recording that dies leaves no bag under the final name.
"""

from __future__ import annotations

import heapq
import io
import os
import shutil
import zlib
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer as McapWriter
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

STORAGE = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
MCAP_COMPRESSION = {"none": None, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}
BAG_VERSION = 9  # rosbag2 metadata version written by Jazzy


def typestore_with(msg_files: dict[str, Path] | None = None):
    """The pinned ROS 2 Jazzy type store plus custom types: {type name: .msg file}."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, path in (msg_files or {}).items():
        types.update(get_types_from_msg(Path(path).read_text(), name))
    if types:
        store.register(types)
    return store


def header_stamp_ns(cdr: bytes) -> int:
    """The header stamp of a CDR message whose first field is std_msgs/Header:
    after the 4-byte encapsulation, int32 sec and uint32 nanosec."""
    sec = int.from_bytes(cdr[4:8], "little" if cdr[1] == 1 else "big", signed=True)
    nanosec = int.from_bytes(cdr[8:12], "little" if cdr[1] == 1 else "big")
    return sec * 1_000_000_000 + nanosec


class SimTimeOrderer:
    """Log times in sim time that keep cause before effect.

    A recorder that falls behind takes its topics' queues in whatever order
    its executor picks, so "the clock when the message was taken" puts a
    command one or more steps away from the state it answers. Instead each
    message's publication (source) timestamp orders it, and its log time is
    its header stamp if it has one, else the newest sim time published before
    it (a /clock value or a header stamp). In lock-step the sim publishes a
    state, a policy answers, and only then the sim steps, so a command gets
    the time of the state it answers, and a reward the time of the step that
    earned it. Messages wait ``window_ns`` of source time for late arrivals.
    """

    def __init__(self, window_ns: int = 2_000_000_000):
        self.window_ns = window_ns
        self.heap: list = []
        self.seq = 0
        self.newest_source_ns = 0
        self.sim_ns = 0

    def push(self, source_ns: int, topic: str | None, stamp_ns: int | None, cdr: bytes):
        """Add one message (topic None: a /clock tick, not written); returns the
        (topic, log time, cdr) now ready, in order."""
        heapq.heappush(self.heap, (source_ns, self.seq, topic, stamp_ns, cdr))
        self.seq += 1
        self.newest_source_ns = max(self.newest_source_ns, source_ns)
        return self._pop(self.newest_source_ns - self.window_ns)

    def flush(self):
        return self._pop(None)

    def _pop(self, before_ns):
        out = []
        while self.heap and (before_ns is None or self.heap[0][0] < before_ns):
            _, _, topic, stamp_ns, cdr = heapq.heappop(self.heap)
            if stamp_ns is not None:
                self.sim_ns = max(self.sim_ns, stamp_ns)
            if topic is not None:
                out.append((topic, stamp_ns if stamp_ns is not None else self.sim_ns, cdr))
        return out


class BagWriter:
    def __init__(self, path: str | Path, storage: str, typestore, compression: str = "none"):
        if storage not in STORAGE:
            raise ValueError(f"storage {storage!r} is not one of {', '.join(STORAGE)}")
        if compression not in MCAP_COMPRESSION or (compression != "none" and storage != "mcap"):
            raise ValueError(f"compression {compression!r}: mcap takes one of {', '.join(MCAP_COMPRESSION)}; sqlite3 takes none")
        self.compression = compression
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag {self.path} already exists; remove it or choose another name")
        # The same directory name inside, so that the storage file is named as
        # rosbag2 names it (<name>_0.mcap) and metadata.yaml stays valid.
        self.partial = self.path.with_name(f".{self.path.name}.partial")
        shutil.rmtree(self.partial, ignore_errors=True)
        self.partial.mkdir(parents=True)
        self.typestore = typestore
        self.storage = storage
        self.writer = None
        self.topics: dict[str, str] = {}
        self.connections = {}
        self.counts: dict[str, int] = {}
        self._chunk_indexes, self._chunk_index_blocks = bytearray(), []  # see _compact_chunk_indexes

    def add_topic(self, topic: str, msgtype: str) -> bool:
        """Declare a topic (before ``open``); True when its type starts with a
        std_msgs/Header (see header_stamp_ns)."""
        if msgtype not in self.typestore.fielddefs:
            raise KeyError(f"topic {topic}: type {msgtype} has no definition to embed in the bag (not a Jazzy type, "
                           f"not in the spec's types, and no installed package {msgtype.split('/')[0]} has it)")
        self.topics[topic] = msgtype
        self.counts[topic] = 0
        fields = self.typestore.fielddefs[msgtype][1]
        return bool(fields) and fields[0][0] == "header" and fields[0][1][1] == "std_msgs/msg/Header"

    def open(self) -> None:
        """Create the storage; the thread that opens the bag must write and close it
        (sqlite3 connections belong to their thread)."""
        self.writer = Writer(self.partial / self.path.name, version=BAG_VERSION, storage_plugin=STORAGE[self.storage])
        self.writer.open()
        for topic, msgtype in self.topics.items():
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.typestore)

    def write(self, topic: str, stamp_ns: int, cdr: bytes) -> None:
        self.writer.write(self.connections[topic], int(stamp_ns), cdr)
        self.counts[topic] += 1

    def flush(self) -> None:
        """Put every message written so far on disk as whole records: the pending mcap
        chunk closed as a chunk of its own, the sqlite3 transaction committed. rosbags
        (pinned in constraints.txt) otherwise keeps up to 1 MiB of an mcap file, and a
        sqlite3 bag's whole recording, in memory, all lost when the recorder is killed;
        flushed, a killed recorder's bag holds all but what came after the last flush
        (``ingest --recover`` reads it)."""
        storage = self.writer.storage
        if self.storage == "mcap":
            if storage.chunk.bio.tell():
                storage.close_chunk()
            self._compact_chunk_indexes()
            storage.bio.flush()
        else:
            storage.conn.commit()

    def _compact_chunk_indexes(self) -> None:
        """rosbags keeps each chunk's index record (written into the summary at close) as
        a BytesIO, about 250 bytes of memory each; a flush every 0.5 s makes 7200 an
        hour, and a recorder's memory grew 1.7 %/h in an hour's soak. Here they wait as
        length-prefixed bytes, zlib-compressed 64 KiB at a time (alike records: about a
        fifth), and go back to rosbags at close."""
        storage = self.writer.storage
        for record in storage.chunks:
            self._chunk_indexes += len(record.getbuffer()).to_bytes(4, "little") + record.getbuffer()
        storage.chunks.clear()
        if len(self._chunk_indexes) >= 1 << 16:
            self._chunk_index_blocks.append(zlib.compress(self._chunk_indexes))
            self._chunk_indexes = bytearray()

    def _restore_chunk_indexes(self) -> None:
        data = b"".join(zlib.decompress(block) for block in self._chunk_index_blocks) + self._chunk_indexes
        records, at = [], 0
        while at < len(data):
            size = int.from_bytes(data[at:at + 4], "little")
            record = io.BytesIO()
            record.write(data[at + 4:at + 4 + size])  # write_record takes its length from tell()
            records.append(record)
            at += 4 + size
        self.writer.storage.chunks[:0] = records
        self._chunk_indexes, self._chunk_index_blocks = bytearray(), []

    def close(self) -> Path:
        """Finish the bag and give it its final name."""
        if self.storage == "mcap":
            self._restore_chunk_indexes()
        self.writer.close()
        if self.compression != "none":
            for path in (self.partial / self.path.name).glob("*.mcap"):
                compress_mcap_chunks(path, MCAP_COMPRESSION[self.compression])
        os.replace(self.partial / self.path.name, self.path)
        self.partial.rmdir()
        return self.path

    def abort(self) -> None:
        try:
            if self.writer is not None:
                if self.storage == "mcap":
                    self._restore_chunk_indexes()
                self.writer.close()
        finally:
            shutil.rmtree(self.partial, ignore_errors=True)


def compress_mcap_chunks(path: Path, compression) -> None:
    """Rewrite an mcap file with compressed chunks (what rosbag2's zstd storage
    presets write). rosbags writes uncompressed chunks; the mcap library
    writes compressed ones; records are copied unchanged."""
    tmp = path.with_name(path.name + ".tmp")
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        reader = make_reader(src)
        header, summary = reader.get_header(), reader.get_summary()
        writer = McapWriter(dst, compression=compression)
        writer.start(header.profile, header.library)
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {
            cid: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], c.metadata)
            for cid, c in summary.channels.items()
        }
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        writer.finish()
    os.replace(tmp, path)
