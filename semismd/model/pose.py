"""Depth-enhanced joint pose network (paper §III-C): one ego motion for the whole rig.

Per level l:   ``pF_l = Convs_d_l( stsF_l ⊙ align_l(dF_l) )``
  * stsF_l [M, C_l, H_l, W_l]: the STST output of level l (M = B·G·N images);
  * dF_l: the depth decoder's feature at the same resolution (``DepthDecoder``'s
    level_features); ``align_l`` is a 1x1 conv to C_l channels;
  * ``Convs_d_l``: the two frames of each camera are fused at the level's own
    resolution (capped at H/8 x W/8, area-resampled), before any pooling, so the
    temporal comparison sees the detail that motion estimation needs: concatenate
    target and source (target first, so the order of the frames is known), 3x3 conv
    2·C_l -> P + ReLU, then area-resample to the coarsest level's grid (H/32 x W/32).
  With the DM switch off (``use_depth=False``) the product is skipped (pF_l from
  stsF_l alone) and ``align`` does not exist.

All levels are concatenated (L·P channels) and a light decoder (1x1 -> 3x3 -> 3x3 -> 1x1
convs, as Monodepth2's PoseDecoder) gives 6 numbers per cell, averaged over space: per
camera n the motion of camera n, axis-angle ``w_n`` (radians, times ``rotation_scale``)
and translation ``t_n`` (metres, times ``translation_scale``) of T_srccam_tgtcam.  The
final conv starts near zero, so the untrained net predicts (almost) no motion.

The extrinsics turn each camera's estimate into an estimate of the ego motion,
``T_src_tgt = E_n · T_n · E_n^-1`` (the inverse of the paper's ``P_n = E_n^-1 · P · E_n``,
:func:`semismd.geometry.ego_motion_from_camera`); the rig's estimate is their mean over
cameras.  (A decoder shared by all cameras cannot know which way a camera
looks, so it could not output ego-frame motion directly; in its own frame the same flow
means the same motion for every camera.)

The matrix and the per-camera motions come from :mod:`semismd.geometry`
(``pose_vec_to_mat``, ``camera_motion_from_ego``).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from ..geometry import ego_motion_from_camera
from .adapter import resample

__all__ = ["PoseNet"]

#: Finest grid, as a fraction of the image, at which the two frames are fused (H/8 x W/8).
FUSION_STRIDE = 8


class PoseNet(nn.Module):
    def __init__(self, level_channels: Sequence[int], depth_feature_channels: Sequence[int] | None,
                 num_frames: int, pose_channels: int = 64, hidden: int = 256, rotation_scale: float = 0.01,
                 translation_scale: float = 1.0):
        super().__init__()
        L = len(level_channels)
        if num_frames != 2:
            raise ValueError(f"PoseNet: pairs exactly two frames, got num_frames={num_frames}")
        self.use_depth = depth_feature_channels is not None
        self.rotation_scale = float(rotation_scale)
        self.translation_scale = float(translation_scale)
        self.num_frames = num_frames
        if self.use_depth:
            if len(depth_feature_channels) != L:
                raise ValueError("PoseNet: one depth feature per level is needed")
            self.align = nn.ModuleList([nn.Conv2d(cd, c, 1) for cd, c in zip(depth_feature_channels, level_channels)])
        self.convs_d = nn.ModuleList([nn.Sequential(nn.Conv2d(num_frames * c, pose_channels, 3, padding=1),
                                                    nn.ReLU(inplace=True)) for c in level_channels])
        self.decoder = nn.Sequential(
            nn.Conv2d(L * pose_channels, hidden, 1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 6, 1))
        # He initialisation for the ReLU stack: with PyTorch's default conv init the activations
        # shrank ~3x per layer (0.12 -> 0.007 at the head's input, measured), so one optimiser
        # step moved the predicted motion by ~1 mm and learning the 0.5-2 m motions took
        # thousands of steps even with direct supervision.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(m.bias)
        # A near-zero head: the untrained net predicts (almost) no motion, and gradients still
        # reach every layer from the first step (an exactly zero head would block them once).
        nn.init.normal_(self.decoder[-1].weight, std=1e-3)
        nn.init.zeros_(self.decoder[-1].bias)

    def forward(self, sts_features: list[torch.Tensor], depth_features: list[torch.Tensor] | None,
                E: torch.Tensor, image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """sts_features / depth_features: L tensors [B·G·N, C, H_l, W_l] (frame-major, then camera);
        E [B,N,4,4] = T_ego_cam; image_hw the input's (H, W).

        Returns (axisangle [B, 3] radians, translation [B, 3] metres) of T_src_tgt (float32).
        """
        if self.use_depth and depth_features is None:
            raise ValueError("PoseNet: built with depth features (DM on) but none were given")
        B, N = E.shape[:2]
        G = self.num_frames
        H, W = image_hw
        fuse_cap = (max(1, H // FUSION_STRIDE), max(1, W // FUSION_STRIDE))
        grid = sts_features[-1].shape[-2:]
        parts = []
        for l, f in enumerate(sts_features):
            if self.use_depth:
                f = f * self.align[l](depth_features[l])
            f = resample(f, (min(f.shape[-2], fuse_cap[0]), min(f.shape[-1], fuse_cap[1])))
            h, w = f.shape[-2:]
            pair = f.reshape(B, G, N, -1, h, w).transpose(1, 2).reshape(B * N, -1, h, w)  # frames stacked
            parts.append(resample(self.convs_d[l](pair), grid))
        p = torch.cat(parts, dim=1)  # [B·N, L·P, h, w]
        hidden = self.decoder[:-1](p)
        # The 6-number head and the change of frame in fp32 even under autocast (bf16 rounds to ~0.4 %).
        with torch.autocast(device_type=p.device.type, enabled=False):
            out = self.decoder[-1](hidden.float()).mean(dim=(2, 3)).reshape(B, N, 6)
            w_ego, t_ego = ego_motion_from_camera(out[..., :3] * self.rotation_scale,
                                                  out[..., 3:] * self.translation_scale, E.float())
        return w_ego.mean(dim=1), t_ego.mean(dim=1)
