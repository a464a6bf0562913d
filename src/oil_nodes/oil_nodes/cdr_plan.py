"""The decoding plan of one message type and field list: what BatchDecoder does to every message.

Made once per (type, fields) from the type definitions (``typestore.fielddefs``):
the catalogue of the type's leaves, the requested fields resolved to slots
(one per leaf read), the type tree with those slots tagged, and the walk of
one message compiled from it, in two modes ("layout": the byte offsets of a
template; "values": one message's values, the per-message path). The
executor, ``oil_nodes.cdr.BatchDecoder``, runs it over batches.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype

# base type: (wire size = alignment, struct code, numpy code, output kind)
# output kind: "f" float64, "i" int64, "u" uint64, "b" bool. Codes follow
# rosbags.serde.primitives (byte is signed, char unsigned).
_BASES: dict[str, tuple[int, str, str, str]] = {
    "bool": (1, "?", "u1", "b"),
    "byte": (1, "b", "i1", "i"),
    "char": (1, "B", "u1", "i"),
    "int8": (1, "b", "i1", "i"),
    "uint8": (1, "B", "u1", "i"),
    "int16": (2, "h", "i2", "i"),
    "uint16": (2, "H", "u2", "i"),
    "int32": (4, "i", "i4", "i"),
    "uint32": (4, "I", "u4", "i"),
    "int64": (8, "q", "i8", "i"),
    "uint64": (8, "Q", "u8", "u"),
    "float32": (4, "f", "f4", "f"),
    "float64": (8, "d", "f8", "f"),
    "float128": (16, "", "", ""),  # laid out, never decoded (rosbags cannot either)
}
_OUT_DTYPE = {"f": np.dtype(np.float64), "i": np.dtype(np.int64), "u": np.dtype(np.uint64), "b": np.dtype(bool)}
_TIME_TYPES = {"builtin_interfaces/msg/Time", "builtin_interfaces/msg/Duration"}
_HEADER = "std_msgs/msg/Header"

# node kinds of the compiled type tree (tuples, for a fast walk)
_NUM, _STR, _STRUCT, _ARR, _SEQ = range(5)

_U32 = {True: struct.Struct("<I").unpack_from, False: struct.Struct(">I").unpack_from}


class CdrDecodeError(ValueError):
    """A message is truncated or corrupt. ``index`` is its position in the batch."""

    def __init__(self, msgtype: str, index: int, reason: str):
        super().__init__(f"{msgtype} message {index} is truncated or corrupt: {reason}")
        self.msgtype = msgtype
        self.index = index
        self.reason = reason


class _Corrupt(Exception):
    pass


class _Layout:
    """Byte layout of one message: where each requested leaf lies, and its structure bytes."""

    __slots__ = ("little", "runs", "strs", "struct", "row")

    def __init__(self, little, runs, strs, struct_ranges, row):
        self.little = little
        self.runs = runs  # per slot: [(abs offset, count)] for numeric slots
        self.strs = strs  # per slot: [(abs start, abs end)] of string contents (no NUL)
        self.struct = struct_ranges  # merged [(abs start, abs end)] of the structure bytes
        self.row = row  # this message as a uint8 array


class DecodePlan:
    """How to read ``fields`` (dotted leaf paths, see BatchDecoder) from a message of ``msgtype``.

    An unknown field path raises ValueError here, naming the type and listing
    the valid paths; a message that does not fit raises CdrDecodeError.
    """

    def __init__(self, typestore: Any, msgtype: str, fields: list[str] | tuple[str, ...], *, keep_dtype: bool = False):
        if msgtype not in typestore.fielddefs:
            raise ValueError(f"message type {msgtype!r} is not in the type store")
        self.typestore = typestore
        self.msgtype = msgtype
        self.fields = list(fields)
        self.keep_dtype = keep_dtype
        self.max_seq = int(getattr(typestore, "max_sequence_length", 2**32))

        # pass 1: catalogue every leaf and message path of the type
        self.leaves: dict[str, tuple[str, bool, int | None]] = {}  # path -> (base, scalar, static count)
        self.messages: dict[str, tuple[str, bool]] = {}  # path -> (msgtype, scalar)
        self._build(msgtype, "", {}, True, 1, catalogue=True, depth=0)

        # resolve requested fields to slots (one slot per leaf to read)
        self.slots: list[str] = []  # slot -> leaf path
        want: dict[str, int] = {}
        self.outputs: list[tuple[str, str, Any]] = []  # (key, "leaf"|"time", slot or (sec, nsec))

        def slot(path: str) -> int:
            if path not in want:
                want[path] = len(self.slots)
                self.slots.append(path)
            return want[path]

        fdefs = typestore.fielddefs[msgtype][1]
        has_header = bool(fdefs) and fdefs[0][0] == "header" and tuple(fdefs[0][1]) == (Nodetype.NAME, _HEADER)
        requested = list(self.fields)
        if has_header and "header.stamp" not in requested:
            requested.append("header.stamp")
        for path in requested:
            if path in self.leaves:
                base = self.leaves[path][0]
                if base == "float128":
                    raise ValueError(f"{msgtype} field {path!r} is float128, which is not supported")
                self.outputs.append((path, "leaf", slot(path)))
            elif path in self.messages and self.messages[path][0] in _TIME_TYPES and self.messages[path][1]:
                self.outputs.append((path, "time", (slot(path + ".sec"), slot(path + ".nanosec"))))
            elif path in self.messages:
                sub = [p for p in self.leaves if p.startswith(path + ".")]
                raise ValueError(
                    f"{msgtype} field {path!r} is a message ({self.messages[path][0]}), not a leaf; "
                    f"request its fields: {_brief(sub)}"
                )
            else:
                raise ValueError(f"{msgtype} has no field {path!r}; valid fields: {_brief(list(self.leaves))}")

        # pass 2: the type tree with requested leaves tagged by slot
        self.root = self._build(msgtype, "", want, True, 1, catalogue=False, depth=0)
        self.slot_base = [self.leaves[p][0] for p in self.slots]
        self.slot_scalar = [self.leaves[p][1] for p in self.slots]
        self.slot_static = [self.leaves[p][2] for p in self.slots]
        self.num_slots = [i for i, b in enumerate(self.slot_base) if b != "string"]
        self._walkers: dict[tuple[str, bool], Any] = {}
        self.str_slots = [i for i, b in enumerate(self.slot_base) if b == "string"]

    # ------------------------------------------------------------------ type tree

    def _build(self, typename, prefix, want, scalar, count, *, catalogue, depth):
        if depth > 64:
            raise ValueError(f"{self.msgtype}: type nesting too deep (recursive definition of {typename}?)")
        if typename not in self.typestore.fielddefs:
            raise ValueError(f"{self.msgtype}: nested type {typename!r} is not in the type store")
        children = []
        for name, desc in self.typestore.fielddefs[typename][1]:
            children.append(self._node(desc, prefix + name, want, scalar, count, catalogue=catalogue, depth=depth))
        return (_STRUCT, tuple(children))

    def _node(self, desc, path, want, scalar, count, *, catalogue, depth):
        kind = desc[0]
        if kind == Nodetype.BASE:
            base = desc[1][0]
            if base != "string" and base not in _BASES:
                raise ValueError(f"{self.msgtype} field {path!r} has unsupported type {base!r}")
            if catalogue:
                self.leaves[path] = (base, scalar, count)
            slot = want.get(path, -1)
            if base == "string":
                return (_STR, slot)
            return (_NUM, slot, _BASES[base][0])
        if kind == Nodetype.NAME:
            if catalogue:
                self.messages[path] = (desc[1], scalar)
            return self._build(desc[1], path + ".", want, scalar, count, catalogue=catalogue, depth=depth + 1)
        if kind == Nodetype.ARRAY:
            sub, length = desc[1]
            static = None if count is None else count * length
            return (_ARR, self._node(sub, path, want, False, static, catalogue=catalogue, depth=depth), int(length))
        if kind == Nodetype.SEQUENCE:
            sub = desc[1][0]
            return (_SEQ, self._node(sub, path, want, False, None, catalogue=catalogue, depth=depth))
        raise ValueError(f"{self.msgtype} field {path!r} has unknown node type {kind!r}")

    # ------------------------------------------------------------------ layout walk

    def walker(self, mode, little):
        """Compiled walk of one message, generated from the type tree (cached).

        ``mode="layout"``: ``f(raw, plen) -> (end, runs, strs, struct)``, the byte
        offsets of the requested leaves and the structure byte ranges (template).
        ``mode="values"``: ``f(raw, plen, out) -> end`` appends the requested values
        of the message to ``out[slot]`` (per-message path). Both come from this one
        generator, so the two paths cannot disagree on the layout. Positions are
        payload-relative (CDR alignment); recorded offsets are absolute (+4).
        Reads past the end raise struct.error, string and sequence lengths are
        checked explicitly, skipped bytes by the caller (``end <= plen``).
        """
        key = (mode, little)
        if key in self._walkers:
            return self._walkers[key]
        e = "<" if little else ">"
        lines: list[str] = []
        env: dict[str, Any] = {"_Corrupt": _Corrupt, "u32": _U32[little], "max_seq": self.max_seq,
                               "unpack_from": struct.unpack_from}
        layout = mode == "layout"
        nslots = len(self.slots)

        def emit(ind, text):
            lines.append("    " * ind + text)

        def align(ind, size, cond=""):
            if size > 1:
                emit(ind, f"{cond}pos = (pos + {size - 1}) & -{size}")

        def sink(slot):  # where values of a slot go
            return f"out[{slot}]" if self.slot_scalar[slot] else f"A{slot}"

        def gen(node, ind, depth):
            kind = node[0]
            if kind == _NUM:
                slot, size = node[1], node[2]
                align(ind, size)
                if slot >= 0:
                    if layout:
                        emit(ind, f"R{slot}.append((pos + 4, 1))")
                    else:
                        env[f"U{slot}"] = struct.Struct(e + _BASES[self.slot_base[slot]][1]).unpack_from
                        emit(ind, f"{sink(slot)}.append(U{slot}(raw, pos + 4)[0])")
                emit(ind, f"pos += {size}")
            elif kind == _STR:
                slot = node[1]
                emit(ind, "pos = (pos + 3) & -4")
                emit(ind, "n = u32(raw, pos + 4)[0]")
                emit(ind, "end = pos + 4 + n")
                emit(ind, "if n < 1 or end > plen: raise _Corrupt(f'invalid string length {n} at payload offset {pos}')")
                emit(ind, "if raw[end + 3]: raise _Corrupt(f'missing string terminator at payload offset {end - 1}')")
                if layout:
                    emit(ind, "S.append((pos + 4, pos + 8))")
                    emit(ind, "S.append((end + 3, end + 4))")
                    if slot >= 0:
                        emit(ind, f"T{slot}.append((pos + 8, end + 3))")
                elif slot >= 0:
                    emit(ind, f"{sink(slot)}.append(raw[pos + 8 : end + 3])")
                emit(ind, "pos = end")
            elif kind == _STRUCT:
                for child in node[1]:
                    gen(child, ind, depth)
                if not node[1]:
                    emit(ind, "pass")
            elif kind == _ARR or kind == _SEQ:
                elem = node[1]
                if kind == _ARR:
                    count = str(node[2])
                else:
                    count = f"c{depth}"
                    minsize = elem[2] if elem[0] == _NUM else 5 if elem[0] == _STR else 1
                    emit(ind, "pos = (pos + 3) & -4")
                    emit(ind, f"{count} = u32(raw, pos + 4)[0]")
                    emit(ind, f"if {count} > max_seq or pos + 4 + {count} * {minsize} > plen: "
                              f"raise _Corrupt(f'invalid sequence length {{{count}}} at payload offset {{pos}}')")
                    if layout:
                        emit(ind, "S.append((pos + 4, pos + 8))")
                    emit(ind, "pos += 4")
                if elem[0] == _NUM:
                    slot, size = elem[1], elem[2]
                    align(ind, size, "" if kind == _ARR else f"if {count}: ")
                    if slot >= 0:
                        if layout:
                            emit(ind, f"R{slot}.append((pos + 4, {count}))")
                        else:
                            code = _BASES[self.slot_base[slot]][1]
                            if kind == _ARR:
                                env[f"U{slot}_{count}"] = struct.Struct(f"{e}{count}{code}").unpack_from
                                emit(ind, f"A{slot}.extend(U{slot}_{count}(raw, pos + 4))")
                            else:
                                emit(ind, f"A{slot}.extend(unpack_from('{e}%d{code}' % {count}, raw, pos + 4))")
                    emit(ind, f"pos += {count} * {size}")
                else:
                    emit(ind, f"for _ in range({count}):")
                    gen(elem, ind + 1, depth + 1)

        if layout:
            emit(0, "def walk(raw, plen):")
            for s_ in range(nslots):
                emit(1, f"R{s_} = []; T{s_} = []")
            emit(1, "S = [(0, 2)]")
        else:
            emit(0, "def walk(raw, plen, out):")
            for s_ in self.num_slots + self.str_slots:
                if not self.slot_scalar[s_]:
                    emit(1, f"A{s_} = []")
        emit(1, "pos = 0")
        gen(self.root, 1, 0)
        if layout:
            runs = ", ".join(f"R{s_}" for s_ in range(nslots))
            strs = ", ".join(f"T{s_}" for s_ in range(nslots))
            emit(1, f"return pos, [{runs}], [{strs}], S")
        else:
            for s_ in self.num_slots + self.str_slots:
                if not self.slot_scalar[s_]:
                    emit(1, f"out[{s_}].append(A{s_})")
            emit(1, "return pos")
        exec(compile("\n".join(lines), f"<cdr walk {self.msgtype} {mode}>", "exec"), env)  # noqa: S102
        self._walkers[key] = env["walk"]
        return env["walk"]

    def run(self, mode, raw, index, *args, trailing_ok=False):
        """Run a walker on one message, turning any failure into CdrDecodeError (``trailing_ok``:
        bytes after the message's end are not one)."""
        n = len(raw)
        if n < 4 or raw[0] != 0 or raw[1] > 1:
            raise CdrDecodeError(self.msgtype, index, "invalid or unsupported CDR encapsulation header")
        little = raw[1] == 1
        plen = n - 4
        try:
            res = self.walker(mode, little)(raw, plen, *args)
        except _Corrupt as exc:
            raise CdrDecodeError(self.msgtype, index, str(exc)) from None
        except struct.error:
            raise CdrDecodeError(self.msgtype, index, f"truncated ({n} bytes)") from None
        end = res[0] if mode == "layout" else res
        if end > plen:
            raise CdrDecodeError(self.msgtype, index, f"truncated: payload needs {end} bytes, has {plen}")
        if plen - end > 3 and not trailing_ok:
            raise CdrDecodeError(
                self.msgtype, index, f"{plen - end} bytes after the end of the message (payload needs {end}, has {plen})"
            )
        return little, res

    def end(self, raw) -> int:
        """Where one message's bytes end (bytes after it are allowed: rclpy's serialize_message
        leaves some after a JointTrajectory)."""
        _, (end, *_) = self.run("layout", raw, 0, trailing_ok=True)
        return 4 + end

    def layout(self, raw, index):
        """Layout of one message (template of the vectorized path)."""
        little, (_, runs, strs, sidx) = self.run("layout", raw, index)
        merged = [list(sidx[0])]
        for a, b in sidx[1:]:  # recorded in increasing order
            if a == merged[-1][1]:
                merged[-1][1] = b
            else:
                merged.append([a, b])
        return _Layout(little, runs, strs, merged, np.frombuffer(raw, dtype=np.uint8))

    # ------------------------------------------------------------------ values

    def wire_size(self, slot):
        return _BASES[self.slot_base[slot]][0]

    def wire_dtype(self, slot, little):
        code = _BASES[self.slot_base[slot]][2]
        return np.dtype(("<" if little else ">") + code)

    def out_dtype(self, slot):
        base = self.slot_base[slot]
        if self.keep_dtype:
            return np.dtype("=" + _BASES[base][2]) if base != "bool" else np.dtype(bool)
        return _OUT_DTYPE[_BASES[base][3]]

    def convert(self, wire, slot):
        if self.slot_base[slot] == "bool":
            return wire != 0
        return wire.astype(self.out_dtype(slot))

    def strings(self, blob, lens, slot, index):
        out = []
        pos = 0
        try:
            for k in lens:
                out.append(blob[pos : pos + k].decode())
                pos += k
        except UnicodeDecodeError as exc:
            raise CdrDecodeError(self.msgtype, index, f"field {self.slots[slot]!r}: {exc}") from None
        return out[0] if self.slot_scalar[slot] else tuple(out)

    @property
    def valid_fields(self) -> list[str]:
        """Every leaf path of the type (what ``fields`` may name), plus Time/Duration paths."""
        return list(self.leaves) + [p for p, (t, sc) in self.messages.items() if t in _TIME_TYPES and sc]


def _brief(paths, limit=30):
    if len(paths) <= limit:
        return ", ".join(paths)
    return ", ".join(paths[:limit]) + f", ... ({len(paths) - limit} more)"
