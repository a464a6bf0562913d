"""Fuzz targets (hypothesis), shared by tests/unit/test_fuzz.py (500 cases each, derandomized:
the same cases every run, so CI is not flaky and a failure reproduces) and
benchmarks/fuzz_bench.py (10 000 each, random: new cases every run).

The only outcomes allowed are a correct read or one clear error of the project's:
* spec: random keys, types and values in a task spec (as data and as YAML text) -> a TaskSpec or SpecError;
* cdr: BatchDecoder on random valid messages of random types -> rosbags' values, bit for bit; on
  damaged ones -> values (equal to rosbags' where rosbags reads them) or CdrDecodeError/RaggedFieldError;
* bags: mcap (uncompressed, zstd, lz4) and db3 files truncated or damaged, through ingest's readers
  -> the bag's data (a cut one read with recover: a prefix of the whole one's) or IngestError.
Each case runs under a time limit (a hang is a failure) and the run reports its peak memory.
"""

from __future__ import annotations

import contextlib
import functools
import resource
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent / "unit"))  # test_cdr's reference helpers

CASE_LIMIT_S = 20.0  # one case taking longer is a hang (the slowest take well under a second)


class Hang(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: float):
    def alarm(signum, frame):
        raise Hang(f"no outcome after {seconds:g} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ---------------------------------------------------------------- spec YAML

SPEC_KEYS = ["version", "task", "description", "rate_hz", "observation", "action", "reward", "episodes",
             "labels", "on_stale", "on_nonfinite", "observation_order", "types", "topic", "type", "joints",
             "names", "fields", "size", "max_age_s", "omit", "clip", "tf", "parent", "child", "low", "high",
             "field", "from", "gap_s", "default", "msg", "scale"]
SCALARS = (st.none() | st.booleans() | st.integers(-10**12, 10**12)
           | st.floats(allow_nan=True, allow_subnormal=False)  # some extension module here sets flush-to-zero
           | st.text(max_size=12) | st.sampled_from(SPEC_KEYS + ["/joint_states", "sensor_msgs/msg/JointState",
                                                                  "std_msgs/msg/Float64MultiArray", "position",
                                                                  "per_bag", "episode_events", "gap", "drop"]))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.sampled_from(SPEC_KEYS) | st.text(max_size=6), inner, max_size=4),
                      max_leaves=12)


@functools.lru_cache(maxsize=1)
def base_specs() -> list:
    from robot_bags import ACME_SPEC, ARM_TRAJECTORY_SPEC, TF_SPEC

    config = Path(__file__).resolve().parent.parent / "src" / "oil_nodes" / "config"
    texts = [ACME_SPEC, ARM_TRAJECTORY_SPEC, TF_SPEC] + [(config / f).read_text() for f in
                                                         ("reacher.yaml", "example_arm.yaml", "hopper.yaml")]
    return [yaml.safe_load(t) for t in texts]


def _mutate(data, draw, depth=0):
    """``data`` with one thing changed somewhere inside: a value replaced, a key dropped or added."""
    # Mostly deep down (the root replaced is refused at once, and rarely tells anything).
    if isinstance(data, dict) and data and depth < 6 and (depth == 0 or draw(st.integers(0, 6))):
        key = draw(st.sampled_from(sorted(data, key=str)))
        return {**data, key: _mutate(data[key], draw, depth + 1)}
    if isinstance(data, list) and data and depth < 6 and draw(st.integers(0, 6)):
        i = draw(st.integers(0, len(data) - 1))
        return data[:i] + [_mutate(data[i], draw, depth + 1)] + data[i + 1:]
    what = draw(st.sampled_from(["replace", "drop", "add"]))
    if what == "drop" and isinstance(data, dict) and data:
        key = draw(st.sampled_from(sorted(data, key=str)))
        return {k: v for k, v in data.items() if k != key}
    if what == "add" and isinstance(data, dict):
        return {**data, draw(st.sampled_from(SPEC_KEYS) | st.text(max_size=6)): draw(VALUES)}
    return draw(VALUES)


def spec_case(data) -> None:
    from oil_nodes.spec import SpecError, TaskSpec

    draw = data.draw
    spec = draw(st.sampled_from(base_specs()))
    for _ in range(draw(st.integers(0, 3))):  # 0: the spec as it is, through the same paths
        spec = _mutate(spec, draw)
    try:
        if draw(st.booleans()):
            TaskSpec.from_dict(spec, source="fuzz")
        else:  # as text, with characters changed too
            text = yaml.safe_dump(spec, sort_keys=False) if isinstance(spec, (dict, list)) else str(spec)
            if draw(st.booleans()) and text:
                i = draw(st.integers(0, len(text) - 1))
                text = text[:i] + draw(st.text(max_size=4)) + text[i + draw(st.integers(0, 4)):]
            TaskSpec.from_yaml(text, source="fuzz")
    except SpecError as exc:
        assert str(exc).startswith("task spec fuzz"), f"a SpecError that does not name the spec: {exc}"


# ---------------------------------------------------------------- CDR


@functools.lru_cache(maxsize=64)
def random_type(seed: int):
    from test_cdr import random_types

    return random_types(np.random.default_rng(5000 + seed), f"fz{seed}")


def cdr_case(data) -> None:
    from test_cdr import check, random_value, ser

    from oil_nodes.cdr import BatchDecoder, CdrDecodeError, RaggedFieldError

    draw = data.draw
    ts, top = random_type(draw(st.integers(0, 63)))
    little = draw(st.booleans())
    raws = []
    for i in range(draw(st.integers(1, 12))):  # (an empty batch: test_cdr.test_empty_batch)
        sseed = draw(st.integers(0, 3)) if draw(st.integers(0, 3)) else 1000 + i  # shared layouts, some unique
        srng, vrng = np.random.default_rng(sseed), np.random.default_rng(draw(st.integers(0, 2**32)))
        msg = ts.types[top](*[random_value(ts, d, srng, vrng) for _, d in ts.fielddefs[top][1]])
        raws.append(ser(msg, top, ts, little=little))
    if draw(st.booleans()):
        check(ts, top, raws)  # valid: rosbags' values, bit for bit
        return
    # Damaged: some messages cut, bytes flipped, or replaced by garbage.
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(raws) - 1))
        raw = bytearray(raws[i])
        how = draw(st.sampled_from(["cut", "flip", "garbage", "grow"]))
        if how == "cut":
            raw = raw[:draw(st.integers(0, len(raw)))]
        elif how == "flip" and raw:
            for _ in range(draw(st.integers(1, 4))):
                raw[draw(st.integers(0, len(raw) - 1))] ^= 1 << draw(st.integers(0, 7))
        elif how == "grow":
            raw += draw(st.binary(max_size=16))
        else:
            raw = bytearray(draw(st.binary(max_size=64)))
        raws[i] = bytes(raw)
    fields = list(BatchDecoder(ts, top, []).valid_fields)
    try:
        BatchDecoder(ts, top, fields).decode(raws)
    except (CdrDecodeError, RaggedFieldError):
        return
    try:  # decoded: where rosbags reads every message too, the values must be its values
        for raw in raws:
            ts.deserialize_cdr(raw, top)
    except Exception:  # rosbags' own errors for damaged bytes (several types)
        return
    try:
        check(ts, top, raws)
    except RaggedFieldError:
        pass


# ---------------------------------------------------------------- bags


@functools.lru_cache(maxsize=1)
def bag_fixtures() -> dict:
    """Small acme recordings, once: {kind: (file bytes, suffix, the whole bag's streams)}."""
    from oil_nodes import msgtypes
    from oil_nodes.bagio import BagWriter
    from robot_bags import ACME_ARM_STATE, write_acme_mcap

    work = Path(tempfile.mkdtemp(prefix="oil_fuzz_bags_"))
    files = {}
    for compression in ("none", "zstd", "lz4"):
        path = work / f"acme_{compression}.mcap"
        write_acme_mcap(path, 30, compression, chunk_size=2048)
        files[compression] = path
    # The db3: the same messages through rosbags' sqlite3 writer.
    from mcap.reader import make_reader

    store = msgtypes.store_with({"acme_msgs/msg/ArmState": ACME_ARM_STATE})
    writer = BagWriter(work / "acme_db3", "sqlite3", store)
    types = {"/arm/state": "acme_msgs/msg/ArmState", "/arm/command": "std_msgs/msg/Float64MultiArray"}
    for topic, msgtype in types.items():
        writer.add_topic(topic, msgtype)
    writer.open()
    with open(files["none"], "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            writer.write(channel.topic, message.log_time, message.data)
    writer.close()
    files["db3"] = next((work / "acme_db3").glob("*.db3"))
    out = {}
    for kind, path in files.items():
        out[kind] = (path.read_bytes(), path.suffix, _streams(read_bag(path, recover=False)))
    return out


@functools.lru_cache(maxsize=1)
def acme_spec():
    from oil_nodes.spec import TaskSpec
    from robot_bags import ACME_ARM_STATE, ACME_SPEC

    return TaskSpec.from_yaml(ACME_SPEC, source="acme", bag_definitions={"acme_msgs/msg/ArmState": ACME_ARM_STATE})


def read_bag(path: Path, recover: bool):
    from oil_nodes import msgtypes
    from oil_nodes.ingest import BagReader, bag_definitions

    bag_definitions([path])  # ingest's first look at a bag: must not raise, whatever the bytes
    spec = acme_spec()
    return BagReader(path, spec, msgtypes.store_with(spec.custom_types()), recover).read()


def _streams(bag) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(s.times, s.values) for s in [*bag.observations, bag.action]]


def bag_case(data, work: Path) -> None:
    from oil_nodes.ingest import IngestError

    draw = data.draw
    kind = draw(st.sampled_from(["none", "zstd", "lz4", "db3"]))
    whole, suffix, streams = bag_fixtures()[kind]
    raw = bytearray(whole)
    how = draw(st.sampled_from(["cut", "cut", "flip", "garbage", "splice"]))
    if how == "cut":
        raw = raw[:draw(st.integers(0, len(raw)))]
    elif how == "flip":
        for _ in range(draw(st.integers(1, 8))):
            raw[draw(st.integers(0, len(raw) - 1))] ^= 1 << draw(st.integers(0, 7))
    elif how == "garbage":
        at = draw(st.integers(0, len(raw)))
        raw[at:at + draw(st.integers(0, 64))] = draw(st.binary(max_size=64))
    else:  # a stretch repeated or moved, as a confused writer might
        a, b = sorted((draw(st.integers(0, len(raw))), draw(st.integers(0, len(raw)))))
        raw[draw(st.integers(0, len(raw))):0] = raw[a:min(b, a + 4096)]
    path = work / f"fuzz{suffix}"
    for extra in (path.with_name(path.name + "-journal"), path.with_name(path.name + "-wal")):
        extra.unlink(missing_ok=True)
    path.write_bytes(bytes(raw))
    recover = draw(st.booleans())
    try:
        bag = read_bag(path, recover)
    except IngestError as exc:
        assert str(exc).startswith(f"bag {path}"), f"an IngestError that does not name the bag: {exc}"
        return
    if how == "cut" and kind != "db3":  # read whole or recovered: what it holds is the recording's start
        for (t, v), (wt, wv) in zip(_streams(bag), streams):
            assert len(t) <= len(wt) and np.array_equal(t, wt[:len(t)]), "a cut bag gave other times"
            assert np.array_equal(v, wv[:len(v)], equal_nan=True), "a cut bag gave other values"


# ---------------------------------------------------------------- running

TARGETS = ("spec", "cdr", "bags")


def run(target: str, examples: int, raise_failures: bool, derandomize: bool) -> dict:
    """Run a target for ``examples`` cases: {cases, failures, first_failure, seconds, peak_rss_mb}.
    With ``raise_failures`` the first failure is raised (hypothesis shrinks it and prints the case)."""
    stats = {"cases": 0, "failures": 0, "first_failure": None}
    work = Path(tempfile.mkdtemp(prefix=f"oil_fuzz_{target}_"))
    body = {"spec": spec_case, "cdr": cdr_case, "bags": lambda data: bag_case(data, work)}[target]
    if target == "bags":
        bag_fixtures()
    elif target == "spec":
        base_specs()

    @settings(max_examples=examples, deadline=None, database=None, derandomize=derandomize,
              suppress_health_check=list(HealthCheck), print_blob=True)
    @given(st.data())
    def prop(data):
        stats["cases"] += 1
        try:
            with time_limit(CASE_LIMIT_S):
                body(data)
        except Exception as exc:
            stats["failures"] += 1
            if stats["first_failure"] is None:
                stats["first_failure"] = f"{type(exc).__name__}: {exc}"[:500]
            if raise_failures:
                raise

    t0 = time.perf_counter()
    prop()
    stats["seconds"] = round(time.perf_counter() - t0, 2)
    stats["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return stats
