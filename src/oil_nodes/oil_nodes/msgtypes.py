"""Message type definitions, without ROS: the ROS 2 Jazzy type store of rosbags.

The task spec checks its field paths against these definitions when it loads,
so that a typo fails at once with the field's name rather than at the first
message. The store is pinned to Jazzy (not "latest") so that a definition
never changes under a dataset.
"""

from __future__ import annotations

from functools import lru_cache

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Nodetype

NUMERIC_BASE_TYPES = {
    "float64", "float32", "double", "float",
    "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
    "byte", "char", "bool",
}


@lru_cache(maxsize=1)
def typestore():
    return get_typestore(Stores.ROS2_JAZZY)


def store_with(definitions: dict[str, str]):
    """A fresh Jazzy type store plus ``definitions`` ({type name: .msg text};
    a text may carry its dependencies as rosbag2's ros2msg format does, after
    a line of '=' and 'MSG: <type>')."""
    store = get_typestore(Stores.ROS2_JAZZY)
    for name, text in definitions.items():
        types = get_types_from_msg(text, name)
        store.register({k: v for k, v in types.items() if k not in store.fielddefs})
    return store


def direct_refs(name: str, store=None) -> list[str]:
    """The message types the fields of ``name`` refer to directly (nested messages, arrays of them)."""
    out = []
    for _, (node, detail) in fields_of(name, store):
        if node == Nodetype.NAME:
            out.append(detail)
        elif node in (Nodetype.SEQUENCE, Nodetype.ARRAY) and detail[0][0] == Nodetype.NAME:
            out.append(detail[0][1])
    return out


def referenced(names: set[str], store=None) -> set[str]:
    """``names`` and every message type they refer to, through nested messages and arrays."""
    out, pending = set(), list(names)
    while pending:
        name = pending.pop()
        if name not in out:
            out.add(name)
            pending += direct_refs(name, store)
    return out


def normalize(name: str) -> str:
    """'sensor_msgs/JointState' -> 'sensor_msgs/msg/JointState'."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return "/".join(parts)


def is_known(name: str, store=None) -> bool:
    return name in (store or typestore()).fielddefs


def fields_of(name: str, store=None) -> list[tuple[str, tuple]]:
    return (store or typestore()).fielddefs[name][1]


def has_header(name: str, store=None) -> bool:
    return any(f == "header" and d == (Nodetype.NAME, "std_msgs/msg/Header") for f, d in fields_of(name, store))


def _is_numeric_array(node, detail) -> bool:
    return node in (Nodetype.SEQUENCE, Nodetype.ARRAY) and detail[0][0] == Nodetype.BASE \
        and detail[0][1][0] in NUMERIC_BASE_TYPES


def numeric_arrays(name: str, store=None, prefix: str = "") -> dict[str, int]:
    """Every dotted path to a numeric array or sequence of the type (header
    excluded): its fixed length, or 0 for a sequence of any length."""
    out = {}
    for fname, (node, detail) in fields_of(name, store):
        if fname == "header":
            continue
        path = f"{prefix}{fname}"
        if _is_numeric_array(node, detail):
            out[path] = int(detail[1]) if node == Nodetype.ARRAY else 0
        elif node == Nodetype.NAME:
            out.update(numeric_arrays(detail, store, path + "."))
    return out


def string_sequences(name: str, store=None) -> list[str]:
    """The type's top-level fields that are sequences or arrays of strings (joint names)."""
    return [f for f, (node, detail) in fields_of(name, store)
            if node in (Nodetype.SEQUENCE, Nodetype.ARRAY) and detail[0][0] == Nodetype.BASE
            and detail[0][1][0] in ("string", "wstring")]


def numeric_array_field(name: str, store=None) -> str | None:
    """The name of the type's numeric sequence field ('data' of
    Float64MultiArray) when it has exactly one at the top level, else None."""
    found = [f for f, (node, detail) in fields_of(name, store) if _is_numeric_array(node, detail)]
    return found[0] if len(found) == 1 else None


def scalar_paths(name: str, prefix: str = "", store=None) -> list[str]:
    """Every dotted path to a numeric scalar in the type (header excluded)."""
    out = []
    for fname, (node, detail) in fields_of(name, store):
        if fname == "header":
            continue
        path = f"{prefix}{fname}"
        if node == Nodetype.BASE and detail[0] in NUMERIC_BASE_TYPES:
            out.append(path)
        elif node == Nodetype.NAME:
            out.extend(scalar_paths(detail, path + ".", store))
    return out


def split_index(path: str) -> tuple[str, int | None]:
    """'q[2]' -> ('q', 2); 'point.x' -> ('point.x', None). A malformed index is a ValueError."""
    if not path.endswith("]"):
        return path, None
    base, _, index = path[:-1].partition("[")
    if not base or not index.isdigit():
        raise ValueError(f"{path!r}: an element is written name[index], index a whole number")
    return base, int(index)


def check_scalar_path(name: str, path: str, store=None) -> str | None:
    """None when ``path`` names a numeric scalar of type ``name`` (or an element
    ``q[2]`` of a numeric array), else why not."""
    try:
        base, index = split_index(path)
    except ValueError as exc:
        return str(exc)
    if index is not None:
        arrays = numeric_arrays(name, store)
        if base not in arrays:
            shown = ", ".join(arrays) or "none"
            return f"{base!r} is not a numeric array of {name} (arrays: {shown})"
        if arrays[base] and index >= arrays[base]:
            return f"{path!r}: {base} has {arrays[base]} elements"
        return None
    paths = scalar_paths(name, store=store)
    if path in paths:
        return None
    shown = ", ".join(paths[:12]) + (", ..." if len(paths) > 12 else "")
    return f"{path!r} is not a numeric field of {name} (fields: {shown or 'none'})"
