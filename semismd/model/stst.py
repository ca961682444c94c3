"""Spatial-Temporal-Semantic Transformer (paper §III-B), one module per feature level.

``forward(x [B, G, N, C_l, H_l, W_l]) -> same shape``:

1. down: resample to H̄ x W̄ (area averaging), 1x1 conv C_l -> C̄ (the paper's
   "convolutional projection" that reduces the channels);
2. add the learnable position code ``L_GN`` of shape [G, N, 1, 1, 1] (one scalar per
   frame and camera, broadcast over C̄ x H̄ x W̄, paper eq. 2);
3. ``W_in`` (one linear layer C̄ -> 3C̄) gives queries, keys and values per token
   (the H̄·W̄ grid cells of one image are its tokens, each a C̄ vector);
4. spatial attention ``A_N``: camera n queries camera (n+1) mod N (clockwise
   neighbour) of the same frame; temporal attention ``A_G``: each frame queries the
   other frame (G = 2) of the same camera.  Multi-head, via
   ``F.scaled_dot_product_attention`` (scale 1/sqrt(head dim));
5. ``W_out · ReLU(W_0 · LayerNorm([A_N, A_G]) + b_0) + b_out`` (2C̄ -> 2C̄ -> C̄);
6. up: 1x1 conv C̄ -> C_l, resample to H_l x W_l (bilinear), added to the input
   (the skip connection of the paper).

The paper gives A_G for the source frame only; DESIGN.md §5 asks each frame to attend
to the other, which also lets the target frame's depth use the source frame.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .adapter import resample

__all__ = ["STST"]


class STST(nn.Module):
    def __init__(self, level_channels: int, channels: int, height: int, width: int, heads: int,
                 num_frames: int, num_cameras: int):
        super().__init__()
        if channels % heads:
            raise ValueError(f"STST: stst_channels {channels} not divisible by stst_heads {heads}")
        if num_frames != 2:
            raise ValueError(f"STST: temporal attention pairs two frames, got num_frames={num_frames}")
        self.size = (height, width)
        self.channels = channels
        self.heads = heads
        self.num_frames = num_frames
        self.num_cameras = num_cameras
        self.down = nn.Conv2d(level_channels, channels, 1)
        self.pos_code = nn.Parameter(torch.randn(num_frames, num_cameras, 1, 1, 1) * 0.02)
        self.w_in = nn.Linear(channels, 3 * channels)
        self.norm = nn.LayerNorm(2 * channels)
        self.w_0 = nn.Linear(2 * channels, 2 * channels)
        self.w_out = nn.Linear(2 * channels, channels)
        self.up = nn.Conv2d(channels, level_channels, 1)

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """q, k, v [..., T, C̄] -> [..., T, C̄], multi-head."""
        lead, T, C = q.shape[:-2], q.shape[-2], q.shape[-1]
        d = C // self.heads

        def split(t):  # [..., T, C] -> [X, heads, T, d]
            return t.reshape(-1, T, self.heads, d).transpose(1, 2)

        out = F.scaled_dot_product_attention(split(q), split(k), split(v))
        return out.transpose(1, 2).reshape(*lead, T, C)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 6 or x.shape[1:3] != (self.num_frames, self.num_cameras):
            raise ValueError(f"STST: expected [B, {self.num_frames}, {self.num_cameras}, C, H, W], "
                             f"got {tuple(x.shape)}")
        B, G, N, C_l, H_l, W_l = x.shape
        h, w = self.size
        y = self.down(resample(x.reshape(B * G * N, C_l, H_l, W_l), (h, w)))  # [BGN, C̄, h, w]
        y = y.reshape(B, G, N, self.channels, h, w) + self.pos_code.to(y.dtype)
        tokens = y.flatten(4).transpose(-1, -2)  # [B, G, N, T, C̄]
        q, k, v = self.w_in(tokens).chunk(3, dim=-1)
        # Spatial: index n gets keys/values of camera (n+1) mod N  (roll by -1 along N).
        a_n = self._attend(q, k.roll(-1, dims=2), v.roll(-1, dims=2))
        # Temporal: frame g gets keys/values of the other frame (G = 2: roll by 1 along G).
        a_g = self._attend(q, k.roll(1, dims=1), v.roll(1, dims=1))
        z = self.norm(torch.cat([a_n, a_g], dim=-1))
        z = self.w_out(F.relu(self.w_0(z)))  # [B, G, N, T, C̄]
        z = z.transpose(-1, -2).reshape(B * G * N, self.channels, h, w)
        z = resample(self.up(z), (H_l, W_l))
        return x + z.reshape(B, G, N, C_l, H_l, W_l)
