"""Recordings that did not finish (a killed recorder): refused with a pointer to --recover, then recovered."""

import shutil

import numpy as np
import pytest

from conftest import CONFIG, REPO
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import IngestError, format_report, ingest
from oil_nodes.nodes import ingest as ingest_cli

SPEC = CONFIG / "reacher.yaml"


def truncated_mcap(tmp_path, fraction):
    """The bundled reacher bag as a killed mcap recorder leaves it: in small zstd chunks, as a
    recorder flushes them, the file cut short (no footer, the last chunk broken), in a rosbag2
    folder without metadata.yaml."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    src = REPO / "bags" / "reacher_mixed_mcap" / "reacher_mixed_mcap.mcap"
    chunked = tmp_path / "chunked.mcap"
    with open(src, "rb") as f, open(chunked, "wb") as out:
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        writer = Writer(out, chunk_size=8192, compression=CompressionType.ZSTD)
        writer.start(header.profile, header.library)
        schemas = {i: writer.register_schema(s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
        channels = {i: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], c.metadata)
                    for i, c in summary.channels.items()}
        for _, channel, msg in reader.iter_messages():
            writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        writer.finish()
    folder = tmp_path / "run"
    folder.mkdir()
    data = chunked.read_bytes()
    (folder / "run_0.mcap").write_bytes(data[: int(len(data) * fraction)])
    return folder, len(data)


def test_a_truncated_mcap_is_refused_then_its_intact_chunks_are_read(tmp_path, capsys):
    folder, size = truncated_mcap(tmp_path, 0.6)
    full = tmp_path / "full.oilds"
    ingest([tmp_path / "chunked.mcap"], SPEC, full)
    with pytest.raises(IngestError, match=r"run_0.mcap has no mcap footer: the recording did not finish; "
                                          r"`ingest --recover` reads what it holds"):
        ingest([folder], SPEC, tmp_path / "cut.oilds")
    assert not (tmp_path / "cut.oilds").exists()
    report = ingest([folder], SPEC, tmp_path / "cut.oilds", recover=True)
    rec = report["recovered"][0]
    assert rec["file"] == "run_0.mcap" and rec["file_bytes"] == int(size * 0.6) and 0 < rec["intact_bytes"] < rec["file_bytes"]
    cut, whole = Dataset.load(tmp_path / "cut.oilds"), Dataset.load(full)
    assert 0 < cut.num_episodes < whole.num_episodes
    # What was recovered is what the full bag holds: its first episodes, and of the one the
    # recorder was in when it died, the steps before (no END marker: "unterminated").
    n = sum(e.length for e in cut.episodes)
    lengths = [e.length for e in cut.episodes]
    assert lengths[:-1] == [e.length for e in whole.episodes[: cut.num_episodes - 1]]
    assert cut.episodes[-1].outcome == "unterminated" and lengths[-1] <= whole.episodes[cut.num_episodes - 1].length
    np.testing.assert_array_equal(cut.observations, whole.observations[:n])
    np.testing.assert_array_equal(cut.actions, whole.actions[:n])
    assert rec["lost_bytes"] >= rec["file_bytes"] - rec["intact_bytes"] - rec.get("cut_chunk", {}).get("bytes_read", 0)
    assert f"{rec['messages_read']} message(s) read" in format_report(report)
    assert f"at least {rec['lost_bytes']} bytes of run_0.mcap lost" in format_report(report)
    assert ingest_cli.main([str(folder), "--task", "reacher", "-o", str(tmp_path / "cli.oilds")]) == 1
    assert "--recover" in capsys.readouterr().err
    assert ingest_cli.main([str(folder), "--task", "reacher", "-o", str(tmp_path / "cli.oilds"), "--recover"]) == 0
    assert "recovered" in capsys.readouterr().out


def test_a_db3_folder_without_metadata_is_refused_then_read(tmp_path):
    src = REPO / "bags" / "reacher_mixed_db3"
    folder = tmp_path / "run"
    folder.mkdir()
    shutil.copy(next(src.glob("*.db3")), folder / "run_0.db3")  # the recorder died before writing metadata.yaml
    with pytest.raises(IngestError, match=r"has run_0.db3 but no metadata.yaml: the recording did not finish; "
                                          r"`ingest --recover`"):
        ingest([folder], SPEC, tmp_path / "x.oilds")
    report = ingest([folder], SPEC, tmp_path / "x.oilds", recover=True)
    ingest([src], SPEC, tmp_path / "full.oilds")
    a, b = Dataset.load(tmp_path / "x.oilds"), Dataset.load(tmp_path / "full.oilds")
    np.testing.assert_array_equal(a.observations, b.observations)  # every committed row is there
    assert "not countable" in format_report(report)


def test_a_loose_db3_file_is_not_taken_for_an_unfinished_recording(tmp_path):
    shutil.copy(next((REPO / "bags" / "reacher_mixed_db3").glob("*.db3")), tmp_path / "monday.db3")
    ingest([tmp_path / "monday.db3"], SPEC, tmp_path / "x.oilds")  # no error, no flag needed


KILLED_SQLITE_WRITER = """
import os, sqlite3, sys
con = sqlite3.connect(sys.argv[1], isolation_level=None)
con.execute(f"PRAGMA journal_mode={sys.argv[2]}")
con.execute("PRAGMA wal_autocheckpoint=0")  # committed WAL frames stay in the WAL, as a killed writer leaves them
con.execute("PRAGMA cache_size=5")  # the torn transaction's pages spill into the file, as a long one's do
span = con.execute("SELECT max(timestamp) - min(timestamp) + 1000000000 FROM messages").fetchone()[0]
if sys.argv[2] == "WAL":  # a transaction committed, into the WAL only
    con.execute("INSERT INTO messages(topic_id, timestamp, data) SELECT topic_id, timestamp + ?, data FROM messages "
                "WHERE id <= 100", (span,))
con.execute("BEGIN")
con.execute("INSERT INTO messages(topic_id, timestamp, data) SELECT topic_id, timestamp + ?, data FROM messages",
            (2 * span,))
os._exit(0)  # killed inside the transaction: never committed
"""


@pytest.mark.parametrize("mode", ["DELETE", "WAL"])
def test_a_db3_with_a_torn_last_transaction_gives_its_committed_rows(tmp_path, mode):
    """A db3 whose writer was killed inside a transaction, with the rollback journal or WAL it
    left: read through sqlite's own recovery (on a copy), the committed rows and no others."""
    import subprocess
    import sys

    from oil_nodes import bagread

    src = next((REPO / "bags" / "reacher_mixed_db3").glob("*.db3"))
    bag = tmp_path / "monday.db3"
    shutil.copy(src, bag)
    subprocess.run([sys.executable, "-c", KILLED_SQLITE_WRITER, str(bag), mode], check=True)
    assert bagread.hot_journal(bag) == ("wal" if mode == "WAL" else "journal")
    before = bag.read_bytes()
    with pytest.raises(IngestError, match=f"monday.db3 has a hot {bagread.hot_journal(bag)} file beside it: "
                                          r"its writer did not finish; `ingest --recover`"):
        ingest([bag], SPEC, tmp_path / "x.oilds")
    report = ingest([bag], SPEC, tmp_path / "x.oilds", recover=True)
    assert bag.read_bytes() == before  # the bag itself is never written
    ingest([src], SPEC, tmp_path / "full.oilds")
    whole, got = Dataset.load(tmp_path / "full.oilds"), Dataset.load(tmp_path / "x.oilds")
    rec = report["recovered"][0]
    import apsw

    rows = apsw.Connection(str(src)).execute("SELECT count(*) FROM messages").fetchall()[0][0]
    if mode == "DELETE":  # rolled back: exactly the rows committed before
        assert rec["messages_read"] == rows and rec["torn_rows_dropped"] > 0
        np.testing.assert_array_equal(got.observations, whole.observations)
        assert "sqlite rolled back its torn transaction" in format_report(report)
    else:  # the WAL's committed transaction too, not the torn one
        assert rec["messages_read"] == rows + 100
        np.testing.assert_array_equal(got.observations[: len(whole)], whole.observations)
        assert "sqlite replayed the committed frames of its WAL" in format_report(report)
