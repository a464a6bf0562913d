"""Start and stop the suite's executables as separate processes (no ROS import).

`launch` is not on PyPI, so tests, benchmarks, the demo and the bag
generator start nodes with this: by name, resolved the way `ros2 run` does
(<package prefix>/lib/oil_nodes/<exe> through the ament index), with ROS
parameters as ``--ros-args -p name:=value``. Stopping sends SIGINT (the nodes
finish cleanly: END events published, bags closed) and kills what lingers.
"""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import Any

PACKAGE = "oil_nodes"


def executable_path(name: str) -> Path:
    from ament_index_python.packages import get_package_prefix

    path = Path(get_package_prefix(PACKAGE)) / "lib" / PACKAGE / name
    if not path.is_file():
        raise FileNotFoundError(f"executable {name}: not installed at {path} (run `make setup`)")
    return path


def ros_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(ros_value(v) if not isinstance(v, str) else f"'{v}'" for v in value) + "]"
    return str(value)


def start(name: str, params: Mapping[str, Any] | None = None, log: Path | None = None,
          env: Mapping[str, str] | None = None) -> subprocess.Popen:
    """Start executable ``name`` with ROS parameters; output to ``log`` (or discarded)."""
    cmd = [str(executable_path(name))]
    if params:
        cmd.append("--ros-args")
        for key, value in params.items():
            cmd += ["-p", f"{key}:={ros_value(value)}"]
    out = open(log, "w") if log else subprocess.DEVNULL
    return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})


def stop(*procs: subprocess.Popen, timeout_s: float = 10.0) -> list[int]:
    """SIGINT each process, wait, kill what lingers; returns the exit codes."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=timeout_s))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(p.wait())
    return codes
