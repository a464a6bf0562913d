"""Raw message reading for ingest: fast paths for the two rosbag2 storage formats.

Ingest needs (log time, serialized bytes) per topic, nothing more. Measured
on this machine (benchmarks/ingest_bench.py, reacher-shaped bag): rosbags'
reader yields about 440k msg/s from mcap, the mcap library's
``iter_messages`` about 145k msg/s (so rosbags is the better general reader
of the two), and both spend most of their time in per-record Python
generators. So, hand-written here because no library reads a bag in batches:

* sqlite3 (.db3): one SQL query per topic and file (apsw, immutable).
* mcap: the records are walked with ``struct`` over whole (decompressed)
  chunks, message records collected per channel, chunk by chunk.

Anything these do not cover (rosbag2 file-compressed bags, mcap records this
walker does not know) returns None from ``read_batches`` and ingest uses
rosbags' reader instead; the report says which path read each bag.
"""

from __future__ import annotations

import mmap
import struct
from pathlib import Path
from typing import Iterator, Sequence

import apsw

from oil_nodes.spec import load_yaml

Batch = tuple[str, Sequence[int], Sequence[bytes]]  # topic, log times, raw messages

MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x03, 0x04, 0x05, 0x06, 0x0F
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_RELEASE_BYTES = 64 << 20  # read mcap pages are dropped every this many bytes


class UnsupportedBag(Exception):
    """This reader does not handle the bag; use the general one."""


class TruncatedBag(ValueError):
    """An mcap file ends inside a record (its recorder was killed): ``at`` bytes of ``size`` are intact."""

    def __init__(self, path: Path, at: int, size: int):
        super().__init__(f"{path.name} ends inside a record at byte {at} of {size} (the recording did not finish)")
        self.path, self.at, self.size = path, at, size


def unfinished(bag: Path) -> str:
    """Why ``bag`` looks like a recording that did not finish, or '': an mcap file
    without its end magic (the footer is written last), or a rosbag2 folder's
    storage file (``<folder>/<folder>_N.db3``) without the metadata.yaml beside it
    that rosbag2 writes when it closes a bag."""
    files = [bag] if bag.is_file() else sorted(bag.glob("*.mcap")) + sorted(bag.glob("*.db3"))
    for f in files:
        if f.suffix == ".mcap":
            size = f.stat().st_size
            with open(f, "rb") as fh:
                fh.seek(max(0, size - len(MCAP_MAGIC)))
                if size < 2 * len(MCAP_MAGIC) or fh.read() != MCAP_MAGIC:
                    return f"{f.name} has no mcap footer: the recording did not finish"
        elif f.suffix == ".db3" and f.stem.rpartition("_")[0] == f.parent.name and \
                not (f.parent / "metadata.yaml").is_file():
            return f"{f.parent}/ has {f.name} but no metadata.yaml: the recording did not finish"
    return ""


def storage_files(bag: Path) -> tuple[str, list[Path]]:
    """(storage id, files) of a bag folder or a bare .mcap/.db3 file."""
    if bag.is_file():
        return ("mcap" if bag.suffix == ".mcap" else "sqlite3"), [bag]
    meta = metadata(bag)
    if meta.get("compression_format") or meta.get("compression_mode", "") not in ("", "none", "NONE", None):
        raise UnsupportedBag("rosbag2 file/message compression")
    return meta["storage_identifier"], [bag / f for f in meta["relative_file_paths"]]


def metadata(bag: Path) -> dict:
    return load_yaml((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def read_batches(bag: Path, topics: set[str], recovered: dict | None = None) -> Iterator[Batch]:
    """Batches of raw messages of ``topics``, each file's in log-time order. With
    ``recovered`` (a dict) a truncated mcap file gives its intact records and
    says in ``recovered`` how much of it was intact; without, it raises TruncatedBag."""
    storage, files = storage_files(bag)
    for path in files:
        if storage == "sqlite3":
            yield from _sqlite_batches(path, topics)
        elif storage == "mcap":
            yield from _mcap_batches(path, topics, recovered)
        else:
            raise UnsupportedBag(f"storage {storage}")


def _connect(path: Path):
    """Read-only and immutable (no locking): apsw, which rosbags already
    needs, fetches rows about 1.5x faster than the sqlite3 module here."""
    return apsw.Connection(f"file:{path}?immutable=1", flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)


def _sqlite_batches(path: Path, topics: set[str], size: int = 50_000) -> Iterator[Batch]:
    con = _connect(path)
    try:
        ids = [(i, name) for i, name in con.execute("SELECT id, name FROM topics") if name in topics]
        for topic_id, name in ids:
            # Row order is insertion order, which is log order; ingest sorts by time itself.
            last = -1  # paged by row id, so memory holds one page, not the topic
            # Pages of about 64 MB for topics of large messages (camera images), judged by the first.
            first = con.execute("SELECT length(data) FROM messages WHERE topic_id = ? LIMIT 1", (topic_id,)).fetchall()
            page = max(1, min(size, (64 << 20) // max(first[0][0] if first else 1, 1)))
            while rows := con.execute("SELECT id, timestamp, data FROM messages WHERE topic_id = ? AND id > ? "
                                      "ORDER BY id LIMIT ?", (topic_id, last, page)).fetchall():
                ids, times, raws = zip(*rows)
                last = ids[-1]
                yield name, times, raws
    finally:
        con.close()


def _decompress(kind: str, data: bytes, size: int) -> bytes:
    if kind == "":
        return data
    if kind == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise UnsupportedBag(f"mcap chunk compression {kind!r}")


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    n = _U32.unpack_from(buf, pos)[0]
    return buf[pos + 4:pos + 4 + n].decode(), pos + 4 + n


def _scan_record(scan: dict, op: int, buf, body: int) -> None:
    """Schemas (id -> (name, text)), channels (id -> (topic, schema id)) and message counts per channel."""
    if op == OP_SCHEMA:
        sid = _U16.unpack_from(buf, body)[0]
        name, p = _string(buf, body + 2)
        _, p = _string(buf, p)  # encoding
        n = _U32.unpack_from(buf, p)[0]
        scan["schemas"][sid] = (name, bytes(buf[p + 4:p + 4 + n]).decode())
    elif op == OP_CHANNEL:
        cid, sid = _U16.unpack_from(buf, body)[0], _U16.unpack_from(buf, body + 2)[0]
        scan["channels"][cid] = (_string(buf, body + 4)[0], sid)
    elif op == OP_MESSAGE:
        cid = _U16.unpack_from(buf, body)[0]
        scan["counts"][cid] = scan["counts"].get(cid, 0) + 1


class McapScan:
    """What ingest needs of an mcap file whose end is missing (rosbags' reader needs
    the footer): its connections and a type store with its schemas, from the
    records before the first one the file ends inside."""

    def __init__(self, path: Path, typestore):
        from rosbags.typesys import get_types_from_msg

        scan: dict = {"schemas": {}, "channels": {}, "counts": {}}
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            try:
                for _ in _mcap_records(data, set(), path, scan):
                    pass
            except TruncatedBag:
                pass
        self.typestore = typestore
        found: dict[str, Connection] = {}
        for cid, (topic, sid) in scan["channels"].items():
            name, text = scan["schemas"].get(sid, ("", ""))
            if name and name not in typestore.fielddefs and text:
                typestore.register(get_types_from_msg(text, name))
            conn = found.setdefault(topic, Connection(topic, name, 0))
            conn.msgcount += scan["counts"].get(cid, 0)
        self.connections = list(found.values())

    def close(self) -> None:
        pass


def _mcap_batches(path: Path, topics: set[str], recovered: dict | None = None) -> Iterator[Batch]:
    with open(path, "rb") as f:
        if path.stat().st_size < len(MCAP_MAGIC) or f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise UnsupportedBag("not an mcap file")
        # Mapped, not read, and pages dropped once read: memory holds about a chunk, not the file.
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            try:
                yield from _mcap_records(data, topics, path)
            except TruncatedBag as exc:
                if recovered is None:
                    raise
                recovered.update(file=path.name, intact_bytes=exc.at, file_bytes=exc.size)


def _mcap_records(data, topics: set[str], path: Path, scan: dict | None = None) -> Iterator[Batch]:
    """Batches of the wanted topics' messages, record after record; a record that
    the file ends inside raises TruncatedBag after the intact ones. ``scan``
    (a dict) collects the schemas, channels and message counts seen."""
    channels: dict[int, str] = {}  # wanted channel id -> topic

    def walk(buf: bytes, pos: int, end: int, out: dict[int, tuple[list, list]]) -> int:
        while pos < end:
            op, length = _RECORD.unpack_from(buf, pos)
            body = pos + 9
            pos = body + length
            if scan is not None:
                _scan_record(scan, op, buf, body)
            if op == OP_MESSAGE:
                cid, _, log_time, _ = _MESSAGE.unpack_from(buf, body)
                if cid in channels:
                    times, raws = out.setdefault(cid, ([], []))
                    times.append(log_time)
                    raws.append(buf[body + 22:pos])
            elif op == OP_CHANNEL:
                cid = _U16.unpack_from(buf, body)[0]
                topic, _ = _string(buf, body + 4)
                if topic in topics:
                    channels[cid] = topic
            elif op == OP_CHUNK:
                size = _U64.unpack_from(buf, body + 16)[0]
                kind, p = _string(buf, body + 28)
                n = _U64.unpack_from(buf, p)[0]
                inner = _decompress(kind, buf[p + 8:p + 8 + n], size)
                walk(inner, 0, len(inner), out)
            elif op == OP_DATA_END:
                return end
        return pos

    # Message records: top level (unchunked files) or inside chunks. Chunks hold
    # their own channel records before first use, so one walk sees every channel.
    pos, end = len(MCAP_MAGIC), len(data)
    released = 0  # pages of the mapping before this are handed back
    while pos < end:
        out: dict[int, tuple[list, list]] = {}
        if hasattr(data, "madvise") and pos - released >= _RELEASE_BYTES:
            # Mapped pages that were read stay resident (and count in the process's memory)
            # until the kernel needs them; a bag is read once, so they are dropped as we go.
            upto = pos - pos % mmap.PAGESIZE
            data.madvise(mmap.MADV_DONTNEED, released, upto - released)
            released = upto
        if pos + 9 > end:
            raise TruncatedBag(path, pos, end)
        op, length = _RECORD.unpack_from(data, pos)
        nxt = pos + 9 + length
        if op == OP_DATA_END:
            break
        if nxt > end:
            raise TruncatedBag(path, pos, end)
        walk(data, pos, nxt, out)
        pos = nxt
        for cid, (times, raws) in out.items():
            order = sorted(range(len(times)), key=times.__getitem__)
            if order != list(range(len(times))):  # records within a chunk need not be in time order
                times, raws = [times[i] for i in order], [raws[i] for i in order]
            yield channels[cid], times, raws


# --------------------------------------------------------------------------
# sqlite3 bags without rosbags: opening one with rosbags' reader scans the
# messages table for counts and time bounds, a third of an ingest's time.


class Connection:
    def __init__(self, topic: str, msgtype: str, msgcount: int):
        self.topic, self.msgtype, self.msgcount = topic, msgtype, msgcount


SEPARATOR = "\n" + "=" * 80 + "\n"


def definitions(text: str, msgtype: str) -> dict[str, str]:
    """A rosbag2 'ros2msg' definition (the type, then each dependency after a
    line of '=' and 'MSG: <type>') split into {type: its .msg text}."""
    out, sections = {}, text.split(SEPARATOR)
    out[msgtype] = sections[0]
    for section in sections[1:]:
        head, _, body = section.partition("\n")
        if head.startswith("MSG: "):
            name = head[5:].strip()
            out[name if "/msg/" in name else name.replace("/", "/msg/", 1)] = body
    return out


class SqliteBag:
    """What ingest needs of a sqlite3 bag: connections, a type store with the
    bag's own definitions (Jazzy's where it has none)."""

    def __init__(self, bag: Path, typestore):
        from rosbags.typesys import get_types_from_msg

        storage, self.files = storage_files(bag)
        if storage != "sqlite3":
            raise UnsupportedBag("not sqlite3")
        counts = {}
        if bag.is_dir():
            meta = metadata(bag)
            counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta.get("topics_with_message_count", [])}
        self.typestore = typestore
        found: dict[str, Connection] = {}
        for path in self.files:
            con = _connect(path)
            try:
                tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
                if not {"topics", "messages"} <= tables:
                    raise UnsupportedBag("missing tables")
                if not counts:
                    per_id = dict(con.execute("SELECT topic_id, count(*) FROM messages GROUP BY topic_id"))
                for topic_id, name, msgtype in con.execute("SELECT id, name, type FROM topics"):
                    n = counts.get(name, per_id.get(topic_id, 0) if not counts else 0)
                    if name in found:
                        found[name].msgcount += 0 if counts else n
                    else:
                        found[name] = Connection(name, msgtype, n)
                if "message_definitions" in tables:
                    for msgtype, encoding, text in con.execute(
                            "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"):
                        if encoding != "ros2msg" or not text:
                            continue
                        for name, body in definitions(text, msgtype).items():
                            if name not in typestore.fielddefs:
                                typestore.register(get_types_from_msg(body, name))
            finally:
                con.close()
        self.connections = list(found.values())

    def close(self) -> None:
        pass


def custom_definitions(bag: Path, known) -> dict[str, str]:
    """{type: ros2msg text} of the bag's topic types that ``known(type)`` is not:
    from the mcap schemas or the db3 ``message_definitions`` table (the text
    carries the type's dependencies after lines of '=')."""
    out: dict[str, str] = {}
    try:
        storage, files = storage_files(bag)
    except UnsupportedBag:
        storage, files = "", []
    if storage == "sqlite3":
        for path in files:
            con = _connect(path)
            try:
                tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
                if "message_definitions" in tables:
                    for msgtype, encoding, text in con.execute(
                            "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"):
                        if encoding == "ros2msg" and text and not known(msgtype):
                            out[msgtype] = text
            finally:
                con.close()
        return out
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        for c in reader.connections:
            if not known(c.msgtype) and c.msgdef and c.msgdef.data:
                out[c.msgtype] = c.msgdef.data
    return out
