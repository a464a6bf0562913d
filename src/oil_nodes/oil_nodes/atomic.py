"""Files written whole or not at all: under a temporary name beside the
destination, then renamed over it (a kill mid-write leaves the old file).

The temporary name is ``.<stem>.partial-<pid><suffix>`` (``write_with``; datasets
and checkpoints: ``.<name>.partial-<pid>``). A writer killed outright
(SIGKILL, power loss) cannot remove its own; ``stale_siblings`` finds those
whose process is gone, for the next writer to remove (``remove_stale``), so
they neither accumulate nor get mistaken for the real thing (their names
start with a dot and never end like the destination's)."""

from __future__ import annotations

import errno
import json
import os
import re
import resource
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def stale_siblings(path: str | Path, kind: str = "partial") -> list[Path]:
    """The ``.<name>.<kind>-<pid>`` (and ``write_with``'s ``.<stem>.<kind>-<pid><suffix>``)
    entries beside ``path`` whose writer process is gone."""
    path = Path(path)
    name, stem, suffix, k = (re.escape(x) for x in (path.name, path.stem, path.suffix, kind))
    pattern = re.compile(rf"\.(?:{name}\.{k}-(\d+)|{stem}\.{k}-(\d+){suffix})")
    try:
        entries = list(path.parent.iterdir())
    except OSError:  # no folder yet (or not one): nothing stale; the write itself says what is wrong
        return []
    stale = []
    for p in entries:
        if (m := pattern.fullmatch(p.name)) and (pid := int(m[1] or m[2])) != os.getpid() and not pid_alive(pid):
            stale.append(p)
    return stale


def remove_stale(path: str | Path, kind: str = "partial") -> list[Path]:
    """Remove what killed writers of ``path`` left (see ``stale_siblings``); returns what was removed."""
    removed = stale_siblings(path, kind)
    for p in removed:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    return removed


def _out_of_space(path: Path) -> str:
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY:
        return f"the file size limit of {limit} bytes (RLIMIT_FSIZE) was reached"
    folder = next((p for p in path.parents if p.is_dir()), None)
    try:
        free = os.statvfs(folder).f_bavail * os.statvfs(folder).f_frsize if folder else None
    except OSError:
        free = None
    if free is not None and free < 1 << 20:
        return f"no space left on the device of {folder} ({free} bytes free)"
    return "the disk is full or a file size limit was reached"


def write_error(path: str | Path, exc: BaseException, what: str = "") -> str:
    """What a failed write of ``what`` (dataset, checkpoint, ...) says: the path, and why
    (a full disk, a size limit, a read-only folder, a file in the way)."""
    path = Path(path)
    why = getattr(exc, "strerror", None) or str(exc)
    rust_errno = re.search(r"os error (\d+)\)", why)  # safetensors' errors carry the errno in their text only
    code = getattr(exc, "errno", None) or (int(rust_errno[1]) if rust_errno else None)
    if code in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT) or "requested and" in why:
        why = f"{why}: {_out_of_space(path)}"  # numpy says only "N requested and M written"
    blocker = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        why = f"{blocker} is a file, not a folder"
    return f"{what} {path}: cannot write it ({why}); nothing was written under that name".lstrip()


def write_with(path: str | Path, save: Callable[[Path], Any]) -> Path:
    """``save(tmp)`` writes the file at ``tmp``; it is then renamed to ``path``. ``tmp``
    keeps ``path``'s suffix, for writers that add theirs when it is missing (numpy,
    stable-baselines3). An OSError (full disk, read-only folder) propagates, saying
    ``write_error``'s words."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale(path)
        save(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise OSError(exc.errno, write_error(path, exc)) from None
    finally:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:  # no such folder: nothing was made there
            pass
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
