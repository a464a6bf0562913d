"""The checks of one key's value (a mapping's keys, a string, a number, a list): each error names the key path.

The key path is as the user wrote it, e.g. "observation[1].fields[0]", after
the file it is in."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any


class SpecError(ValueError):
    """A task spec is malformed; the message names the file and key."""



class KeyChecks:
    """The checks every part of the parser uses; ``source`` names the file in each error."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, why: str) -> SpecError:
        return SpecError(f"task spec {self.source}: {key}: {why}")

    def mapping(self, value: Any, key: str, allowed: set[str], required: Sequence[str]) -> dict:
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a mapping, got {type(value).__name__}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise self.fail(
                f"{key}.{unknown[0]}" if key else unknown[0],
                f"unknown key (allowed: {', '.join(sorted(allowed))})",
            )
        for req in required:
            if req not in value:
                raise self.fail(f"{key}.{req}" if key else req, "missing required key")
        return value

    def string(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not value:
            raise self.fail(key, f"expected a non-empty string, got {value!r}")
        return value

    def number(self, value: Any, key: str, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(key, f"must be > 0, got {value!r}")
        return float(value)

    def choice(self, value: Any, key: str, options: Sequence[str]) -> str:
        if value not in options:
            raise self.fail(key, f"{value!r} is not one of {', '.join(options)}")
        return value

    def string_list(self, value: Any, key: str) -> tuple[str, ...]:
        if not isinstance(value, list) or not value:
            raise self.fail(key, f"expected a non-empty list, got {value!r}")
        items = tuple(self.string(v, f"{key}[{i}]") for i, v in enumerate(value))
        dupes = sorted({v for v in items if items.count(v) > 1})
        if dupes:
            raise self.fail(key, f"repeated entries {dupes}")
        return items

    def topic(self, value: Any, key: str) -> str:
        topic = self.string(value, key)
        if not topic.startswith("/"):
            raise self.fail(key, f"topic {topic!r} must be absolute (start with '/')")
        return topic

    def integer(self, value: Any, key: str, minimum: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.fail(key, f"expected an integer >= {minimum}, got {value!r}")
        return value

    def bounds(self, value: Any, key: str, dim: int) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != dim:
            raise self.fail(key, f"expected a list of {dim} numbers (one per action dimension), got {value!r}")
        return tuple(self.number(v, f"{key}[{i}]") for i, v in enumerate(value))
