"""Columnar batch decoding of ROS 2 CDR messages into numpy arrays.

``BatchDecoder(typestore, msgtype, fields).decode(raws)`` turns a list of
serialized messages of ONE type, as rosbag2 stores them (4-byte CDR
encapsulation header, then the XCDR1 payload with every primitive aligned to
its size relative to the payload start), into one numpy column per requested
field, without building a Python object per message.

Why hand-written: no library decodes CDR batches into columns. rosbags has
per-message deserializers only (``Typestore.deserialize_cdr`` runs generated
code that builds one object per message and per nested message), the mcap
library's ROS 2 support (``mcap-ros2-support``) decodes each message into a
dynamic object as well, and the converters built on them (rosbags-dataframe
and the like) loop over those objects. This module is ROS-free (no rclpy).

How: most messages of a topic share one byte layout (same length, same
string and sequence lengths: the same joint names every message). The layout
of one message (the "template") is walked once with the type definitions
(``typestore.fielddefs``), giving the byte offset of every numeric leaf and
numeric sequence element and of every "structure byte" (the encapsulation
kind, every string/sequence length prefix, every string terminator).
Messages of the same length are stacked, a few MiB at a time (the stack stays
in cache), into a 2-D uint8 array; those whose structure bytes equal the
template's have exactly the template's layout (by induction over the walk:
each length prefix fixes where the next item lies), so each numeric field is
read for all of them at once through a strided view, compared a word at a
time. Messages that do not match try another template (up to
``MAX_TEMPLATES`` per chunk); what is left, and groups smaller than
``MIN_GROUP``, are decoded one at a time (``stats["slow"]``, about rosbags'
speed). The walk is Python code generated once per type (like rosbags'
deserializers), in two modes from one generator: "layout" (offsets, for the
template) and "values" (for the per-message path), so the paths cannot
disagree. Strings are decoded once per distinct byte pattern, not per
message.

Correctness reference: ``typestore.deserialize_cdr``; values are equal bit for
bit (floats are widened to float64, integers to int64, uint64 stays uint64).
Alignment here is always the true one (``pos`` rounded up to the primitive's
size); rosbags skips padding only where it has proved ``pos`` already
aligned, so both give the same offsets. Validation matches rosbags' checks
where they affect the values: encapsulation kind, bounds of every read,
string length >= 1 with a NUL terminator, sequence counts that fit the
remaining bytes and ``typestore.max_sequence_length``, at most 3 trailing
bytes. Not checked: UTF-8 validity of strings that were not requested (the
requested ones are decoded strictly).

Two parts: the plan of one type and field list (oil_nodes.cdr_plan: the
catalogue of leaves, the requested slots, the compiled walks) is made once;
BatchDecoder, here, runs it over batches (length groups, chunks, templates,
the vectorized reads, the columns).
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from oil_nodes.cdr_plan import CdrDecodeError, DecodePlan

__all__ = ["BatchDecoder", "CdrDecodeError", "CdrTemplate", "RaggedFieldError"]

MIN_GROUP = 8  # smaller same-layout groups are decoded per message (numpy overhead)
MAX_TEMPLATES = 16  # layouts tried per chunk before the rest go per message
CHUNK_BYTES = 4 << 20  # same-length messages are stacked this many bytes at a time


class RaggedFieldError(ValueError):
    """A numeric sequence field does not have the same length in every message."""

    def __init__(self, msgtype: str, field: str, lengths: dict[int, tuple[int, int]]):
        found = ", ".join(f"{k} ({n} messages, first at index {i})" for k, (n, i) in sorted(lengths.items()))
        super().__init__(f"{msgtype} field {field!r} changes length across messages: lengths found {found}")
        self.msgtype = msgtype
        self.field = field
        self.lengths = {k: n for k, (n, _) in lengths.items()}


class BatchDecoder:
    """Decode many CDR messages of one type into numpy columns.

    ``fields`` are dotted paths of leaves ("point.x", "position",
    "header.frame_id", "name", "layout.dim.size"). A path through a sequence
    or array (of numbers or of messages) is flattened in wire order.

    ``decode(raws)`` returns a dict keyed by field path:

    - numeric leaf on a path without arrays/sequences: shape [N]
    - numeric leaf under arrays/sequences: [N, K]; a sequence whose length K
      changes across messages raises ``RaggedFieldError`` (a ValueError)
    - dtype: float64 for floats, int64 for integers (uint64 stays uint64),
      bool for bool; ``keep_dtype=True`` keeps the wire dtype instead
    - string leaf: list of N str, or of N tuples of str under arrays/sequences,
      decoded once per distinct byte pattern; ``self.distinct[field]`` maps
      each value of the last batch to its message count
    - a path to a builtin_interfaces Time/Duration message: int64 nanoseconds [N]
    - always "header.stamp" (int64 nanoseconds [N]) when the type starts with
      a std_msgs/Header

    A truncated or corrupt message raises ``CdrDecodeError`` (a ValueError
    with ``.index`` and ``.msgtype``); an unknown field path raises ValueError
    at construction, naming the type and listing the valid paths.

    ``stats`` counts, over all calls, messages decoded vectorized ("fast"),
    per message ("slow"), the layouts walked ("layouts") and "batches".
    """

    def __init__(self, typestore: Any, msgtype: str, fields: list[str] | tuple[str, ...], *, keep_dtype: bool = False):
        self.plan = DecodePlan(typestore, msgtype, fields, keep_dtype=keep_dtype)
        self.typestore = typestore
        self.msgtype = msgtype
        self.fields = self.plan.fields
        self.keep_dtype = keep_dtype
        self.stats = {"fast": 0, "slow": 0, "layouts": 0, "batches": 0}
        self.distinct: dict[str, dict[Any, int]] = {}

    def _fast_group(self, M, layout, gidx, num_pieces, str_pieces):
        """Read every requested leaf of the rows of M (all with ``layout``)."""
        n = M.shape[0]
        for s in self.plan.num_slots:
            runs = layout.runs[s]
            size = self.plan.wire_size(s)
            k = sum(c for _, c in runs)
            if k == 0:
                vals = np.empty((n, 0), dtype=self.plan.out_dtype(s))
            else:
                dt = self.plan.wire_dtype(s, layout.little)
                if len(runs) == 1:
                    o = runs[0][0]
                    block = M[:, o : o + k * size]
                else:
                    bidx = np.concatenate([np.arange(o, o + c * size) for o, c in runs if c])
                    block = np.ascontiguousarray(M[:, bidx])
                vals = self.plan.convert(block.view(dt), s)
            num_pieces[s].append((gidx, vals))
        for s in self.plan.str_slots:
            ranges = layout.strs[s]
            lens = [e - b for b, e in ranges]
            ranges = [(b, e) for b, e in ranges if e > b]
            if not ranges or _rows_equal(M, ranges, M[0]).all():
                row = M[0]
                blob = b"".join(row[b:e].tobytes() for b, e in ranges)
                patterns = [self.plan.strings(blob, lens, s, _first(gidx, 0))]
                inverse = None
            else:
                bidx = np.concatenate([np.arange(b, e) for b, e in ranges])
                R = M[:, bidx]
                width = R.shape[1]
                keys = np.ascontiguousarray(R).view(np.dtype((np.void, width))).ravel()
                uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
                patterns = [self.plan.strings(u.tobytes(), lens, s, _first(gidx, f)) for u, f in zip(uniq, first)]
                inverse = inverse.ravel()
            str_pieces[s].append((gidx, n, patterns, inverse))

    def _slow_one(self, raw, index, out):
        """Per-message path: append this message's values to ``out[slot]``."""
        if not isinstance(raw, bytes):
            raw = bytes(raw)
        self.plan.run("values", raw, index, out)

    def _chunk(self, craws, cidx, L, slow, num_pieces, str_pieces):
        """Decode same-length messages ``craws`` (batch positions ``cidx``: slice or index array)."""
        n = len(craws)
        M = np.frombuffer(b"".join(craws), dtype=np.uint8).reshape(n, L)
        remaining = None  # None: all rows of M
        tries = 0
        while True:
            rows = np.arange(n) if remaining is None else remaining
            first = int(rows[0])
            layout = self.plan.layout(craws[first], _first(cidx, first))
            self.stats["layouts"] += 1
            tries += 1
            ok = _rows_equal(M, layout.struct, layout.row)
            if remaining is not None:
                ok = ok[remaining]
            nok = int(ok.sum())
            if remaining is None and nok == n:
                self._fast_group(M, layout, cidx, num_pieces, str_pieces)
                self.stats["fast"] += n
                return
            matched = rows[ok]
            rest = rows[~ok]
            if nok >= MIN_GROUP:
                self._fast_group(M[matched], layout, _take(cidx, matched), num_pieces, str_pieces)
                self.stats["fast"] += nok
            else:
                for r in matched.tolist():
                    slow(_first(cidx, r))
            if not len(rest):
                return
            if tries >= MAX_TEMPLATES or len(rest) < MIN_GROUP:
                for r in rest.tolist():
                    slow(_first(cidx, r))
                return
            remaining = rest

    def decode(self, raws) -> dict[str, np.ndarray | list]:
        """Decode a batch (list of bytes / memoryview). See the class docstring."""
        N = len(raws)
        self.stats["batches"] += 1
        nslots = len(self.plan.slots)
        num_pieces = [[] for _ in range(nslots)]
        str_pieces = [[] for _ in range(nslots)]
        slow_idx: list[int] = []
        slow_out = [[] for _ in range(nslots)]

        def slow(i):
            self._slow_one(raws[i], i, slow_out)
            slow_idx.append(i)

        if N:
            lens = np.fromiter(map(len, raws), dtype=np.int64, count=N)
            if (lens == lens[0]).all():
                groups = [(int(lens[0]), None)]
            else:
                order = np.argsort(lens, kind="stable")
                sl = lens[order]
                cuts = np.flatnonzero(np.diff(sl)) + 1
                groups = [(int(lens[g[0]]), g) for g in np.split(order, cuts)]
            for L, gidx in groups:
                ng = N if gidx is None else len(gidx)
                if ng < MIN_GROUP:
                    for i in range(ng) if gidx is None else gidx.tolist():
                        slow(i)
                    continue
                # chunks of a few MiB: the stacked array stays in cache (2-3x faster than one big one)
                nchunks = -(-ng * L // CHUNK_BYTES)
                bounds = np.linspace(0, ng, nchunks + 1).astype(int).tolist() if nchunks > 1 else [0, ng]
                for c0, c1 in zip(bounds[:-1], bounds[1:]):
                    if gidx is None:
                        cidx = slice(c0, c1)
                        craws = raws if (c0, c1) == (0, N) else raws[c0:c1]
                    else:
                        cidx = gidx[c0:c1]
                        craws = [raws[i] for i in cidx.tolist()]
                    self._chunk(craws, cidx, L, slow, num_pieces, str_pieces)
            self.stats["slow"] += len(slow_idx)

        sidx_arr = np.array(slow_idx, dtype=np.intp)
        columns: dict[int, Any] = {}
        self.distinct = {}
        for s in self.plan.num_slots:
            columns[s] = self._assemble_num(s, N, num_pieces[s], sidx_arr, slow_out[s])
        for s in self.plan.str_slots:
            columns[s], counts = self._assemble_str(s, N, str_pieces[s], slow_idx, slow_out[s])
            self.distinct[self.plan.slots[s]] = counts

        out: dict[str, np.ndarray | list] = {}
        for key, kind, ref in self.plan.outputs:
            if kind == "leaf":
                out[key] = columns[ref]
            else:
                sec, nsec = columns[ref[0]], columns[ref[1]]
                out[key] = sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64)
        return out

    def _assemble_num(self, s, N, pieces, sidx_arr, slow_vals):
        dtype = self.plan.out_dtype(s)
        scalar = self.plan.slot_scalar[s]
        if slow_vals:
            if scalar:
                arr = np.array(slow_vals, dtype=dtype).reshape(-1, 1)
                pieces = [*pieces, (sidx_arr, arr)]
            else:
                by_len: dict[int, list[int]] = {}
                for j, v in enumerate(slow_vals):
                    by_len.setdefault(len(v), []).append(j)
                for k, js in by_len.items():
                    arr = np.array([slow_vals[j] for j in js], dtype=dtype).reshape(len(js), k)
                    pieces = [*pieces, (sidx_arr[js], arr)]
        if not pieces:
            k = 1 if scalar else (self.plan.slot_static[s] or 0)
            return np.empty((0,) if scalar else (0, k), dtype=dtype)
        lengths: dict[int, tuple[int, int]] = {}
        for idx, vals in pieces:
            k = vals.shape[1]
            first = idx.start if isinstance(idx, slice) else int(idx.min())
            n_, f_ = lengths.get(k, (0, first))
            lengths[k] = (n_ + vals.shape[0], min(f_, first))
        if len(lengths) > 1:
            raise RaggedFieldError(self.msgtype, self.plan.slots[s], lengths)
        (k,) = lengths
        if len(pieces) == 1 and isinstance(pieces[0][0], slice) and pieces[0][0] == slice(0, N):
            vals = pieces[0][1]
            return vals[:, 0].copy() if scalar else vals
        col = np.empty((N, k), dtype=dtype)
        for idx, vals in pieces:
            col[idx] = vals
        return col[:, 0].copy() if scalar else col

    def _assemble_str(self, s, N, pieces, slow_idx, slow_vals):
        counts: Counter = Counter()
        if all(p[3] is None for p in pieces) and len({p[2][0] for p in pieces}) == 1 and not slow_vals and pieces:
            value = pieces[0][2][0]
            counts[value] = N
            return [value] * N, dict(counts)
        col: list = [None] * N
        for idx, n, patterns, inverse in pieces:
            if inverse is None:
                vals = [patterns[0]] * n
                counts[patterns[0]] += n
            else:
                vals = [patterns[j] for j in inverse.tolist()]
                for p, c in zip(patterns, np.bincount(inverse, minlength=len(patterns)).tolist()):
                    counts[p] += c
            if isinstance(idx, slice):
                col[idx] = vals
            else:
                for i, v in zip(idx.tolist(), vals):
                    col[i] = v
        cache: dict[Any, Any] = {}
        scalar = self.plan.slot_scalar[s]
        for i, v in zip(slow_idx, slow_vals):
            key = v if scalar else tuple(v)
            value = cache.get(key)
            if value is None:
                blobs = [key] if scalar else key
                value = cache[key] = self.plan.strings(b"".join(blobs), [len(b) for b in blobs], s, i)
            col[i] = value
            counts[value] += 1
        return col, dict(counts)

    @property
    def valid_fields(self) -> list[str]:
        """Every leaf path of the type (what ``fields`` may name), plus Time/Duration paths."""
        return self.plan.valid_fields


_WORDS = ((8, np.dtype(np.uint64)), (4, np.dtype(np.uint32)), (2, np.dtype(np.uint16)), (1, np.dtype(np.uint8)))


def _rows_equal(M, ranges, row):
    """Bool [n]: rows of M equal ``row`` on the byte ranges, compared a word at a time."""
    ok = np.ones(M.shape[0], dtype=bool)
    for a, b in ranges:
        p = a
        while p < b:
            w, dt = next((w, dt) for w, dt in _WORDS if b - p >= w)  # the widest word that fits
            ok &= M[:, p : p + w].view(dt)[:, 0] == row[p : p + w].view(dt)[0]
            p += w
    return ok


def _first(idx, j):
    """Batch position of row j of a chunk whose positions are ``idx`` (slice or array)."""
    return idx.start + int(j) if isinstance(idx, slice) else int(idx[j])


def _take(idx, rows):
    return rows + idx.start if isinstance(idx, slice) else idx[rows]


def _byte_positions(plan: DecodePlan, layout: Any, slot: int) -> np.ndarray:
    """[occurrences, wire size]: the byte positions of a numeric slot's every value in one message."""
    size = plan.wire_size(slot)
    starts = [o + k * size for o, count in layout.runs[slot] for k in range(count)]
    return np.add.outer(np.asarray(starts, dtype=np.intp), np.arange(size))


class CdrTemplate:
    """Serialize messages of one fixed layout (the same strings and sequence lengths every time,
    as a simulator's /tf: the same frames each step) by writing numbers into a copy of one
    serialized message. The byte offsets are the decoder's own layout walk of ``template``, so
    writing and reading cannot disagree. ``fill({field: values})`` takes each numeric field's
    values in wire order (one per occurrence, as BatchDecoder returns them) and gives the bytes.

    Why by hand: rclpy and rosbags serialize from message objects, and a ten-transform
    TFMessage's objects cost more to fill and convert each control step than these writes
    (measured on a loaded 2-core machine: rclpy's serialize 125 µs, this fill 64 µs)."""

    def __init__(self, typestore: Any, msgtype: str, template: bytes, fields: list[str] | tuple[str, ...]):
        plan = DecodePlan(typestore, msgtype, fields, keep_dtype=True)
        template = bytes(template)
        template = template[:plan.end(template)]
        layout = plan.layout(template, 0)
        self.buf = np.frombuffer(template, dtype=np.uint8).copy()
        self.index: dict[str, tuple[np.ndarray, np.dtype]] = {}
        for field, _, slot in plan.outputs:
            if field not in plan.fields or slot not in plan.num_slots:
                continue  # the header stamp added for a decoder, or a string: fixed in the template
            self.index[field] = (_byte_positions(plan, layout, slot), plan.wire_dtype(slot, layout.little))
        self._order, self._where = (), np.empty(0, dtype=np.intp)
        unknown = set(fields) - set(self.index)
        if unknown:
            raise ValueError(f"{msgtype}: {sorted(unknown)} are not numeric fields a template can fill")

    def fill(self, values: dict[str, Any]) -> bytes:
        fields = tuple(values)
        if fields != self._order:  # the byte positions of these fields, in this order, made once
            self._order = fields
            self._where = np.concatenate([self.index[f][0].ravel() for f in fields])
        self.buf[self._where] = np.concatenate(
            [np.ascontiguousarray(v, dtype=self.index[f][1]).reshape(-1).view(np.uint8) for f, v in values.items()])
        return self.buf.tobytes()


class LayoutReader:
    """Read ``fields`` from messages one at a time (a live subscription's bytes), by byte offsets
    alone while they keep the layout of one seen before: CdrTemplate's reading twin. A message is
    walked in full (and checked, as BatchDecoder checks) when its length is new or its structure
    bytes or string contents differ from the last one of that length; otherwise only its numbers
    are read. ``read(raw)`` gives {field: values}: each numeric field's values in wire order (one
    per occurrence, as CdrTemplate.fill takes them), a string field's as a list, a stamp as
    integer nanoseconds.

    Why: a simulated arm's /tf (the same twelve frames every control step) took 80 µs a message
    to deserialize with rosbags, in a loop that waits for every step; this reads it in 20 µs."""

    def __init__(self, typestore: Any, msgtype: str, fields: list[str] | tuple[str, ...]):
        self.plan = DecodePlan(typestore, msgtype, fields)
        self._known: dict[int, tuple] = {}  # message length -> (checked byte positions, their bytes, reads)

    def _learn(self, raw: bytes) -> tuple:
        plan = self.plan
        layout = plan.layout(raw, 0)
        row = layout.row
        ranges = [*layout.struct, *(r for s in plan.str_slots for r in layout.strs[s])]
        checked = np.concatenate([np.arange(a, b, dtype=np.intp) for a, b in ranges]) if ranges else np.empty(0, np.intp)
        reads: dict[int, Any] = {}
        for s in plan.num_slots:
            reads[s] = (_byte_positions(plan, layout, s), plan.wire_dtype(s, layout.little), plan.out_dtype(s))
        for s in plan.str_slots:
            reads[s] = [bytes(row[a:b]).decode() for a, b in layout.strs[s]]
        known = self._known[len(raw)] = (checked, row[checked].copy(), reads)
        return known

    def read(self, raw: bytes) -> dict[str, Any]:
        row = np.frombuffer(raw, dtype=np.uint8)
        known = self._known.get(len(raw))
        if known is None or not np.array_equal(row[known[0]], known[1]):
            known = self._learn(raw)
        slots = {}
        for s, how in known[2].items():
            slots[s] = how if isinstance(how, list) else row[how[0]].view(how[1]).reshape(-1).astype(how[2])
        out: dict[str, Any] = {}
        for key, kind, ref in self.plan.outputs:
            if kind == "leaf":
                out[key] = slots[ref]
            else:
                out[key] = slots[ref[0]].astype(np.int64) * 1_000_000_000 + slots[ref[1]].astype(np.int64)
        return out
