"""Monodepth2-style depth decoder: skips from the 5 levels, sigmoid disparity heads.

``forward(features) -> (disps, level_features)``:

* features: 5 tensors [M, C_l, H/2^(l+1), W/2^(l+1)] (C = 64, 64, 128, 256, 512);
* disps: ``num_outputs`` tensors [M, 1, H/2^s, W/2^s], s = 0..num_outputs-1, sigmoid
  outputs in (0, 1), float32.  ``num_outputs=1`` is the paper's form (one full-size map;
  the losses build their pyramid from it), 4 is Monodepth2's (a head per scale);
* level_features: 5 decoder features, the l-th at the resolution of encoder level l
  (channels :attr:`DepthDecoder.level_feature_channels` = 32, 64, 128, 256, 256),
  for the depth-enhanced pose network.

Decoder stage i (4 -> 0): 3x3 ConvBlock -> nearest x2 upsampling -> concat encoder
level i-1 -> 3x3 ConvBlock; the output of stage i is at H/2^i.  ConvBlocks are
reflection-padded 3x3 convs + ELU, as in Monodepth2.

:func:`disp_to_depth` maps the sigmoid to metric depth, with the focal-length rule of
:class:`semismd.model.semismd.ModelConfig`.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["DepthDecoder", "ConvBlock", "disp_to_depth", "DECODER_CHANNELS", "NUM_SCALES"]

DECODER_CHANNELS = (16, 32, 64, 128, 256)
NUM_SCALES = 4


class ConvBlock(nn.Module):
    """Reflection-padded 3x3 conv + ELU: [M,Cin,H,W] -> [M,Cout,H,W]."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, 3)
        self.act = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(F.pad(x, (1, 1, 1, 1), mode="reflect")))


class DepthDecoder(nn.Module):
    def __init__(self, enc_channels: Sequence[int], dec_channels: Sequence[int] = DECODER_CHANNELS,
                 num_outputs: int = 1):
        super().__init__()
        if not 1 <= num_outputs <= NUM_SCALES:
            raise ValueError(f"DepthDecoder: num_outputs must be in 1..{NUM_SCALES}, got {num_outputs}")
        self.num_outputs = num_outputs
        if len(enc_channels) != 5 or len(dec_channels) != 5:
            raise ValueError("DepthDecoder: needs 5 encoder and 5 decoder channel counts")
        self.enc_channels = tuple(enc_channels)
        self.dec_channels = tuple(dec_channels)
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(5):  # index i = decoder stage
            in0 = enc_channels[-1] if i == 4 else dec_channels[i + 1]
            self.upconv0.append(ConvBlock(in0, dec_channels[i]))
            in1 = dec_channels[i] + (enc_channels[i - 1] if i > 0 else 0)
            self.upconv1.append(ConvBlock(in1, dec_channels[i]))
        self.dispconv = nn.ModuleList([nn.Conv2d(dec_channels[s], 1, 3) for s in range(num_outputs)])
        # He initialisation (fan-in; ELU is ReLU-like for positive inputs): with PyTorch's default
        # the features shrank to ~0.08 at the last stage (measured), so a step of Adam moved the
        # disparity logit by ~0.006 and spreading it over the 2-40 m of a street took hundreds of
        # steps.  The heads start 10x smaller, so the untrained depth stays near model.init_depth.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(m.bias)
        for conv in self.dispconv:
            conv.weight.data.mul_(0.1)

    @property
    def level_feature_channels(self) -> tuple[int, ...]:
        """Channels of the decoder feature aligned with encoder level l = 0..4."""
        d = self.dec_channels
        return (d[1], d[2], d[3], d[4], d[4])

    def forward(self, features: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        if len(features) != 5:
            raise ValueError(f"DepthDecoder: expected 5 levels, got {len(features)}")
        x = features[4]
        disps: list[torch.Tensor | None] = [None] * self.num_outputs
        level_feats: list[torch.Tensor | None] = [None] * 5
        for i in range(4, -1, -1):
            x = self.upconv0[i](x)
            if i == 4:
                level_feats[4] = x  # H/32, before upsampling
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], dim=1)
            x = self.upconv1[i](x)  # H/2^i
            if i > 0:
                level_feats[i - 1] = x
            if i < self.num_outputs:
                # fp32 even under autocast: bf16 keeps 8 bits, i.e. ~0.4 % depth error far away
                with torch.autocast(device_type=x.device.type, enabled=False):
                    disps[i] = torch.sigmoid(self.dispconv[i](F.pad(x.float(), (1, 1, 1, 1), mode="reflect")))
        return disps, level_feats


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float,
                  focal_scale: torch.Tensor | None = None) -> torch.Tensor:
    """Sigmoid disparity [..., 1, h, w] -> metric depth [..., 1, h, w] metres in [min_depth, max_depth].

    Monodepth2's map, linear in inverse depth: ``1/d_ref = 1/max + (1/min - 1/max) * disp``.
    With ``focal_scale`` [...] (= (fx/W) / focal_ref per image) the depth is
    ``clamp(d_ref * focal_scale, min, max)``: the network predicts depth as if every
    camera had the reference focal length, and a camera with twice the focal length
    sees the same content twice as far.  Computed in float32.
    """
    disp = disp.float()
    inv = 1.0 / max_depth + (1.0 / min_depth - 1.0 / max_depth) * disp
    depth = 1.0 / inv
    if focal_scale is not None:
        depth = (depth * focal_scale.float()[..., None, None, None]).clamp(min_depth, max_depth)
    return depth
