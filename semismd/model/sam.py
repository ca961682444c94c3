"""Frozen semantic encoders: MobileSAM's TinyViT, and a small random stand-in.

Both share SAM's output contract: ``forward(images [M,3,H,W] in [0,1]) -> [M,256,g,g]``
on the grid of the *padded square*: the image is resized so its longest side fills
the square, normalised with SAM's pixel mean/std, and zero-padded at the bottom/right
(MobileSAM's ``ResizeLongestSide`` + ``Sam.preprocess``).  So the image content
occupies the top-left :func:`sam_content_grid` cells of the g x g map.  MobileSAM has
g = 64 (16 px cells of its 1024-px square, 12.5 image px per cell at 800 px wide); the
stand-in keeps that proportion on a small image (g = 8: at 96 px wide, 12 px per cell).

The encoders are frozen: every parameter has ``requires_grad=False`` and the module
stays in eval mode when a parent calls ``train()``.  There is deliberately no
``torch.no_grad`` inside: the semantic loss needs the gradient to flow through the
encoder into its *input* (the warped source image).
"""
from __future__ import annotations

import math
import os
import warnings

import torch
import torch.nn as nn
import torch.nn.functional as F

from .tiny_vit import LayerNorm2d, mobilesam_tiny_vit

__all__ = ["SemanticEncoder", "MobileSAMEncoder", "TinySemanticEncoder", "sam_content_grid",
           "SAM_CHANNELS", "SAM_GRID", "SAM_PIXEL_MEAN", "SAM_PIXEL_STD"]

SAM_CHANNELS = 256
SAM_GRID = 64
#: SAM's normalisation, in 0..255 pixel units (mobile_sam/modeling/sam.py).
SAM_PIXEL_MEAN = (123.675, 116.28, 103.53)
SAM_PIXEL_STD = (58.395, 57.12, 57.375)


def sam_content_grid(H: int, W: int, grid: int = SAM_GRID) -> tuple[int, int]:
    """Rows and columns of the SAM grid covered by an H x W image (rest is padding).

    The longest side fills all ``grid`` cells; the other covers ``ceil(grid * short / long)``
    (a partly covered cell counts as content).  448 x 800 -> (36, 64).
    """
    long = max(H, W)
    return math.ceil(grid * H / long), math.ceil(grid * W / long)


def _resize_longest_side(H: int, W: int, long_side: int) -> tuple[int, int]:
    """MobileSAM's ResizeLongestSide.get_preprocess_shape."""
    scale = long_side / max(H, W)
    return int(H * scale + 0.5), int(W * scale + 0.5)


class SemanticEncoder(nn.Module):
    """Base: SAM preprocessing at ``input_size`` px, a frozen backbone, output [M,256,grid,grid]."""

    input_size: int
    grid: int

    def __init__(self, input_size: int, grid: int):
        super().__init__()
        self.input_size = input_size
        self.grid = grid
        self.register_buffer("pixel_mean", torch.tensor(SAM_PIXEL_MEAN).view(1, 3, 1, 1) / 255.0, persistent=False)
        self.register_buffer("pixel_std", torch.tensor(SAM_PIXEL_STD).view(1, 3, 1, 1) / 255.0, persistent=False)

    def freeze(self) -> None:
        for p in self.parameters():
            p.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True):  # frozen: BatchNorm statistics must never update
        return super().train(False)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """[M,3,H,W] in [0,1] -> [M,3,S,S]: resize longest side to S (bilinear, antialiased),
        normalise with SAM's mean/std, zero-pad bottom/right.  Differentiable in ``images``."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"{type(self).__name__}: images must be [M, 3, H, W], got {tuple(images.shape)}")
        H, W = images.shape[-2:]
        h, w = _resize_longest_side(H, W, self.input_size)
        x = images
        if (h, w) != (H, W):
            x = F.interpolate(x, (h, w), mode="bilinear", align_corners=False, antialias=True)
        x = (x - self.pixel_mean.to(x.dtype)) / self.pixel_std.to(x.dtype)
        return F.pad(x, (0, self.input_size - w, 0, self.input_size - h))

    def backbone(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images [M,3,H,W] RGB in [0,1] -> semantic features [M,256,grid,grid]."""
        out = self.backbone(self.preprocess(images))
        if out.shape[1:] != (SAM_CHANNELS, self.grid, self.grid):
            raise RuntimeError(f"{type(self).__name__}: produced {tuple(out.shape)}, expected "
                               f"[M,{SAM_CHANNELS},{self.grid},{self.grid}]")
        return out


class MobileSAMEncoder(SemanticEncoder):
    """MobileSAM's image encoder (TinyViT-5M, 1024-px padded input, 6,065,532 parameters).

    ``checkpoint``: path to the official ``mobile_sam.pt`` (full SAM state dict, keys
    ``image_encoder.*``) or to a bare encoder state dict.  ``None`` leaves the weights
    random-initialised with a warning: only meaningful for timing and shape tests.
    """

    def __init__(self, checkpoint: str | os.PathLike | None):
        super().__init__(input_size=1024, grid=SAM_GRID)
        self.encoder = mobilesam_tiny_vit()
        if checkpoint is None:
            warnings.warn("MobileSAMEncoder without sam_checkpoint: random-initialised weights, the semantic "
                          "features are meaningless (fine for timing and shape tests only)", stacklevel=2)
        else:
            self.load_checkpoint(checkpoint)
        self.freeze()

    def load_checkpoint(self, path: str | os.PathLike) -> None:
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"MobileSAM checkpoint not found: {path}")
        sd = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(sd, dict):
            raise ValueError(f"{path}: expected a state dict, got {type(sd).__name__}")
        prefix = "image_encoder."
        if any(k.startswith(prefix) for k in sd):
            sd = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
        expected = {k: tuple(v.shape) for k, v in self.encoder.state_dict().items()}
        missing = sorted(set(expected) - set(sd))
        unexpected = sorted(set(sd) - set(expected))
        bad = [f"{k}: {tuple(sd[k].shape)} != {s}" for k, s in expected.items() if k in sd and tuple(sd[k].shape) != s]
        if missing or unexpected or bad:
            raise ValueError(f"{path}: not a MobileSAM image encoder: missing {missing[:6]}, unexpected "
                             f"{unexpected[:6]}, wrong shapes {bad[:6]}")
        self.encoder.load_state_dict(sd, strict=True)

    def backbone(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(x)


class TinySemanticEncoder(SemanticEncoder):
    """Small random-initialised stand-in with MobileSAM's output contract at its proportions.

    Same preprocessing at 128 px (so the content/padding layout of the grid is the same as
    MobileSAM's), then 16-px patches as MobileSAM: a stride-16 16x16 conv (3 -> 64) + GELU,
    a 1x1 conv to 256 channels and LayerNorm2d like SAM's neck: [M,256,8,8], 18 k
    parameters.  So on a small image each cell covers about as much of the image as a
    MobileSAM cell does at 800 px (an earlier stand-in gave a 64 x 64 grid, finer than a
    96-px image itself, and cost more than the whole ResNet).  For fast tests and CPU runs;
    its features carry no semantics.
    """

    def __init__(self, seed: int = 0):
        super().__init__(input_size=128, grid=8)
        # A fixed seed: the "frozen pretrained" stand-in is the same network in every process.
        g = torch.Generator().manual_seed(seed)
        self.patch = nn.Conv2d(3, 64, 16, 16)
        self.proj = nn.Conv2d(64, SAM_CHANNELS, 1)
        self.norm = LayerNorm2d(SAM_CHANNELS)
        with torch.no_grad():
            for conv in (self.patch, self.proj):
                fan_in = conv.weight[0].numel()
                conv.weight.copy_(torch.randn(conv.weight.shape, generator=g) * math.sqrt(2.0 / fan_in))
                conv.bias.zero_()
        self.freeze()

    def backbone(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.proj(F.gelu(self.patch(x))))
