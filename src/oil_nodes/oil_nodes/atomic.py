"""Files written whole or not at all: under a temporary name beside the
destination, then renamed over it (a kill mid-write leaves the old file)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable


def write_with(path: str | Path, save: Callable[[Path], Any]) -> Path:
    """``save(tmp)`` writes the file at ``tmp``; it is then renamed to ``path``. ``tmp``
    keeps ``path``'s suffix, for writers that add theirs when it is missing (numpy,
    stable-baselines3)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        save(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_text(path: str | Path, text: str) -> Path:
    return write_with(path, lambda tmp: tmp.write_text(text))


def write_json(path: str | Path, doc: Any, indent: int | None = 1) -> Path:
    return write_text(path, json.dumps(doc, indent=indent, allow_nan=True) + "\n")


def replace_dir(tmp: str | Path, path: str | Path) -> Path:
    """Put the finished directory ``tmp`` at ``path``, over an old one if any: the old one
    is moved aside first and removed only once the new one is in place."""
    tmp, path = Path(tmp), Path(path)
    if path.exists():
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old)
    else:
        os.replace(tmp, path)
    return path
