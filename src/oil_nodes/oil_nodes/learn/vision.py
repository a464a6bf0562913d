"""Image observations: a convolutional encoder per camera, fused with the vector.

The shape is robomimic's and DrQ's: per camera a small conv stack (3x3
convolutions, the first with stride 2, ReLU), a 1x1 convolution to
``keypoints`` maps, and a spatial softmax that turns each map into the
expected (x, y) of its activation in [-1, 1] (Levine et al. 2016; robomimic's
``SpatialSoftmax``): 2 x keypoints features a camera, concatenated with the
normalised vector before the policy's MLP. Training batches get DrQ's
random shift (``random_shift``: each image moved by up to ``shift_pad``
pixels, edges replicated), drawn from each seed's own generator in
``data.TransitionData`` so that resuming and batched seeds stay exact.

Observations stay one tensor, so every algorithm runs unchanged: the flat
observation is ``[vector (normalised) | camera 0's pixels | camera 1's ...]``,
pixels as float32 in HWC order and the camera's units (0-255, depth in
millimetres); ``ConvEncoder`` splits it, scales (1/255; depth to metres) and
encodes. ``flat_observation`` builds it from a vector and frames (serving).

Batched seeds (``stacked.Stack``) turn each ``nn.Conv2d`` into a
``StackedConv2d`` (K convolutions, one per seed, called in turn: each is the
exact call the single run makes, so seed k matches its single run, bit for bit
on some CPUs and to rounding on others: on an AMD EPYC with AVX-512 the
gradients come 1e-9 apart, though forward and loss are equal); an
ensemble's ``BatchedConv2d`` (BCND's M members) is concatenated to K x M.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from oil_nodes.learn.config import ConfigBase, check

DEFAULT_CHANNELS = (32, 32, 32)
DEFAULT_KEYPOINTS = 32
DEFAULT_SHIFT_PAD = 4  # DrQ's pad for 84x84 images


@dataclass
class VisionConfig(ConfigBase):
    """The image options every offline learner has (used only when the task has cameras)."""

    encoder_channels: tuple[int, ...] = DEFAULT_CHANNELS  # widths of the 3x3 convolutions, the first with stride 2
    encoder_keypoints: int = DEFAULT_KEYPOINTS  # spatial-softmax keypoints per camera (2 features each)
    shift_pad: int = DEFAULT_SHIFT_PAD  # random shift of training images, pixels each way (0: none)


class BatchedConv2d(nn.Module):
    """M independent convolutions (an ensemble's): [M, B, C, H, W] -> [M, B, C', H', W']."""

    def __init__(self, members: int, d_in: int, d_out: int, kernel: int, stride: int = 1):
        super().__init__()
        self.stride = int(stride)
        self.weight = nn.Parameter(torch.empty(members, d_out, d_in, kernel, kernel))
        self.bias = nn.Parameter(torch.empty(members, d_out))
        bound = 1.0 / math.sqrt(d_in * kernel * kernel)  # nn.Conv2d's default init, per member
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            self.bias.uniform_(-bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        return torch.stack([F.conv2d(x[m], self.weight[m], self.bias[m], self.stride) for m in range(len(self.weight))])


class StackedConv2d(nn.Module):
    """K seeds' ``nn.Conv2d``: [K, B, C, H, W] -> [K, B, C', H', W'], each the single run's call."""

    def __init__(self, convs: Sequence[nn.Conv2d]):
        super().__init__()
        first = convs[0]
        self.stride, self.padding = first.stride, first.padding
        self.weight = nn.Parameter(torch.stack([c.weight.detach() for c in convs]).clone())
        self.bias = nn.Parameter(torch.stack([c.bias.detach() for c in convs]).clone())

    def forward(self, x: Tensor) -> Tensor:
        return torch.stack([F.conv2d(x[k], self.weight[k], self.bias[k], self.stride, self.padding)
                            for k in range(len(self.weight))])


def spatial_softmax(maps: Tensor) -> Tensor:
    """[..., K, H, W] -> [..., 2K]: each map's expected (x, y), coordinates in [-1, 1]."""
    *lead, k, h, w = maps.shape
    p = torch.softmax(maps.reshape(*lead, k, h * w), -1).reshape(*lead, k, h, w)
    xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
    ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
    x = (p.sum(-2) * xs).sum(-1)
    y = (p.sum(-1) * ys).sum(-1)
    return torch.cat([x, y], -1)


def camera_scale(channels: str) -> float:
    return 1.0 / 1000.0 if channels == "depth" else 1.0 / 255.0  # depth: millimetres to metres


class ConvEncoder(nn.Module):
    """The flat observation [..., vector_dim + pixels] -> [..., vector_dim + 2 x keypoints per camera].

    ``config``: {vector_dim, cameras: [{name, shape: [H, W, C], channels}], channels: [..], keypoints};
    ``members``: an ensemble's M (BCND), each member its own encoder."""

    def __init__(self, config: dict[str, Any], members: int | None = None):
        super().__init__()
        self.config = _checked(config)
        self.vector_dim = int(self.config["vector_dim"])
        self.cameras = [(c["name"], tuple(c["shape"]), camera_scale(c["channels"])) for c in self.config["cameras"]]
        widths = list(self.config["channels"])
        keypoints = int(self.config["keypoints"])

        def conv(d_in: int, d_out: int, kernel: int, stride: int) -> nn.Module:
            if members is None:
                return nn.Conv2d(d_in, d_out, kernel, stride)
            return BatchedConv2d(members, d_in, d_out, kernel, stride)

        stacks = []
        for _, shape, _ in self.cameras:
            layers, d = [], shape[2]
            for i, width in enumerate(widths):
                layers.append(conv(d, width, 3, 2 if i == 0 else 1))
                d = width
            layers.append(conv(d, keypoints, 1, 1))
            stacks.append(nn.ModuleList(layers))
        self.stacks = nn.ModuleList(stacks)
        self.out_dim = self.vector_dim + 2 * keypoints * len(self.cameras)
        self.in_dim = self.vector_dim + sum(int(np.prod(s)) for _, s, _ in self.cameras)

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"observation of {x.shape[-1]} values, the encoder takes {self.in_dim} "
                             f"(vector {self.vector_dim} + pixels of {[n for n, _, _ in self.cameras]})")
        lead = x.shape[:-1]
        parts, offset = [x[..., :self.vector_dim]], self.vector_dim
        for (_, shape, scale), layers in zip(self.cameras, self.stacks):
            n = int(np.prod(shape))
            h = (x[..., offset:offset + n].reshape(*lead, *shape) * scale).movedim(-1, -3)  # HWC -> CHW
            offset += n
            for layer in layers[:-1]:
                h = F.relu(layer(h))
            parts.append(spatial_softmax(layers[-1](h)))
        return torch.cat(parts, -1)


def _checked(config: dict[str, Any]) -> dict[str, Any]:
    c = dict(config)
    check(int(c.get("vector_dim", -1)) >= 0, f"encoder: vector_dim must be >= 0, got {c.get('vector_dim')}")
    check(bool(c.get("cameras")), "encoder: no cameras")
    check(len(c.get("channels", ())) >= 1 and all(int(w) >= 1 for w in c["channels"]),
          f"encoder: channels must be one or more widths >= 1, got {c.get('channels')}")
    check(int(c.get("keypoints", 0)) >= 1, f"encoder: keypoints must be >= 1, got {c.get('keypoints')}")
    for cam in c["cameras"]:
        h, w, ch = cam["shape"]
        check(h >= 7 and w >= 7, f"encoder: camera {cam['name']}: {h}x{w} is too small for the conv stack (>= 7x7)")
    return {"vector_dim": int(c["vector_dim"]), "cameras": [dict(name=str(cam["name"]), shape=[int(v) for v in cam["shape"]],
                                                                   channels=str(cam["channels"])) for cam in c["cameras"]],
            "channels": [int(w) for w in c["channels"]], "keypoints": int(c["keypoints"])}


def encoder_config(cameras: Sequence[Any], vector_dim: int, config: Any) -> dict[str, Any] | None:
    """The encoder of a task's cameras (``spec.cameras``) under an algorithm's
    config (its ``encoder_channels``, ``encoder_keypoints``), or None without cameras."""
    if not cameras:
        return None
    check(int(getattr(config, "shift_pad", 0)) >= 0, f"shift_pad must be >= 0, got {getattr(config, 'shift_pad', 0)}")
    return _checked({"vector_dim": vector_dim,
                     "cameras": [{"name": c.name, "shape": list(c.shape), "channels": c.channels} for c in cameras],
                     "channels": list(getattr(config, "encoder_channels", DEFAULT_CHANNELS)),
                     "keypoints": getattr(config, "encoder_keypoints", DEFAULT_KEYPOINTS)})


def random_shift(images: Tensor, pad: int, generator: torch.Generator) -> Tensor:
    """DrQ's augmentation on [B, H, W, C]: each image shifted by up to ``pad``
    pixels each way, the edge replicated (the same as padding by replication
    and cropping at a random offset)."""
    if pad <= 0:
        return images
    b, h, w = images.shape[:3]
    d = torch.randint(-pad, pad + 1, (2, b), generator=generator, device=images.device)
    rows = (torch.arange(h, device=images.device) + d[0, :, None]).clamp(0, h - 1)
    cols = (torch.arange(w, device=images.device) + d[1, :, None]).clamp(0, w - 1)
    return images[torch.arange(b, device=images.device)[:, None, None], rows[:, :, None], cols[:, None, :]]


def flat_observation(vector_n: Tensor, frames: dict[str, Any], config: dict[str, Any]) -> Tensor:
    """The flat observation [B, vector + pixels] from the normalised vector [B, vector_dim]
    and each camera's frames ({name: [B, H, W, C]} or one frame [H, W, C] when B = 1)."""
    parts = [vector_n]
    b = vector_n.shape[0]
    for cam in config["cameras"]:
        if cam["name"] not in frames:
            raise ValueError(f"no frame from camera {cam['name']!r} (frames given: {sorted(frames)})")
        f = np.asarray(frames[cam["name"]])
        shape = tuple(cam["shape"])
        if f.shape == shape:
            f = f[None]
        if f.shape != (b, *shape):
            raise ValueError(f"camera {cam['name']}: frames of shape {f.shape}, expected {(b, *shape)}")
        parts.append(torch.as_tensor(f.astype(np.float32), device=vector_n.device).reshape(b, -1))
    return torch.cat(parts, -1)
