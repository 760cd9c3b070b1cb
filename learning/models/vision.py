"""Camera frames -> features, inside every family's model: one encoder per camera.

Frames stay uint8 until a batch reaches the encoder, which scales them to [-1, 1] (as
robomimic's ``ObsUtils`` does per batch; no float copy of a dataset). Each camera has its own
encoder (Diffusion Policy's ``MultiImageObsEncoder``): a conv trunk with GroupNorm (no
running statistics, so ensembles, checkpoints and served policies need no batch state) and a
spatial softmax that turns each of ``KEYPOINTS`` feature maps into the expected (x, y) of its
activation - the keypoint read-out robomimic and Diffusion Policy use for manipulation.

- ``conv`` (default): two 3x3 conv layers of 32 channels, keypoints on half-resolution
  maps; about 21 MFLOP a 64x64 frame, so a CPU trains on thousands of frames in minutes.
- ``resnet18``: ResNet-18's conv trunk as torchvision builds it (as robomimic's
  ``ResNet18Conv``), GroupNorm for BatchNorm, trained from scratch (no pretrained weights
  can be fetched here); for frames of about 84 px and more.

``random_shift`` is DrQ's augmentation (pad by replicating the border, crop back at a random
offset), applied by the training loop to uint8 batches.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

KEYPOINTS = 32
"""Spatial-softmax keypoints per camera; each gives an (x, y): 64 features a camera."""
CHUNK_BYTES = 4 << 20
"""On the CPU an encoder takes a batch in chunks whose largest activation is at most this
(4 MiB: 32 frames of 64x64 for ``conv``). One 256-frame batch has activations of 32 MiB
each, which glibc's malloc serves with fresh ``mmap`` pages (its threshold tops out at
32 MiB), so every pass page-faults all of them in again: 3x the time of the same
arithmetic in chunks that stay in the heap and in cache (``benchmarks/camera_training.py``).
Each frame is encoded on its own (GroupNorm is per frame): chunks compute the same function."""
_BF16_PROBES = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")  # private: absent = no
CPU_BF16 = any(getattr(torch.cpu, probe, lambda: False)() for probe in _BF16_PROBES)
"""Whether this CPU multiplies bfloat16 natively (AVX512-BF16 or AMX): there training runs
the trunk's convs after the first in bfloat16 (float32 accumulation; the weights, the first
conv, GroupNorm and the read-out in float32: mixed precision as CUDA training does it): 23%
off an encoder's forward and backward on an AMD EPYC (conv 130 -> 100 ms, resnet18 1.7 ->
1.3 s for 256 64x64 frames, 1 thread). Elsewhere it stays off (oneDNN would emulate
bfloat16 there; not measured)."""


class SpatialSoftmax(nn.Module):
    """(N, C, H, W) feature maps -> (N, 2K): per keypoint map, the softmax-weighted mean (x, y)
    in [-1, 1], with a learned temperature."""

    pos_x: Tensor
    pos_y: Tensor

    def __init__(self, channels: int, height: int, width: int, keypoints: int = KEYPOINTS) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(channels, keypoints, kernel_size=1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("pos_x", xs.reshape(-1), persistent=False)  # (H*W,)
        self.register_buffer("pos_y", ys.reshape(-1), persistent=False)

    def forward(self, maps: Tensor) -> Tensor:
        # softmax((W m + b) / T) over positions: the temperature scales the (K, C) weight
        # rather than the (N, K, H*W) logits, and the bias (one constant per keypoint map,
        # which a softmax over positions ignores) is left out: the same function, without
        # three passes over the logits (a fifth of a training step, forward and backward).
        weight = self.keypoints.weight * self.log_temperature.neg().exp()  # (K, C, 1, 1)
        logits = nn.functional.conv2d(maps, weight)  # (N, K, H, W), in the layout of maps
        n, k = logits.shape[:2]
        positions = torch.stack([self.pos_x, self.pos_y])  # (2, H*W)
        if logits.is_contiguous(memory_format=torch.channels_last):  # (N, H*W, K) is a view
            xy = positions @ torch.softmax(logits.permute(0, 2, 3, 1).reshape(n, -1, k), dim=1)
        else:
            xy = (torch.softmax(logits.flatten(2), dim=-1) @ positions.T).transpose(1, 2)
        return xy.reshape(n, -1)  # (N, 2, K) -> (N, 2K): every x, then every y


class _GroupNorm(nn.GroupNorm):
    """GroupNorm in float32 under bfloat16 autocast (the statistics need the precision, and the
    CPU's bfloat16 GroupNorm backward is 4x slower than its float one); otherwise nn's."""

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.float())


def _group_norm(channels: int) -> nn.GroupNorm:
    return _GroupNorm(min(8, channels // 4) or 1, channels)


class _InputConv2d(nn.Conv2d):
    """A trunk's first conv, on the frames themselves: float32 under bfloat16 autocast too (it
    costs nothing measurable, and the pixels keep their precision; mixed precision usually
    keeps the first layer in full precision)."""

    def forward(self, x: Tensor) -> Tensor:
        with torch.autocast("cpu", enabled=False):
            return super().forward(x.float())


def _conv_trunk(in_channels: int) -> tuple[nn.Module, int, int]:
    """(module, output channels, stride): two 3x3 convs of 32 channels, stride 2 in all, so
    the keypoints are read from half-resolution maps (see ``benchmarks/families_quality.py``'s
    pixels set: stride 4 left ReacherPixels' fingertip 2-3 cm from the target)."""
    layers = nn.Sequential(
        _InputConv2d(in_channels, 32, kernel_size=3, stride=2, padding=1),
        _group_norm(32),
        nn.ReLU(),
        nn.Conv2d(32, 32, kernel_size=3, stride=1, padding=1),
        _group_norm(32),
        nn.ReLU(),
    )
    return layers, 32, 2


class _BasicBlock(nn.Module):
    """ResNet's two-conv residual block (He et al. 2016), GroupNorm for BatchNorm."""

    def __init__(self, in_channels: int, channels: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride=stride, padding=1, bias=False)
        self.norm1 = _group_norm(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm2 = _group_norm(channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != channels:
            projection = nn.Conv2d(in_channels, channels, 1, stride=stride, bias=False)
            self.shortcut = nn.Sequential(projection, _group_norm(channels))

    def forward(self, x: Tensor) -> Tensor:
        out = torch.relu(self.norm1(self.conv1(x)))
        return torch.relu(self.norm2(self.conv2(out)) + self.shortcut(x))


def _resnet18_trunk(in_channels: int) -> tuple[nn.Module, int, int]:
    """ResNet-18's convolutional trunk, layer for layer as torchvision's ``resnet18`` (7x7 stem,
    max pool, four stages of two basic blocks, 64-512 channels, stride 32; no classifier).
    Written here because torchvision's wheels do not load beside the CPU build of torch."""
    stages, channels = [], 64
    for width, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
        stages += [_BasicBlock(channels, width, stride), _BasicBlock(width, width, 1)]
        channels = width
    trunk = nn.Sequential(
        _InputConv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False),
        _group_norm(64),
        nn.ReLU(),
        nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
        *stages,
    )
    return trunk, 512, 32


TRUNKS = {"conv": _conv_trunk, "resnet18": _resnet18_trunk}


class ImageEncoder(nn.Module):
    """One camera: (N, H, W, C) uint8 -> (N, 2 * KEYPOINTS) float features."""

    def __init__(self, shape: tuple[int, int, int], kind: str) -> None:
        super().__init__()
        height, width, channels = shape
        self.trunk, out_channels, stride = TRUNKS[kind](channels)
        side = (-(-height // stride), -(-width // stride))  # ceil: every trunk pads its convs
        self.pool = SpatialSoftmax(out_channels, *side)
        self.output_dim = 2 * KEYPOINTS
        first = next(m for m in self.trunk.modules() if isinstance(m, nn.Conv2d))
        widest = max(  # floats a frame in the largest activation: the first conv's, or the logits
            first.out_channels * -(-height // first.stride[0]) * -(-width // first.stride[1]),
            KEYPOINTS * side[0] * side[1],
        )
        self.chunk_frames = max(1, CHUNK_BYTES // (4 * widest))
        """Frames a CPU pass encodes at once (``CHUNK_BYTES``)."""
        self.bf16_convs = CPU_BF16
        """Whether passes that will be backpropagated run the trunk's convs in bfloat16 on the
        CPU (``CPU_BF16``); predictions and validation always run in float32."""

    def forward(self, frames: Tensor) -> Tensor:
        n = frames.shape[0]
        if n <= self.chunk_frames or frames.device.type != "cpu" or torch.jit.is_tracing():
            return self._encode(frames)
        return torch.cat([self._encode(part) for part in frames.split(self.chunk_frames)])

    def _encode(self, frames: Tensor) -> Tensor:
        # (N, C, H, W) in [-1, 1], kept channels-last (the frames' own layout: faster convs)
        x = frames.permute(0, 3, 1, 2).float().mul_(2 / 255).sub_(1)
        bf16 = self.bf16_convs and frames.device.type == "cpu" and torch.is_grad_enabled()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):  # GroupNorm stays float
            maps = self.trunk(x)
        return self.pool(maps.float())


class CameraEncoders(nn.Module):
    """Every camera of a policy: {cam: (..., H, W, C) uint8} -> (..., cameras * 2K), cameras in
    sorted order. ``generator`` draws the initial weights (nn's initialisers use the global
    RNG, so they run under a fork of it seeded from the generator)."""

    def __init__(
        self, images: dict[str, tuple[int, int, int]], kind: str, generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        self.names = sorted(images)
        with torch.random.fork_rng():
            if generator is not None:
                torch.manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
            encoders = {cam: ImageEncoder(images[cam], kind) for cam in self.names}
        self.encoders = nn.ModuleDict(encoders)
        self.output_dim = sum(e.output_dim for e in encoders.values())

    def forward(self, images: dict[str, Tensor]) -> Tensor:
        features = []
        for cam in self.names:
            frames = images[cam]  # (..., H, W, C)
            lead = frames.shape[:-3]
            out = self.encoders[cam](frames.reshape(-1, *frames.shape[-3:]))  # (N, 2K)
            features.append(out.reshape(*lead, out.shape[-1]))
        return torch.cat(features, dim=-1)


def random_shift(frames: Tensor, pad: int, generator: torch.Generator, group: int = 1) -> Tensor:
    """(N, H, W, C) uint8 -> the same frames shifted by up to ``pad`` pixels each way, one
    random offset per frame, the border replicated (DrQ's pad-and-crop without the copy).
    ``group`` consecutive frames share an offset: the frames of one history window, so that what
    moves between them is the scene and not the crop (DrQ shifts a frame stack as one image)."""
    if pad == 0:
        return frames
    n, h, w, c = frames.shape
    device = frames.device  # ``generator`` is a stream on it
    dy, dx = torch.randint(-pad, pad + 1, (2, n // group, 1), generator=generator, device=device)
    if group > 1:
        dy, dx = dy.repeat_interleave(group, dim=0), dx.repeat_interleave(group, dim=0)  # (N, 1) each
    rows = (torch.arange(h, device=device) + dy).clamp_(0, h - 1)  # (N, H)
    cols = (torch.arange(w, device=device) + dx).clamp_(0, w - 1)  # (N, W)
    first = torch.arange(0, n * h * w, h * w, device=device)[:, None, None]  # each frame's pixel 0
    pixels = (first + rows[:, :, None] * w + cols[:, None, :]).view(-1)  # (N*H*W,)
    # one gather of whole pixels (C bytes each): 4x faster than indexing (N, H, W) separately
    return frames.reshape(-1, c).index_select(0, pixels).view(n, h, w, c)
