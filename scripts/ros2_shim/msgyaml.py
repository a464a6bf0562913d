"""Messages to YAML and back, as ros2cli prints and parses them.

rosidl_runtime_py (message_to_yaml, set_message_fields) is not on PyPI, so
the two conversions the verbs need are written out here, with its output
form: block-style YAML in field order, arrays and strings longer than the
truncate length cut with '...'.
"""

from __future__ import annotations

import array
import importlib
import sys

import numpy
import yaml


class _Dumper(yaml.SafeDumper):
    """Mappings keep field order."""


_Dumper.add_representer(dict, lambda dumper, data: dumper.represent_mapping("tag:yaml.org,2002:map", data.items()))


def to_plain(value, truncate_length: int | None = None, no_arr: bool = False, no_str: bool = False):
    """A message (or field value) as dicts, lists and scalars."""
    if hasattr(value, "get_fields_and_field_types"):
        return {name: (f"<sequence type: {kind}, length: {len(getattr(value, name))}>"
                       if no_arr and _is_sequence(getattr(value, name)) else
                       to_plain(getattr(value, name), truncate_length, no_arr, no_str))
                for name, kind in value.get_fields_and_field_types().items()}
    if isinstance(value, bytes):
        value = "".join(chr(c) for c in value)
    if isinstance(value, str):
        if no_str:
            return f"<string length: <{len(value)}>>"
        return value[:truncate_length] + "..." if truncate_length is not None and len(value) > truncate_length else value
    if _is_sequence(value):
        items = [to_plain(v, truncate_length, no_arr, no_str) for v in list(value)[:truncate_length]]
        return items + ["..."] if truncate_length is not None and len(value) > truncate_length else items
    if isinstance(value, numpy.generic):
        return value.item()
    return value


def _is_sequence(value) -> bool:
    return isinstance(value, (list, tuple, array.array, numpy.ndarray))


def to_yaml(msg, truncate_length: int | None = None, no_arr: bool = False, no_str: bool = False,
            flow_style: bool = False) -> str:
    return yaml.dump(to_plain(msg, truncate_length, no_arr, no_str), Dumper=_Dumper, allow_unicode=True,
                     width=sys.maxsize, default_flow_style=flow_style)


def fill(msg, values, path: str = ""):
    """Set a message's fields from YAML-parsed values ({} or None leaves the defaults); returns it.

    A bad key or value raises ValueError naming the field's path."""
    if values is None:
        return msg
    if not isinstance(values, dict):
        raise ValueError(f"{path or type(msg).__name__}: expected a mapping of fields, got {values!r}")
    fields = msg.get_fields_and_field_types()
    for name, value in values.items():
        where = f"{path}.{name}" if path else name
        if name not in fields:
            raise ValueError(f"{type(msg).__name__} has no field '{where}' (fields: {', '.join(fields)})")
        current = getattr(msg, name)
        if hasattr(current, "get_fields_and_field_types"):
            fill(current, value, where)
            continue
        element = _element_class(msg, name)
        if element is not None:  # a sequence of messages
            value = [fill(element(), item, f"{where}[{i}]") for i, item in enumerate(value or [])]
        try:
            # Scalars take the field's type, as ros2cli's set_message_fields does
            # (generated setters check types only when ROS_PYTHON_CHECK_FIELDS=1).
            if isinstance(current, (bool, int, float, str)) and type(value) is not type(current):
                value = type(current)(value)
            setattr(msg, name, value)
        except (AssertionError, TypeError, ValueError) as exc:
            raise ValueError(f"field '{where}': {exc}") from None
    return msg


def _element_class(msg, name: str):
    """The message class of a field that is a sequence or array of messages, else None."""
    slot = dict(zip(msg.__slots__, msg.SLOT_TYPES))["_" + name]
    inner = getattr(slot, "value_type", None)
    if inner is None or not hasattr(inner, "namespaces"):
        return None
    return getattr(importlib.import_module(".".join(inner.namespaces)), inner.name)
