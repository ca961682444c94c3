"""Depth-enhanced joint pose network (paper §III-C): one ego motion for the whole rig.

Per level l:   ``pF_l = Convs_d_l( stsF_l ⊙ align_l(dF_l) )``
  * stsF_l [M, C_l, H_l, W_l]: the STST output of level l (M = B·G·N images);
  * dF_l: the depth decoder's feature at the same resolution (``DepthDecoder``'s
    level_features); ``align_l`` is a 1x1 conv to C_l channels;
  * ``Convs_d_l``: area-resample to the coarsest level's grid (H/32 x W/32), 3x3 conv
    C_l -> P + ReLU.
  With the DM switch off (``use_depth=False``) the product is skipped (pF_l from
  stsF_l alone) and ``align`` does not exist.

All levels are concatenated (5P channels), the two frames of each camera are stacked
along channels (target first, so the order of the frames is known), and a light
decoder (1x1 -> 3x3 -> 3x3 -> 1x1 convs, as Monodepth2's PoseDecoder) gives 6 numbers per
cell, averaged over space and cameras and multiplied by ``pose_scale``:
axis-angle [B, 3] (radians) and translation [B, 3] (metres) of ``T_src_tgt``.

The matrix and the per-camera motions come from :mod:`semismd.geometry`
(``pose_vec_to_mat``, ``camera_motion_from_ego``: ``P_n = E_n^-1 · P · E_n``).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from .adapter import resample

__all__ = ["PoseNet"]


class PoseNet(nn.Module):
    def __init__(self, level_channels: Sequence[int], depth_feature_channels: Sequence[int] | None,
                 num_frames: int, pose_channels: int = 64, hidden: int = 256, pose_scale: float = 0.01):
        super().__init__()
        L = len(level_channels)
        self.use_depth = depth_feature_channels is not None
        self.pose_scale = float(pose_scale)
        self.num_frames = num_frames
        if self.use_depth:
            if len(depth_feature_channels) != L:
                raise ValueError("PoseNet: one depth feature per level is needed")
            self.align = nn.ModuleList([nn.Conv2d(cd, c, 1) for cd, c in zip(depth_feature_channels, level_channels)])
        self.convs_d = nn.ModuleList([nn.Sequential(nn.Conv2d(c, pose_channels, 3, padding=1), nn.ReLU(inplace=True))
                                      for c in level_channels])
        self.decoder = nn.Sequential(
            nn.Conv2d(num_frames * L * pose_channels, hidden, 1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 6, 1))

    def forward(self, sts_features: list[torch.Tensor], depth_features: list[torch.Tensor] | None,
                B: int, N: int) -> tuple[torch.Tensor, torch.Tensor]:
        """sts_features / depth_features: L tensors [B·G·N, C, H_l, W_l] (frame-major, then camera).

        Returns (axisangle [B, 3], translation [B, 3]) of T_src_tgt.
        """
        if self.use_depth and depth_features is None:
            raise ValueError("PoseNet: built with depth features (DM on) but none were given")
        grid = sts_features[-1].shape[-2:]
        parts = []
        for l, f in enumerate(sts_features):
            if self.use_depth:
                f = f * self.align[l](depth_features[l])
            parts.append(self.convs_d[l](resample(f, grid)))
        p = torch.cat(parts, dim=1)  # [B·G·N, L·P, h, w]
        G = self.num_frames
        p = p.reshape(B, G, N, *p.shape[1:]).transpose(1, 2).reshape(B * N, -1, *grid)  # frames stacked
        hidden = self.decoder[:-1](p)
        # The 6-number head in fp32 even under autocast: bf16 would round the motion to ~0.4 %.
        with torch.autocast(device_type=p.device.type, enabled=False):
            out = self.decoder[-1](hidden.float())
        out = out.mean(dim=(2, 3)).reshape(B, N, 6).mean(dim=1) * self.pose_scale
        return out[:, :3], out[:, 3:]
