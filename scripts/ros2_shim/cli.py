"""Entry point: hand over to a real `ros2` if there is one, else parse the verb and run it."""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys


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

    from ros2_shim import bag, calls, run, topic

    parser = argparse.ArgumentParser(prog="ros2", description="ros2 is an extensible command-line tool for ROS 2 "
                                     "(here: the verbs the oil suite uses, without ros2cli installed).")
    commands = parser.add_subparsers(dest="command", metavar="Call `ros2 <command> -h` for more detailed usage.")
    commands.required = True
    for module in (run, topic, bag, calls):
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


if __name__ == "__main__":
    sys.exit(main())
