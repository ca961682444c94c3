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

Cost volumes (``correlation_radius`` r > 0, an option that changes the method): at each of the
finest ``correlation_levels`` levels (every level by default) the two STST grids of a camera are
compared explicitly, the cosine similarity of each target cell with the source cells within r cells
(``local_correlation``, FlowNetC's cost volume); averaged over the
grid, layer-normalised over the (2r+1)^2 displacements and standardised over the training pairs
(``RunningStandardize``), each camera's profile goes through a linear map of its own; the mean over
the cameras joins the LayerNorm'd rig feature before the MLP.  Why: the paper's form scores what
always predicting the training mean motion scores on held-out worlds, even supervised; a linear
probe of its pooled features does no better, while one of these profiles, computed from the same
untrained features, halves that error (docs/benchmarks.md, the pose network on its own).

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

__all__ = ["PoseNet", "POSE_INPUTS", "local_correlation"]

POSE_INPUTS = ("features", "pixels")
#: Channels of the raw-pixel pose encoder's five stride-2 convs (``pose_input='pixels'``).
PIXEL_CHANNELS = (16, 32, 64, 128, 256)


def _conv(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2), nn.ReLU(inplace=True))


def local_correlation(target: torch.Tensor, source: torch.Tensor, radius: int) -> torch.Tensor:
    """Cosine similarity of each target cell with the source cells around it (FlowNetC's cost volume).

    target, source [M,C,h,w] -> [M,(2r+1)^2,h,w]: channel ``(dy+r)·(2r+1) + (dx+r)`` holds
    ``<t(y,x), s(y+dy,x+dx)> / (|t||s|)`` for displacements dy, dx in [-r, r] cells (0 where the
    source cell lies outside the grid).  Computed in fp32: a product of unit vectors.
    """
    with torch.autocast(device_type=target.device.type, enabled=False):
        t = nn.functional.normalize(target.float(), dim=1, eps=1e-6)
        s = nn.functional.pad(nn.functional.normalize(source.float(), dim=1, eps=1e-6), (radius,) * 4)
        h, w = t.shape[-2:]
        k = 2 * radius + 1
        return torch.stack([(t * s[:, :, i:i + h, j:j + w]).sum(1) for i in range(k) for j in range(k)], dim=1)


class RunningStandardize(nn.Module):
    """x [B, *shape] -> (x - mean) / std per element of ``shape``, with running statistics over the
    training batches (the mean of the first ``1/momentum`` batches, then an exponential average), used
    in train and eval mode alike and never differentiated: unlike BatchNorm it works at batch size 1,
    and a prediction does not depend on the other samples of its batch.  A training batch updates the
    statistics before it is standardised, so the n-th sample lies within sqrt(n-1) standard
    deviations (about sqrt(1/momentum) later): no blow-up while the variance rests on few samples."""

    def __init__(self, shape: Sequence[int], momentum: float = 0.01, eps: float = 1e-6):
        super().__init__()
        self.momentum, self.eps = float(momentum), float(eps)
        self.register_buffer("mean", torch.zeros(*shape))
        self.register_buffer("var", torch.ones(*shape))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            with torch.no_grad():
                m = max(self.momentum, 1.0 / float(self.count + 1))
                d = x.detach().float()
                batch_mean, batch_sq = d.mean(0), (d * d).mean(0)
                second = self.var + self.mean ** 2
                self.mean.mul_(1 - m).add_(m * batch_mean)
                self.var.copy_(((1 - m) * second + m * batch_sq - self.mean ** 2).clamp_min(0))
                self.count += 1
        return (x - self.mean) / (self.var + self.eps).sqrt()


def extrinsics_code(E: torch.Tensor) -> torch.Tensor:
    """E [B,N,4,4] = T_ego_cam -> [B,N,12]: its top three rows (rotation, and translation in metres)."""
    return E[..., :3, :].reshape(*E.shape[:-2], 12)


class PoseNet(nn.Module):
    def __init__(self, level_channels: Sequence[int], depth_feature_channels: Sequence[int] | None,
                 num_frames: int, pose_channels: int = 64, hidden: int = 256, max_rotation: float = 0.1,
                 max_translation: float = 4.0, pose_input: str = "features", correlation_radius: int = 0,
                 num_cameras: int = 6, correlation_levels: int | None = None):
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
        if correlation_radius < 0 or (correlation_radius and pose_input != "features"):
            raise ValueError("PoseNet: correlation_radius must be >= 0, and > 0 only with pose_input='features'")
        self.correlation_radius = int(correlation_radius)
        # the cost volumes compare the finest ``correlation_levels`` levels (None: every level)
        self.correlation_levels = L if correlation_levels is None else int(correlation_levels)
        if not 1 <= self.correlation_levels <= L:
            raise ValueError(f"PoseNet: correlation_levels must be in [1, {L}], got {correlation_levels}")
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
        if self.correlation_radius:
            # camera n's cost-volume profile [Lc·K²] (Lc = correlation_levels) -> hidden by its own linear map (W_n, b_n)
            k2 = self.correlation_levels * (2 * self.correlation_radius + 1) ** 2
            self.flow_weight = nn.Parameter(torch.randn(num_cameras, k2, hidden) * (2.0 / k2) ** 0.5)
            self.flow_bias = nn.Parameter(torch.zeros(num_cameras, hidden))
            # measured: a profile varies from pair to pair by a small fraction of its level, which
            # left the head's output nearly constant (2 cm spread against the truth's 75) though it
            # correlated with the true motion (r = 0.9); standardised over the training pairs, a
            # linear map of it predicts held-out motion at half the constant-mean error.
            self.flow_norm = RunningStandardize((num_cameras, k2))
        self.decoder = nn.Sequential(_conv(width, hidden, 1), _conv(hidden, hidden), _conv(hidden, hidden))
        # LayerNorm first: the rig feature's scale varies by orders of magnitude (measured: ~1e4 in eval mode
        # at initialisation, before BatchNorm has statistics), which would saturate the tanh bounds.
        # With the cost volumes (correlation_radius > 0) their rig feature joins after the LayerNorm,
        # beside the normalised decoder feature: measured, summed into it their per-pair variation
        # was a few per cent of the LayerNorm's scale and the head's output barely varied.
        self.head = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden * (2 if self.correlation_radius else 1), hidden),
                                  nn.ReLU(inplace=True), nn.Linear(hidden, 6))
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
        for l, sts in enumerate(sts_features):
            f = sts * self.align[l](depth_features[l]) if self.use_depth else sts
            h, w = f.shape[-2:]
            pair = f.reshape(B, G, N, -1, h, w).transpose(1, 2).reshape(B * N, -1, h, w)  # frames stacked
            parts.append(self.convs_d[l](pair))
        return torch.cat(parts, dim=1)

    def correlation_profiles(self, sts_features: list[torch.Tensor], B: int, N: int) -> torch.Tensor:
        """Each camera's cost volume (target against source, ``local_correlation``) at each of the
        finest ``correlation_levels`` levels (Lc), averaged over the grid and layer-normalised over
        its (2r+1)^2 displacements (its shape, where the match is, carries the motion; its level
        does not): [B, N, Lc·(2r+1)^2] (level-major, finest first), fp32."""
        G, r = self.num_frames, self.correlation_radius
        out = []
        for f in sts_features[:self.correlation_levels]:
            h, w = f.shape[-2:]
            frames = f.reshape(B, G, N, -1, h, w)
            corr = local_correlation(frames[:, 0].reshape(B * N, -1, h, w), frames[:, 1].reshape(B * N, -1, h, w), r)
            profile = corr.mean(dim=(2, 3))
            out.append(nn.functional.layer_norm(profile, profile.shape[-1:]).reshape(B, N, -1))
        return torch.cat(out, dim=-1)

    def flow_profile(self, sts_features: list[torch.Tensor], B: int, N: int) -> torch.Tensor:
        """[B, N, hidden]: camera n's correlation profile through its own linear map."""
        c = self.flow_norm(self.correlation_profiles(sts_features, B, N))
        with torch.autocast(device_type=c.device.type, enabled=False):
            return torch.einsum("bnk,nkh->bnh", c, self.flow_weight.float()) + self.flow_bias.float()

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
            x = self.head[0](rig.float())
            if self.correlation_radius:
                if self.flow_weight.shape[0] != N:
                    raise ValueError(f"PoseNet: built for {self.flow_weight.shape[0]} cameras' cost volumes, got {N}")
                x = torch.cat([x, self.flow_profile(sts_features, B, N).mean(dim=1)], dim=1)  # every camera counts
            out = self.head[1:](x)
            axisangle = self.max_rotation * torch.tanh(out[:, :3])
            translation = self.max_translation * torch.tanh(out[:, 3:])
        return axisangle, translation
