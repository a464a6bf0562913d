"""Offline ingest: rosbag2 bags (.mcap, .db3) through a task spec into a dataset.

Alignment (docs/executables.md, "How bags become transitions"):
  * Time of a message: its header stamp where the type has a std_msgs/Header
    (and the stamp is not zero: a JointTrajectory stamped 0 starts "now"),
    else its log (receive) time. Commands and rewards are usually unstamped,
    so their log times must share the observations' clock (a robot's driver
    and recorder on one clock, or sim time for both).
  * Episodes: from oil_msgs/EpisodeEvent START..END pairs, from one bag per
    episode, or from gaps longer than gap_s in the first observation topic,
    as the spec says. An episode starts once every observation topic has been
    seen (and not before its START marker).
  * Samples: at t_k = t_0 + k / rate_hz while t_k < the episode's end. Each
    observation topic contributes its latest message stamped at or before
    t_k, never a later one.
  * Action of sample k: the first command logged in [t_k, t_k+1); a sample
    with none is dropped and counted. Reward of sample k: the sum of reward
    messages in (t_k, t_k+1], so the last sample collects the reward logged
    at the episode's end.
  * Stale: a topic whose latest message is older than its max_age_s at t_k;
    dropped or kept (flagged) as the spec's on_stale says. Non-finite values
    fail the ingest or drop the message, as on_nonfinite says.
  * Messages are ordered by their time before sampling; out-of-order arrivals
    and exact duplicates (same time, same values) are counted, duplicates
    dropped.
  * Cameras (the spec's ``image:`` entries) align the same way: as-of by
    header stamp, stale after their own max_age_s. Frames are decoded in
    parallel while the bag is read and go to disk, not memory
    (oil_nodes.frames). The report gives each camera's rate, frames dropped
    (gaps in its stream), late (logged more than max_age_s after their
    stamp), stale samples and decode time; a camera whose images change size
    is refused, naming it.
"""

from __future__ import annotations

import contextlib
import gc
import glob
import hashlib
import os
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from oil_nodes import bagread, frames, msgtypes
from oil_nodes.cdr import BatchDecoder, CdrDecodeError, RaggedFieldError
from oil_nodes.dataset import EpisodeInfo, write_dataset
from oil_nodes.spec import EPISODE_EVENT, POSE_FIELDS, TF_MESSAGE, TF_TOPICS, MessageError, TaskSpec, TopicFields
from oil_nodes.tf import TfError, TfTree

BAG_SUFFIXES = (".mcap", ".db3")
START, END = 0, 1


class IngestError(ValueError):
    """Bad input: the message names the bag, topic or field."""


# --------------------------------------------------------------------------
# Finding bags.


def resolve_bags(inputs: Iterable[str | Path]) -> list[Path]:
    """Bag paths from files, folders and globs. A folder with metadata.yaml is
    one bag (split bags included); another folder is searched for bags; a
    bare .mcap or .db3 file is a bag of its own."""
    found: list[Path] = []
    for item in inputs:
        item = str(item)
        matches = sorted(glob.glob(item)) if any(c in item for c in "*?[") else [item]
        if not matches:
            raise IngestError(f"no bag matches {item!r}")
        for m in matches:
            p = Path(m)
            if not p.exists():
                raise IngestError(f"bag {p}: no such file or folder")
            if p.is_dir():
                if (p / "metadata.yaml").is_file():
                    found.append(p)
                else:
                    inner = sorted({q.parent for q in p.rglob("metadata.yaml")})
                    loose = sorted(q for q in p.rglob("*") if q.suffix in BAG_SUFFIXES
                                   and not (q.parent / "metadata.yaml").is_file())
                    if not inner and not loose:
                        raise IngestError(f"folder {p}: no rosbag2 bag (.mcap, .db3 or metadata.yaml) in it")
                    found += inner + loose
            elif p.suffix in BAG_SUFFIXES:
                found.append(p.parent if (p.parent / "metadata.yaml").is_file() else p)
            else:
                raise IngestError(f"bag {p}: not a rosbag2 bag (expected a folder, .mcap or .db3)")
    unique = list(dict.fromkeys(found))
    return unique


def bag_definitions(bags: list[Path]) -> dict[str, str]:
    """The definitions the bags carry of types that are not Jazzy's (the first bag's, per type)."""
    out: dict[str, str] = {}
    for bag in bags:
        try:
            found = bagread.custom_definitions(bag, msgtypes.is_known)
        except Exception:  # an unreadable bag fails later, with the reader's error naming it
            continue
        for name, text in found.items():
            out.setdefault(name, text)
    return out


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def storage_files(bag: Path) -> list[Path]:
    if bag.is_file():
        return [bag]
    return sorted(q for q in bag.iterdir() if q.suffix in BAG_SUFFIXES or q.name.endswith((".mcap.zstd", ".db3.zstd")))


# --------------------------------------------------------------------------
# Reading one bag into per-topic streams.


@dataclass
class Counts:
    """What ingest repaired or dropped; stored in the report."""

    out_of_order: int = 0
    duplicates: int = 0
    nonfinite_dropped: int = 0
    stale_samples: int = 0
    stale_dropped: int = 0
    samples_without_command: int = 0
    extra_commands: int = 0
    incomplete_episodes: int = 0
    empty_episodes: int = 0

    def add(self, other: Counts) -> None:
        for k, v in other.__dict__.items():
            setattr(self, k, getattr(self, k) + v)


@dataclass
class Stream:
    """One topic of one bag: times (ns, sorted) and values [n, dim]."""

    times: np.ndarray
    values: np.ndarray
    rate_hz: float = float("nan")
    fresh_times: np.ndarray | None = None  # how old each value is, where not its time (a frame's pose)


@dataclass(frozen=True)
class Event:
    """What episodes are cut by, of one oil_msgs/EpisodeEvent."""

    stamp: int  # ns
    event: int
    label: str
    outcome: str
    source: str
    seed: int


@dataclass
class BagData:
    path: Path
    observations: list[Stream]
    action: Stream
    reward: Stream | None
    events: list[Event]
    start_ns: int
    end_ns: int
    counts: Counts = field(default_factory=Counts)
    message_counts: dict[str, int] = field(default_factory=dict)
    reader_used: str = ""
    recovered: dict | None = None
    cameras: list = field(default_factory=list)  # frames.CameraStream per spec camera

    def __post_init__(self) -> None:
        # Rewards of a window by difference of cumulative sums, computed once.
        self.reward_cumsum = (np.concatenate([[0.0], np.cumsum(self.reward.values[:, 0])])
                              if self.reward is not None else None)


def _order(times: np.ndarray, values: np.ndarray, counts: Counts) -> np.ndarray:
    """Indices sorting by time (stable), without exact duplicates (same time, same values)."""
    counts.out_of_order += int(np.sum(np.diff(times) < 0)) if len(times) > 1 else 0
    idx = np.argsort(times, kind="stable")
    t, v = times[idx], values[idx]
    dup = np.zeros(len(idx), dtype=bool)
    if len(idx) > 1:
        same = (t[1:] == t[:-1]) & np.all((v[1:] == v[:-1]) | (np.isnan(v[1:]) & np.isnan(v[:-1])), axis=1)
        dup[1:] = same
    counts.duplicates += int(dup.sum())
    return idx[~dup]


CHUNK = 5_000  # messages per topic decoded at a time: raw bytes are held only this long


class TopicBuffer:
    """Raw messages of one topic in, (times, vectors) out, decoded a chunk at a
    time with cdr.BatchDecoder (no Python object per message). A chunk whose
    layout varies in a way the vectors care about (a joint count, an array
    size) goes through the per-message path, which names the first bad message."""

    def __init__(self, src: TopicFields, typestore, fail: Callable[[str], IngestError]):
        self.src, self.typestore, self.fail = src, typestore, fail
        if src.is_named:  # a JointTrajectory's values: points.<field>, every point's in wire order
            fields = [src.names_field, *(self.value_path(f) for f in src.fields)]
        elif src.is_array:
            fields = list(src.fields)
        else:  # an element q[2] is read as its whole array, then indexed
            fields = list(dict.fromkeys(msgtypes.split_index(f)[0] for f in src.fields))
        self.decoder = BatchDecoder(typestore, src.type, fields)
        self.log_times: list[int] = []
        self.raws: list[bytes] = []
        self.offset = 0  # index of the first buffered message
        self.times: list[np.ndarray] = []
        self.values: list[np.ndarray] = []

    def value_path(self, field: str) -> str:
        return f"{self.src.point_field}.{field}" if self.src.point_field else field

    def add(self, log_times: list[int], raws: list[bytes]) -> None:
        self.log_times += log_times
        self.raws += raws
        if len(self.raws) >= CHUNK:
            self.flush()

    def flush(self) -> None:
        if not self.raws:
            return
        log_times = np.asarray(self.log_times, dtype=np.int64)
        try:
            out = self.decoder.decode(self.raws)
            values = self._vectors(out)
        except RaggedFieldError:
            out, values = None, self._vectors_one_by_one(log_times)
        except CdrDecodeError as exc:
            raise self.fail(f"topic {self.src.topic}: message {self.offset + exc.index} is corrupt: {exc}") from None
        if self.src.has_header:  # a zero stamp (a trajectory to start "now") has no time of its own
            stamps = np.asarray(out["header.stamp"] if out is not None else self._stamps(), dtype=np.int64)
            times = np.where(stamps == 0, log_times, stamps)
        else:
            times = log_times
        self.times.append(np.asarray(times, dtype=np.int64))
        self.values.append(values)
        self.offset += len(self.raws)
        self.log_times, self.raws = [], []

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        self.flush()
        if not self.times:
            return np.empty(0, dtype=np.int64), np.empty((0, self.src.dim))
        return np.concatenate(self.times), np.concatenate(self.values)

    def _vectors(self, out: dict) -> np.ndarray:
        src, n = self.src, len(self.raws)
        if src.is_named:
            values = np.empty((n, src.raw_dim))
            names = out[src.names_field]
            groups: dict[tuple, list[int]] = {}
            for i, key in enumerate(names):
                groups.setdefault(key, []).append(i)
            for key, rows in groups.items():
                index = {name: k for k, name in enumerate(key)}
                missing = [j for j in src.joints if j not in index]
                if missing:
                    raise self.fail(f"message {self.offset + rows[0]}: topic {src.topic}: joint(s) {missing} "
                                    f"not in the message's names {list(key)}")
                cols = [index[j] for j in src.joints]
                rows_a = np.asarray(rows)
                for f, fname in enumerate(src.fields):
                    arr = out[self.value_path(fname)]
                    if src.point_field and arr.shape[1] > len(key) and arr.shape[1] % len(key) == 0:
                        arr = arr[:, :len(key)]  # several points: the first one's
                    if arr.shape[1] != len(key):
                        raise self.fail(f"message {self.offset + rows[0]}: topic {src.topic}: field {fname} has "
                                        f"{arr.shape[1]} values for {len(key)} joint names")
                    values[rows_a, f * len(cols):(f + 1) * len(cols)] = arr[rows_a][:, cols]
            return src.finish(values)
        columns = []
        for f in src.fields:
            base, index = (f, None) if src.is_array else msgtypes.split_index(f)
            arr = np.asarray(out[base], dtype=np.float64)
            want = src.size if src.is_array else (None if index is None else index + 1)
            if want is not None and (arr.ndim != 2 or (arr.shape[1] != want if src.is_array else arr.shape[1] < want)):
                raise self.fail(f"message {self.offset}: topic {src.topic}: field {base} has "
                                f"{arr.shape[1] if arr.ndim == 2 else 1} values, the spec expects "
                                f"{'' if src.is_array else 'at least '}{want}")
            columns.append(arr if src.is_array else arr[:, index] if index is not None else arr)
        if src.is_array:
            return src.finish(np.concatenate(columns, axis=1))
        return src.finish(np.stack(columns, axis=1))

    def _vectors_one_by_one(self, log_times: np.ndarray) -> np.ndarray:
        values = np.empty((len(self.raws), self.src.dim))
        for i, raw in enumerate(self.raws):
            try:
                values[i] = self.src.to_vector(self.typestore.deserialize_cdr(raw, self.src.type))
            except MessageError as exc:
                raise self.fail(f"message {self.offset + i} at t={log_times[i] / 1e9:.6f} s: {exc}") from None
        return values

    def _stamps(self) -> np.ndarray:
        msgs = (self.typestore.deserialize_cdr(raw, self.src.type) for raw in self.raws)
        return np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in msgs], dtype=np.int64)


def _rate(times: np.ndarray) -> float:
    d = np.diff(times)
    d = d[d > 0]
    return float(1e9 / np.median(d)) if len(d) else float("nan")


class BagReader:
    """Reads one bag's spec topics; every error names the bag."""

    def __init__(self, path: Path, spec: TaskSpec, typestore, recover: bool = False,
                 decoding: tuple | None = None):
        self.path, self.spec, self.typestore, self.recover = path, spec, typestore, recover
        self.decoding = decoding  # cameras: (thread pool, its workers, scratch folder)
        self.recovered: dict | None = None  # an unfinished recording read with recover: why, and what was intact

    def fail(self, why: str) -> IngestError:
        return IngestError(f"bag {self.path}: {why}")

    def read(self) -> BagData:
        why = bagread.unfinished(self.path)
        if why and not self.recover:
            raise self.fail(f"{why}; `ingest --recover` reads what it holds and reports what was lost")
        self.recovered = {"why": why} if why else None
        try:
            try:
                reader = bagread.open_bag(self.path, self.typestore)
            except bagread.UnsupportedBag:  # rosbag2 file compression: rosbags' reader
                reader = AnyReader([self.path], default_typestore=self.typestore)
                reader.open()
        except Exception as exc:  # rosbags raises several types for corrupt or truncated files
            raise self.fail(f"cannot read ({type(exc).__name__}: {exc})") from None
        try:
            return self._read(reader)
        except (IngestError, MessageError):
            raise
        except Exception as exc:
            raise self.fail(f"cannot read ({type(exc).__name__}: {exc})") from None
        finally:
            reader.close()

    def _connections(self, reader, topic: str, msgtype: str, key: str):
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            have = ", ".join(sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})) or "none"
            raise self.fail(f"topic {topic} ({key}) is not in the bag; it has: {have}")
        for c in conns:
            if c.msgtype != msgtype:
                raise self.fail(f"topic {topic} ({key}) has type {c.msgtype}, the spec says {msgtype}")
        return conns

    def _batches(self, reader, conns):
        """Raw messages in batches: the fast readers of bagread where they
        apply, rosbags' reader otherwise (``self.reader_used`` says which)."""
        try:
            bagread.storage_files(self.path)
            self.reader_used = "oil"
            return bagread.read_batches(self.path, set(conns), self.recovered)
        except bagread.UnsupportedBag:
            self.reader_used = "rosbags"
        return ((conn.topic, [t], [raw]) for conn, t, raw in
                reader.messages(connections=[c for cs in conns.values() for c in cs]))

    def _stream(self, buffer: TopicBuffer, key: str, counts: Counts) -> Stream:
        src = buffer.src
        times, values = buffer.result()
        if not len(times):
            raise self.fail(f"topic {src.topic} ({key}) has no messages")
        keep = _order(times, values, counts)
        times, values = times[keep], values[keep]
        bad = ~np.all(np.isfinite(values), axis=1)
        if bad.any():
            first = int(np.argmax(bad))
            names = [n for n, ok in zip(src.names(), np.isfinite(values[first])) if not ok]
            if self.spec.on_nonfinite == "reject":
                raise self.fail(f"topic {src.topic} ({key}): {int(bad.sum())} message(s) with NaN or infinite values, "
                                f"first at t={times[first] / 1e9:.6f} s in {names} (on_nonfinite: drop to skip them)")
            counts.nonfinite_dropped += int(bad.sum())
            times, values = times[~bad], values[~bad]
        return Stream(times, values, _rate(times))

    def _tf_tree(self, typestore, raws: dict[str, list[bytes]]) -> TfTree:
        tree = TfTree()
        for topic, items in raws.items():
            for k, raw in enumerate(items):
                try:
                    tree.add_message(typestore.deserialize_cdr(raw, TF_MESSAGE), static=topic == "/tf_static")
                except Exception as exc:  # rosbags raises several types for corrupt messages
                    raise self.fail(f"topic {topic}: message {k} is corrupt ({type(exc).__name__}: {exc})") from None
        return tree

    def _tf_stream(self, tree: TfTree, src, key: str) -> Stream:
        """A frame's pose at every change of its path through the tree."""
        try:
            times, poses, fresh = tree.series(*src.frames)
        except TfError as exc:
            raise self.fail(f"{key}: {exc}") from None
        columns = [POSE_FIELDS.index(f) for f in src.fields]
        return Stream(times, src.finish(poses[:, columns]), _rate(times), fresh)

    def _events(self, typestore, raws: list[bytes]) -> list[Event]:
        topic = self.spec.episodes.topic
        names = ["event", "label", "outcome", "source", "seed"]
        try:
            out = BatchDecoder(typestore, EPISODE_EVENT, names).decode(raws)
        except CdrDecodeError as exc:
            raise self.fail(f"topic {topic}: message {exc.index} is corrupt: {exc}") from None
        except ValueError as exc:  # the bag's own EpisodeEvent lacks a field
            raise self.fail(f"topic {topic}: {exc}") from None
        columns = [out["header.stamp"].tolist()] + [
            out[n].tolist() if isinstance(out[n], np.ndarray) else out[n] for n in names]
        return [Event(*row) for row in zip(*columns)]

    def _read(self, reader) -> BagData:
        spec, counts = self.spec, Counts()
        if not reader.connections or sum(c.msgcount for c in reader.connections) == 0:
            raise self.fail("the bag is empty (no messages)")
        # Check every topic first, then read the bag once for all of them.
        wanted = [(src.topic, src.type, f"observation[{i}]") for i, src in enumerate(spec.observation)
                  if not src.is_tf]
        wanted.append((spec.action.topic, spec.action.type, "action"))
        if spec.reward is not None:
            wanted.append((spec.reward.topic, spec.reward.type, "reward"))
        if spec.episodes.source == "episode_events":
            wanted.append((spec.episodes.topic, EPISODE_EVENT, "episodes"))
        wanted += [(c.topic, c.type, f"camera {c.name}") for c in spec.cameras]
        conns = {topic: self._connections(reader, topic, msgtype, key) for topic, msgtype, key in wanted}
        if spec.tf_entries:  # frames' poses: /tf, /tf_static or both
            present = {c.topic for c in reader.connections}
            tf_topics = [t for t in TF_TOPICS if t in present]
            if not tf_topics:
                i = spec.observation.index(spec.tf_entries[0])
                raise self.fail(f"observation[{i}] (frame {'/'.join(spec.tf_entries[0].frames)}): the bag has "
                                f"neither /tf nor /tf_static")
            conns.update({t: self._connections(reader, t, TF_MESSAGE, "tf") for t in tf_topics})
        sources = {src.topic: (src, f"observation[{i}]") for i, src in enumerate(spec.observation) if not src.is_tf}
        sources[spec.action.topic] = (spec.action, "action")
        if spec.reward is not None:
            sources[spec.reward.topic] = (TopicFields(spec.reward.topic, spec.reward.type, (spec.reward.field,)), "reward")
        try:
            buffers = {t: TopicBuffer(src, reader.typestore, self.fail)
                       for t, (src, _) in sources.items()}
        except ValueError as exc:
            raise self.fail(str(exc)) from None
        event_raws: list[bytes] = []
        tf_raws: dict[str, list[bytes]] = {t: [] for t in TF_TOPICS}
        cameras = {}
        if spec.cameras:
            pool, workers, scratch = self.decoding
            cameras = {c.topic: frames.CameraBuffer(c, reader.typestore, pool, workers, scratch / f"{c.name}.bag.npy",
                                                    self.fail) for c in spec.cameras}
        for topic, times, raws in self._batches(reader, conns):
            if topic in buffers:
                buffers[topic].add(times, raws)
            elif topic in cameras:
                cameras[topic].add(list(times), list(raws))
            elif topic in tf_raws:
                tf_raws[topic] += raws
            else:
                event_raws += raws
        camera_streams = [cameras[c.topic].result() for c in spec.cameras]
        tree = self._tf_tree(reader.typestore, tf_raws) if spec.tf_entries else None
        obs = [self._tf_stream(tree, src, f"observation[{i}]") if src.is_tf else
               self._stream(buffers[src.topic], f"observation[{i}]", counts) for i, src in enumerate(spec.observation)]
        action = self._stream(buffers[spec.action.topic], "action", counts)
        reward = self._stream(buffers[spec.reward.topic], "reward", counts) if spec.reward is not None else None
        events = []
        if spec.episodes.source == "episode_events":
            events = self._events(reader.typestore, event_raws)
            if not events:
                raise self.fail(f"topic {spec.episodes.topic} (episodes) has no episode markers, "
                                f"and the spec takes episodes from them")
            # By time; at one time an END closes the episode before the next one STARTs.
            events.sort(key=lambda e: (e.stamp, e.event != END))
        times = [s.times for s in obs] + [action.times]
        message_counts = {}
        for c in reader.connections:
            message_counts[c.topic] = message_counts.get(c.topic, 0) + c.msgcount
        return BagData(self.path, obs, action, reward, events, int(min(t[0] for t in times)),
                       int(max(t[-1] for t in times)), counts, message_counts, self.reader_used, self.recovered,
                       camera_streams)


# --------------------------------------------------------------------------
# Episodes and samples.


@dataclass
class EpisodeSpan:
    start_ns: int
    end_ns: int  # exclusive for samples
    label: str
    outcome: str
    source: str = ""
    seed: int = -1


def episode_spans(bag: BagData, spec: TaskSpec, counts: Counts) -> list[EpisodeSpan]:
    if spec.episodes.source == "per_bag":
        return [EpisodeSpan(bag.start_ns, bag.end_ns + 1, spec.default_label, "")]
    if spec.episodes.source == "gap":
        t = bag.observations[0].times
        cuts = np.flatnonzero(np.diff(t) > spec.episodes.gap_s * 1e9)
        starts = [int(t[0])] + [int(t[c + 1]) for c in cuts]
        ends = [int(t[c]) + 1 for c in cuts] + [int(t[-1]) + 1]
        return [EpisodeSpan(s, e, spec.default_label, "") for s, e in zip(starts, ends)]
    spans, open_start = [], None
    for ev in bag.events:
        if ev.event == START:
            if open_start is not None:
                counts.incomplete_episodes += 1  # a START without END: the episode was cut
                spans.append(_span(open_start, ev.stamp, "unterminated", spec))
            open_start = ev
        elif ev.event == END and open_start is not None:
            spans.append(_span(open_start, ev.stamp, ev.outcome or "", spec))
            open_start = None
    if open_start is not None:
        counts.incomplete_episodes += 1
        spans.append(_span(open_start, bag.end_ns + 1, "unterminated", spec))
    return spans


def _span(start_event: Event, end_ns: int, outcome: str, spec: TaskSpec) -> EpisodeSpan:
    label = start_event.label if start_event.label in ("expert", "unlabelled") else spec.default_label
    return EpisodeSpan(start_event.stamp, end_ns, label, outcome, start_event.source, start_event.seed)


def sample_episode(bag: BagData, span: EpisodeSpan, spec: TaskSpec, counts: Counts) -> dict[str, np.ndarray] | None:
    """The transitions of one episode, aligned as the module docstring says."""
    period = int(round(1e9 / spec.rate_hz))
    # Every observation topic seen (at or after the episode's start, or before it: latched).
    t0 = max(span.start_ns, max(int(s.times[0]) for s in [*bag.observations, *bag.cameras]))
    if t0 >= span.end_ns:
        counts.empty_episodes += 1
        return None
    grid = t0 + period * np.arange((span.end_ns - 1 - t0) // period + 1, dtype=np.int64)
    parts, stale = [], np.zeros(len(grid), dtype=bool)
    for src, stream in zip(spec.observation, bag.observations):
        idx = np.searchsorted(stream.times, grid, side="right") - 1  # latest at or before t_k
        parts.append(stream.values[np.maximum(idx, 0)])
        if src.max_age_s is not None:
            fresh = stream.times if stream.fresh_times is None else stream.fresh_times
            stale |= (grid - fresh[np.maximum(idx, 0)]) > src.max_age_s * 1e9
    observations = spec.assemble(parts)
    camera_rows = {}
    for cam, stream in zip(spec.cameras, bag.cameras):
        idx = np.maximum(np.searchsorted(stream.times, grid, side="right") - 1, 0)
        camera_rows[cam.name] = idx
        if cam.max_age_s is not None:
            old = (grid - stream.times[idx]) > cam.max_age_s * 1e9
            stream.stats["stale_samples"] = stream.stats.get("stale_samples", 0) + int(old.sum())
            stale |= old
    nxt = grid + period
    a = np.searchsorted(bag.action.times, grid, side="left")  # first command at or after t_k
    a_end = np.searchsorted(bag.action.times, nxt, side="left")
    has_cmd = a < a_end
    counts.samples_without_command += int((~has_cmd).sum())
    counts.extra_commands += int(np.maximum(a_end - a - 1, 0).sum())
    actions = bag.action.values[np.minimum(a, len(bag.action.times) - 1)]
    if bag.reward is not None:
        csum = bag.reward_cumsum
        lo = np.searchsorted(bag.reward.times, grid, side="right")
        hi = np.searchsorted(bag.reward.times, nxt, side="right")
        rewards = csum[hi] - csum[lo]
    else:
        rewards = np.zeros(len(grid))
    counts.stale_samples += int(stale.sum())
    keep = has_cmd.copy()
    if spec.on_stale == "drop":
        counts.stale_dropped += int((stale & has_cmd).sum())
        keep &= ~stale
    if not keep.any():
        counts.empty_episodes += 1
        return None
    n = int(keep.sum())
    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    if span.outcome == "terminated":
        terminals[-1] = True
    else:
        timeouts[-1] = True
    return {"observations": observations[keep], "actions": actions[keep], "rewards": rewards[keep],
            "terminals": terminals, "timeouts": timeouts, "stale": stale[keep], "timestamps": grid[keep],
            "camera_rows": {name: rows[keep] for name, rows in camera_rows.items()}}


# --------------------------------------------------------------------------
# The whole ingest.


@contextlib.contextmanager
def _gc_paused():
    """Reading a bag makes a tuple and a bytes object per message, alive until
    their chunk is decoded, and the cyclic GC scans them again and again: with
    it on, fetching 161k sqlite3 rows took 0.20 s instead of 0.10 s. Reading
    makes no reference cycles, so the collector waits until it is done."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def ingest(inputs: Iterable[str | Path], spec: TaskSpec | str | Path, output: str | Path,
           progress: Callable[[str], None] | None = None, expert: Iterable[str | Path] = (),
           recover: bool = False, allow_outside_types: bool = False, backend=None) -> dict:
    """Bags -> dataset at ``output`` (written atomically). Returns the report.

    ``backend`` (``oil_nodes.compute``: a process pool or a Ray cluster) reads and samples
    the bags one task per bag, and this process merges them in the bags' order: the dataset
    is the one a local ingest writes. Specs with cameras are ingested here (their frames go
    through a scratch folder beside the output).

    A recording that did not finish (an mcap file without its footer, a rosbag2
    folder without metadata.yaml) is refused unless ``recover``: then every intact
    record is read, and the report's ``recovered`` says, per bag, how much was lost.

    Every episode of the ``expert`` bags is labelled expert (the user vouches
    for them), whatever their episode events say; the other bags' labels come
    from their START events or the spec's default."""
    inputs, expert = list(inputs), list(expert)
    expert_bags = resolve_bags(expert) if expert else []
    bags = resolve_bags(inputs) if inputs else []
    bags += [b for b in expert_bags if b not in bags]
    if not bags:
        raise IngestError("no bags given")
    if not isinstance(spec, TaskSpec):  # custom types the spec does not define come from the bags
        spec = TaskSpec.load(spec, bag_definitions=bag_definitions(bags), allow_outside_types=allow_outside_types)
    say = progress or (lambda _: None)
    output = Path(output)
    # Cameras: decoded on a thread pool, frames kept in a scratch folder beside the output until written.
    scratch = output.with_name(f".{output.name}.frames-{os.getpid()}")
    pool = None
    try:
        decoding = None
        if spec.cameras:
            shutil.rmtree(scratch, ignore_errors=True)
            scratch.mkdir(parents=True)
            pool, workers = frames.decode_pool()
            decoding = (pool, workers, scratch)
        distributed = backend if backend is not None and not spec.cameras and len(bags) > 1 else None
        return _ingest(bags, expert_bags, spec, output, say, recover, decoding, distributed)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        shutil.rmtree(scratch, ignore_errors=True)


@dataclass
class BagPart:
    """What one bag gives the dataset, before the merge numbers its episodes: the
    sampled episodes (arrays and their span), its counts, rates and provenance.
    ``bag`` (its streams) is kept only where its cameras are gathered in this process."""

    path: Path
    episodes: list[tuple[dict[str, np.ndarray], EpisodeSpan]]
    counts: Counts
    rates: list[tuple[str, float]]  # (topic, rate), as the spec lists them
    provenance: dict
    recovered: dict | None
    bag: BagData | None = None


def ingest_bag(path: Path, spec: TaskSpec, recover: bool = False, decoding: tuple | None = None,
               keep_bag: bool = False) -> BagPart:
    """Read and sample one bag (an ingest of many bags runs one of these per bag, anywhere,
    and ``merge_parts`` puts them together in the bags' order)."""
    # Bags without embedded definitions (older sqlite3) fall back to Jazzy's, pinned.
    with _gc_paused():
        bag = BagReader(path, spec, msgtypes.store_with(spec.custom_types()), recover, decoding).read()
    counts = Counts()
    counts.add(bag.counts)
    recovered = None
    if bag.recovered is not None:
        recovered = {"bag": str(path), **bag.recovered, "messages_read": sum(bag.message_counts.values()),
                     "read_ns": [bag.start_ns, bag.end_ns]}
    rates = [(src.topic, stream.rate_hz) for src, stream in zip(spec.observation, bag.observations)]
    rates.append((spec.action.topic, bag.action.rate_hz))
    provenance = {"bag": str(path), "reader": bag.reader_used,
                  "files": [{"name": f.name, "sha256": sha256_file(f), "bytes": f.stat().st_size}
                            for f in storage_files(path)],
                  "message_counts": bag.message_counts}
    episodes = []
    for span in episode_spans(bag, spec, counts):
        ep = sample_episode(bag, span, spec, counts)
        if ep is not None:
            episodes.append((ep, span))
    return BagPart(path, episodes, counts, rates, provenance, recovered, bag if keep_bag else None)


def _ingest_part(job: tuple) -> BagPart:
    """One bag of a distributed ingest (oil_nodes.compute): no cameras, nothing kept but the part."""
    path, spec, recover = job
    return ingest_bag(path, spec, recover)


def _ingest(bags: list[Path], expert_bags: list[Path], spec: TaskSpec, output: Path, say: Callable[[str], None],
            recover: bool, decoding: tuple | None, backend=None) -> dict:
    gatherer = frames.FrameGatherer(spec.cameras, decoding[2]) if decoding else None
    camera_stats: dict[str, list[dict]] = {c.name: [] for c in spec.cameras}
    sources: dict[str, tuple[tuple[int, int], Path]] = {}
    columns: dict[str, list[np.ndarray]] = {
        k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts", "stale", "timestamps")}
    episodes, provenance, counts, recovered = [], [], Counts(), []
    rates: dict[str, list[float]] = {}
    start = 0
    if backend is not None:  # one task per bag, anywhere; merged below in the bags' order
        parts: Iterable[BagPart] = backend.map(_ingest_part, [(path, spec, recover) for path in bags])
    else:
        parts = (ingest_bag(path, spec, recover, decoding, keep_bag=True) for path in bags)
    for b, part in enumerate(parts):
        path, bag = part.path, part.bag
        cameras = bag.cameras if bag is not None else []
        for stream in cameras:
            first = sources.setdefault(stream.cam.name, (stream.source, path))
            if first[0] != stream.source:
                raise IngestError(f"bag {path}: camera {stream.cam.name}: topic {stream.cam.topic} images are "
                                  f"{stream.source[0]}x{stream.source[1]}, bag {first[1]}'s "
                                  f"{first[0][0]}x{first[0][1]}; one camera must keep its size across the bags")
        readers = {s.cam.name: frames.RowReader(s.path) for s in cameras}
        counts.add(part.counts)
        if part.recovered is not None:
            recovered.append(part.recovered)
        for topic, rate in part.rates:
            rates.setdefault(topic, []).append(rate)
        provenance.append(part.provenance)
        n_before = len(episodes)
        for ep, span in part.episodes:
            for k in columns:
                columns[k].append(ep[k])
            for stream in cameras:
                gatherer.add(stream, readers[stream.cam.name], ep["camera_rows"][stream.cam.name])
            n = len(ep["rewards"])
            label = "expert" if path in expert_bags else span.label
            episodes.append(EpisodeInfo(len(episodes), start, n, label, float(ep["rewards"].sum()), span.outcome,
                                        span.source, span.seed, str(path)))
            start += n
        for stream in cameras:
            readers[stream.cam.name].close()
            stream.path.unlink()
            camera_stats[stream.cam.name].append(stream.stats)
        say(f"bag {b + 1}/{len(bags)} {path}: {len(episodes) - n_before} episode(s)")
    if not episodes:
        raise IngestError(f"no episode with transitions in {len(bags)} bag(s): check the episode markers and topics "
                          f"({counts.__dict__})")
    arrays = {k: np.concatenate(v) for k, v in columns.items()}
    report = make_report(spec, episodes, counts, rates, len(bags))
    if recovered:
        report["recovered"] = recovered
    if spec.cameras:
        report["cameras"] = {c.name: camera_report(c, camera_stats[c.name]) for c in spec.cameras}
    write_dataset(output, spec, arrays, episodes, provenance, report, gatherer.close() if gatherer else None)
    return report


def camera_report(cam, per_bag: list[dict]) -> dict:
    """One camera's figures over the bags: sums of counts, the median of rates."""
    def total(key: str) -> int:
        return int(sum(s.get(key, 0) for s in per_bag))

    frames_n = total("frames")
    decode_s = float(sum(s["decode_s"] for s in per_bag))
    rates = [s["rate_hz"] for s in per_bag if s["rate_hz"] is not None]
    return {"topic": cam.topic, "shape": list(cam.shape), "source": per_bag[0]["source"],
            "rate_hz": float(np.median(rates)) if rates else None, "expected_rate_hz": cam.rate_hz,
            "frames": frames_n, "dropped": total("dropped"), "late": total("late"),
            "stale_samples": total("stale_samples"), "out_of_order": total("out_of_order"),
            "duplicates": total("duplicates"), "decode_s": round(decode_s, 3),
            "decode_ms_per_frame": round(1e3 * decode_s / max(frames_n, 1), 3)}


def recovery_summary(rec: dict) -> str:
    """What an unfinished recording gave and lost, as far as its file tells."""
    t0, t1 = (t / 1e9 for t in rec["read_ns"])
    read = f"{rec['messages_read']} message(s) read, the spec's topics from t={t0:.3f} s to t={t1:.3f} s"
    if "lost_bytes" not in rec:  # a db3: rows are committed or not, the file keeps no trace of the others
        done = (f"sqlite {rec['sqlite_recovery']}"
                + (f" ({rec['torn_rows_dropped']} row(s) of it were in the file, uncommitted: not read)"
                   if rec.get("torn_rows_dropped") else "") + "; ") if "sqlite_recovery" in rec else ""
        return f"{read}; {done}rows not committed before the stop are lost (not countable)"
    if not rec["lost_bytes"]:
        return f"{read}; {rec['file']} ends between two records: what its writer had not written yet is lost (not countable)"
    lost = f"at least {rec['lost_bytes']} bytes of {rec['file']} lost"
    if "cut_chunk" in rec:
        c = rec["cut_chunk"]
        kind = "uncompressed" if c["compression"] == "none" else c["compression"]
        lost += (f" (the {kind} chunk it was cut in: {c['messages_read']} message(s) read from it, "
                 f"{c['bytes'] - c['bytes_read']} of its {c['bytes']} bytes of records lost")
        if "lost_messages_estimate" in rec:
            lost += f", about {rec['lost_messages_estimate']} message(s)"
        lost += f", up to t={rec['lost_until_ns'] / 1e9:.3f} s)"
    return f"{read}; {lost}"


def make_report(spec: TaskSpec, episodes: list[EpisodeInfo], counts: Counts, rates: dict, n_bags: int) -> dict:
    returns = np.array([e.episode_return for e in episodes])
    labels: dict[str, int] = {}
    for e in episodes:
        labels[e.label] = labels.get(e.label, 0) + 1
    return {
        "bags": n_bags,
        "episodes": len(episodes),
        "transitions": int(sum(e.length for e in episodes)),
        "labels": labels,
        "returns": {"min": float(returns.min()), "median": float(np.median(returns)), "max": float(returns.max())},
        "counts": dict(counts.__dict__),
        "rates_hz": {t: float(np.nanmedian(r)) if np.isfinite(r).any() else None for t, r in rates.items()},
        "spec_rate_hz": spec.rate_hz,
    }


def format_report(report: dict) -> str:
    r = report
    lines = [f"{r['episodes']} episode(s), {r['transitions']} transition(s) from {r['bags']} bag(s); labels "
             + ", ".join(f"{k} {v}" for k, v in sorted(r["labels"].items())),
             f"returns: min {r['returns']['min']:.3f}, median {r['returns']['median']:.3f}, max {r['returns']['max']:.3f}"]
    nonzero = {k: v for k, v in r["counts"].items() if v}
    lines.append("dropped/repaired: " + (", ".join(f"{k} {v}" for k, v in nonzero.items()) or "nothing"))
    lines.append(f"topic rates (spec {r['spec_rate_hz']:g} Hz): "
                 + ", ".join(f"{t} {v:.1f} Hz" if v else f"{t} n/a" for t, v in r["rates_hz"].items()))
    for name, c in r.get("cameras", {}).items():
        rate = f"{c['rate_hz']:.1f} Hz" if c["rate_hz"] else "rate n/a"
        lines.append(f"camera {name} ({c['topic']}, {c['source']} -> {'x'.join(map(str, c['shape']))}): {rate}, "
                     f"{c['frames']} frames, dropped {c['dropped']}, late {c['late']}, stale samples "
                     f"{c['stale_samples']}, decode {c['decode_ms_per_frame']:.2f} ms/frame")
    for rec in r.get("recovered", []):
        lines.append(f"recovered {rec['bag']}: {rec['why']}; {recovery_summary(rec)}")
    return "\n".join(lines)
