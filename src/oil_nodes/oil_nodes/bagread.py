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
from collections.abc import Iterator, Sequence
from pathlib import Path

import apsw

from oil_nodes.spec import load_yaml

Batch = tuple[str, Sequence[int], Sequence[bytes]]  # topic, log times, raw messages

MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_STATISTICS, OP_DATA_END = 0x02, 0x03, 0x04, 0x05, 0x06, 0x0B, 0x0F
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_RELEASE_BYTES = 64 << 20  # read mcap pages are dropped every this many bytes


class UnsupportedBag(Exception):
    """This reader does not handle the bag; use the general one."""


class TruncatedBag(ValueError):
    """An mcap file ends inside a record (its recorder was killed): ``at`` bytes of ``size``
    are whole records; ``chunk`` says what the chunk it ends inside held and what of it was read."""

    def __init__(self, path: Path, at: int, size: int, chunk: dict | None = None):
        super().__init__(f"{path.name} ends inside a record at byte {at} of {size} (the recording did not finish)")
        self.path, self.at, self.size, self.chunk = path, at, size, chunk

    def summary(self) -> dict:
        """What was lost, as far as the file tells: at least the bytes of the cut record
        (of a chunk: its declared records' bytes not read); of a chunk also about how many
        messages (at the size of those read) and up to what log time (its header says)."""
        out = {"file": self.path.name, "intact_bytes": self.at, "file_bytes": self.size,
               "lost_bytes": self.size - self.at}
        if self.chunk is not None:
            c = self.chunk
            out.update(cut_chunk=c, lost_bytes=c["bytes"] - c["bytes_read"], lost_until_ns=c["end_ns"])
            if c["messages_read"] and c["bytes_read"]:
                out["lost_messages_estimate"] = round(c["messages_read"] * (c["bytes"] - c["bytes_read"]) / c["bytes_read"])
        return out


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
        elif f.suffix == ".db3" and f.parent.name in (f.stem, f.stem.rpartition("_")[0]) and \
                not (f.parent / "metadata.yaml").is_file():
            return f"{f.parent}/ has {f.name} but no metadata.yaml: the recording did not finish"
        elif f.suffix == ".db3" and (kind := hot_journal(f)):
            return f"{f.name} has a hot {kind} file beside it: its writer did not finish"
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
            if recovered is not None and path.resolve() in SQLITE_RECOVERY:
                recovered.update(file=path.name, **SQLITE_RECOVERY[path.resolve()])
        elif storage == "mcap":
            yield from _mcap_batches(path, topics, recovered)
        else:
            raise UnsupportedBag(f"storage {storage}")


def _connect(path: Path):
    """Read-only and immutable (no locking): apsw, which rosbags already
    needs, fetches rows about 1.5x faster than the sqlite3 module here. A file
    with a hot journal or WAL beside it is read through sqlite's own recovery."""
    if hot_journal(path):
        path = _sqlite_recovered(path)
    return apsw.Connection(f"file:{path}?immutable=1", flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)


def hot_journal(path: Path) -> str:
    """The journal a killed sqlite writer left beside ``path`` ('journal' or 'wal'), or ''."""
    for kind in ("wal", "journal"):
        extra = path.with_name(f"{path.name}-{kind}")
        if extra.is_file() and extra.stat().st_size:
            with open(extra, "rb") as f:
                if kind == "wal" or any(f.read(8)):  # a journal kept (PERSIST) after a commit is zeroed
                    return kind
    return ""


_RECOVERED: dict[Path, Path] = {}  # db3 with a hot journal -> its recovered copy
_RECOVERY_DIR: list = []
SQLITE_RECOVERY: dict[Path, dict] = {}  # what sqlite's recovery of a db3 did, for the ingest report


def _sqlite_recovered(path: Path) -> Path:
    """A copy of ``path`` and its journal, opened once read-write so that sqlite does
    its own recovery: a rollback journal undoes the torn transaction, a WAL gives its
    committed frames. Measured (tests/unit/test_recover.py): read as it
    is, the file shows rows of the uncommitted transaction (journal mode) or no
    table at all (WAL mode). The bag itself is never written."""
    import shutil
    import tempfile

    key = path.resolve()
    if key not in _RECOVERED:
        kind = hot_journal(path)
        if not _RECOVERY_DIR:  # removed when the process ends
            _RECOVERY_DIR.append(tempfile.TemporaryDirectory(prefix="oil_db3_recovery_"))
        folder = Path(_RECOVERY_DIR[0].name) / str(len(_RECOVERED))
        folder.mkdir()
        for suffix in ("", "-journal", "-wal"):
            if path.with_name(path.name + suffix).is_file():
                shutil.copyfile(path.with_name(path.name + suffix), folder / (path.name + suffix))
        con = apsw.Connection(str(folder / path.name))
        try:
            con.execute("SELECT count(*) FROM sqlite_master").fetchall()  # the rollback or WAL replay happens here
            if hot_journal(folder / path.name) == "wal":
                con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()  # then immutable reads see the frames
        finally:
            con.close()
        _RECOVERED[key] = folder / path.name
        SQLITE_RECOVERY[key] = {"sqlite_recovery": "rolled back its torn transaction" if kind == "journal"
                                else "replayed the committed frames of its WAL"}
        try:  # what the file shows without the journal: rows of the torn transaction too
            raw = apsw.Connection(f"file:{path}?immutable=1", flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
            try:
                shown = raw.execute("SELECT count(*) FROM messages").fetchall()[0][0]
            finally:
                raw.close()
            kept = apsw.Connection(f"file:{folder / path.name}?immutable=1",
                                   flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
            try:
                SQLITE_RECOVERY[key]["torn_rows_dropped"] = max(0, shown - kept.execute(
                    "SELECT count(*) FROM messages").fetchall()[0][0])
            finally:
                kept.close()
        except apsw.Error:
            pass
    return _RECOVERED[key]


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


_INFLATE_PIECE = 1 << 20  # decompressed bytes taken at a time: a chunk never inflates past its declared size
MAX_CHUNK_BYTES = 4 << 30  # a chunk declaring more than this is garbage, not a recording


class BadMcap(ValueError):
    """An mcap file whose records cannot be what they say (damaged, not just cut short)."""


def _inflate(kind: str, data, size: int, partial: bool) -> bytes:
    """A chunk's records, decompressed as a stream so that a damaged chunk can never take
    more memory than the ``size`` it declares; with ``partial`` (the file ends inside
    the chunk) as far as the bytes there decode, a whole zstd/lz4 block at a time."""
    if size > MAX_CHUNK_BYTES:
        raise BadMcap(f"a chunk declares {size} bytes of records")
    if kind == "":
        return bytes(data[:size])
    out, total = [], 0
    if kind == "zstd":
        import zstandard

        reader = zstandard.ZstdDecompressor().stream_reader(bytes(data), read_across_frames=True)
        try:
            while total <= size and (piece := reader.read(_INFLATE_PIECE)):
                out.append(piece)
                total += len(piece)
        except zstandard.ZstdError:
            if not partial:
                raise
    elif kind == "lz4":
        import lz4.frame

        inflater = lz4.frame.LZ4FrameDecompressor()
        piece = b""
        try:
            piece = inflater.decompress(bytes(data), max_length=_INFLATE_PIECE)
            while True:
                out.append(piece)
                total += len(piece)
                if total > size or inflater.eof or (inflater.needs_input and not piece):
                    break
                piece = inflater.decompress(b"", max_length=_INFLATE_PIECE)
        except RuntimeError:  # lz4 reports a damaged frame as a RuntimeError
            if not partial:
                raise
    else:
        raise UnsupportedBag(f"mcap chunk compression {kind!r}")
    inflated = b"".join(out)
    if len(inflated) > size:
        raise BadMcap(f"a {kind} chunk inflates past the {size} bytes it declares")
    if len(inflated) < size and not partial:
        raise BadMcap(f"a {kind} chunk inflates to {len(inflated)} of the {size} bytes it declares")
    return inflated


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    n = _U32.unpack_from(buf, pos)[0]
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _scan_record(scan: dict, op: int, buf, body: int) -> None:
    """Schemas (id -> (name, encoding, text)), channels (id -> (topic, schema id)), message
    counts per channel and the log-time span, wherever the records are (in chunks or not)."""
    if op == OP_SCHEMA:
        sid = _U16.unpack_from(buf, body)[0]
        name, p = _string(buf, body + 2)
        encoding, p = _string(buf, p)
        n = _U32.unpack_from(buf, p)[0]
        scan["schemas"][sid] = (name, encoding, bytes(buf[p + 4:p + 4 + n]).decode())
    elif op == OP_CHANNEL:
        cid, sid = _U16.unpack_from(buf, body)[0], _U16.unpack_from(buf, body + 2)[0]
        scan["channels"][cid] = (_string(buf, body + 4)[0], sid)
    elif op == OP_MESSAGE:
        cid, _, log_time, _ = _MESSAGE.unpack_from(buf, body)
        scan["counts"][cid] = scan["counts"].get(cid, 0) + 1
        scan["span"] = (min(scan["span"][0], log_time), max(scan["span"][1], log_time))


def register_definition(typestore, msgtype: str, text: str) -> None:
    """Register a rosbag2 'ros2msg' definition (the type and its dependencies) where the store lacks it."""
    from rosbags.typesys import get_types_from_msg

    for name, body in definitions(text, msgtype).items():
        if name not in typestore.fielddefs:
            typestore.register(get_types_from_msg(body, name))


def _summary_scan(data, path: Path) -> dict | None:
    """Schemas, channels and message counts from a whole mcap file's summary section (what
    rosbags' reader reads, but every length checked against the file: a damaged length
    makes rosbags allocate what it says); None where the file has no usable summary."""
    size, footer = len(data), len(data) - len(MCAP_MAGIC) - 29  # footer record: 9 + 8 + 8 + 4 bytes
    if footer < len(MCAP_MAGIC) or data[footer] != OP_FOOTER or bytes(data[size - len(MCAP_MAGIC):]) != MCAP_MAGIC:
        return None
    pos = _U64.unpack_from(data, footer + 9)[0]
    if not len(MCAP_MAGIC) <= pos <= footer:
        return None
    scan: dict = {"schemas": {}, "channels": {}, "counts": {}, "span": (2**64, -1), "cut": None}
    statistics = False
    while pos < footer:
        if pos + 9 > footer:
            return None
        op, length = _RECORD.unpack_from(data, pos)
        body = pos + 9
        if body + length > footer:
            return None
        if op == OP_STATISTICS:
            start, end = struct.unpack_from("<QQ", data, body + 26)
            n = _U32.unpack_from(data, body + 42)[0]
            for k in range(min(n, length - 46) // 10):
                cid, count = struct.unpack_from("<HQ", data, body + 46 + 10 * k)
                scan["counts"][cid] = count
            scan["span"] = (start, end)
            statistics = True
        elif op in (OP_SCHEMA, OP_CHANNEL):
            _scan_record(scan, op, data, body)
        pos = body + length
    return scan if statistics and scan["channels"] else None  # else the records tell


def mcap_scan(path: Path) -> dict:
    """Schemas, channels, counts and time span of an mcap file: from its summary where
    it is whole, else from every whole record, in chunks or not, up to where it was
    cut; ``scan['cut']`` is the TruncatedBag, if it was."""
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise BadMcap(f"{path.name} holds {len(head)} byte(s) and no record: its writer died before it wrote any"
                          if MCAP_MAGIC.startswith(head) else f"{path.name} is not an mcap file (no magic)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            scan = _summary_scan(data, path)
            if scan is None:
                scan = {"schemas": {}, "channels": {}, "counts": {}, "span": (2**64, -1), "cut": None}
                try:
                    for _ in _mcap_records(data, set(), path, scan):
                        pass
                except TruncatedBag as cut:
                    scan["cut"] = cut
    return scan


class McapScan:
    """What ingest needs of a bag's mcap files, read by this module rather than rosbags'
    reader (which needs the footer a killed recorder never wrote, and allocates whatever
    a damaged length says): its connections, a type store with its schemas (custom
    types included, wherever their schema records are) and where a file was cut."""

    def __init__(self, paths: Path | list[Path], typestore):
        self.typestore = typestore
        found: dict[str, Connection] = {}
        self.cut = None
        for path in [paths] if isinstance(paths, Path) else paths:
            scan = mcap_scan(path)
            for cid, (topic, sid) in scan["channels"].items():
                name, encoding, text = scan["schemas"].get(sid, ("", "", ""))
                if name and text and encoding == "ros2msg":
                    register_definition(typestore, name, text)
                conn = found.setdefault(topic, Connection(topic, name, 0))
                conn.msgcount += scan["counts"].get(cid, 0)
            self.cut = self.cut or scan["cut"]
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
                    if bytes(data[max(0, len(data) - len(MCAP_MAGIC)):]) == MCAP_MAGIC:  # whole, then damaged
                        raise BadMcap(f"{path.name}: the record at byte {exc.at} runs past the end of the file "
                                      f"(damaged: the file has its footer)") from None
                    raise
                recovered.update(exc.summary())


def _mcap_records(data, topics: set[str], path: Path, scan: dict | None = None) -> Iterator[Batch]:
    """Batches of the wanted topics' messages, record after record. A file cut short
    (a killed recorder) gives every whole record before the cut, those of the chunk
    it was cut in too (parsed, or decompressed, as far as its bytes go), then raises
    TruncatedBag. ``scan`` (a dict) collects the schemas, channels, counts and span."""
    channels: dict[int, str] = {}  # wanted channel id -> topic

    def walk(buf, pos: int, end: int, out: dict[int, tuple[list, list]], in_chunk: bool, partial: bool) -> int:
        """Records of buf[pos:end]; returns where the last whole one ends. A record
        running past ``end`` is where a cut chunk stops (``partial``), else damage."""
        while pos < end:
            if pos + 9 > end:
                if partial:
                    return pos
                raise BadMcap(f"{path.name}: a record header at byte {pos} of a chunk runs past its end")
            op, length = _RECORD.unpack_from(buf, pos)
            body = pos + 9
            if body + length > end:
                if partial:
                    return pos
                raise BadMcap(f"{path.name}: a record of {length} bytes at byte {pos} runs past its "
                              f"{'chunk' if in_chunk else 'file'}")
            if scan is not None:
                _scan_record(scan, op, buf, body)
            if op == OP_MESSAGE:
                cid, _, log_time, _ = _MESSAGE.unpack_from(buf, body)
                if cid in channels:
                    times, raws = out.setdefault(cid, ([], []))
                    times.append(log_time)
                    raws.append(buf[body + 22:body + length])
            elif op == OP_CHANNEL:
                cid = _U16.unpack_from(buf, body)[0]
                topic, _ = _string(buf, body + 4)
                if topic in topics:
                    channels[cid] = topic
            elif op == OP_CHUNK:
                if in_chunk:
                    raise BadMcap(f"{path.name}: a chunk inside a chunk")
                walk_chunk(buf, body, body + length, out, partial=False)
            elif op == OP_DATA_END and not in_chunk:
                return end
            pos = body + length
        return pos

    def walk_chunk(buf, body: int, end: int, out, partial: bool) -> dict:
        """A chunk's records (as far as they go when ``partial``); what it held and what was read."""
        start_ns, end_ns, size = struct.unpack_from("<QQQ", buf, body)
        kind, p = _string(buf, body + 28)
        n = _U64.unpack_from(buf, p)[0]
        inner = _inflate(kind, buf[p + 8:min(p + 8 + n, end)], size, partial)
        before = {cid: len(v[0]) for cid, v in out.items()}
        read = walk(inner, 0, len(inner), out, True, partial)
        return {"compression": kind or "none", "bytes": size, "bytes_read": read, "start_ns": start_ns,
                "end_ns": end_ns, "messages_read": sum(len(v[0]) - before.get(cid, 0) for cid, v in out.items())}

    def batches(out: dict[int, tuple[list, list]]) -> Iterator[Batch]:
        for cid, (times, raws) in out.items():
            order = sorted(range(len(times)), key=times.__getitem__)
            if order != list(range(len(times))):  # records within a chunk need not be in time order
                times, raws = [times[i] for i in order], [raws[i] for i in order]
            yield channels[cid], times, raws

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
            chunk = None
            if op == OP_CHUNK and pos + 9 + 40 <= end:  # the chunk a recorder was writing when it died
                # Whatever its declared lengths say, only the bytes up to the file's end are there.
                try:
                    chunk = walk_chunk(data, pos + 9, end, out, partial=True)
                except (struct.error, UnicodeDecodeError):
                    chunk = None  # its header is cut too
                yield from batches(out)
            raise TruncatedBag(path, pos, end, chunk)
        walk(data, pos, nxt, out, False, False)
        pos = nxt
        yield from batches(out)
    else:  # whole records up to the end, and no data end record: a writer killed between two writes
        raise TruncatedBag(path, end, end)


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
                        if encoding == "ros2msg" and text:
                            register_definition(typestore, msgtype, text)
            finally:
                con.close()
        self.connections = list(found.values())

    def close(self) -> None:
        pass


def open_bag(bag: Path, typestore):
    """A reader of a bag's connections and types (whole or not): sqlite3, or mcap read by
    this module; UnsupportedBag where only rosbags' reader can (file-compressed bags)."""
    try:
        return SqliteBag(bag, typestore)
    except UnsupportedBag:
        storage, files = (("mcap", [bag]) if bag.is_file() and bag.suffix == ".mcap" else
                          ("mcap", sorted(bag.glob("*.mcap"))) if bag.is_dir() and not (bag / "metadata.yaml").is_file()
                          else storage_files(bag))
        if storage != "mcap" or not files:
            raise
        return McapScan(files, typestore)


def custom_definitions(bag: Path, known) -> dict[str, str]:
    """{type: ros2msg text} of the bag's topic types that ``known(type)`` is not:
    from the mcap schemas (of an unfinished file: its schema records, wherever
    they are) or the db3 ``message_definitions`` table (the text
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
    mcaps = ([bag] if bag.suffix == ".mcap" else []) if bag.is_file() else files if storage == "mcap" else \
        sorted(bag.glob("*.mcap")) if not (bag / "metadata.yaml").is_file() else []
    if mcaps:  # the schema records, wherever they are (also in a file without its footer)
        for path in mcaps:
            scan = mcap_scan(path)
            for _, sid in scan["channels"].values():
                name, encoding, text = scan["schemas"].get(sid, ("", "", ""))
                if encoding == "ros2msg" and text and not known(name):
                    out.setdefault(name, text)
        return out
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        for c in reader.connections:
            if not known(c.msgtype) and c.msgdef and c.msgdef.data:
                out[c.msgtype] = c.msgdef.data
    return out
