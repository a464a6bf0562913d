"""Cameras: what a policy sees of an Image or CompressedImage topic, made one way.

Ingest, the live observation assembler and policy_server all turn a camera
message into a frame through ``preprocess`` here, so a policy sees in the
robot's loop exactly the pixels it saw in training: decode, crop (source
pixels), resize to the spec's height x width, channel order RGB, HWC.

  * rgb and mono frames are uint8; depth frames are uint16 millimetres, 0 where
    the sensor has no reading (32FC1 metres are converted, NaN/inf/<= 0 -> 0).
  * A JPEG much larger than the frame is decoded smaller in libjpeg-turbo's
    DCT (1/2, 1/4 or 1/8, never below the frame's size; OpenCV's
    IMREAD_REDUCED_*), then resized: a 640x480 JPEG to 84x84 decodes at
    160x120, several times faster than a full decode, and the same in
    ingest and serving, since both come here.
  * Resizing uses INTER_AREA (averaging, no aliasing when shrinking) for rgb and
    mono, and INTER_NEAREST for depth: averaging depth would blend a surface
    with the "no reading" zeros and the background into depths nothing has.
  * Decoding is OpenCV's (opencv-python-headless: libjpeg-turbo and libpng).
    Measured here (2 shared cores, one thread; ``python -m oil_nodes.camera``)
    decoding a 640x480 JPEG and resizing it to 84x84 RGB: full decodes, cv2
    3.5 ms a frame and Pillow 3.7 ms at load 1.5 (9.3 and 8.4 ms at load 6);
    ``preprocess`` (cv2, decoded at 1/4) 3.8 ms at load 6, 2.4x cv2's full
    decode. About even on a full decode; cv2 is chosen because it releases
    the GIL (threads decode in parallel), has the DCT-scaled decode, reads
    16-bit PNG depth, and does the colour conversions.

Building messages (sim_bridge, tests): ``image_fields`` and
``compressed_fields`` give the fields of a sensor_msgs Image and
CompressedImage for a frame, as plain values, so this module needs no ROS.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_TYPES = (IMAGE, COMPRESSED_IMAGE)
CHANNELS = ("rgb", "mono", "depth")
NAME_PATTERN = re.compile(r"[a-z0-9_]+")

# Raw encodings: {encoding: (numpy dtype, channels)}; the channel order is the name's.
ENCODINGS = {
    "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
    "mono8": (np.uint8, 1), "mono16": (np.uint16, 1), "16UC1": (np.uint16, 1), "32FC1": (np.float32, 1),
}
# Which encodings each kind of camera takes. mono16 is a grey image in some
# drivers and depth in millimetres in others (OpenNI): both are accepted.
ACCEPTS = {
    "rgb": ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16"),
    "mono": ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16"),
    "depth": ("16UC1", "32FC1", "mono16"),
}
# compressed_depth_image_transport puts a 12-byte header before the PNG:
# int32 format, float32 depthQuantA, depthQuantB (for 32FC1: depth = A / (v - B)).
_DEPTH_HEADER = struct.Struct("<iff")


class FrameError(ValueError):
    """A camera message cannot become the spec's frame; the message names the topic and field."""


@dataclass(frozen=True)
class CameraSpec:
    """One camera of a task: an observation key of its own, beside the vector."""

    name: str
    topic: str
    type: str  # IMAGE or COMPRESSED_IMAGE
    height: int  # what the policy sees, after crop and resize
    width: int
    channels: str  # rgb | mono | depth
    crop: tuple[int, int, int, int] | None = None  # top, left, height, width in source pixels
    max_age_s: float | None = None  # older than this at sample time is stale; None: never
    rate_hz: float | None = None  # the camera's expected rate (report, sim rendering)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, 3 if self.channels == "rgb" else 1)

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.uint16 if self.channels == "depth" else np.uint8)

    @property
    def is_compressed(self) -> bool:
        return self.type == COMPRESSED_IMAGE

    def describe(self) -> str:
        crop = f", crop {list(self.crop)}" if self.crop else ""
        age = "never stale" if self.max_age_s is None else f"stale after {self.max_age_s:g} s"
        rate = f", {self.rate_hz:g} Hz" if self.rate_hz else ""
        return (f"{self.name}: {'x'.join(map(str, self.shape))} {self.dtype.name} {self.channels} "
                f"from {self.topic} ({self.type}{crop}{rate}, {age})")


# --------------------------------------------------------------------------
# Decoding.


def _raw_array(cam: CameraSpec, msg: Any) -> tuple[np.ndarray, str]:
    """An Image message's pixels as an (h, w[, c]) array in its own encoding."""
    encoding = str(msg.encoding)
    if encoding not in ENCODINGS:
        raise FrameError(f"topic {cam.topic}: field encoding: {encoding!r} is not one of {', '.join(ENCODINGS)}")
    dtype, c = ENCODINGS[encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = msg.data
    size = len(data)
    if h <= 0 or w <= 0:
        raise FrameError(f"topic {cam.topic}: field height/width: empty image {h}x{w}")
    row = w * c * np.dtype(dtype).itemsize
    if step < row:
        raise FrameError(f"topic {cam.topic}: field step: {step} bytes a row, {w}x{c} {encoding} needs {row}")
    if size != step * h:
        raise FrameError(f"topic {cam.topic}: field data: {size} bytes, step*height is {step}*{h} = {step * h}")
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.view(np.uint8)
    rows = buf.reshape(h, step)[:, :row]
    big = bool(getattr(msg, "is_bigendian", 0))
    wire = np.dtype(dtype).newbyteorder(">" if big else "<")
    pixels = np.ascontiguousarray(rows).view(wire).reshape((h, w, c) if c > 1 else (h, w))
    return pixels.astype(dtype, copy=False), encoding


def _compressed_array(cam: CameraSpec, msg: Any) -> tuple[np.ndarray, str]:
    """A CompressedImage's pixels, decoded, as an (h, w[, c]) array and the encoding that describes it."""
    fmt = str(msg.format).lower()
    data = msg.data
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.view(np.uint8)
    depth_scale = None
    if "compresseddepth" in fmt:
        if buf.size < _DEPTH_HEADER.size:
            raise FrameError(f"topic {cam.topic}: field data: {buf.size} bytes, shorter than a compressedDepth header")
        _, quant_a, quant_b = _DEPTH_HEADER.unpack_from(buf.tobytes()[:_DEPTH_HEADER.size])
        if fmt.startswith("32fc1"):
            depth_scale = (quant_a, quant_b)
        buf = buf[_DEPTH_HEADER.size:]
    elif not any(k in fmt for k in ("jpeg", "jpg", "png")):
        raise FrameError(f"topic {cam.topic}: field format: {msg.format!r} is neither JPEG nor PNG")
    if buf.size == 0:
        raise FrameError(f"topic {cam.topic}: field data: empty")
    factor, source = _jpeg_reduction(cam, buf) if depth_scale is None and cam.channels != "depth" else (1, None)
    if factor > 1:  # libjpeg-turbo scales in the DCT: 1/2, 1/4, 1/8 of the work of a full decode
        flag = _REDUCED[factor][cam.channels == "mono"] | cv2.IMREAD_IGNORE_ORIENTATION
        pixels = cv2.imdecode(buf, flag)
        if pixels is not None:
            return pixels, ("mono8" if pixels.ndim == 2 else "bgr8"), factor, source
    pixels = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise FrameError(f"topic {cam.topic}: field data: not a decodable image (format {msg.format!r})")
    if depth_scale is not None:  # inverse-depth quantised: depth = A / (v - B), 0 = no reading
        a, b = depth_scale
        v = pixels.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            metres = np.where(v > 0, a / (v - b), 0).astype(np.float32)
        return metres, "32FC1", 1, None
    if pixels.dtype == np.uint16:
        return (pixels if pixels.ndim == 2 else pixels[..., 0]), ("16UC1" if "16uc1" in fmt else "mono16"), 1, None
    if pixels.dtype != np.uint8:
        raise FrameError(f"topic {cam.topic}: field data: decoded to {pixels.dtype}, expected 8 or 16 bits")
    if pixels.ndim == 2:
        return pixels, "mono8", 1, None
    return pixels, ("bgr8" if pixels.shape[2] == 3 else "bgra8"), 1, None  # OpenCV decodes colour as BGR(A)


# cv2.imdecode flags that decode a JPEG at 1/f of its size: {f: (colour, grey)}
_REDUCED = {2: (cv2.IMREAD_REDUCED_COLOR_2, cv2.IMREAD_REDUCED_GRAYSCALE_2),
            4: (cv2.IMREAD_REDUCED_COLOR_4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
            8: (cv2.IMREAD_REDUCED_COLOR_8, cv2.IMREAD_REDUCED_GRAYSCALE_8)}
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(data: np.ndarray) -> tuple[int, int] | None:
    """(height, width) from a JPEG's frame header (SOFn), or None if it is not a JPEG.
    OpenCV offers no header-only read; this walks the marker segments (ITU T.81, B.1)."""
    b = data
    if b.size < 4 or b[0] != 0xFF or b[1] != 0xD8:
        return None
    i, n = 2, b.size
    while i + 9 < n:
        if b[i] != 0xFF:
            return None
        marker = int(b[i + 1])
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        length = (int(b[i + 2]) << 8) | int(b[i + 3])
        if marker in _SOF:
            return (int(b[i + 5]) << 8) | int(b[i + 6]), (int(b[i + 7]) << 8) | int(b[i + 8])
        i += 2 + length
    return None


def _jpeg_reduction(cam: CameraSpec, buf: np.ndarray) -> tuple[int, tuple[int, int] | None]:
    """The largest factor (8, 4, 2) a JPEG can be decoded smaller by and still be no smaller
    than what the crop and resize keep (so nothing is upsampled), and its full size."""
    size = jpeg_size(buf)
    if size is None:
        return 1, None
    h, w = size
    for f in (8, 4, 2):
        if cam.crop is not None:
            top, left, ch, cw = cam.crop
            if top % f or left % f or ch % f or cw % f or top + ch > h or left + cw > w:
                continue
            h_kept, w_kept = ch // f, cw // f
        else:
            if h % f or w % f:
                continue
            h_kept, w_kept = h // f, w // f
        if h_kept >= cam.height and w_kept >= cam.width:
            return f, size
    return 1, size


def decode(cam: CameraSpec, msg: Any) -> tuple[np.ndarray, tuple[int, int]]:
    """``preprocess``'s frame and the source image's (height, width), which
    ingest checks stays the same through a camera's stream."""
    if cam.is_compressed:
        pixels, encoding, factor, source = _compressed_array(cam, msg)
    else:
        (pixels, encoding), factor, source = _raw_array(cam, msg), 1, None
    if encoding not in ACCEPTS[cam.channels]:
        raise FrameError(f"topic {cam.topic}: field encoding: {encoding} cannot be a {cam.channels} frame "
                         f"(a {cam.channels} camera takes {', '.join(ACCEPTS[cam.channels])})")
    source = source or pixels.shape[:2]
    if cam.crop is not None:
        top, left, h, w = cam.crop
        if top + h > source[0] or left + w > source[1]:
            raise FrameError(f"topic {cam.topic}: crop {list(cam.crop)} (top, left, height, width) "
                             f"does not fit the {source[0]}x{source[1]} image")
        top, left, h, w = top // factor, left // factor, h // factor, w // factor  # a JPEG decoded smaller
        pixels = pixels[top:top + h, left:left + w]
    if cam.channels == "depth":
        if encoding == "32FC1":
            with np.errstate(invalid="ignore"):
                mm = pixels * np.float32(1000.0)
            mm = np.where(np.isfinite(mm) & (mm > 0), np.minimum(np.rint(mm), 65535), 0)
            pixels = mm.astype(np.uint16)
        interpolation = cv2.INTER_NEAREST
    else:
        if pixels.dtype == np.uint16:  # mono16 grey: the high byte
            pixels = (pixels >> 8).astype(np.uint8)
        interpolation = cv2.INTER_AREA
    if pixels.shape[:2] != (cam.height, cam.width):
        pixels = cv2.resize(np.ascontiguousarray(pixels), (cam.width, cam.height), interpolation=interpolation)
    if cam.channels == "rgb":
        pixels = _to_rgb(pixels, encoding)
    elif cam.channels == "mono":
        pixels = _to_mono(pixels, encoding)
    out = np.ascontiguousarray(pixels, dtype=cam.dtype).reshape(cam.shape)
    return out, (int(source[0]), int(source[1]))


def _to_rgb(pixels: np.ndarray, encoding: str) -> np.ndarray:
    if pixels.ndim == 2:
        return cv2.cvtColor(pixels, cv2.COLOR_GRAY2RGB)
    return {
        "rgb8": lambda p: p, "bgr8": lambda p: cv2.cvtColor(p, cv2.COLOR_BGR2RGB),
        "rgba8": lambda p: cv2.cvtColor(p, cv2.COLOR_RGBA2RGB), "bgra8": lambda p: cv2.cvtColor(p, cv2.COLOR_BGRA2RGB),
    }[encoding](pixels)


def _to_mono(pixels: np.ndarray, encoding: str) -> np.ndarray:
    if pixels.ndim == 2:
        return pixels
    return cv2.cvtColor(pixels, {"rgb8": cv2.COLOR_RGB2GRAY, "bgr8": cv2.COLOR_BGR2GRAY,
                                 "rgba8": cv2.COLOR_RGBA2GRAY, "bgra8": cv2.COLOR_BGRA2GRAY}[encoding])


def preprocess(cam: CameraSpec, msg: Any) -> np.ndarray:
    """An Image or CompressedImage message (rclpy's or rosbags') as the frame the
    policy sees: ``cam.shape`` of ``cam.dtype``, RGB channel order. Raises
    FrameError naming the topic and field when the message cannot be that."""
    return decode(cam, msg)[0]


# --------------------------------------------------------------------------
# Building messages.


def image_fields(frame: np.ndarray, encoding: str) -> dict[str, Any]:
    """The fields of a sensor_msgs/Image holding ``frame`` (HWC or HW; RGB order
    for colour; uint16 millimetres for 16UC1/mono16; 32FC1 takes metres as
    float, or uint16 millimetres, converted) in ``encoding``."""
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding {encoding!r} is not one of {', '.join(ENCODINGS)}")
    dtype, c = ENCODINGS[encoding]
    frame = np.asarray(frame)
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[..., 0]
    if c == 1:
        if frame.ndim != 2:
            raise ValueError(f"{encoding}: a one-channel frame, got shape {frame.shape}")
        if encoding == "32FC1" and frame.dtype == np.uint16:
            frame = frame.astype(np.float32) / np.float32(1000.0)
        pixels = frame.astype(dtype)
    else:
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"{encoding}: an RGB frame (h, w, 3), got shape {frame.shape}")
        rgb = frame.astype(np.uint8)
        pixels = {"rgb8": lambda p: p, "bgr8": lambda p: cv2.cvtColor(p, cv2.COLOR_RGB2BGR),
                  "rgba8": lambda p: cv2.cvtColor(p, cv2.COLOR_RGB2RGBA),
                  "bgra8": lambda p: cv2.cvtColor(p, cv2.COLOR_RGB2BGRA)}[encoding](rgb)
    pixels = np.ascontiguousarray(pixels.astype(pixels.dtype.newbyteorder("<")))
    h, w = pixels.shape[:2]
    return dict(height=h, width=w, encoding=encoding, is_bigendian=0, step=w * c * np.dtype(dtype).itemsize,
                data=pixels.tobytes())


def compressed_fields(frame: np.ndarray, fmt: str = "jpeg", quality: int = 90) -> dict[str, Any]:
    """The fields of a sensor_msgs/CompressedImage holding ``frame`` (RGB uint8
    HWC, grey uint8 HW[1], or uint16 HW[1] as PNG), with the format string
    image_transport writes ("rgb8; jpeg compressed bgr8", ...)."""
    frame = np.asarray(frame)
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[..., 0]
    if fmt not in ("jpeg", "png"):
        raise ValueError(f"format {fmt!r}: jpeg or png")
    if frame.dtype == np.uint16:
        if fmt != "png" or frame.ndim != 2:
            raise ValueError("a uint16 frame is one-channel PNG")
        ok, buf = cv2.imencode(".png", frame)
        return dict(format="16UC1; png compressed 16UC1", data=buf.tobytes())
    if frame.dtype != np.uint8:
        raise ValueError(f"frames of uint8 or uint16, got {frame.dtype}")
    colour = frame.ndim == 3
    pixels = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR) if colour else frame
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", pixels, params)
    if not ok:
        raise ValueError(f"cannot encode a {frame.shape} frame as {fmt}")
    enc = "bgr8" if colour else "mono8"
    return dict(format=f"{'rgb8' if colour else 'mono8'}; {fmt} compressed {enc}", data=buf.tobytes())


def _measure() -> None:
    """cv2 against Pillow on a 640x480 JPEG to 84x84 RGB (the module docstring's figure)."""
    import io
    import json
    import time
    from types import SimpleNamespace

    from PIL import Image as PILImage

    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:480, 0:640]
    frame = np.stack([(x * 255 // 640), (y * 255 // 480), ((x + y) % 256)], -1).astype(np.uint8)
    frame = np.clip(frame.astype(int) + rng.integers(-20, 20, frame.shape), 0, 255).astype(np.uint8)
    msg = SimpleNamespace(**compressed_fields(frame))
    cam = CameraSpec("front", "/camera", COMPRESSED_IMAGE, 84, 84, "rgb")
    n = 200
    buf = np.frombuffer(msg.data, np.uint8)

    def timed(fn) -> float:
        t = time.perf_counter()
        for _ in range(n):
            fn()
        return round((time.perf_counter() - t) / n * 1e3, 3)

    print(json.dumps({
        "cv2_full_ms": timed(lambda: cv2.cvtColor(cv2.resize(cv2.imdecode(buf, cv2.IMREAD_COLOR), (84, 84),
                                                             interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)),
        "pillow_full_ms": timed(lambda: np.asarray(PILImage.open(io.BytesIO(msg.data)).convert("RGB")
                                                   .resize((84, 84), PILImage.BOX))),
        "preprocess_ms": timed(lambda: preprocess(cam, msg)),  # cv2, decoded at 1/4 in the DCT
    }))


if __name__ == "__main__":
    _measure()
