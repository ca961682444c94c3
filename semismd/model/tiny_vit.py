"""MobileSAM's image encoder (TinyViT-5M + SAM neck) in plain PyTorch.

A port of ``mobile_sam/modeling/tiny_vit_sam.py`` (mobilesam-mirror) without timm:
identical module names, so the state dict has the reference keys and shapes and the
official ``mobile_sam.pt`` image-encoder weights load unchanged (``tests/test_tiny_vit.py``
compares keys, shapes and outputs against the reference code).

Differences from the reference, none of which changes the output for given weights:
* no stochastic depth (MobileSAM uses drop_path_rate = 0); the encoder is frozen in Semi-SMD;
* in eval mode each Conv2d_BN runs as one convolution with the BatchNorm folded in, and the
  maps are channels-last (faster convolutions; token <-> map reshapes are views);
* ``grad_checkpointing`` (off by default) recomputes each block in backward when a gradient
  flows through the encoder (into its input: the semantic loss), instead of keeping its
  activations (the reference's ``use_checkpoint``, per block);
* attention runs through ``F.scaled_dot_product_attention`` with the learned relative
  position bias as additive mask (the reference multiplies explicitly);
* the spatial size is taken from the input instead of being fixed at construction
  (the reference hard-codes a 64 x 64 output grid, i.e. a 1024-px input), so a
  non-square input (the content rows of the padded square) runs with the same weights.

Input ``[M, 3, Hs, Ws]`` (multiples of 16) already normalised with SAM's pixel mean/std
(see ``semismd.model.sam``); output ``[M, 256, Hs/16, Ws/16]`` (256 x 64 x 64 for 1024 px).
"""
from __future__ import annotations

import itertools

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

__all__ = ["TinyViT", "mobilesam_tiny_vit", "MOBILESAM_TINY_VIT_NUM_PARAMS"]

#: Parameters of MobileSAM's image encoder, classifier head included (unused but in the checkpoint).
MOBILESAM_TINY_VIT_NUM_PARAMS = 6_065_532


def _tokens_to_map(x: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """tokens [M, H*W, C] -> map [M, C, H, W] in channels-last memory (a view of contiguous tokens)."""
    return x.reshape(x.shape[0], H, W, x.shape[-1]).permute(0, 3, 1, 2)


def _map_to_tokens(x: torch.Tensor) -> torch.Tensor:
    """map [M, C, H, W] -> tokens [M, H*W, C] (a view when the map is channels-last)."""
    M, C, H, W = x.shape
    return x.permute(0, 2, 3, 1).reshape(M, H * W, C)


def _plain(module: nn.Module, *args):
    return module(*args)


def _checkpointed(module: nn.Module, *args):
    """Run a block keeping only its input; backward recomputes its activations."""
    return checkpoint(module, *args, use_reentrant=False)


class Conv2d_BN(nn.Sequential):
    """Conv (no bias) + BatchNorm, keys ``c`` and ``bn`` as in the reference.

    In eval mode (always, for the frozen encoder) the BatchNorm is an affine map, folded into
    the convolution's weight and bias at each call: one op instead of two, and in backward
    (the semantic loss's gradient into the input) one saved activation instead of two.  The
    same function up to float rounding (tested against the reference).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c, bn = self.c, self.bn
        if self.training or not bn.track_running_stats:
            return bn(c(x))
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        weight = c.weight * scale.view(-1, 1, 1, 1)
        bias = bn.bias - bn.running_mean * scale
        return F.conv2d(x, weight, bias, c.stride, c.padding, c.dilation, c.groups)

    def __init__(self, a: int, b: int, ks: int = 1, stride: int = 1, pad: int = 0, groups: int = 1,
                 bn_weight_init: float = 1.0):
        super().__init__()
        self.add_module("c", nn.Conv2d(a, b, ks, stride, pad, groups=groups, bias=False))
        bn = nn.BatchNorm2d(b)
        nn.init.constant_(bn.weight, bn_weight_init)
        nn.init.constant_(bn.bias, 0.0)
        self.add_module("bn", bn)


class PatchEmbed(nn.Module):
    """Two stride-2 3x3 convs: [M,3,S,S] -> [M,C,S/4,S/4]."""

    def __init__(self, in_chans: int, embed_dim: int):
        super().__init__()
        self.seq = nn.Sequential(Conv2d_BN(in_chans, embed_dim // 2, 3, 2, 1), nn.GELU(),
                                 Conv2d_BN(embed_dim // 2, embed_dim, 3, 2, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.seq(x)


class MBConv(nn.Module):
    """Inverted residual block (1x1 expand, 3x3 depthwise, 1x1 project) on [M,C,H,W]."""

    def __init__(self, chans: int, expand_ratio: float):
        super().__init__()
        hidden = int(chans * expand_ratio)
        self.conv1 = Conv2d_BN(chans, hidden, ks=1)
        self.act1 = nn.GELU()
        self.conv2 = Conv2d_BN(hidden, hidden, ks=3, stride=1, pad=1, groups=hidden)
        self.act2 = nn.GELU()
        self.conv3 = Conv2d_BN(hidden, chans, ks=1, bn_weight_init=0.0)
        self.act3 = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act2(self.conv2(self.act1(self.conv1(x))))
        return self.act3(self.conv3(y) + x)


class PatchMerging(nn.Module):
    """[M,C,H,W] -> tokens [M,L',C'] with L' = H'W' (stride 1 for the last stage, as MobileSAM)."""

    def __init__(self, dim: int, out_dim: int):
        super().__init__()
        self.act = nn.GELU()
        self.conv1 = Conv2d_BN(dim, out_dim, 1, 1, 0)
        # MobileSAM keeps the 64x64 grid in the last stage: stride 1 for these widths.
        stride = 1 if out_dim in (320, 448, 576) else 2
        self.conv2 = Conv2d_BN(out_dim, out_dim, 3, stride, 1, groups=out_dim)
        self.conv3 = Conv2d_BN(out_dim, out_dim, 1, 1, 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.act(self.conv1(x))
        x = self.act(self.conv2(x))
        return self.conv3(x)


class ConvLayer(nn.Module):
    """Stage 0: MBConv blocks then PatchMerging; [M,C,H,W] -> [M,C',H',W']."""

    def __init__(self, dim: int, depth: int, out_dim: int, conv_expand_ratio: float):
        super().__init__()
        self.blocks = nn.ModuleList([MBConv(dim, conv_expand_ratio) for _ in range(depth)])
        self.downsample = PatchMerging(dim, out_dim)

    def forward(self, x: torch.Tensor, run=None) -> torch.Tensor:
        run = run or _plain
        for blk in self.blocks:
            x = run(blk, x)
        return run(self.downsample, x)


class Mlp(nn.Module):
    """Pre-norm MLP on tokens [M,L,C]."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(self.norm(x))))


class Attention(nn.Module):
    """Window attention with learned relative-position bias; tokens [M,L,C] with L = window^2."""

    def __init__(self, dim: int, key_dim: int, num_heads: int, window: int):
        super().__init__()
        self.num_heads = num_heads
        self.key_dim = key_dim
        self.d = key_dim  # attn_ratio = 1 in TinyViT blocks
        self.norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, num_heads * (2 * key_dim + self.d))
        self.proj = nn.Linear(num_heads * self.d, dim)
        points = list(itertools.product(range(window), range(window)))
        offsets: dict[tuple[int, int], int] = {}
        idxs = []
        for p1 in points:
            for p2 in points:
                off = (abs(p1[0] - p2[0]), abs(p1[1] - p2[1]))
                if off not in offsets:
                    offsets[off] = len(offsets)
                idxs.append(offsets[off])
        self.attention_biases = nn.Parameter(torch.zeros(num_heads, len(offsets)))
        self.register_buffer("attention_bias_idxs", torch.tensor(idxs, dtype=torch.long).view(len(points), len(points)),
                             persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, L, _ = x.shape
        qkv = self.qkv(self.norm(x)).view(B, L, self.num_heads, -1)
        q, k, v = qkv.split([self.key_dim, self.key_dim, self.d], dim=3)
        q, k, v = (t.permute(0, 2, 1, 3) for t in (q, k, v))  # [B, heads, L, d]
        # [1, heads, L, L]: a 4-D mask (a 3-D one sends SDPA to its unfused math path on CPU, 4-5x
        # slower), in q's dtype (bf16 under autocast: SDPA's fused kernels need them to match).
        bias = self.attention_biases[:, self.attention_bias_idxs].to(q.dtype)[None]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # scale = key_dim^-0.5
        return self.proj(out.transpose(1, 2).reshape(B, L, self.num_heads * self.d))


class TinyViTBlock(nn.Module):
    """Windowed attention (zero-padded to whole windows) + depthwise conv + MLP on tokens [M,H*W,C]."""

    def __init__(self, dim: int, num_heads: int, window_size: int, mlp_ratio: float, local_conv_size: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"TinyViTBlock: dim {dim} not divisible by num_heads {num_heads}")
        self.window_size = window_size
        self.attn = Attention(dim, dim // num_heads, num_heads, window_size)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.local_conv = Conv2d_BN(dim, dim, ks=local_conv_size, stride=1, pad=local_conv_size // 2, groups=dim)

    def forward(self, x: torch.Tensor, H: int, W: int) -> torch.Tensor:
        B, L, C = x.shape
        ws = self.window_size
        res = x
        if H == ws and W == ws:
            x = self.attn(x)
        else:
            x = x.view(B, H, W, C)
            pad_b, pad_r = (ws - H % ws) % ws, (ws - W % ws) % ws
            if pad_b or pad_r:
                x = F.pad(x, (0, 0, 0, pad_r, 0, pad_b))
            pH, pW = H + pad_b, W + pad_r
            nH, nW = pH // ws, pW // ws
            x = x.view(B, nH, ws, nW, ws, C).transpose(2, 3).reshape(B * nH * nW, ws * ws, C)
            x = self.attn(x)
            x = x.view(B, nH, nW, ws, ws, C).transpose(2, 3).reshape(B, pH, pW, C)
            x = x[:, :H, :W].reshape(B, L, C)
        x = res + x
        x = _map_to_tokens(self.local_conv(_tokens_to_map(x, H, W)))
        return x + self.mlp(x)


class BasicLayer(nn.Module):
    """Stages 1..3: TinyViT blocks on tokens, optional PatchMerging."""

    def __init__(self, dim: int, depth: int, num_heads: int, window_size: int, mlp_ratio: float,
                 local_conv_size: int, out_dim: int | None):
        super().__init__()
        self.blocks = nn.ModuleList([TinyViTBlock(dim, num_heads, window_size, mlp_ratio, local_conv_size)
                                     for _ in range(depth)])
        self.downsample = PatchMerging(dim, out_dim) if out_dim is not None else None

    def forward(self, x: torch.Tensor, H: int, W: int, run=None) -> torch.Tensor:
        """tokens [M,H*W,C] -> [M,C',H',W'] if downsampling else [M,C,H,W]."""
        run = run or _plain
        for blk in self.blocks:
            x = run(blk, x, H, W)
        x = _tokens_to_map(x, H, W)
        return run(self.downsample, x) if self.downsample is not None else x


class LayerNorm2d(nn.Module):
    """LayerNorm over channels of [M,C,H,W] (SAM neck)."""

    def __init__(self, num_channels: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = x.mean(1, keepdim=True)
        s = (x - u).pow(2).mean(1, keepdim=True)
        x = (x - u) / torch.sqrt(s + self.eps)
        return self.weight[:, None, None] * x + self.bias[:, None, None]


class TinyViT(nn.Module):
    """TinyViT backbone + SAM neck: [M,3,S,S] (SAM-normalised) -> [M,256,S/16,S/16].

    ``norm_head`` and ``head`` (ImageNet classifier) exist only so the MobileSAM
    checkpoint loads strictly; the SAM encoder never runs them.
    """

    grad_checkpointing: bool = False

    def __init__(self, in_chans: int = 3, num_classes: int = 1000, embed_dims=(64, 128, 160, 320),
                 depths=(2, 2, 6, 2), num_heads=(2, 4, 5, 10), window_sizes=(7, 7, 14, 7),
                 mlp_ratio: float = 4.0, mbconv_expand_ratio: float = 4.0, local_conv_size: int = 3,
                 out_chans: int = 256):
        super().__init__()
        self.patch_embed = PatchEmbed(in_chans, embed_dims[0])
        self.layers = nn.ModuleList()
        n = len(depths)
        for i in range(n):
            out_dim = embed_dims[min(i + 1, n - 1)] if i < n - 1 else None
            if i == 0:
                self.layers.append(ConvLayer(embed_dims[0], depths[0], out_dim, mbconv_expand_ratio))
            else:
                self.layers.append(BasicLayer(embed_dims[i], depths[i], num_heads[i], window_sizes[i],
                                              mlp_ratio, local_conv_size, out_dim))
        self.norm_head = nn.LayerNorm(embed_dims[-1])
        self.head = nn.Linear(embed_dims[-1], num_classes) if num_classes > 0 else nn.Identity()
        self.neck = nn.Sequential(nn.Conv2d(embed_dims[-1], out_chans, 1, bias=False), LayerNorm2d(out_chans),
                                  nn.Conv2d(out_chans, out_chans, 3, padding=1, bias=False), LayerNorm2d(out_chans))
        for m in self.modules():  # the reference's init (trunc_normal std .02 on Linear)
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[-2] % 16 or x.shape[-1] % 16:
            raise ValueError(f"TinyViT: expected [M, 3, Hs, Ws] with Hs, Ws multiples of 16, got {tuple(x.shape)}")
        # Checkpoint only when a gradient will flow (frozen weights: only into the input).
        run = _checkpointed if (self.grad_checkpointing and torch.is_grad_enabled() and x.requires_grad) else _plain
        # Channels-last throughout: the convolutions (most of stage 0's time) run faster on it,
        # and tokens [M, HW, C] <-> maps [M, C, H, W] become views instead of copies.
        x = x.contiguous(memory_format=torch.channels_last)
        x = self.layers[0](run(self.patch_embed, x), run)  # [M, C1, H, W]
        for layer in self.layers[1:]:
            _, _, H, W = x.shape
            x = layer(_map_to_tokens(x), H, W, run)
        return run(self.neck, x).contiguous()


def mobilesam_tiny_vit() -> TinyViT:
    """The exact configuration of MobileSAM's ``image_encoder`` (build_sam.py, vit_t)."""
    return TinyViT(in_chans=3, num_classes=1000, embed_dims=(64, 128, 160, 320), depths=(2, 2, 6, 2),
                   num_heads=(2, 4, 5, 10), window_sizes=(7, 7, 14, 7), mlp_ratio=4.0,
                   mbconv_expand_ratio=4.0, local_conv_size=3)
