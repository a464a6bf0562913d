"""Validation against message definitions: the types a spec names, and each entry's fields in them.

Types are Jazzy's standard ones, the spec's own .msg files (``types``) and the
definitions a bag carries; field paths are resolved in them when the spec
loads, so a typo fails here and not on the first message.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from oil_nodes import msgtypes
from oil_nodes.spec.fields import (
    JOINT_STATE,
    JOINT_STATE_FIELDS,
    JOINT_TRAJECTORY_FIELDS,
    NAMED_TYPES,
    POSE_FIELDS,
    TF_MESSAGE,
    ObservationSource,
    TopicFields,
)
from oil_nodes.spec.keys import KeyChecks


class MessageChecks(KeyChecks):
    """The checks that need the type store: the message types, the spec's and bags' definitions, the entries."""

    def __init__(self, source: str, base_dir: Path | None = None, bag_definitions: Mapping[str, str] | None = None,
                 allow_outside_types: bool = False):
        super().__init__(source)
        self.base_dir, self.allow_outside_types = base_dir, allow_outside_types
        self.bag_definitions = dict(bag_definitions or {})
        self.store = msgtypes.typestore()

    def msg_type(self, value: Any, key: str) -> str:
        name = msgtypes.normalize(self.string(value, key))
        if not msgtypes.is_known(name, self.store):
            raise self.fail(
                key,
                f"unknown message type {value!r}: not a ROS 2 Jazzy standard type, and no definition of it "
                f"(give one under 'types', a .msg file; ingest and spec_check --bag take it from the bag)",
            )
        return name

    def types(self, value: Any) -> tuple[dict[str, str], dict[str, str]]:
        """The spec's custom types and the bags' definitions of those it does not
        define: ({name: .msg text}, {name: .msg text}). The spec's are .msg files
        (relative to its folder) or ``{msg: text}`` (as stored in datasets and
        checkpoints). A type that both define, or a bag's definition carries as a
        dependency, must have the same fields in both."""
        own: dict[str, str] = {}
        value = {} if value is None else value
        for name, item in self.mapping(value, "types", set(value) if isinstance(value, dict) else set(), []).items():
            key, name = f"types.{name}", msgtypes.normalize(name)
            if isinstance(item, dict) and set(item) == {"msg"}:
                own[name] = self.string(item["msg"], f"{key}.msg")
            else:
                path = Path(self.string(item, key))
                path = path if path.is_absolute() or self.base_dir is None else self.base_dir / path
                if self.base_dir is not None and not self.allow_outside_types and \
                        not path.resolve().is_relative_to(self.base_dir.resolve()):
                    raise self.fail(key, f"{path} is outside the spec's folder {self.base_dir} (a symlink that "
                                         f"leads out counts); --allow-outside-types reads it")
                try:
                    own[name] = path.read_text()
                except OSError as exc:
                    raise self.fail(key, f"cannot read {path}: {exc.strerror}") from None
        defined = {}
        for name, text in own.items():
            defined.update(self._parsed(name, text, f"types.{name}"))
        from_bags = {}
        for name, text in self.bag_definitions.items():
            for dep, fields in self._parsed(name, text, f"the bag's {name}").items():
                if dep in defined and defined[dep] != fields:
                    raise self.fail(f"types.{dep}", "the bag's definition of it has other fields than the spec's")
            if name not in own:
                from_bags[name] = text
        return own, from_bags

    def _parsed(self, name: str, text: str, key: str) -> dict:
        """{type: its fields} of a .msg text and the dependencies it carries."""
        from rosbags.typesys import get_types_from_msg

        try:
            return {k: v[1] for k, v in get_types_from_msg(text, name).items()}
        except Exception as exc:  # rosbags' parser raises its own error types
            raise self.fail(key, f"not a valid .msg definition: {exc}") from None

    def tf_entry(self, item: dict, key: str, max_age: float | None) -> ObservationSource:
        """A frame's pose in another, from /tf and /tf_static: ``tf: {parent, child}``."""
        frames = self.mapping(item["tf"], f"{key}.tf", {"parent", "child"}, ["parent", "child"])
        parent, child = (self.string(frames[k], f"{key}.tf.{k}").lstrip("/") for k in ("parent", "child"))
        if parent == child:
            raise self.fail(f"{key}.tf", f"parent and child are the same frame {parent!r}")
        fields = self.string_list(item.get("fields", list(POSE_FIELDS)), f"{key}.fields")
        for i, f in enumerate(fields):
            self.choice(f, f"{key}.fields[{i}]", POSE_FIELDS)
        return ObservationSource(topic=f"/tf/{parent}/{child}", type=TF_MESSAGE, fields=fields, stamped=False,
                                 max_age_s=max_age, frames=(parent, child))

    def topic_fields(self, item: dict, key: str, kind: type, **extra: Any) -> TopicFields:
        topic = self.topic(item["topic"], f"{key}.topic")
        mtype = self.msg_type(item["type"], f"{key}.type")
        joints = self.string_list(item["joints"], f"{key}.joints") if "joints" in item else ()
        arrays = msgtypes.numeric_arrays(mtype, self.store)
        stamped = msgtypes.has_header(mtype, self.store)
        names_field, point_field = NAMED_TYPES.get(mtype, (item.get("names", ""), ""))
        if names_field:
            if "names" in item and mtype in NAMED_TYPES:
                raise self.fail(f"{key}.names", f"{mtype}'s names are its {names_field!r} field")
            strings = msgtypes.string_sequences(mtype, self.store)
            if names_field not in strings:
                raise self.fail(f"{key}.names", f"{names_field!r} is not a string array of {mtype} "
                                                f"(string arrays: {', '.join(strings) or 'none'})")
            if not joints:
                what = "JointState" if mtype == JOINT_STATE else f"{mtype} (names: {names_field})"
                raise self.fail(f"{key}.joints", f"{what} needs the joint names, in order")
            if "fields" not in item and mtype not in NAMED_TYPES:
                raise self.fail(f"{key}.fields", "missing required key")
            fields = self.string_list(item.get("fields", ["positions" if point_field else "position"]), f"{key}.fields")
            for i, f in enumerate(fields):
                if mtype in NAMED_TYPES:
                    self.choice(f, f"{key}.fields[{i}]", JOINT_TRAJECTORY_FIELDS if point_field else JOINT_STATE_FIELDS)
                elif arrays.get(f, -1) != 0:
                    raise self.fail(f"{key}.fields[{i}]", f"{f!r} is not a numeric sequence of {mtype} "
                                                          f"(one value per name; sequences: "
                                                          f"{', '.join(a for a, n in arrays.items() if n == 0) or 'none'})")
            return kind(topic=topic, type=mtype, fields=fields, joints=joints, names_field=names_field,
                        point_field=point_field, stamped=stamped, **extra)
        fields = self.string_list(item["fields"], f"{key}.fields") if "fields" in item else None
        if fields is None:
            only = msgtypes.numeric_array_field(mtype, self.store)
            if only is None:
                raise self.fail(f"{key}.fields", "missing required key")
            fields = (only,)
        if all(f in arrays for f in fields):  # whole arrays
            fixed = {f: arrays[f] for f in fields if arrays[f]}
            if len(set(fixed.values())) > 1:
                raise self.fail(f"{key}.fields", f"arrays of different lengths {[arrays[f] for f in fields]}")
            if "size" in item:
                size = int(self.number(item["size"], f"{key}.size", positive=True))
                for f, n in fixed.items():
                    if n != size:
                        raise self.fail(f"{key}.size", f"{size}, but {f} has {n} elements")
            elif fixed:
                size = next(iter(fixed.values()))
            elif joints:
                size = len(joints)
            else:
                raise self.fail(f"{key}.size", f"{mtype} needs 'size' (or 'joints'): how many values each of "
                                               f"{list(fields)} holds")
            if joints and len(joints) != size:
                raise self.fail(f"{key}.joints", f"{len(joints)} joints for {size} values")
            return kind(topic=topic, type=mtype, fields=fields, joints=joints, size=size, stamped=stamped, **extra)
        if joints:
            raise self.fail(f"{key}.joints", f"joints only apply to entries picked by name or to whole arrays, "
                                             f"not to {mtype}'s scalars")
        for i, f in enumerate(fields):
            why = msgtypes.check_scalar_path(mtype, f, self.store)
            if why:
                raise self.fail(f"{key}.fields[{i}]", why + (" (or list whole arrays only)" if f in arrays else ""))
        return kind(topic=topic, type=mtype, fields=fields, joints=joints, stamped=stamped, **extra)

    def omit(self, value: Any, key: str, src: TopicFields) -> tuple[tuple[str, tuple[str, ...]], ...]:
        if value is None:
            return ()
        if not src.is_named:
            raise self.fail(key, f"omit applies to joints picked by name (JointState, or 'names'), not {src.type}")
        value = self.mapping(value, key, set(src.fields), [])
        out = []
        for f, joints in value.items():
            joints = self.string_list(joints, f"{key}.{f}")
            unknown = [j for j in joints if j not in src.joints]
            if unknown:
                raise self.fail(f"{key}.{f}", f"joint(s) {unknown} are not in this entry's joints")
            out.append((f, joints))
        return tuple(out)

    def clip(self, value: Any, key: str, src: TopicFields) -> tuple[tuple[str, float, float], ...]:
        if value is None:
            return ()
        value = self.mapping(value, key, set(src.fields), [])
        out = []
        for f, bounds in value.items():
            if not isinstance(bounds, list) or len(bounds) != 2:
                raise self.fail(f"{key}.{f}", f"expected [low, high], got {bounds!r}")
            low, high = (self.number(b, f"{key}.{f}[{i}]") for i, b in enumerate(bounds))
            if not low < high:
                raise self.fail(f"{key}.{f}", f"low must be < high, got [{low}, {high}]")
            out.append((f, low, high))
        return tuple(out)
