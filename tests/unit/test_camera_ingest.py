"""Camera bags through ingest: frames aligned as-of, stored memory-mapped; drops, late and stale frames counted;
a size change and bad frames refused by name; version-1 datasets still load."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from camera_bags import CAMERA_SPEC, PERIOD_NS, STEPS, T0, frame, write_camera_bag
from oil_nodes.camera import compressed_fields, preprocess
from oil_nodes.dataset import VERSION, Dataset, DatasetError
from oil_nodes.ingest import IngestError, format_report, ingest
from oil_nodes.spec import TaskSpec

ARTIFACTS = Path(__file__).parent / "artifacts"


@pytest.fixture
def spec():
    return TaskSpec.from_yaml(CAMERA_SPEC)


def wrist(k, spec):
    return preprocess(spec.camera("wrist"), SimpleNamespace(**compressed_fields(frame(k), "png")))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_camera_frames_are_aligned_and_memory_mapped(tmp_path, spec, storage):
    bag = write_camera_bag(tmp_path / "bag", storage)
    report = ingest([bag], spec, tmp_path / "d.oilds")
    ds = Dataset.load(tmp_path / "d.oilds")
    assert ds.meta["version"] == VERSION == 2 and [c.name for c in ds.spec.cameras] == ["front", "wrist"]
    # The grid starts when every topic has been seen: the first frame, 2 ms after the first joint state.
    assert ds.timestamps[0] == T0 + 2_000_000 and len(ds) == STEPS
    front = ds.frames("front")
    assert isinstance(front, np.memmap) and front.shape == (len(ds), 12, 16, 3) and front.dtype == np.uint8
    for i, t in enumerate(ds.timestamps):
        k = (t - T0 - 2_000_000) // PERIOD_NS  # the latest frame stamped at or before the sample
        np.testing.assert_array_equal(front[i], frame(k))
        np.testing.assert_array_equal(ds.frames("wrist")[i], wrist(k, spec))
    picked = ds.frames("front")[np.array([3, 0, 3])]
    np.testing.assert_array_equal(picked[1], frame(0))
    np.testing.assert_array_equal(ds.observations[:, 1], -ds.observations[:, 0])  # joints by name, as before
    cams = report["cameras"]
    assert cams["front"]["frames"] == STEPS and cams["front"]["rate_hz"] == pytest.approx(10)
    assert cams["front"]["dropped"] == cams["front"]["late"] == cams["front"]["stale_samples"] == 0
    assert cams["wrist"]["source"] == "12x16" and cams["wrist"]["shape"] == [4, 6, 1]
    assert cams["front"]["decode_ms_per_frame"] > 0
    assert "camera front (/camera/front/image_raw, 12x16 -> 12x16x3): 10.0 Hz, 12 frames, dropped 0" in format_report(report)
    meta = json.loads((tmp_path / "d.oilds" / "meta.json").read_text())
    assert [c["file"] for c in meta["cameras"]] == ["frames/front.npy", "frames/wrist.npy"]
    assert not list(tmp_path.glob(".*"))  # no scratch left beside the dataset
    # Held-out episodes: the frames of the rest, by row
    held = ds.holding_out([])
    assert held is ds


def test_dropped_late_and_stale_frames_are_counted(tmp_path, spec):
    bag = write_camera_bag(tmp_path / "bag", skip=(4, 5, 6), late_ns={8: 400_000_000, 9: 300_000_000})
    report = ingest([bag], spec, tmp_path / "d.oilds")
    front = report["cameras"]["front"]
    assert front["dropped"] == 3 and front["frames"] == STEPS - 3
    assert front["late"] == 2  # logged 0.3 s and 0.4 s after their stamps, max_age_s 0.15
    # Samples at frames 5 and 6 see frame 3, 0.2 and 0.3 s old: stale, dropped (on_stale: drop)
    assert front["stale_samples"] == 2 and report["counts"]["stale_dropped"] == 2
    ds = Dataset.load(tmp_path / "d.oilds")
    assert len(ds) == STEPS - 2
    k = (ds.timestamps - T0 - 2_000_000) // PERIOD_NS
    seen = np.where(np.isin(k, (4, 5, 6)), 3, k)
    for i in range(len(ds)):
        np.testing.assert_array_equal(ds.frames("front")[i], frame(seen[i]))


def test_keep_stale_flags_them(tmp_path, spec):
    kept = TaskSpec.from_yaml(CAMERA_SPEC + "on_stale: keep\n")
    bag = write_camera_bag(tmp_path / "bag", skip=(4, 5, 6))
    ingest([bag], kept, tmp_path / "d.oilds")
    ds = Dataset.load(tmp_path / "d.oilds")
    assert len(ds) == STEPS and int(ds.stale.sum()) == 2


def test_camera_that_changes_size_is_refused_by_name(tmp_path, spec):
    bag = write_camera_bag(tmp_path / "bag", sizes={5: (10, 16)})
    with pytest.raises(IngestError, match=r"camera front: topic /camera/front/image_raw: message 5 is 10x16, "
                                          r"the camera's earlier images 12x16"):
        ingest([bag], spec, tmp_path / "d.oilds")
    assert not (tmp_path / "d.oilds").exists() and not list(tmp_path.glob(".d.oilds*"))
    other = write_camera_bag(tmp_path / "other", sizes={k: (10, 16) for k in range(STEPS)})
    with pytest.raises(IngestError, match=r"bag .*other: camera front: .* images are 10x16, bag .*first's 12x16"):
        ingest([write_camera_bag(tmp_path / "first"), other], spec, tmp_path / "d.oilds")


def test_bad_frame_data_names_bag_camera_topic_and_field(tmp_path, spec):
    bag = write_camera_bag(tmp_path / "bag", "sqlite3", bad_data=(3,))
    with pytest.raises(IngestError, match=r"bag .*bag: camera front: message 3: topic /camera/front/image_raw: "
                                          r"field data: 569 bytes, step\*height is 48\*12 = 576"):
        ingest([bag], spec, tmp_path / "d.oilds")


def test_camera_topic_missing_is_named(tmp_path, spec):
    bag = write_camera_bag(tmp_path / "bag")
    d = spec.to_dict()
    d["observation"][1]["image"]["topic"] = "/camera/left"
    with pytest.raises(IngestError, match=r"topic /camera/left \(camera front\) is not in the bag"):
        ingest([bag], TaskSpec.from_dict(d), tmp_path / "d.oilds")


def test_holding_out_keeps_the_frames_of_the_rest(tmp_path, spec):
    bags = [write_camera_bag(tmp_path / f"bag{i}", steps=6 + i) for i in range(3)]
    ingest(bags, spec, tmp_path / "d.oilds")
    ds = Dataset.load(tmp_path / "d.oilds")
    held = ds.holding_out([1])
    rows = np.r_[0:ds.episodes[0].length, ds.episodes[2].start:ds.episodes[2].stop]
    np.testing.assert_array_equal(held.frames("wrist")[np.arange(len(held))], ds.frames("wrist")[rows])
    np.testing.assert_array_equal(np.asarray(held.frames("front")), ds.frames("front")[rows])
    with pytest.raises(DatasetError, match="no camera 'rear'"):
        ds.frames("rear")


def test_version_1_dataset_still_loads():
    ds = Dataset.load(ARTIFACTS / "version1.oilds")
    assert ds.meta["version"] == 1 and not ds.spec.cameras and len(ds) > 0
    assert ds.observations.shape == (len(ds), ds.spec.obs_dim)
