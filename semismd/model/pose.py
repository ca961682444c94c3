"""Depth-enhanced joint pose network (paper §III-C): ONE ego motion for the whole rig.

The paper decodes one global ``P_{s->t}`` from the fused features of all cameras ("convolution and
mean operations") and gives each camera ``P_n = E_n^-1 · P · E_n``.  Here, per camera n of the
M = B·G·N images:

1. Per level l (``pose_input='features'``, the paper's form):
   ``pF_l = Convs_d_l( [stsF_l ⊙ align_l(dF_l)]_target ‖ [...]_source )``: the STST output of the
   level times the depth decoder's feature at the same resolution (``align_l`` a 1x1 conv to C_l
   channels; the DM switch off skips the product), the two frames of the camera stacked target
   first (so the order is known), one 3x3 conv 2·C_l -> P + ReLU, **at the level's own
   resolution** (H/2 ... H/32).  The frames meet where the detail is: at 64x96 a 1 m forward
   motion moves most pixels by under a pixel on the H/8 grid the previous form fused on.
2. Then the paper's "convolution and sampling": stride-2 3x3 convs (+ ReLU) bring each level to the
   coarsest grid (4 - l of them for level l), and the L levels are concatenated (the paper's
   ``∪_l pF_l``) -> [B·N, L·P, H/32, W/32].
   ``pose_input='pixels'`` (an option, Monodepth2's pose input) replaces 1-2 by a 5-layer stride-2
   CNN on the camera's two raw RGB frames concatenated (6 channels, target first), to L·P channels.
3. The camera is named before any mean: a code of its extrinsics (the 12 numbers of E_n's top
   three rows, a linear map to L·P channels) is added to every cell, then the decoder (1x1 -> 3x3 ->
   3x3 convs + ReLU) and the mean over the grid give one vector per camera [B, N, hidden].
   (Steps 1-2 and 3 are the paper's per-level fusion and its "light decoder with convolution and
   mean operations"; the paper does not say how the decoder knows which camera a feature is from.)
4. The mean over the cameras (the rig's one feature), then LayerNorm and an MLP (hidden -> hidden -> 6) decode
   the ego motion T_src_tgt in the ego frame: axis-angle ``w`` (radians) and translation ``t``
   (metres), each bounded, ``w = max_rotation · tanh(o_w)``, ``t = max_translation · tanh(o_t)``.

Why not each camera's motion in its own frame, converted by E_n and averaged (the form before
issue 18): measured not to learn even under direct supervision (translation error 78-126 cm/frame
at 64x96, worse than always predicting the training mean); and a constant per-camera output
averages to ~0.08x of itself along the ego's forward axis, so that net could not even learn the
mean motion without reading every camera's flow.  SurroundDepth (``joint_pose``) and VFDepth also
decode one pose from features averaged or fused over all cameras.

The last layer starts at exactly zero: the untrained net predicts no motion in train and in eval
mode (fresh BatchNorm statistics of the encoder cannot move it), and its weights get a gradient
from the first step on.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

__all__ = ["PoseNet", "POSE_INPUTS"]

POSE_INPUTS = ("features", "pixels")
#: Channels of the raw-pixel pose encoder's five stride-2 convs (``pose_input='pixels'``).
PIXEL_CHANNELS = (16, 32, 64, 128, 256)


def _conv(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2), nn.ReLU(inplace=True))


def extrinsics_code(E: torch.Tensor) -> torch.Tensor:
    """E [B,N,4,4] = T_ego_cam -> [B,N,12]: its top three rows (rotation, and translation in metres)."""
    return E[..., :3, :].reshape(*E.shape[:-2], 12)


class PoseNet(nn.Module):
    def __init__(self, level_channels: Sequence[int], depth_feature_channels: Sequence[int] | None,
                 num_frames: int, pose_channels: int = 64, hidden: int = 256, max_rotation: float = 0.1,
                 max_translation: float = 4.0, pose_input: str = "features"):
        super().__init__()
        L = len(level_channels)
        if num_frames != 2:
            raise ValueError(f"PoseNet: pairs exactly two frames, got num_frames={num_frames}")
        if pose_input not in POSE_INPUTS:
            raise ValueError(f"PoseNet: pose_input must be one of {POSE_INPUTS}, got {pose_input!r}")
        self.pose_input = pose_input
        self.use_depth = depth_feature_channels is not None and pose_input == "features"
        self.max_rotation = float(max_rotation)
        self.max_translation = float(max_translation)
        self.num_frames = num_frames
        P = pose_channels
        if pose_input == "features":
            if self.use_depth:
                if len(depth_feature_channels) != L:
                    raise ValueError("PoseNet: one depth feature per level is needed")
                self.align = nn.ModuleList([nn.Conv2d(cd, c, 1) for cd, c in zip(depth_feature_channels, level_channels)])
            self.convs_d = nn.ModuleList([nn.Sequential(_conv(num_frames * c, P),
                                                        *[_conv(P, P, 3, stride=2) for _ in range(L - 1 - l)])
                                          for l, c in enumerate(level_channels)])
            width = L * P
        else:
            chans = (3 * num_frames,) + PIXEL_CHANNELS
            self.pixels = nn.Sequential(*[_conv(a, b, 7 if i == 0 else 3, stride=2)
                                          for i, (a, b) in enumerate(zip(chans[:-1], chans[1:]))],
                                        nn.Conv2d(chans[-1], L * P, 1))
            width = L * P
        self.camera_code = nn.Linear(12, width)
        self.decoder = nn.Sequential(_conv(width, hidden, 1), _conv(hidden, hidden), _conv(hidden, hidden))
        # LayerNorm first: the rig feature's scale varies by orders of magnitude (measured: ~1e4 in eval mode
        # at initialisation, before BatchNorm has statistics), which would saturate the tanh bounds.
        self.head = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
                                  nn.Linear(hidden, 6))
        # He initialisation for the ReLU stacks: with PyTorch's default init the activations shrank
        # ~3x per layer (measured), so one optimiser step barely moved the prediction.
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(m.bias)
        nn.init.zeros_(self.head[-1].weight)  # no motion at initialisation, whatever the features
        nn.init.zeros_(self.head[-1].bias)

    def camera_features(self, sts_features: list[torch.Tensor] | None, depth_features: list[torch.Tensor] | None,
                        images: torch.Tensor | None, B: int, N: int) -> torch.Tensor:
        """Steps 1-2: each camera's frame pair -> [B·N, L·P, h, w] on the coarsest grid (rows b·N + n)."""
        G = self.num_frames
        if self.pose_input == "pixels":
            if images is None:
                raise ValueError("PoseNet: pose_input='pixels' needs the images")
            H, W = images.shape[-2:]
            pair = images.reshape(B, G, N, 3, H, W).transpose(1, 2).reshape(B * N, G * 3, H, W)
            return self.pixels(pair)
        if self.use_depth and depth_features is None:
            raise ValueError("PoseNet: built with depth features (DM on) but none were given")
        parts = []
        for l, f in enumerate(sts_features):
            if self.use_depth:
                f = f * self.align[l](depth_features[l])
            h, w = f.shape[-2:]
            pair = f.reshape(B, G, N, -1, h, w).transpose(1, 2).reshape(B * N, -1, h, w)  # frames stacked
            parts.append(self.convs_d[l](pair))
        return torch.cat(parts, dim=1)

    def forward(self, sts_features: list[torch.Tensor] | None, depth_features: list[torch.Tensor] | None,
                E: torch.Tensor, image_hw: tuple[int, int], images: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """sts_features / depth_features: L tensors [B·G·N, C, H_l, W_l] (frame-major, then camera);
        E [B,N,4,4] = T_ego_cam; image_hw the input's (H, W); images [B,G,N,3,H,W] in [0,1] (only
        for ``pose_input='pixels'``).

        Returns (axisangle [B, 3] radians, translation [B, 3] metres) of T_src_tgt (float32), each
        component within ``max_rotation`` / ``max_translation``.
        """
        B, N = E.shape[:2]
        x = self.camera_features(sts_features, depth_features, images, B, N)
        code = self.camera_code(extrinsics_code(E).to(x.dtype)).reshape(B * N, -1, 1, 1)
        per_camera = self.decoder(torch.relu(x + code)).mean(dim=(2, 3)).reshape(B, N, -1)
        rig = per_camera.mean(dim=1)  # [B, hidden]: every camera counts, none is picked
        # The 6-number head and the bounds in fp32 even under autocast (bf16 rounds to ~0.4 %).
        with torch.autocast(device_type=rig.device.type, enabled=False):
            out = self.head(rig.float())
            axisangle = self.max_rotation * torch.tanh(out[:, :3])
            translation = self.max_translation * torch.tanh(out[:, 3:])
        return axisangle, translation
