"""Semantic feature adapter (paper eq. 1) and the resampling used across the model.

Per level l: ``sF_l = F_l + DeConvs_l(Convs_l(F_l) + F_seg)``.

* The SAM feature is cropped to the part of the 64 x 64 grid the image covers
  (:func:`semismd.model.sam.sam_content_grid`, e.g. 36 x 64 for 448 x 800; the rest of
  SAM's map is padding), so each cell adds the semantics of the same image region
  (stretching the padded square onto the image would misalign them).
* Common grid: the SAM content grid, or the level's own grid where that is coarser
  (levels 3 and 4 at 448 x 800: 28 x 50 and 14 x 25); there the SAM feature is
  area-averaged down.  Upsampling a coarse level to the finer SAM grid would add
  cost (256-channel 3x3 convs) and no information, since DeConvs brings the result
  back to the coarse level anyway.
* ``Convs_l``: resample the level to the common grid, 3x3 conv C_l -> 256 + ELU;
  ``+ F_seg`` (on the common grid);
* ``DeConvs_l``: 3x3 conv 256 -> C_l, resample back to H_l x W_l.

The paper writes eq. 1 without the ``F_l +``; we keep the encoder feature as a
residual because the SAM grid (1/12.5 of 800 px) is coarser than levels 0..2
(1/2 .. 1/8), so replacing F_l by a map that passed through the SAM grid would throw
away the encoder's fine detail before the depth decoder's skips.  Resampling before
the 3x3 convs (not after) keeps the cost independent of the level's resolution.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from .sam import SAM_CHANNELS, sam_content_grid

__all__ = ["SemanticAdapter", "resample"]


def resample(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resize [M,C,h,w] -> [M,C,size]: area averaging where a dimension shrinks (no
    aliasing), then bilinear (align_corners=False) where one grows."""
    h, w = x.shape[-2:]
    th, tw = int(size[0]), int(size[1])
    if (h, w) == (th, tw):
        return x
    if th < h or tw < w:
        x = F.adaptive_avg_pool2d(x, (min(th, h), min(tw, w)))
    if x.shape[-2:] != (th, tw):
        x = F.interpolate(x, (th, tw), mode="bilinear", align_corners=False)
    return x


class SemanticAdapter(nn.Module):
    """``forward(features, sam_feature, image_hw) -> features``.

    features: list of L tensors [M, C_l, H_l, W_l]; sam_feature [M, 256, g, g] (g = 64 for
    MobileSAM, 8 for the stand-in);
    image_hw: (H, W) of the input images (decides which SAM cells are content).
    Returns the list of adapted features, same shapes.
    """

    def __init__(self, level_channels: Sequence[int], sam_channels: int = SAM_CHANNELS):
        super().__init__()
        self.sam_channels = sam_channels
        self.convs = nn.ModuleList([nn.Sequential(nn.Conv2d(c, sam_channels, 3, padding=1), nn.ELU(inplace=True))
                                    for c in level_channels])
        self.deconvs = nn.ModuleList([nn.Conv2d(sam_channels, c, 3, padding=1) for c in level_channels])

    def forward(self, features: list[torch.Tensor], sam_feature: torch.Tensor,
                image_hw: tuple[int, int]) -> list[torch.Tensor]:
        if len(features) != len(self.convs):
            raise ValueError(f"SemanticAdapter: expected {len(self.convs)} levels, got {len(features)}")
        M = features[0].shape[0]
        g = sam_feature.shape[-1]
        if sam_feature.dim() != 4 or sam_feature.shape != (M, self.sam_channels, g, g):
            raise ValueError(f"SemanticAdapter: sam_feature must be [{M},{self.sam_channels},g,g] (a square grid), "
                             f"got {tuple(sam_feature.shape)}")
        hg, wg = sam_content_grid(*image_hw, grid=g)
        seg = sam_feature[:, :, :hg, :wg]
        out = []
        for f, conv, deconv in zip(features, self.convs, self.deconvs):
            grid = (min(hg, f.shape[-2]), min(wg, f.shape[-1]))
            g = conv(resample(f, grid)) + resample(seg, grid).to(f.dtype)
            out.append(f + resample(deconv(g), f.shape[-2:]))
        return out
