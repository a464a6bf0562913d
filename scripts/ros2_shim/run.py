"""ros2 run: an executable from the ament index, in the foreground (`bag play`/`record` run one too)."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess


def executable_path(package: str, executable: str) -> str:
    """As ros2run: <package prefix from the ament index>/lib/<package>/<executable>."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = get_package_prefix(package)
    except PackageNotFoundError:
        raise LookupError(f"Package '{package}' not found") from None
    path = os.path.join(prefix, "lib", package, executable)
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        raise LookupError("No executable found")
    return path


def run_executable(path: str, argv: list[str]) -> int:
    """Run it in the foreground; Ctrl-C reaches it through the terminal, and we wait for it to end."""
    process = subprocess.Popen([path, *argv])
    while process.returncode is None:
        try:
            process.communicate()
        except KeyboardInterrupt:
            pass
    if process.returncode != 0:
        if process.returncode < 0:
            print("[ros2run]:", signal.strsignal(-process.returncode))
        else:
            print("[ros2run]:", f"Process exited with failure {process.returncode}")
    return process.returncode


def add_commands(commands) -> None:
    parser = commands.add_parser("run", help="Run a package specific executable")
    parser.add_argument("package_name", help="Name of the ROS package")
    parser.add_argument("executable_name", help="Name of the executable")
    parser.add_argument("argv", nargs=argparse.REMAINDER, help="Pass arbitrary arguments to the executable")
    parser.set_defaults(main=lambda a: run_executable(executable_path(a.package_name, a.executable_name), a.argv))
