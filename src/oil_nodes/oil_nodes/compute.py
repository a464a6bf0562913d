"""Where independent work runs: a local process pool (the default) or a Ray cluster.

The parts of a benchmark, the runs of a candidate set, the closed-loop
evaluations of a ranking and the bags of an ingest are independent tasks.
``connect(cluster)`` picks the engine that runs them:

* ``local`` (the default): ``concurrent.futures.ProcessPoolExecutor`` with
  spawned workers, as before this module (with one worker: in this process);
* ``auto``: Ray, if it is importable: the cluster ``RAY_ADDRESS`` names, else a
  private one started for the run (on 127.0.0.1, dashboard and usage statistics
  off, its own token). A cluster that ``ray start`` started on this machine is
  not looked for (it may be another user's): name it, or set ``RAY_ADDRESS``.
  Without Ray, local;
* an address (``10.0.0.5:6379``, ``ray://head:10001``): that Ray cluster.

With no ``--cluster`` given, ``RAY_ADDRESS`` (Ray's own convention) chooses Ray
at that address; without it, local. Nothing changes for a user who never
sets either.

Both backends give the same results for the same inputs: a task's result
depends on its arguments only (seeds travel with the task, never with the
worker), and ``map`` returns results in the order of its items. On Ray a task
whose worker process dies is run again (``max_retries``; Ray's own retry), and
callers that record each finished part at once (``paper_bench``'s
``paper.json``) never run a finished part again.

Functions sent to Ray must be importable on the cluster's nodes (oil_nodes is,
where the repository's environment is active), or go by value: ``ship`` names
folders whose loaded modules Ray pickles by value (benchmarks/ for the
benchmark scripts' own helpers).

This module does not import rclpy, and imports Ray only when Ray is chosen.
"""

from __future__ import annotations

import importlib.util
import multiprocessing
import os
import secrets
import sys
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

CLUSTER_HELP = ("where tasks run: local (a process pool on this machine, the default), auto (Ray: RAY_ADDRESS's "
                "cluster, else a private one on this machine; local without Ray) or a Ray cluster's address "
                "(host:6379); default: RAY_ADDRESS's cluster if set, else local")
RETRIES = 3  # runs of a task whose worker died, after the first
LOOPBACK_ONLY = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # 0: Ray on this machine only, on 127.0.0.1


class ComputeError(RuntimeError):
    """The cluster asked for cannot be reached or used; the message says which and why."""


def gpus_for(device: str) -> float:
    """A task's GPU request for a training device: one GPU for cuda, none for cpu (auto: none, so
    that it runs anywhere, and takes a GPU where its node has one and Ray gives it one)."""
    return 1.0 if str(device).startswith("cuda") else 0.0


# --------------------------------------------------------------------------
# Local: the process pool.

_STATE: dict = {}  # per worker process: the state map_with made there


def _make_state(make: Callable, args: tuple) -> None:
    _STATE["state"] = make(*args)


def _with_state(fn: Callable, item: Any) -> Any:
    return fn(_STATE["state"], item)


class _Backend:
    """What both backends share: ``with connect(...) as backend:`` closes it."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def map(self, fn: Callable, items: Sequence, gpus: float = 0.0) -> list:
        """``fn(item)`` for each item, as tasks; the results in the items' order."""
        return [self.result(t) for t in [self.submit(fn, item, gpus=gpus) for item in items]]


class LocalBackend(_Backend):
    """A process pool of ``workers`` spawned processes (1 and ``inline``: everything runs in this process)."""

    name = "local"

    def __init__(self, workers: int | None = None, initializer: Callable[[], None] | None = None,
                 inline: bool = True):
        self.workers = max(1, int(workers if workers is not None else os.cpu_count() or 1))
        self.initializer = initializer
        self.inline = inline and self.workers == 1
        self._pool: ProcessPoolExecutor | None = None

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=self.initializer)
        return self._pool

    def submit(self, fn: Callable, *args: Any, gpus: float = 0.0) -> Future:
        if self.inline:  # in this process, as the callers did without a pool
            future: Future = Future()
            try:
                future.set_result(fn(*args))
            except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
                future.set_exception(exc)
            return future
        return self._executor().submit(fn, *args)

    def as_completed(self, tasks: Iterable[Future]) -> Iterator[Future]:
        pending = set(tasks)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            yield from done

    @staticmethod
    def result(task: Future) -> Any:
        return task.result()

    def map_with(self, make_state: Callable, state_args: tuple, fn: Callable, items: Sequence) -> list:
        """``fn(state, item)`` for each item, in order, where each worker builds ``state =
        make_state(*state_args)`` once (a simulator, a scorer) and keeps it for its items."""
        items = list(items)
        if self.inline or len(items) <= 1:
            state = make_state(*state_args)
            return [fn(state, item) for item in items]
        with ProcessPoolExecutor(min(self.workers, len(items)), mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_make_state, initargs=(make_state, state_args)) as pool:
            return list(pool.map(_with_state, [fn] * len(items), items))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def describe(self) -> dict:
        return {"backend": "local", "workers": self.workers}


# --------------------------------------------------------------------------
# Ray.


# For the Ray processes oil starts on this machine (``ray start``, ``ray.init``): usage statistics
# off (Ray otherwise reports to its makers over the network), and workers at the niceness of the
# command that asked for the work. Ray's default, 15, starves them beside any busy process: the
# cluster tests (tests/integration/test_cluster.py) took 710 s at 15 against 109 s at 0 beside two CPU-bound processes.
RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_worker_niceness": "0"}


class _StateActor:
    """A Ray actor holding map_with's state (a simulator with its task, a scorer) between items."""

    def __init__(self, make_state: Callable, args: tuple):
        self.state = make_state(*args)

    def call(self, fn: Callable, item: Any) -> Any:
        return fn(self.state, item)


class _Channel:
    """A Ray actor between a task and the process that started it: progress one way, a stop
    request the other (a trainer node's ~/progress and its Ctrl-C, for a job on the cluster)."""

    def __init__(self):
        self.items, self.stop_requested = [], False

    def put(self, item: Any) -> None:
        self.items.append(item)

    def drain(self) -> list:
        items, self.items = self.items, []
        return items

    def stop(self) -> None:
        self.stop_requested = True

    def stopped(self) -> bool:
        return self.stop_requested


class RayBackend(_Backend):
    """Tasks on a Ray cluster (one CPU each, a GPU where asked), retried when their worker dies."""

    name = "ray"

    def __init__(self, address: str | None, ship: Sequence[str | Path] = (), retries: int = RETRIES):
        import ray
        from ray import cloudpickle

        self.ray, self.retries, self.started_here, self.connected_here = ray, int(retries), False, False
        self._scratch = None
        for folder in ship:  # the callers' own modules (benchmarks/) go by value
            folder = Path(folder).resolve()
            for module in list(sys.modules.values()):
                file = getattr(module, "__file__", None)
                if file and module.__name__ != "__main__" and Path(file).resolve().parent == folder:
                    cloudpickle.register_pickle_by_value(module)
        if not ray.is_initialized():
            if address is None:  # a private cluster on this machine
                self._scratch = tempfile.mkdtemp(prefix="oil-ray-")
                os.environ.update(RAY_ENV)
                os.environ[LOOPBACK_ONLY] = "0"  # Ray's one-machine mode: every address it hands out is 127.0.0.1
                # Its own token (Ray's token authentication), not one written to ~/.ray.
                token = Path(self._scratch) / "auth_token"
                token.write_text(secrets.token_hex(32))
                os.environ.setdefault("RAY_AUTH_TOKEN_PATH", str(token))
                ray.init(include_dashboard=False, _node_ip_address="127.0.0.1", _temp_dir=self._scratch,
                         object_store_memory=200 * 1024 ** 2, log_to_driver=False)
                self.started_here = True
            else:
                os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
                host = address.rpartition("://")[2].rsplit(":", 1)[0]
                # A driver on a loopback cluster's machine is that address's (Ray would take 127.0.0.1).
                here = {"_node_ip_address": host} if host.startswith("127.") and host != "127.0.0.1" else {}
                try:
                    ray.init(address=address, log_to_driver=False, **here)
                except (ConnectionError, RuntimeError, ValueError) as exc:
                    raise ComputeError(f"cluster {address}: cannot connect to Ray there: {exc}") from None
                self.connected_here = True
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._remote: dict[tuple, Any] = {}

    def _fn(self, fn: Callable, gpus: float):
        key = (fn, gpus)
        if key not in self._remote:
            self._remote[key] = self.ray.remote(fn).options(num_cpus=1, num_gpus=gpus, max_retries=self.retries)
        return self._remote[key]

    def submit(self, fn: Callable, *args: Any, gpus: float = 0.0):
        return self._fn(fn, gpus).remote(*args)

    def as_completed(self, tasks: Iterable) -> Iterator:
        pending = list(tasks)
        while pending:
            done, pending = self.ray.wait(pending, num_returns=1)
            yield from done

    def result(self, task) -> Any:
        try:
            return self.ray.get(task)
        except self.ray.exceptions.RayTaskError as exc:  # the task's own exception, as the pool raises it
            raise exc.as_instanceof_cause() from None

    def map_with(self, make_state: Callable, state_args: tuple, fn: Callable, items: Sequence) -> list:
        from ray.util import ActorPool

        items = list(items)
        if not items:
            return []
        actor = self.ray.remote(num_cpus=1, max_restarts=self.retries, max_task_retries=self.retries)(_StateActor)
        actors = [actor.remote(make_state, state_args) for _ in range(min(self.workers, len(items)))]
        try:
            return list(ActorPool(actors).map(lambda a, item: a.call.remote(fn, item), items))
        finally:
            for a in actors:
                self.ray.kill(a)

    def channel(self):
        """A channel actor (``_Channel``) for one task's progress and stop request."""
        return self.ray.remote(num_cpus=0)(_Channel).remote()

    def close(self) -> None:
        """Disconnect (and end the private cluster) where this backend connected; a Ray the caller
        had connected to stays connected."""
        if self.started_here or self.connected_here:
            self.ray.shutdown()
            self.started_here = self.connected_here = False
        if self._scratch is not None:  # the private cluster's files
            import shutil

            shutil.rmtree(self._scratch, ignore_errors=True)
            self._scratch = None

    def describe(self) -> dict:
        return {"backend": "ray", "workers": self.workers,
                "nodes": len([n for n in self.ray.nodes() if n.get("Alive")])}


_lock = threading.Lock()


def ray_available() -> bool:
    return importlib.util.find_spec("ray") is not None


def connect(cluster: str | None = None, workers: int | None = None, initializer: Callable[[], None] | None = None,
            ship: Sequence[str | Path] = (), inline: bool = True) -> LocalBackend | RayBackend:
    """The backend ``cluster`` names (see the module's docstring); ``workers``, ``initializer``
    and ``inline`` (one worker: run in this process) are the local pool's."""
    cluster = (cluster or "").strip()
    if not cluster:
        cluster = os.environ.get("RAY_ADDRESS", "").strip() or "local"
    if cluster == "local":
        return LocalBackend(workers, initializer, inline)
    if not ray_available():
        if cluster == "auto":
            return LocalBackend(workers, initializer, inline)
        raise ComputeError(f"cluster {cluster}: Ray is not installed here (pip install ray), or use --cluster local")
    with _lock:
        if cluster == "auto":
            return RayBackend(os.environ.get("RAY_ADDRESS", "").strip() or None, ship)
        return RayBackend(cluster, ship)


# --------------------------------------------------------------------------
# A cluster of Ray nodes on this machine (the tests' and cluster_bench's), each its own processes.


def loopback(node: int) -> str:
    """Node ``node``'s address in a LocalCluster: 127.0.0.2, 127.0.0.3, ... (see LocalCluster)."""
    return f"127.0.0.{node + 2}"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def _processes_naming(text: str) -> list[int]:
    """Ids of the processes whose command line holds ``text``, and of all their descendants
    (Linux's /proc; Ray's workers rename themselves, ray::IDLE, but stay their raylet's children)."""
    parents: dict[int, int] = {}
    roots = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if text.encode() in (entry / "cmdline").read_bytes():
                roots.add(int(entry.name))
        except (OSError, IndexError, ValueError):
            continue
    found, grew = set(roots) - {os.getpid()}, True
    while grew:
        more = {pid for pid, parent in parents.items() if parent in found} - found - {os.getpid()}
        found |= more
        grew = bool(more)
    return sorted(found)


class LocalCluster:
    """A Ray head and ``nodes - 1`` worker nodes started with ``ray start`` as separate processes,
    all on 127.0.0.1 (``--node-ip-address``), dashboard and usage statistics off, a small object
    store, ``cpus`` CPUs each, their ports their own (free ones, or the OS's choice) and their
    files under ``scratch``; the cluster's own token (Ray's token authentication) is there too.

    ``stop()`` ends the processes this cluster started, by id (those naming ``scratch`` and their
    children): ``ray stop`` would stop every Ray on the machine, another's too."""

    def __init__(self, scratch: str | Path, nodes: int = 2, cpus: int = 1, object_store_mb: int = 80,
                 token: str | Path | None = None):
        import subprocess

        self.scratch = Path(scratch).absolute()
        # Ray puts its sockets at <temp-dir>/session_<date>_<time>_<us>_<pid>/sockets/plasma_store
        # (up to 64 characters after the temp dir), and a socket's path is at most 107 bytes.
        if len(str(self.scratch / "ray")) > 107 - 64:
            raise ComputeError(f"{self.scratch}: too long a path for Ray's sockets (at most "
                               f"{107 - 64 - 4} characters); take a shorter scratch folder, e.g. under /tmp")
        self.scratch.mkdir(parents=True, exist_ok=True)
        # A driver process reads its token once: clusters one process drives one after another share one.
        token = Path(token) if token else self.scratch / "auth_token"
        if not token.is_file():
            token.write_text(secrets.token_hex(32))
        self.env = {**os.environ, **RAY_ENV, "RAY_AUTH_TOKEN_PATH": str(token)}
        self.env.pop("RAY_ADDRESS", None)
        # Ray replaces 127.0.0.1 (and localhost) in --node-ip-address and --address by the
        # machine's routable address; other loopback addresses it keeps. So node i is 127.0.0.<i+2>:
        # every address Ray hands out is loopback, and each node's is its own.
        self.address = f"{loopback(0)}:{_free_port()}"
        ray_cli = str(Path(sys.executable).with_name("ray"))
        common = [f"--num-cpus={cpus}",
                  f"--object-store-memory={object_store_mb * 1024 ** 2}", "--disable-usage-stats",
                  "--min-worker-port=0", "--max-worker-port=0"]
        try:
            for i in range(nodes):
                where = ([f"--node-ip-address={loopback(i)}"]
                         + (["--head", f"--port={self.address.rsplit(':', 1)[1]}", "--include-dashboard=false",
                             f"--temp-dir={self.scratch / 'ray'}"] if i == 0 else [f"--address={self.address}"]))
                ports = [f"--dashboard-agent-listen-port={_free_port()}", f"--metrics-export-port={_free_port()}",
                         f"--runtime-env-agent-port={_free_port()}", f"--dashboard-agent-grpc-port={_free_port()}"]
                proc = subprocess.run([ray_cli, "start", *where, *common, *ports], env=self.env,
                                      capture_output=True, text=True, timeout=120)
                if proc.returncode != 0:
                    raise ComputeError(f"ray start ({'head' if i == 0 else f'node {i}'}) failed: "
                                       f"{proc.stdout[-2000:]}{proc.stderr[-2000:]}")
        except BaseException:
            self.stop()
            raise

    def processes(self) -> list[int]:
        """This cluster's processes (ids): those naming its scratch folder, and their children."""
        return _processes_naming(str(self.scratch))

    def stop(self) -> None:
        import signal
        import time

        pids = self.processes()
        for sig, wait_s in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
            for pid in pids:
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait_s
            while pids and time.monotonic() < deadline:
                pids = [pid for pid in pids if Path(f"/proc/{pid}").exists() and not _zombie(pid)]
                time.sleep(0.1)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
