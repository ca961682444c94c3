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
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .tiny_vit import LayerNorm2d, mobilesam_tiny_vit

__all__ = ["SemanticEncoder", "MobileSAMEncoder", "TinySemanticEncoder", "SamGeometry", "sam_content_grid",
           "sam_geometry", "sam_cell_fraction", "sam_cell_pool", "sam_cell_intrinsics", "SAM_CHANNELS", "SAM_GRID", "SAM_PATCH",
           "MOBILESAM_CROP_ALIGN", "MOBILESAM_CROP_MARGIN", "SAM_PIXEL_MEAN", "SAM_PIXEL_STD"]

SAM_CHANNELS = 256
SAM_GRID = 64
#: Input pixels per output cell of both encoders (MobileSAM: 1024 px -> 64 cells).
SAM_PATCH = 16
#: MobileSAM's content crop: rounded up to whole stage-2 windows of TinyViT (14 tokens of 16 px),
#: plus one stage-3 window (7 tokens of 16 px) of the square's padding (see MobileSAMEncoder).
MOBILESAM_CROP_ALIGN = 224
MOBILESAM_CROP_MARGIN = 112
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


@dataclass(frozen=True)
class SamGeometry:
    """Where an H x W image lies in a semantic encoder's input square and output grid.

    ``resized`` (h, w): the image after ResizeLongestSide to the square's side ``size`` (S);
    ``extent`` (hc, wc): the part of the square the backbone runs on (S x S, or the content
    rounded up to the encoder's ``crop_align`` when it crops); ``content`` (hg, wg): the grid
    cells the image covers (:func:`sam_content_grid`); ``grid``: g = S / 16.
    """

    image_hw: tuple[int, int]
    size: int
    grid: int
    resized: tuple[int, int]
    extent: tuple[int, int]
    content: tuple[int, int]


def sam_geometry(H: int, W: int, size: int, crop_align: int | None = None, crop_margin: int = 0) -> SamGeometry:
    """The layout of an H x W image in a ``size`` x ``size`` SAM square (16-px cells).

    ``crop_align`` None: the backbone sees the whole square; else each side of the content is
    rounded up to a multiple of ``crop_align`` px, plus ``crop_margin`` px of padding, at most S."""
    h, w = _resize_longest_side(H, W, size)
    if crop_align:
        extent = tuple(size if c >= size else min(size, math.ceil(c / crop_align) * crop_align + crop_margin)
                       for c in (h, w))
    else:
        extent = (size, size)
    grid = size // SAM_PATCH
    return SamGeometry((H, W), size, grid, (h, w), extent, sam_content_grid(H, W, grid))


def sam_cell_fraction(mask: torch.Tensor, grid: int) -> torch.Tensor:
    """Fraction of each SAM cell's 16 x 16 input pixels that a mask covers: mask [M,1,H,W] in
    [0, 1] at the image's size -> [M,1,grid,grid] (:func:`sam_cell_pool`).  Padding cells get 0;
    a content cell cut by the image's edge at most its content fraction."""
    if mask.dim() != 4 or mask.shape[1] != 1:
        raise ValueError(f"sam_cell_fraction: mask must be [M,1,H,W], got {tuple(mask.shape)}")
    return sam_cell_pool(mask.float(), grid)


def sam_cell_pool(x: torch.Tensor, grid: int) -> torch.Tensor:
    """Block sums / 256 of a map on the SAM grid: x [M,C,H,W] at the image's size -> [M,C,grid,grid].

    x goes through the encoders' resize (longest side to 16·grid, bilinear, antialiased), is
    zero-padded to the square and averaged over each 16 x 16 block, padding included (so a
    {0,1} mask gives the fraction of each cell it covers; ``pool(x) / pool(ones)`` the mean of x
    over each cell's content).
    """
    if x.dim() != 4:
        raise ValueError(f"sam_cell_pool: x must be [M,C,H,W], got {tuple(x.shape)}")
    S = grid * SAM_PATCH
    H, W = x.shape[-2:]
    h, w = _resize_longest_side(H, W, S)
    if (h, w) != (H, W):
        x = F.interpolate(x, (h, w), mode="bilinear", align_corners=False, antialias=True)
    return F.avg_pool2d(F.pad(x, (0, S - w, 0, S - h)), SAM_PATCH)


def sam_cell_intrinsics(K: torch.Tensor, H: int, W: int, grid: int) -> torch.Tensor:
    """Intrinsics [...,3,3] of an H x W image -> intrinsics of its SAM grid (cell units).

    Pixel centres at integer coordinates (docs/ARCHITECTURE.md): image pixel u lies at
    resized (u + 0.5)·s - 0.5 (s = resized / original per axis) and cell j covers resized
    pixels [16 j, 16 j + 16), centre 16 j + 7.5, so u maps to cell coordinate (u + 0.5)·s/16 - 0.5.
    """
    h, w = _resize_longest_side(H, W, grid * SAM_PATCH)
    ax, ay = w / W / SAM_PATCH, h / H / SAM_PATCH
    S = torch.tensor([[ax, 0.0, 0.5 * ax - 0.5], [0.0, ay, 0.5 * ay - 0.5], [0.0, 0.0, 1.0]],
                     dtype=K.dtype, device=K.device)
    return S @ K


class SemanticEncoder(nn.Module):
    """Base: SAM preprocessing at ``input_size`` px, a frozen backbone, output [M,256,g,g], g = S/16.

    * ``crop_to_content``: the backbone runs on the image's content rows (and columns) only,
      rounded up to ``crop_align`` px of the square, instead of on the whole zero-padded
      square; the output keeps the square grid's layout, with zeros in the cells not
      computed (padding cells, which nothing reads: the adapter takes the content cells,
      the semantic loss weighs cells by their content).  The backbone's weights do not
      depend on its input size.  How close this is to the padded form on the content cells
      is measured in ``tests/test_tiny_vit.py`` (exact for the stand-in, whose cells do not
      overlap).
    * ``chunk``: images per backbone call (0 = all at once).  It bounds the transient memory
      of one block's activations (a MobileSAM stage-0 block at 1024 px holds ~64 MB per image
      per tensor) and, with gradient checkpointing, of each block recomputed in backward.
    """

    crop_align: int = SAM_PATCH
    crop_margin: int = 0

    def __init__(self, input_size: int, crop_to_content: bool = True, chunk: int = 0):
        super().__init__()
        if input_size % SAM_PATCH or input_size < 4 * SAM_PATCH:
            raise ValueError(f"{type(self).__name__}: input_size must be a multiple of {SAM_PATCH} and >= "
                             f"{4 * SAM_PATCH}, got {input_size}")
        if chunk < 0:
            raise ValueError(f"{type(self).__name__}: chunk must be >= 0 (0 = all images at once), got {chunk}")
        self.input_size = input_size
        self.grid = input_size // SAM_PATCH
        self.crop_to_content = crop_to_content
        self.chunk = chunk
        self.register_buffer("pixel_mean", torch.tensor(SAM_PIXEL_MEAN).view(1, 3, 1, 1) / 255.0, persistent=False)
        self.register_buffer("pixel_std", torch.tensor(SAM_PIXEL_STD).view(1, 3, 1, 1) / 255.0, persistent=False)

    def freeze(self) -> None:
        for p in self.parameters():
            p.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True):  # frozen: BatchNorm statistics must never update
        return super().train(False)

    def geometry(self, H: int, W: int) -> SamGeometry:
        """The layout of an H x W image in this encoder's square and grid."""
        return sam_geometry(H, W, self.input_size, self.crop_align if self.crop_to_content else None, self.crop_margin)

    def preprocess(self, images: torch.Tensor, extent: tuple[int, int] | None = None) -> torch.Tensor:
        """[M,3,H,W] in [0,1] -> [M,3,hc,wc]: resize longest side to S (bilinear, antialiased),
        normalise with SAM's mean/std, zero-pad bottom/right to ``extent`` (default: the S x S
        square, MobileSAM's own input).  Differentiable in ``images``."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"{type(self).__name__}: images must be [M, 3, H, W], got {tuple(images.shape)}")
        H, W = images.shape[-2:]
        h, w = _resize_longest_side(H, W, self.input_size)
        hc, wc = extent if extent is not None else (self.input_size, self.input_size)
        x = images
        if (h, w) != (H, W):
            x = F.interpolate(x, (h, w), mode="bilinear", align_corners=False, antialias=True)
        x = (x - self.pixel_mean.to(x.dtype)) / self.pixel_std.to(x.dtype)
        return F.pad(x, (0, wc - w, 0, hc - h))

    def backbone(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images [M,3,H,W] RGB in [0,1] -> semantic features [M,256,g,g] (content cells top-left)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"{type(self).__name__}: images must be [M, 3, H, W], got {tuple(images.shape)}")
        geo = self.geometry(*images.shape[-2:])
        step = self.chunk if self.chunk > 0 else images.shape[0]
        outs = [self.backbone(self.preprocess(images[i:i + step], geo.extent)) for i in range(0, images.shape[0], step)]
        out = outs[0] if len(outs) == 1 else torch.cat(outs)
        cells = (geo.extent[0] // SAM_PATCH, geo.extent[1] // SAM_PATCH)
        if out.shape[1:] != (SAM_CHANNELS, *cells):
            raise RuntimeError(f"{type(self).__name__}: produced {tuple(out.shape)}, expected "
                               f"[M,{SAM_CHANNELS},{cells[0]},{cells[1]}]")
        if cells != (self.grid, self.grid):
            out = F.pad(out, (0, self.grid - cells[1], 0, self.grid - cells[0]))
        return out


class MobileSAMEncoder(SemanticEncoder):
    """MobileSAM's image encoder (TinyViT-5M, 1024-px padded input, 6,065,532 parameters).

    ``checkpoint``: path to the official ``mobile_sam.pt`` (full SAM state dict, keys
    ``image_encoder.*``) or to a bare encoder state dict.  ``None`` leaves the weights
    random-initialised with a warning: only meaningful for timing and shape tests.

    ``input_size``: the square's side (MobileSAM's 1024; smaller is an option that changes
    the features, ``ModelConfig.sam_input_size``).  ``crop_to_content``: see
    :class:`SemanticEncoder`.  TinyViT's windows (7 tokens of 8 px in stage 1, 14 and 7 of
    16 px in stages 2 and 3) start at the square's top-left corner in both forms, so they
    hold the same tokens as long as they lie inside the crop; its 3x3 convolutions and the
    windows' attention carry the missing padding's influence upwards from the crop's edge.
    So the content is rounded up to whole stage-2 windows (224 px) and one stage-3 window
    (112 px) of padding is kept below it: 448 x 800 and 384 x 640 images run on 784 x 1024
    instead of 1024 x 1024 (77 %).  Measured against the padded square on the content cells
    (random weights; no MobileSAM checkpoint here): relative difference 2e-5 with the
    reference's initialisation, 1.4 % with 5x larger linear weights (sharper attention);
    without the margin (672 rows) 1.6e-3 and 6 % (tests/test_tiny_vit.py).
    ``grad_checkpoint``: when a gradient must reach the input (the semantic loss on the
    warped source), each block's activations are recomputed in backward instead of kept.
    """

    crop_align = MOBILESAM_CROP_ALIGN
    crop_margin = MOBILESAM_CROP_MARGIN

    def __init__(self, checkpoint: str | os.PathLike | None, input_size: int = 1024, crop_to_content: bool = True,
                 chunk: int = 2, grad_checkpoint: bool = True):
        super().__init__(input_size=input_size, crop_to_content=crop_to_content, chunk=chunk)
        self.encoder = mobilesam_tiny_vit()
        self.encoder.grad_checkpointing = grad_checkpoint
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
    parameters.  Its cells do not overlap, so the content crop (16-px aligned) is exact.  So on a small image each cell covers about as much of the image as a
    MobileSAM cell does at 800 px (an earlier stand-in gave a 64 x 64 grid, finer than a
    96-px image itself, and cost more than the whole ResNet).  For fast tests and CPU runs;
    its features carry no semantics.
    """

    def __init__(self, seed: int = 0, input_size: int = 128, crop_to_content: bool = True, chunk: int = 0):
        super().__init__(input_size=input_size, crop_to_content=crop_to_content, chunk=chunk)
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
