"""Recordings cut inside a chunk (a recorder killed by power loss): read to the last whole
message, the custom types resolved from the schema records the cut file still holds."""

import struct

import numpy as np
import pytest

from oil_nodes import bagread
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import IngestError, format_report, ingest
from oil_nodes.nodes import spec_check
from robot_bags import ACME_SPEC, write_acme_mcap

STEPS = 2000  # 4000 messages, about 540 KiB: one rosbag2 chunk (768 KiB) holds the whole recording


@pytest.fixture
def spec_file(tmp_path):
    path = tmp_path / "acme.yaml"
    path.write_text(ACME_SPEC)
    return path


def cut(tmp_path, compression, fraction=0.6, of_chunk=False):
    """The acme recording cut at ``fraction`` of its length (or of its chunk's: compressed, the
    chunk is a small part of the file); (cut file, whole file, messages written)."""
    from mcap.reader import make_reader

    whole = tmp_path / f"whole_{compression}.mcap"
    written = write_acme_mcap(whole, STEPS, compression)
    data = whole.read_bytes()
    at = int(len(data) * fraction)
    if of_chunk:
        with open(whole, "rb") as f:
            (index,) = make_reader(f).get_summary().chunk_indexes
        at = index.chunk_start_offset + int(index.chunk_length * fraction)
    path = tmp_path / f"cut_{compression}.mcap"
    path.write_bytes(data[:at])
    return path, whole, written


def messages_before(whole, written, at):
    """How many of the messages lie whole in the first ``at`` bytes of an uncompressed file
    (found by their record's channel, sequence and times, unique to each)."""
    data, n = whole.read_bytes(), 0
    for seq, (ns, topic) in enumerate(written):
        pos = data.find(struct.pack("<HIQQ", 1 if topic == "/arm/state" else 2, seq, ns, ns))
        assert pos > 0
        length = struct.unpack_from("<Q", data, pos - 8)[0]
        n += pos + length <= at
    return n


def read_all(path, recovered=None):
    out = []
    for topic, times, raws in bagread.read_batches(path, {"/arm/state", "/arm/command"}, recovered):
        out += [(t, topic, bytes(r)) for t, r in zip(times, raws)]
    return sorted(out)


def test_a_cut_uncompressed_chunk_is_read_to_its_last_whole_message(tmp_path, spec_file, capsys):
    path, whole, written = cut(tmp_path, "none")
    # Without --recover: the unfinished recording is named, with the way to read it
    # (not "unknown message type": the definition is in the file).
    with pytest.raises(IngestError, match=r"cut_none.mcap has no mcap footer: the recording did not finish; "
                                          r"`ingest --recover`") as refused:
        ingest([path], spec_file, tmp_path / "x.oilds")
    assert "unknown message type" not in str(refused.value)
    assert spec_check.main([str(spec_file), "--bag", str(path)]) == 0
    err = capsys.readouterr().err
    assert "cut_none.mcap has no mcap footer: the recording did not finish" in err and "--recover" in err

    report = ingest([path], spec_file, tmp_path / "cut.oilds", recover=True)
    rec = report["recovered"][0]
    before = messages_before(whole, written, path.stat().st_size)
    assert 0.5 * len(written) < before < 0.7 * len(written)
    assert rec["messages_read"] >= 0.95 * before  # the target: in fact every whole one
    assert rec["messages_read"] == before
    chunk = rec["cut_chunk"]
    assert chunk["compression"] == "none" and chunk["messages_read"] == before
    assert rec["lost_until_ns"] == max(ns for ns, _ in written)
    assert abs(rec["lost_messages_estimate"] - (len(written) - before)) < 0.05 * len(written)
    assert rec["lost_bytes"] == chunk["bytes"] - chunk["bytes_read"] > 0.3 * chunk["bytes"]  # its records past the cut
    text = format_report(report)
    assert f"{before} message(s) read" in text and "about" in text and "the uncompressed chunk it was cut in" in text

    ingest([whole], spec_file, tmp_path / "whole.oilds")
    got, full = Dataset.load(tmp_path / "cut.oilds"), Dataset.load(tmp_path / "whole.oilds")
    assert got.spec.custom_types().keys() == {"acme_msgs/msg/ArmState"}  # resolved from the cut file
    n = len(got)
    assert n >= 0.95 * (before // 2) - 2
    np.testing.assert_array_equal(got.observations, full.observations[:n])
    np.testing.assert_array_equal(got.actions, full.actions[:n])


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_cut_compressed_chunk_is_read_as_far_as_it_decodes(tmp_path, spec_file, compression):
    path, whole, written = cut(tmp_path, compression, of_chunk=True)
    recovered: dict = {}
    got, full = read_all(path, recovered), read_all(whole)
    assert got == full[: len(got)]  # a prefix of the recording, byte for byte
    assert len(got) >= 0.3 * len(full)  # lost: the blocks the cut left incomplete (128 KiB zstd, 64 KiB lz4)
    assert recovered["cut_chunk"]["compression"] == compression
    assert recovered["cut_chunk"]["messages_read"] == len(got)
    report = ingest([path], spec_file, tmp_path / "cut.oilds", recover=True)
    assert report["recovered"][0]["messages_read"] == len(got)
    assert Dataset.load(tmp_path / "cut.oilds").spec.custom_types().keys() == {"acme_msgs/msg/ArmState"}


def test_damage_inside_a_whole_file_is_an_error_not_a_cut(tmp_path):
    path = tmp_path / "bad.mcap"
    write_acme_mcap(path, 50)
    data = bytearray(path.read_bytes())
    pos = data.find(struct.pack("<HIQQ", 2, 1, 1_000_001_000, 1_000_001_000))
    data[pos - 8:pos] = struct.pack("<Q", 10**6)  # a message record claiming a megabyte, inside its chunk
    path.write_bytes(bytes(data))
    with pytest.raises(bagread.BadMcap, match=r"bad.mcap: a record of 1000000 bytes at byte \d+ runs past its chunk"):
        read_all(path)
