"""Typed hyperparameters: the base of every algorithm's ``Config`` dataclass,
validated once at construction, and the check helpers ``validate`` uses."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields
from typing import Any


@dataclass
class ConfigBase:
    """Typed hyperparameters, validated once (``validate``) at construction."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):  # JSON/YAML give lists; keep tuples for hashing and equality
                setattr(self, f.name, tuple(v))
        self.validate()

    def validate(self) -> None:  # overridden
        pass

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> ConfigBase:
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{cls.__module__}.{cls.__qualname__}: unknown option(s) {unknown}; "
                             f"known: {sorted(known)}")
        return cls(**d)


def check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def check_choice(name: str, value: Any, choices: Iterable[Any]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")


def check_average(name: str, decay: float | None) -> None:
    """A moving average's decay: None (off) or in (0, 1)."""
    check(decay is None or 0.0 < decay < 1.0, f"{name} must be in (0, 1) or null, got {decay}")
