"""Entry point: hand over to a real `ros2` if there is one, else parse the verb and run it."""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager


def real_ros2() -> str | None:
    """A `ros2` on the PATH that is not one of these shims (a sourced ROS 2 install), or None."""
    for folder in os.environ.get("PATH", "").split(os.pathsep):
        found = shutil.which("ros2", path=folder)
        if found and not is_shim(found):
            return found
    return None


def is_shim(path: str) -> bool:
    """This repo's launcher (in any clone's venv), which scripts/setup.sh writes."""
    with open(path, "rb") as f:
        return b"ros2_shim" in f.read(1024)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if (other := real_ros2()) is not None:
        os.execv(other, [other, *argv])
    # Ctrl-C ends a verb even where SIGINT came in ignored (a shell's background
    # jobs, nohup): Python only raises KeyboardInterrupt if it owns the signal.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from rclpy.exceptions import NameValidationException
    from yaml import YAMLError

    from ros2_shim import bag, calls, topic

    parser = argparse.ArgumentParser(prog="ros2", description="ros2 is an extensible command-line tool for ROS 2 "
                                     "(here: the verbs the oil suite uses, without ros2cli installed).")
    commands = parser.add_subparsers(dest="command", metavar="Call `ros2 <command> -h` for more detailed usage.")
    commands.required = True
    add_run(commands)
    for module in (topic, bag, calls):
        module.add_commands(commands)
    args = parser.parse_args(argv)
    try:
        return args.main(args) or 0
    except KeyboardInterrupt:
        return signal.SIGINT  # as ros2cli: Ctrl-C ends a command quietly
    except BrokenPipeError:  # output piped into `head`: no second error when Python flushes at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (LookupError, RuntimeError, TimeoutError, ValueError, OSError, NameValidationException,
            YAMLError) as exc:
        print(exc, file=sys.stderr)
        return 1


def add_verbs(commands, name: str, help_text: str):
    parser = commands.add_parser(name, help=help_text)
    verbs = parser.add_subparsers(dest="verb", metavar="Call `ros2 %s <command> -h` for more detailed usage." % name)
    verbs.required = True
    return verbs


# --------------------------------------------------------------------------
# Shared by the verbs.

@contextmanager
def graph_node(what: str):
    """A hidden node of its own context, as ros2cli's: (node, executor)."""
    from rclpy.executors import ExternalShutdownException

    from oil_nodes.nodes.clients import client_node

    try:
        with client_node(f"_ros2cli_{what}_{os.getpid()}") as pair:
            yield pair
    except ExternalShutdownException:  # Ctrl-C arrived while spinning
        raise KeyboardInterrupt from None


def wait_for(executor, ready, timeout_s: float | None, waiting_message: str = "", after_s: float = 1.0):
    """Spin until ``ready()`` gives a value (returned) or ``timeout_s`` passes (None).

    No daemon keeps the graph here, so a fresh node discovers it first; the
    message prints once if that takes longer than ``after_s``."""
    start = time.monotonic()
    told = not waiting_message
    while (value := ready()) is None or value is False:
        waited = time.monotonic() - start
        if timeout_s is not None and waited > timeout_s:
            return None
        if not told and waited > after_s:
            print(waiting_message, flush=True)
            told = True
        executor.spin_once(timeout_sec=0.05)
    return value


def absolute_name(name: str) -> str:
    return name if name.startswith("/") else "/" + name


# --------------------------------------------------------------------------
# ros2 run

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
            print("[ros2run]:", "Process exited with failure %d" % process.returncode)
    return process.returncode


def add_run(commands) -> None:
    parser = commands.add_parser("run", help="Run a package specific executable")
    parser.add_argument("package_name", help="Name of the ROS package")
    parser.add_argument("executable_name", help="Name of the executable")
    parser.add_argument("argv", nargs=argparse.REMAINDER, help="Pass arbitrary arguments to the executable")
    parser.set_defaults(main=lambda a: run_executable(executable_path(a.package_name, a.executable_name), a.argv))


if __name__ == "__main__":
    sys.exit(main())
