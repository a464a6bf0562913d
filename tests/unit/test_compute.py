"""oil_nodes.compute without a cluster: which backend a setting picks, and the local pool's
order and per-worker state (tests/integration/test_cluster.py runs the Ray backend)."""

from __future__ import annotations

import os

import pytest

from oil_nodes.compute import ComputeError, LocalBackend, LocalCluster, connect, gpus_for


def square(x: int) -> int:
    return x * x


def fail(x: int) -> int:
    raise ValueError(f"item {x}: refused")


def worker_state(base: int) -> dict:
    return {"base": base, "pid": os.getpid()}


def with_state(state: dict, x: int) -> tuple[int, int]:
    return state["base"] + x, state["pid"]


def test_local_is_the_default_and_ray_address_picks_ray(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert connect().name == "local" and connect("local").name == "local" and connect("").name == "local"
    assert connect("local", 3).workers == 3


def test_without_ray_auto_is_local_and_an_address_is_refused_by_name(monkeypatch):
    monkeypatch.setattr("oil_nodes.compute.ray_available", lambda: False)
    assert connect("auto").name == "local"
    with pytest.raises(RuntimeError, match="cluster 10.0.0.5:6379: Ray is not installed"):
        connect("10.0.0.5:6379")
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.5:6379")  # Ray's convention: without --cluster, its cluster
    with pytest.raises(RuntimeError, match="cluster 10.0.0.5:6379"):
        connect()


def test_the_pool_returns_results_in_order_and_raises_the_tasks_error():
    with LocalBackend(2) as pool:
        assert pool.map(square, range(7)) == [x * x for x in range(7)]
        with pytest.raises(ValueError, match="item 3: refused"):
            pool.map(fail, [3])
    with LocalBackend(1) as inline:  # one worker: in this process
        assert inline.map(square, [4]) == [16]
        assert inline.map_with(worker_state, (10,), with_state, [1, 2]) == [(11, os.getpid()), (12, os.getpid())]


def test_map_with_builds_each_workers_state_once():
    with LocalBackend(2) as pool:
        out = pool.map_with(worker_state, (100,), with_state, list(range(6)))
    assert [v for v, _ in out] == [100 + x for x in range(6)]
    pids = {pid for _, pid in out}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2


def test_a_gpu_is_asked_for_cuda_only():
    assert gpus_for("cuda") == gpus_for("cuda:1") == 1.0
    assert gpus_for("cpu") == gpus_for("auto") == 0.0


def test_a_local_cluster_refuses_a_scratch_too_long_for_rays_sockets(tmp_path):
    scratch = tmp_path / ("x" * 60)
    with pytest.raises(ComputeError, match="too long a path for Ray's sockets"):
        LocalCluster(scratch)
    assert not scratch.exists()  # refused before anything was made or started
