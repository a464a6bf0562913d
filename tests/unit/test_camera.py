"""Cameras: every encoding decoded against a frame built by hand, crop and resize, bad frames named, the spec's image entries."""

import copy
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from oil_nodes import msgtypes
from oil_nodes.camera import COMPRESSED_IMAGE, IMAGE, CameraSpec, FrameError, compressed_fields, decode, image_fields, preprocess
from oil_nodes.nodes import spec_check
from oil_nodes.spec import SpecError, TaskSpec

H, W = 6, 8
RGB = np.arange(H * W * 3, dtype=np.uint8).reshape(H, W, 3) * 5  # distinct values per pixel and channel
DEPTH_MM = (np.arange(H * W, dtype=np.uint16).reshape(H, W) * 997) % 60000


def cam(channels="rgb", type=IMAGE, height=H, width=W, crop=None):
    return CameraSpec("front", "/camera/front", type, height, width, channels, crop=crop)


def image(encoding, pixels, step_pad=0, big=False):
    """An Image message built by hand: rows of ``pixels`` bytes, ``step_pad`` bytes of padding after each."""
    h, w = pixels.shape[:2]
    rows = pixels.astype(pixels.dtype.newbyteorder(">" if big else "<")).reshape(h, -1).view(np.uint8)
    rows = np.concatenate([rows, np.full((h, step_pad), 0xAB, np.uint8)], axis=1)
    return SimpleNamespace(height=h, width=w, encoding=encoding, is_bigendian=int(big), step=rows.shape[1],
                           data=rows.tobytes())


def grey(rgb):  # ITU-R 601 luma, as OpenCV and ROS compute it
    return np.rint(rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114).astype(np.uint8)


@pytest.mark.parametrize("encoding,pixels", [
    ("rgb8", RGB), ("bgr8", RGB[..., ::-1]),
    ("rgba8", np.concatenate([RGB, np.full((H, W, 1), 7, np.uint8)], -1)),
    ("bgra8", np.concatenate([RGB[..., ::-1], np.full((H, W, 1), 7, np.uint8)], -1)),
])
def test_colour_encodings_give_rgb(encoding, pixels):
    frame = preprocess(cam(), image(encoding, np.ascontiguousarray(pixels), step_pad=3))
    assert frame.dtype == np.uint8 and frame.shape == (H, W, 3)
    np.testing.assert_array_equal(frame, RGB)
    mono = preprocess(cam("mono"), image(encoding, np.ascontiguousarray(pixels)))
    assert mono.shape == (H, W, 1)
    assert np.abs(mono[..., 0].astype(int) - grey(RGB)).max() <= 1


def test_mono8_and_mono16():
    g = grey(RGB)
    np.testing.assert_array_equal(preprocess(cam("mono"), image("mono8", g))[..., 0], g)
    np.testing.assert_array_equal(preprocess(cam("rgb"), image("mono8", g)), np.repeat(g[..., None], 3, -1))
    g16 = g.astype(np.uint16) * 256 + 17
    for big in (False, True):
        np.testing.assert_array_equal(preprocess(cam("mono"), image("mono16", g16, big=big))[..., 0], g)
        depth = preprocess(cam("depth"), image("mono16", g16, big=big))
        assert depth.dtype == np.uint16
        np.testing.assert_array_equal(depth[..., 0], g16)


def test_depth_16uc1_and_32fc1():
    np.testing.assert_array_equal(preprocess(cam("depth"), image("16UC1", DEPTH_MM, step_pad=2))[..., 0], DEPTH_MM)
    metres = DEPTH_MM.astype(np.float32) / 1000
    metres[0, 0], metres[0, 1], metres[0, 2] = np.nan, np.inf, -1.0  # no reading
    out = preprocess(cam("depth"), image("32FC1", metres))[..., 0]
    want = DEPTH_MM.copy()
    want[0, :3] = 0
    np.testing.assert_array_equal(out, want)
    with pytest.raises(FrameError, match="topic /camera/front: field encoding: 16UC1 cannot be a rgb frame"):
        preprocess(cam("rgb"), image("16UC1", DEPTH_MM))


def test_jpeg_and_png():
    smooth = np.zeros((48, 64, 3), np.uint8)
    smooth[..., 0], smooth[..., 1], smooth[:, :, 2] = 200, np.arange(64) * 3, 60  # JPEG keeps smooth images
    for fmt in ("jpeg", "rgb8; jpeg compressed bgr8"):
        data = cv2.imencode(".jpg", smooth[..., ::-1].copy(), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        frame = preprocess(cam(type=COMPRESSED_IMAGE, height=48, width=64), SimpleNamespace(format=fmt, data=data))
        assert np.abs(frame.astype(int) - smooth).max() <= 6
    png = cv2.imencode(".png", np.ascontiguousarray(RGB[..., ::-1]))[1].tobytes()  # lossless: exact
    np.testing.assert_array_equal(preprocess(cam(type=COMPRESSED_IMAGE), SimpleNamespace(format="png", data=png)), RGB)
    png16 = cv2.imencode(".png", DEPTH_MM)[1].tobytes()
    out = preprocess(cam("depth", type=COMPRESSED_IMAGE), SimpleNamespace(format="16UC1; png compressed", data=png16))
    np.testing.assert_array_equal(out[..., 0], DEPTH_MM)
    # compressed_depth_image_transport: a 12-byte header, then the PNG
    header = np.array([1], "<i4").tobytes() + np.zeros(2, "<f4").tobytes()
    out = preprocess(cam("depth", type=COMPRESSED_IMAGE),
                     SimpleNamespace(format="16UC1; compressedDepth png", data=header + png16))
    np.testing.assert_array_equal(out[..., 0], DEPTH_MM)


def test_builders_round_trip_through_rosbags_messages():
    store = msgtypes.typestore()
    Img, Comp = store.types[IMAGE], store.types[COMPRESSED_IMAGE]
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    hdr = Header(stamp=Time(sec=1, nanosec=0), frame_id="cam")
    for encoding in ("rgb8", "bgr8", "rgba8", "bgra8"):
        f = image_fields(RGB, encoding)
        raw = store.serialize_cdr(Img(header=hdr, **{**f, "data": np.frombuffer(f["data"], np.uint8)}), IMAGE)
        np.testing.assert_array_equal(preprocess(cam(), store.deserialize_cdr(raw, IMAGE)), RGB)
    for encoding in ("16UC1", "32FC1"):
        f = image_fields(DEPTH_MM, encoding)
        msg = store.deserialize_cdr(store.serialize_cdr(
            Img(header=hdr, **{**f, "data": np.frombuffer(f["data"], np.uint8)}), IMAGE), IMAGE)
        np.testing.assert_array_equal(preprocess(cam("depth"), msg)[..., 0], DEPTH_MM)
    f = compressed_fields(RGB, "png")
    assert f["format"] == "rgb8; png compressed bgr8"
    msg = store.deserialize_cdr(store.serialize_cdr(
        Comp(header=hdr, format=f["format"], data=np.frombuffer(f["data"], np.uint8)), COMPRESSED_IMAGE), COMPRESSED_IMAGE)
    np.testing.assert_array_equal(preprocess(cam(type=COMPRESSED_IMAGE), msg), RGB)
    f = compressed_fields(DEPTH_MM, "png")
    out = preprocess(cam("depth", type=COMPRESSED_IMAGE), SimpleNamespace(**f))
    np.testing.assert_array_equal(out[..., 0], DEPTH_MM)


def test_crop_then_resize():
    frame, source = decode(cam(height=4, width=4, crop=[1, 2, 4, 4]), image("rgb8", RGB))
    assert source == (H, W)
    np.testing.assert_array_equal(frame, RGB[1:5, 2:6])
    # INTER_AREA halving: each output pixel is the mean of a 2x2 block
    small = preprocess(cam(height=2, width=2, crop=[1, 2, 4, 4]), image("rgb8", RGB))
    block = RGB[1:5, 2:6].astype(float).reshape(2, 2, 2, 2, 3).mean(axis=(1, 3))
    assert np.abs(small - block).max() <= 0.5 + 1e-9
    # depth: nearest, never a blend of readings with "no reading"
    d = DEPTH_MM.copy()
    d[::2, ::2] = 0
    out = preprocess(cam("depth", height=3, width=4), image("16UC1", d))[..., 0]
    assert set(np.unique(out)) <= set(np.unique(d))
    with pytest.raises(FrameError, match=r"topic /camera/front: crop \[4, 0, 4, 4\] .* does not fit the 6x8 image"):
        preprocess(cam(crop=[4, 0, 4, 4]), image("rgb8", RGB))


def test_bad_frames_name_topic_and_field():
    msg = image("rgb8", RGB)
    short = SimpleNamespace(**{**msg.__dict__, "data": msg.data[:-5]})
    with pytest.raises(FrameError, match=r"topic /camera/front: field data: 139 bytes, step\*height is 24\*6 = 144"):
        preprocess(cam(), short)
    with pytest.raises(FrameError, match="topic /camera/front: field encoding: 'yuv422' is not one of"):
        preprocess(cam(), SimpleNamespace(**{**msg.__dict__, "encoding": "yuv422"}))
    with pytest.raises(FrameError, match="topic /camera/front: field step: 10 bytes a row"):
        preprocess(cam(), SimpleNamespace(**{**msg.__dict__, "step": 10}))
    with pytest.raises(FrameError, match="topic /camera/front: field format: 'tiff' is neither JPEG nor PNG"):
        preprocess(cam(type=COMPRESSED_IMAGE), SimpleNamespace(format="tiff", data=b"xx"))
    with pytest.raises(FrameError, match="topic /camera/front: field data: not a decodable image"):
        preprocess(cam(type=COMPRESSED_IMAGE), SimpleNamespace(format="jpeg", data=b"\xff\xd8 not a jpeg"))


SPEC = {
    "version": 1, "task": "cam_arm", "rate_hz": 10,
    "observation": [
        {"topic": "/joint_states", "type": "sensor_msgs/msg/JointState", "joints": ["a", "b"]},
        {"image": {"name": "front", "topic": "/camera/front/image_raw", "type": "sensor_msgs/msg/Image",
                   "height": 84, "width": 84, "channels": "rgb", "crop": [0, 80, 480, 480], "rate_hz": 30}},
        {"image": {"name": "wrist_depth", "topic": "/wrist/depth", "type": "sensor_msgs/CompressedImage",
                   "height": 32, "width": 40, "channels": "depth", "max_age_s": 0.2}},
    ],
    "action": {"topic": "/cmd", "type": "std_msgs/msg/Float64MultiArray", "size": 2, "low": [-1, -1], "high": [1, 1]},
    "episodes": {"from": "per_bag"},
}


def test_spec_cameras_beside_the_vector():
    spec = TaskSpec.from_dict(copy.deepcopy(SPEC))
    assert spec.obs_dim == 2 and spec.observation_names() == ["/joint_states/position/a", "/joint_states/position/b"]
    front, depth = spec.cameras
    assert (front.shape, front.dtype, front.crop, front.rate_hz) == ((84, 84, 3), np.uint8, (0, 80, 480, 480), 30.0)
    assert front.max_age_s == pytest.approx(0.1)  # three of its own periods
    assert (depth.shape, depth.dtype, depth.type, depth.max_age_s) == ((32, 40, 1), np.uint16, COMPRESSED_IMAGE, 0.2)
    again = TaskSpec.from_yaml(spec.to_yaml())
    assert again.cameras == spec.cameras and not spec.differences(again)
    other = copy.deepcopy(SPEC)
    other["observation"][1]["image"]["width"] = 96
    assert spec.differences(TaskSpec.from_dict(other)) == ["camera front: width 84 != 96"]


@pytest.mark.parametrize("index,key,value,message", [
    (1, "channels", "rgbd", r"observation\[1\]\.image\.channels: 'rgbd' is not one of rgb, mono, depth"),
    (1, "type", "sensor_msgs/msg/PointCloud2", r"observation\[1\]\.image\.type: .* is not one of"),
    (1, "height", 0, r"observation\[1\]\.image\.height: expected an integer >= 1"),
    (1, "width", 8.5, r"observation\[1\]\.image\.width: expected an integer >= 1"),
    (1, "crop", [0, 0, 10], r"observation\[1\]\.image\.crop: expected \[top, left, height, width\]"),
    (1, "crop", [0, -1, 10, 10], r"observation\[1\]\.image\.crop\[1\]: expected an integer >= 0"),
    (1, "name", "state", r"observation\[1\]\.image\.name: 'state'"),
    (1, "name", "Front", r"observation\[1\]\.image\.name: 'Front': letters"),
    (2, "name", "front", r"observation\[2\]\.image\.name: camera 'front' is named twice"),
    (2, "topic", "/joint_states", r"observation\[2\]\.image\.topic: /joint_states is also"),
    (1, "fps", 30, r"observation\[1\]\.image\.fps: unknown key"),
    (1, "max_age_s", -1, r"observation\[1\]\.image\.max_age_s: must be > 0"),
])
def test_bad_camera_entries_name_the_key(index, key, value, message):
    d = copy.deepcopy(SPEC)
    d["observation"][index]["image"][key] = value
    with pytest.raises(SpecError, match=message):
        TaskSpec.from_dict(d)


def test_missing_camera_key_and_cameras_only():
    d = copy.deepcopy(SPEC)
    del d["observation"][2]["image"]["channels"]
    with pytest.raises(SpecError, match=r"observation\[2\]\.image\.channels: missing required key"):
        TaskSpec.from_dict(d)
    d = copy.deepcopy(SPEC)
    d["observation"] = d["observation"][1:]
    with pytest.raises(SpecError, match="observation: has no vector entry"):
        TaskSpec.from_dict(d)


def test_spec_check_prints_each_camera(tmp_path, capsys):
    path = tmp_path / "cam.yaml"
    path.write_text(TaskSpec.from_dict(copy.deepcopy(SPEC)).to_yaml())
    assert spec_check.main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "cameras:" in out
    assert "front: 84x84x3 uint8 rgb from /camera/front/image_raw (sensor_msgs/msg/Image, crop [0, 80, 480, 480]" in out
    assert "wrist_depth: 32x40x1 uint16 depth from /wrist/depth (sensor_msgs/msg/CompressedImage" in out
    assert spec_check.main([str(path), "--json"]) == 0
    import json
    doc = json.loads(capsys.readouterr().out)
    assert doc["cameras"][1] == {"name": "wrist_depth", "shape": [32, 40, 1], "dtype": "uint16",
                                 "topic": "/wrist/depth", "type": COMPRESSED_IMAGE}


def test_large_jpeg_is_decoded_smaller_with_the_same_result():
    y, x = np.mgrid[0:480, 0:640]
    big = np.stack([x * 255 // 640, y * 255 // 480, (x // 40 + y // 40) % 2 * 200], -1).astype(np.uint8)
    data = cv2.imencode(".jpg", np.ascontiguousarray(big[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    from oil_nodes.camera import jpeg_size
    assert jpeg_size(np.frombuffer(data, np.uint8)) == (480, 640)
    msg = SimpleNamespace(format="rgb8; jpeg compressed bgr8", data=data)
    frame, source = decode(cam(type=COMPRESSED_IMAGE, height=84, width=84), msg)
    assert source == (480, 640) and frame.shape == (84, 84, 3)
    full = cv2.resize(big, (84, 84), interpolation=cv2.INTER_AREA)
    assert np.abs(frame.astype(int) - full).mean() < 3
    # a crop in source pixels, divisible by the factor, then decoded at 1/4
    cropped = preprocess(cam(type=COMPRESSED_IMAGE, height=84, width=84, crop=[0, 80, 480, 480]), msg)
    want = cv2.resize(big[:, 80:560], (84, 84), interpolation=cv2.INTER_AREA)
    assert np.abs(cropped.astype(int) - want).mean() < 3
    odd = preprocess(cam(type=COMPRESSED_IMAGE, height=84, width=84, crop=[1, 81, 479, 479]), msg)  # full decode
    assert np.abs(odd.astype(int) - cv2.resize(big[1:480, 81:560], (84, 84), interpolation=cv2.INTER_AREA)).mean() < 3
    grey = preprocess(cam("mono", type=COMPRESSED_IMAGE, height=60, width=80), msg)
    assert np.abs(grey[..., 0].astype(int) - grey_of(cv2.resize(big, (80, 60), interpolation=cv2.INTER_AREA))).mean() < 3


def grey_of(rgb):
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(int)
