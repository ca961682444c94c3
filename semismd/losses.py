"""Losses of Semi-SMD (paper §III-D, DESIGN.md §6).

Readings of the paper taken here
--------------------------------
* Reprojection: ``lambda_l1 * L1 + (1 - lambda_l1) * (1 - SSIM) / 2`` with
  ``lambda_l1 = 0.2``: the paper's lambda weighs the **L1** term (its equation puts
  lambda_l1 on ``||I_tgt - Lambda(I_src)||_1`` and ``1 - lambda_l1`` on SSIM), so SSIM
  gets 0.8, close to Monodepth2's 0.85.  3x3 SSIM as Monodepth2 (reflection pad,
  3x3 average pool).
* Balance: ``L = l1 L_d + l2 sg|L_d|/sg|L_curv| L_curv + l3 sg|L_d|/sg|L_rep| L_rep
  + l4 sg|L_d|/sg|L_seg| L_seg`` with ``l1 = l2 = 0.5`` (depth, curvature) and
  ``l3 = l4 = 3`` (reprojection, semantic), in the order the paper's equation lists
  the four terms.  With the depth loss switched off, or skipped because no sample of
  the batch has LiDAR, the anchor ``|L_d|`` is 1.
* Sparse depth loss: DESIGN.md §6, ``|d_gt - d_pred| / D_max`` over LiDAR pixels with
  ``D_min < d_gt < D_max`` (the paper's eq. writes the reciprocals of inverse depths,
  i.e. depths), mean over pixels, summed over the scales.
* Every scale's prediction is upsampled to the full resolution first (Monodepth2),
  bilinearly with ``align_corners=False`` (a scale-s map's pixel covers 2^s x 2^s
  full-resolution pixels).  All losses are summed over scales.
* Reprojection: the source frame (f1) is warped into the target frame (f0) with the
  target depth and ``T_cam`` (target camera -> source camera), per camera.  A pixel
  counts when it is not sky in the target, not ego body, inside the source image, and
  does not land on sky or ego body in the source (the paper masks both images).
* Semantic loss: at scale 0 only (the paper's L_seg has no sum over scales; SAM is the
  expensive part).  The target's SAM features are the ones the forward computed for the
  adapter (the unmasked image, as the paper's L_seg has no mask); the warped source has its
  invalid pixels replaced by the target's, so the two images agree there by construction,
  and the L1 is averaged over the SAM cells weighted by their valid fraction (the mask is
  applied to the features).

All photometric, log and normalisation arithmetic runs in float32 with autocast off,
whatever dtype the model produced (bf16 on GPU).
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable, Mapping

import torch
import torch.nn.functional as F

from semismd.geometry import camera_motion_from_ego, inverse_warp, odometry_motion

__all__ = [
    "ssim",
    "dssim",
    "photometric_error",
    "sparse_depth_loss",
    "curvature",
    "curvature_loss",
    "normalize_median_mad",
    "reprojection_loss",
    "semantic_loss",
    "semantic_feature_loss",
    "balance_losses",
    "LossConfig",
    "SemiSMDLoss",
    "odometry_camera_motion",
    "LOSS_NAMES",
]

LOSS_NAMES = ("depth", "curvature", "reprojection", "semantic")

_C1 = 0.01**2
_C2 = 0.03**2


def _fp32(x: torch.Tensor) -> torch.Tensor:
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def _no_autocast(device: torch.device):
    return torch.autocast(device_type=device.type, enabled=False)


def _window_filter(x: torch.Tensor, window: str) -> torch.Tensor:
    """3x3 local mean [B,C,H,W] with reflection padding (no edge repeat, like torch 'reflect')."""
    xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
    if window == "box":
        return F.avg_pool2d(xp, 3, 1)
    if window == "gaussian":
        # Sampled Gaussian, sigma 1.5, normalised: kornia.metrics.ssim's window for size 3.
        g = torch.exp(-torch.tensor([1.0, 0.0, 1.0], dtype=x.dtype, device=x.device) ** 2 / (2 * 1.5**2))
        g = g / g.sum()
        C = x.shape[1]
        k = (g[:, None] * g[None, :]).expand(C, 1, 3, 3)
        return F.conv2d(xp, k, groups=C)
    raise ValueError(f"ssim: window must be 'box' or 'gaussian', got {window!r}")


def ssim(x: torch.Tensor, y: torch.Tensor, window: str = "box") -> torch.Tensor:
    """Per-pixel 3x3 SSIM **map** [B,C,H,W] of images x, y [B,C,H,W] in [0, 1].

    ``window='box'``: Monodepth2's SSIM (reflection pad 1, 3x3 average pool, C1 = 0.01^2,
    C2 = 0.03^2).  ``window='gaussian'``: the 3-tap sigma-1.5 Gaussian window of
    ``kornia.metrics.ssim(x, y, 3, eps=0)``.  Computed in float32, autocast off.
    """
    if x.shape != y.shape or x.dim() != 4:
        raise ValueError(f"ssim: x {tuple(x.shape)} and y {tuple(y.shape)} must be equal [B, C, H, W]")
    with _no_autocast(x.device):
        x, y = _fp32(x), _fp32(y)
        mu_x = _window_filter(x, window)
        mu_y = _window_filter(y, window)
        sigma_x = _window_filter(x * x, window) - mu_x * mu_x
        sigma_y = _window_filter(y * y, window) - mu_y * mu_y
        sigma_xy = _window_filter(x * y, window) - mu_x * mu_y
        num = (2 * mu_x * mu_y + _C1) * (2 * sigma_xy + _C2)
        den = (mu_x * mu_x + mu_y * mu_y + _C1) * (sigma_x + sigma_y + _C2)
        return num / den


def dssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Structural dissimilarity ``clamp((1 - SSIM) / 2, 0, 1)`` [B,C,H,W] (Monodepth2's SSIM output)."""
    return ((1.0 - ssim(x, y)) / 2.0).clamp(0.0, 1.0)


def photometric_error(target: torch.Tensor, warped: torch.Tensor, l1_weight: float = 0.2) -> torch.Tensor:
    """Per-pixel ``l1_weight * |t - w| + (1 - l1_weight) * (1 - SSIM)/2``, channel mean -> [B,1,H,W] fp32."""
    with _no_autocast(target.device):
        t, w = _fp32(target), _fp32(warped)
        l1 = (t - w).abs().mean(1, keepdim=True)
        return l1_weight * l1 + (1.0 - l1_weight) * dssim(t, w).mean(1, keepdim=True)


def _upsample(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[M,1,h,w] -> [M,1,H,W] bilinear, align_corners=False (identity when already that size)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def reduce_to(x: torch.Tensor, size: tuple[int, int], op: str) -> torch.Tensor:
    """Level-k version of a full-size map: x [M,C,H,W] -> [M,C,H/f,W/f] for ``size = (H/f, W/f)``.

    op: ``'subsample'`` keeps the top-left pixel of each f x f block (point samples such as
    LiDAR returns stay exact values); ``'area'`` takes the block mean; ``'all'`` the block
    minimum (a {0,1} mask stays 1 only where the whole block is usable).
    """
    H, W = x.shape[-2:]
    if (H, W) == tuple(size):
        return x
    f = H // size[0]
    if f < 1 or H != size[0] * f or W != size[1] * f:
        raise ValueError(f"reduce_to: {H}x{W} is not an integer multiple of {size[0]}x{size[1]}")
    if op == "subsample":
        return x[..., ::f, ::f]
    if op == "area":
        return F.avg_pool2d(x, f)
    if op == "all":
        return -F.max_pool2d(-x, f)
    raise ValueError(f"reduce_to: op must be subsample, area or all, got {op!r}")


def inverse_depth_pyramid(depth: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """The paper's pyramid of one full-size prediction: depth [M,1,H,W] metres ->
    ``levels`` maps [M,1,H/2^k,W/2^k], k = 0..levels-1, each the block mean of inverse depth
    (the quantity the network predicts), returned as depth.  Level 0 is ``depth`` itself."""
    H, W = depth.shape[-2:]
    if H % 2 ** (levels - 1) or W % 2 ** (levels - 1):
        raise ValueError(f"inverse_depth_pyramid: {H}x{W} does not halve {levels - 1} times")
    inv = 1.0 / _fp32(depth).clamp_min(1e-6)
    return [depth if k == 0 else 1.0 / F.avg_pool2d(inv, 2 ** k) for k in range(levels)]


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum(x*mask)/max(sum(mask), 1), sum(mask))."""
    count = mask.sum()
    return (x * mask).sum() / count.clamp_min(1.0), count


DEPTH_LOSS_KINDS = ("l1", "log_l1")
PYRAMID_MODES = ("upsample", "pyramid")


def sparse_depth_loss(depth_preds: list[torch.Tensor], depth_gt: torch.Tensor, depth_range: torch.Tensor,
                      kind: str = "l1", ignore: torch.Tensor | None = None, mode: str = "upsample") -> torch.Tensor:
    """Sparse LiDAR depth loss (paper eq. 3, DESIGN.md §6), summed over the predictions.

    Args:
        depth_preds: list of [M,1,h,w] predicted depth, metres.
        depth_gt: [M,1,H,W] LiDAR depth, metres, 0 = none.
        depth_range: [M,2] (D_min, D_max) metres per image.
        kind: ``'l1'`` (the paper: ``|gt - pred| / D_max``) or ``'log_l1'`` (``|log gt - log pred|``,
            every metre of range weighted by its relative error; an option).
        ignore: [M,1,H,W] 1 = not scene (the ego body, self-occlusion mask): no supervision there.
        mode: ``'upsample'``: each prediction is upsampled to the LiDAR map's size (Monodepth2's
            heads); ``'pyramid'``: the LiDAR map (and ``ignore``) is reduced to each prediction's
            size by point subsampling (the paper's pyramid levels, see :func:`reduce_to`).
    Returns:
        scalar fp32: sum over predictions of the mean error over LiDAR pixels with
        ``D_min < gt < D_max`` not ignored.  Zero (with a graph) when no pixel is valid; the
        caller reports that as skipped.
    """
    if kind not in DEPTH_LOSS_KINDS:
        raise ValueError(f"sparse_depth_loss: kind must be one of {DEPTH_LOSS_KINDS}, got {kind!r}")
    if mode not in PYRAMID_MODES:
        raise ValueError(f"sparse_depth_loss: mode must be one of {PYRAMID_MODES}, got {mode!r}")
    with _no_autocast(depth_gt.device):
        gt_full = _fp32(depth_gt)
        M = gt_full.shape[0]
        if depth_range.shape != (M, 2):
            raise ValueError(f"sparse_depth_loss: depth_range must be [M={M}, 2], got {tuple(depth_range.shape)}")
        dmin = depth_range[:, 0].float().reshape(M, 1, 1, 1)
        dmax = depth_range[:, 1].float().reshape(M, 1, 1, 1)
        keep_full = None if ignore is None else (_fp32(ignore) < 0.5).float()
        total = gt_full.new_zeros(())
        for pred in depth_preds:
            p = _fp32(pred)
            if mode == "upsample":
                p = _upsample(p, gt_full.shape[-2:])
                gt, keep = gt_full, keep_full
            else:
                gt = reduce_to(gt_full, p.shape[-2:], "subsample")
                keep = None if keep_full is None else reduce_to(keep_full, p.shape[-2:], "subsample")
            valid = ((gt > dmin) & (gt < dmax)).float()
            if keep is not None:
                valid = valid * keep
            if kind == "l1":
                e = (gt - p).abs() / dmax
            else:
                e = (gt.clamp_min(1e-6).log() - p.clamp_min(1e-6).log()).abs()
            err, _ = _masked_mean(e, valid)
            total = total + err
        return total


def normalize_median_mad(x: torch.Tensor, mask: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Per image ``(x - median) / mean|x - median|`` over the masked pixels; x, mask [M,1,H,W] -> [M,1,H,W].

    Invariant to ``x -> a x + b`` for a > 0.  An image with no valid pixel gets zeros.
    """
    M = x.shape[0]
    flat = x.reshape(M, -1)
    m = mask.reshape(M, -1) > 0.5
    nan = torch.full_like(flat, float("nan"))
    med = torch.nanmedian(torch.where(m, flat, nan), dim=1, keepdim=True).values
    med = torch.nan_to_num(med, nan=0.0)
    dev = (flat - med).abs() * m
    mad = dev.sum(1, keepdim=True) / m.sum(1, keepdim=True).clamp_min(1)
    return ((flat - med) / (mad + eps) * m).reshape_as(x)


def curvature(x: torch.Tensor, t: int) -> torch.Tensor:
    """Paper's t-step curvature ``C_t = grad_t(grad_t x)``, ``grad_t x(y,u) = x(y,u) - x(y+t,u+t)``.

    x [M,C,H,W] -> [M,C,H-2t,W-2t]: ``x(y,u) - 2 x(y+t,u+t) + x(y+2t,u+2t)``.
    """
    H, W = x.shape[-2:]
    if H <= 2 * t or W <= 2 * t:
        raise ValueError(f"curvature: image {H}x{W} too small for step t={t}")
    return (x[..., : H - 2 * t, : W - 2 * t] - 2 * x[..., t : H - t, t : W - t] + x[..., 2 * t :, 2 * t :])


def curvature_loss(depth_preds: list[torch.Tensor], prior: torch.Tensor, mask: torch.Tensor,
                   steps: int = 3, mode: str = "upsample") -> torch.Tensor:
    """Curvature loss against the world-model prior (paper §III-D), summed over predictions and t = 1..steps.

    Args:
        depth_preds: list of [M,1,h,w] predicted depth, metres (> 0).
        prior: [M,1,H,W] relative inverse depth prior (any positive-scale affine map of it).
        mask: [M,1,H,W] 1 = usable pixel (not sky, not ego body).
        mode: ``'upsample'``: each prediction upsampled to the prior's size (Monodepth2's heads);
            ``'pyramid'``: prior (block mean) and mask (whole block usable) reduced to each
            prediction's size (the paper's levels).
    Returns:
        scalar fp32.  Both inverse depths are normalised per image by median and mean
        absolute deviation over the mask, so the loss is invariant to ``prior -> a prior + b``
        (a > 0); mean L1 of the curvatures over pixels whose three taps are all unmasked.
    """
    with _no_autocast(prior.device):
        if mode not in PYRAMID_MODES:
            raise ValueError(f"curvature_loss: mode must be one of {PYRAMID_MODES}, got {mode!r}")
        pr_full = _fp32(prior)
        mk_full = (_fp32(mask) > 0.5).float()
        total = pr_full.new_zeros(())
        for pred in depth_preds:
            p = _fp32(pred)
            if mode == "upsample":
                p = _upsample(p, pr_full.shape[-2:])
            pr = reduce_to(pr_full, p.shape[-2:], "area")
            mk = reduce_to(mk_full, p.shape[-2:], "all")
            prior_n = normalize_median_mad(pr, mk)
            inv = 1.0 / p.clamp_min(1e-6)
            inv_n = normalize_median_mad(inv, mk)
            H, W = mk.shape[-2:]
            for t in range(1, steps + 1):
                if H <= 2 * t or W <= 2 * t:  # a coarse level of a small image: no room for this step
                    continue
                diff = (curvature(inv_n, t) - curvature(prior_n, t)).abs()
                m = mk[..., : H - 2 * t, : W - 2 * t] * mk[..., t : H - t, t : W - t] * mk[..., 2 * t :, 2 * t :]
                err, _ = _masked_mean(diff, m)
                total = total + err
        return total


def scale_intrinsics(K: torch.Tensor, f: int) -> torch.Tensor:
    """Intrinsics [..., 3, 3] of an image reduced by the factor f (block mean of f x f pixels).

    With pixel centres at integer coordinates (docs/ARCHITECTURE.md) a full-size pixel u lies
    at ``(u + 0.5) / f - 0.5`` in the reduced image."""
    if f == 1:
        return K
    S = torch.tensor([[1.0 / f, 0.0, 0.5 / f - 0.5], [0.0, 1.0 / f, 0.5 / f - 0.5], [0.0, 0.0, 1.0]],
                     dtype=K.dtype, device=K.device)
    return S @ K


def reprojection_loss(tgt_image: torch.Tensor, src_image: torch.Tensor, depth_preds: list[torch.Tensor],
                      K_tgt: torch.Tensor, K_src: torch.Tensor, T_src_tgt: torch.Tensor,
                      tgt_mask: torch.Tensor | None = None, src_mask: torch.Tensor | None = None,
                      l1_weight: float = 0.2, mode: str = "upsample") -> tuple[torch.Tensor, list[dict]]:
    """Photometric reprojection loss, summed over the predictions.

    Args:
        tgt_image, src_image: [M,3,H,W] in [0, 1] (M = cameras x samples).
        depth_preds: list of [M,1,h,w] target depth, metres.
        K_tgt, K_src: [M,3,3] at (H, W).  T_src_tgt: [M,4,4] target camera -> source camera.
        tgt_mask, src_mask: [M,1,H,W] 1 = usable (not sky / not ego body) in each image.
        l1_weight: lambda_l1 (0.2 in the paper), weight of the L1 term.
        mode: ``'upsample'`` (Monodepth2): each prediction upsampled to (H, W), the full-size
            images compared; ``'pyramid'`` (the paper's levels): at each prediction's size
            (H/f, W/f) both images are reduced by block means, the masks to blocks usable
            throughout, the intrinsics scaled (:func:`scale_intrinsics`), and the images compared
            there, so the coarse levels see motions of f times more pixels (coarse to fine).
    Returns:
        (scalar fp32, list per prediction of {"warped" [M,3,h,w], "valid" [M,1,h,w], "usable"
        [M,1,h,w] the target's usable pixels at that size}) where
        valid = in view, in front, usable in the target and landing on usable source pixels.  The
        loss is the mean over the target's usable pixels of the photometric error of the warped
        source where valid, and elsewhere of the unwarped source (a constant, no gradient), so no
        motion can lower the loss by taking pixels out of view.
    """
    if mode not in PYRAMID_MODES:
        raise ValueError(f"reprojection_loss: mode must be one of {PYRAMID_MODES}, got {mode!r}")
    with _no_autocast(tgt_image.device):
        tgt_full = _fp32(tgt_image)
        src_full = _fp32(src_image)
        H, W = tgt_full.shape[-2:]
        M = tgt_full.shape[0]
        tmask_full = tgt_full.new_ones(M, 1, H, W) if tgt_mask is None else (_fp32(tgt_mask) > 0.5).float()
        # Warp the source's "unusable" indicator along with the image; it only gates (thresholded), so
        # its gradient is irrelevant and it is detached.
        src_ok_full = None if src_mask is None else (_fp32(src_mask) > 0.5).float()
        total = tgt_full.new_zeros(())
        per_scale = []
        for pred in depth_preds:
            d = _fp32(pred)
            if mode == "upsample":
                d = _upsample(d, (H, W))
            size = tuple(d.shape[-2:])
            f = H // size[0]
            tgt, src = reduce_to(tgt_full, size, "area"), reduce_to(src_full, size, "area")
            tmask = reduce_to(tmask_full, size, "all")
            src_bad = None if src_ok_full is None else 1.0 - reduce_to(src_ok_full, size, "all")
            Kt, Ks = scale_intrinsics(_fp32(K_tgt), f), scale_intrinsics(_fp32(K_src), f)
            stacked = src if src_bad is None else torch.cat([src, src_bad], 1)
            warped_all, in_view = inverse_warp(stacked, d, Kt, Ks, _fp32(T_src_tgt))
            warped = warped_all[:, :3]
            valid = in_view * tmask
            if src_bad is not None:
                valid = valid * (warped_all[:, 3:].detach() < 0.5).float()
            # A usable target pixel without a correspondence (out of view, behind the camera, landing on
            # sky or ego body) is not dropped from the mean but counts with the error of the unwarped
            # comparison, a constant: dropping it would make "move everything out of view" a zero-loss
            # minimum (measured: an ego motion of 50 m up scored 0.0 against 0.10 for the true one).
            with torch.no_grad():
                unexplained = photometric_error(tgt, src, l1_weight)
            per_pixel = torch.where(valid > 0.5, photometric_error(tgt, warped, l1_weight), unexplained)
            err, _ = _masked_mean(per_pixel, tmask)
            total = total + err
            per_scale.append({"warped": warped, "valid": valid, "usable": tmask})
        return total, per_scale


def _check_frozen(sam_encoder) -> None:
    """Refuse an encoder with trainable parameters: a module, or ``model.sam_features`` (a bound
    method of the model, whose encoder is ``model.sam``)."""
    module = sam_encoder
    if not isinstance(module, torch.nn.Module):
        owner = getattr(sam_encoder, "__self__", None)
        module = getattr(owner, "sam", None) if isinstance(owner, torch.nn.Module) else None
    if isinstance(module, torch.nn.Module) and any(p.requires_grad for p in module.parameters()):
        raise ValueError("semantic_loss: sam_encoder has trainable parameters; the SAM encoder must be frozen")


def semantic_loss(f_tgt: torch.Tensor | None, warped_src: torch.Tensor, valid: torch.Tensor,
                  sam_encoder: Callable[[torch.Tensor], torch.Tensor],
                  tgt_image: torch.Tensor, *, f_src: torch.Tensor,
                  usable: torch.Tensor | None = None) -> torch.Tensor:
    """L1 between frozen SAM features of the target and of the warped source (paper's L_seg).

    Args:
        f_tgt: [M,C,g,g] frozen SAM features of the target image (the model's forward computed
            them for the adapter: ``outputs["sam"]``), or None to compute them here (no graph).
        warped_src: [M,3,h,w] the source warped into the target, in [0, 1]; valid [M,1,h,w]
            (detached) where it is meaningful (:func:`reprojection_loss`).
        sam_encoder: images [M,3,h,w] -> [M,C,g,g] in SAM's padded-square layout
            (``model.sam_features``); frozen (no trainable parameters).
        tgt_image: [M,3,H,W] the target, in [0, 1].
        f_src: [M,C,g,g] frozen SAM features of the UNWARPED source image (``outputs["sam"]``'s
            second frame): the comparison for the target's cells that have no correspondence.
        usable: [M,1,h,w] the target's usable pixels (not sky, not ego body); None = all.
    Returns:
        scalar fp32: over the SAM cells weighted by their usable fraction
        (:func:`semismd.model.sam.sam_cell_fraction`), the mean over channels of
        |f_tgt - f_warp| for the cell's valid fraction and of |f_tgt - f_src| (a constant, no
        gradient) for its usable-but-not-valid fraction, where f_warp = SAM(warped source with
        its invalid pixels replaced by the target's).

    Where the warp is not valid the two images fed to the encoder are the same by construction
    (the target's pixels), so their features agree there up to context; those pixels count with
    the unwarped comparison instead, as in :func:`reprojection_loss`, so no motion can lower the
    loss by taking pixels out of view (before issue 18 they carried no weight, and a motion that
    emptied the view scored 0, the minimum: measured in the loss-balance run, the term fell to
    ~1e-12).  The target is the unmasked image the adapter saw, so its features are computed
    once per step.  The warped source's features are computed with a graph: the gradient reaches
    the warp (depth, pose) through the encoder's activations but never updates the encoder.
    (Before issue 14 both images were multiplied by the mask and the encoder ran on both, and
    the mean ran over all g x g cells, padding included; tests/test_losses.py compares the two.)
    """
    from semismd.model.sam import sam_cell_fraction

    _check_frozen(sam_encoder)
    m = (valid.detach() > 0.5).to(warped_src.dtype)
    size = tuple(warped_src.shape[-2:])
    u = m.new_ones(m.shape) if usable is None else (usable.detach() > 0.5).to(m.dtype)
    m = m * u
    tgt = reduce_to(_fp32(tgt_image), size, "area").to(warped_src.dtype)
    src = warped_src * m + tgt.detach() * (1.0 - m)
    if f_tgt is None:
        with torch.no_grad():
            f_tgt = sam_encoder(_fp32(tgt_image))
    f_warp = sam_encoder(src)
    if not (f_tgt.shape == f_warp.shape == f_src.shape) or f_warp.shape[-1] != f_warp.shape[-2]:
        raise ValueError(f"semantic_loss: target features {tuple(f_tgt.shape)}, warped-source features "
                         f"{tuple(f_warp.shape)} and source features {tuple(f_src.shape)} must all be [M,C,g,g]")
    g = f_warp.shape[-1]
    return _explained_feature_l1(f_tgt.detach(), f_warp, f_src.detach(), sam_cell_fraction(m, g),
                                 sam_cell_fraction(u, g))


def _explained_feature_l1(f_tgt: torch.Tensor, f_warp: torch.Tensor, f_src: torch.Tensor,
                          w_valid: torch.Tensor, w_usable: torch.Tensor) -> torch.Tensor:
    """sum_cells (w_valid · |f_tgt - f_warp| + (w_usable - w_valid) · |f_tgt - f_src|) / sum w_usable
    (channel means, fp32): cells without a correspondence count with the unwarped comparison."""
    with _no_autocast(f_warp.device):
        d_warp = (_fp32(f_tgt) - _fp32(f_warp)).abs().mean(1, keepdim=True)
        with torch.no_grad():
            d_src = (_fp32(f_tgt) - _fp32(f_src)).abs().mean(1, keepdim=True)
        rest = (w_usable - w_valid).clamp_min(0.0)
        return (d_warp * w_valid + d_src * rest).sum() / w_usable.sum().clamp_min(1e-6)


def semantic_feature_loss(f_tgt: torch.Tensor, f_src: torch.Tensor, tgt_depth: torch.Tensor, K_tgt: torch.Tensor,
                          K_src: torch.Tensor, T_src_tgt: torch.Tensor, valid: torch.Tensor,
                          usable: torch.Tensor | None = None) -> torch.Tensor:
    """OPTION (changes the method): L1 between the target's SAM features and the source's SAM
    features warped into the target on the SAM grid; no SAM run, no backward through it.

    Args:
        f_tgt, f_src: [M,C,g,g] frozen SAM features of the target and the source images (the
            forward's ``outputs["sam"]``), content cells top-left.
        tgt_depth: [M,1,H,W] target depth, metres; K_tgt, K_src [M,3,3] at (H, W);
        T_src_tgt [M,4,4] target camera -> source camera; valid [M,1,H,W] (detached) the pixels
            where the image warp is meaningful; usable [M,1,H,W] the target's usable pixels
            (None = all).
    Returns:
        scalar fp32.  Each content cell of the target is warped with its mean inverse depth
        (:func:`semismd.model.sam.sam_cell_pool`) and the intrinsics of the grid
        (:func:`semismd.model.sam.sam_cell_intrinsics`); the source features are sampled there
        bilinearly.  Over the cells weighted by their usable fraction, a cell's valid fraction
        that lands inside the source grid compares with the sampled features and the rest with
        the unwarped source's cell (a constant), as in :func:`semantic_loss`.  The gradient
        reaches depth and pose through the sampling positions.
    """
    from semismd.model.sam import sam_cell_fraction, sam_cell_intrinsics, sam_cell_pool, sam_content_grid

    if f_tgt.shape != f_src.shape or f_tgt.dim() != 4 or f_tgt.shape[-1] != f_tgt.shape[-2]:
        raise ValueError(f"semantic_feature_loss: features must be equal [M,C,g,g], got {tuple(f_tgt.shape)} "
                         f"and {tuple(f_src.shape)}")
    g = f_tgt.shape[-1]
    H, W = tgt_depth.shape[-2:]
    hg, wg = sam_content_grid(H, W, g)
    with _no_autocast(tgt_depth.device):
        inv = 1.0 / _fp32(tgt_depth).clamp_min(1e-6)
        cover = sam_cell_pool(torch.ones_like(inv), g)[..., :hg, :wg]
        depth_c = cover / sam_cell_pool(inv, g)[..., :hg, :wg].clamp_min(1e-9)  # 1 / mean inverse depth
        Kt = sam_cell_intrinsics(_fp32(K_tgt), H, W, g)
        Ks = sam_cell_intrinsics(_fp32(K_src), H, W, g)
        src_c = _fp32(f_src.detach())[..., :hg, :wg]
        warped, in_view = inverse_warp(src_c, depth_c, Kt, Ks, _fp32(T_src_tgt))
        u = torch.ones_like(inv) if usable is None else (usable.detach() > 0.5).float()
        w_valid = sam_cell_fraction((valid.detach() > 0.5).float() * u, g)[..., :hg, :wg] * in_view
        w_usable = sam_cell_fraction(u, g)[..., :hg, :wg]
        return _explained_feature_l1(f_tgt.detach()[..., :hg, :wg], warped, src_c, w_valid, w_usable)


SEMANTIC_SOURCES = ("image", "features")
MOTION_SOURCES = ("predicted", "odometry")


def balance_losses(losses: Mapping[str, torch.Tensor], weights: Mapping[str, float], anchor: str = "depth",
                   eps: float = 1e-12, magnitudes: Mapping[str, torch.Tensor] | None = None
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Balanced total ``L = w_a L_a + sum_i w_i sg(|L_a|) / sg(|L_i|) L_i`` (paper's total loss).

    Args:
        losses: name -> scalar loss (only the active ones).  weights: name -> lambda.
        anchor: the name of the anchor loss (the sparse depth loss); when it is not in
            ``losses`` (switched off or skipped) the anchor magnitude is 1.
        magnitudes: name -> the |L| to balance with instead of this batch's own (e.g. running
            means, ``LossConfig.balance_momentum``); a name not in it uses its batch value.
    Returns:
        (total scalar, effective multiplier per loss as detached tensors: ``w_a`` for the anchor,
        ``w_i |L_a| / |L_i|`` for the others).  sg = detach: the multipliers carry no gradient.
    """
    missing = [k for k in losses if k not in weights]
    if missing:
        raise ValueError(f"balance_losses: no weight for {missing}")
    magnitudes = magnitudes or {}
    if anchor in losses:
        a = (magnitudes[anchor] if anchor in magnitudes else losses[anchor]).detach().float().abs()
    else:
        a = None
    total = None
    used: dict[str, torch.Tensor] = {}
    for name, value in losses.items():
        v = value.float()
        if name == anchor:
            factor = torch.as_tensor(float(weights[name]), device=v.device)
        else:
            mag = (magnitudes[name] if name in magnitudes else v).detach().float().abs().clamp_min(eps)
            factor = float(weights[name]) * ((a if a is not None else 1.0) / mag)
        term = factor * v
        total = term if total is None else total + term
        used[name] = factor.detach() if torch.is_tensor(factor) else torch.tensor(factor)
    if total is None:
        raise ValueError("balance_losses: no loss to balance")
    return total, used


@dataclass
class LossConfig:
    """Switches and weights of the Semi-SMD loss (defaults: the paper)."""

    use_depth: bool = True
    depth_loss: str = "l1"             # l1 (paper: |gt - pred| / D_max) | log_l1 (option)
    use_curvature: bool = True
    use_reprojection: bool = True
    use_semantic: bool = True
    weight_depth: float = 0.5          # lambda_1
    weight_curvature: float = 0.5      # lambda_2
    weight_reprojection: float = 3.0   # lambda_3
    weight_semantic: float = 3.0       # lambda_4
    balance: bool = True               # False: plain weighted sum (for experiments)
    balance_momentum: float = 0.0
    """The magnitudes |L_d| and |L_i| the balance divides by: 0 = each batch's own (the paper's
    sg(|L|)); m in (0, 1) = running means ``r <- m r + (1 - m) |L|`` over the training steps (the
    first step starts them at its own values).  At batch size 1 the batch's own ratio swung the
    photometric multiplier 0.75-8.35 from step to step (issue 18); the constants lambda stay the
    paper's.  The running means are part of a checkpoint (``SemiSMDLoss.state_dict``); each rank
    keeps its own (no collective)."""
    l1_weight: float = 0.2             # lambda_l1 of the reprojection loss (weight of L1)
    num_scales: int = 4                # pyramid levels k = 0..K (paper: K = 3) or Monodepth2 heads used
    curvature_steps: int = 3           # T in the paper
    semantic_scales: int = 1           # scales warped for the semantic loss (paper: scale 0)
    semantic_source: str = "image"
    """What the semantic loss compares with the target's SAM features. 'image' (the paper):
    SAM features of the warped source image, the gradient passing back through the frozen
    encoder.  'features': an OPTION THAT CHANGES THE METHOD: the source frame's own SAM
    features (computed by the forward anyway) warped into the target on the SAM grid
    (:func:`semantic_feature_loss`); no SAM run and no backward through it in the loss, but a
    gradient only through where the coarse grid is sampled (12.5 px cells at 800 px)."""
    motion: str = "predicted"
    """The motion the photometric terms warp with. 'predicted' (the paper): the pose net's
    ``outputs["T_cam"]``. 'odometry': AN OPTION THAT CHANGES THE METHOD: the batch's own ego
    motion, ``inv(T_world_ego[1]) @ T_world_ego[0]``, through each camera's extrinsics; the pose
    net is then trained by nothing (its output is still logged against the odometry).  For a rig
    whose odometry is good, and as the learning benchmark's ceiling: the depth the photometric
    terms give when the motion is right (issue 18)."""
    semantic_every: int = 1
    """Compute the semantic loss on every k-th training step only (step % k == 0; the loss
    needs ``step=``).  1: every step (the paper).  k > 1 is an OPTION THAT CHANGES THE METHOD:
    the SAM cost of the loss falls by k, and so does the semantic term's average weight
    (multiply ``weight_semantic`` by k to keep the average; the balancing normalises each
    step's term by its own magnitude)."""

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("bool", bool) and not isinstance(v, bool):
                raise ValueError(f"LossConfig.{f.name} must be a bool, got {v!r}")
        for name in ("weight_depth", "weight_curvature", "weight_reprojection", "weight_semantic"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0:
                raise ValueError(f"LossConfig.{name} must be a number >= 0, got {v!r}")
        if self.depth_loss not in DEPTH_LOSS_KINDS:
            raise ValueError(f"LossConfig.depth_loss must be one of {DEPTH_LOSS_KINDS}, got {self.depth_loss!r}")
        if not (0.0 <= self.l1_weight <= 1.0):
            raise ValueError(f"LossConfig.l1_weight must be in [0, 1], got {self.l1_weight!r}")
        for name, lo in (("num_scales", 1), ("curvature_steps", 1), ("semantic_scales", 1)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"LossConfig.{name} must be an int >= {lo}, got {v!r}")
        if self.semantic_source not in SEMANTIC_SOURCES:
            raise ValueError(f"LossConfig.semantic_source must be one of {SEMANTIC_SOURCES}, got {self.semantic_source!r}")
        if self.motion not in MOTION_SOURCES:
            raise ValueError(f"LossConfig.motion must be one of {MOTION_SOURCES}, got {self.motion!r}")
        if not isinstance(self.semantic_every, int) or isinstance(self.semantic_every, bool) or self.semantic_every < 1:
            raise ValueError(f"LossConfig.semantic_every must be an int >= 1, got {self.semantic_every!r}")
        if isinstance(self.balance_momentum, bool) or not (0.0 <= self.balance_momentum < 1.0):
            raise ValueError(f"LossConfig.balance_momentum must be in [0, 1), got {self.balance_momentum!r}")
        if self.semantic_scales > self.num_scales:
            raise ValueError(f"LossConfig.semantic_scales ({self.semantic_scales}) > num_scales ({self.num_scales})")
        if not any(self.enabled().values()):
            raise ValueError("LossConfig: every loss is switched off")

    def enabled(self) -> dict[str, bool]:
        return {"depth": self.use_depth, "curvature": self.use_curvature,
                "reprojection": self.use_reprojection, "semantic": self.use_semantic}

    def weights(self) -> dict[str, float]:
        return {"depth": float(self.weight_depth), "curvature": float(self.weight_curvature),
                "reprojection": float(self.weight_reprojection), "semantic": float(self.weight_semantic)}


_REQUIRED_BATCH = ("images", "K")


def odometry_camera_motion(batch: Mapping) -> torch.Tensor:
    """The batch's own motion per camera (``loss.motion='odometry'``): T_cam [B,N,4,4] float32,
    target camera -> source camera, ``inv(E) @ odometry_motion(T_world_ego) @ E`` (in float64)."""
    for k in ("T_world_ego", "E"):
        if k not in batch:
            raise KeyError(f"SemiSMDLoss: loss.motion='odometry' needs the batch's {k!r}")
    return camera_motion_from_ego(odometry_motion(batch["T_world_ego"]), batch["E"].double()).float()


class SemiSMDLoss:
    """The Semi-SMD training loss on the batch and model-output dicts of docs/ARCHITECTURE.md.

    ``loss_fn(outputs, batch, sam_encoder=None, step=None) -> (total, terms)``:

    * ``outputs["depth"]``: list of tensors [B,G,N,1,h_s,w_s] metres: one full-size map (the
      paper's form: every loss is computed on its pyramid of ``num_scales`` levels, see
      :func:`inverse_depth_pyramid` and :func:`reduce_to`) or >= num_scales heads at
      1/2^s (Monodepth2's form: each upsampled to full size);
      ``outputs["T_cam"]`` [B,N,4,4] target camera -> source camera (f0 -> f1) (not read with
      ``motion='odometry'``, which takes it from the batch's ``T_world_ego`` and ``E``).
    * ``batch``: images [B,G,N,3,H,W], K [B,G,N,3,3], depth/prior/sky [B,G,N,1,H,W],
      occ [B,N,1,H,W], has_depth/has_prior/has_sky/has_occ [B] bool, depth_range [B,2].
    * ``outputs["sam"]`` (optional) [B,G,N,C,g,g]: the frozen SAM features the forward computed
      for the adapter; the semantic loss reuses the target frame's (and, with
      ``semantic_source='features'``, the source frame's) instead of running SAM again.
    * ``sam_encoder``: images [M,3,H,W] -> frozen features (``model.sam_features``); required when
      the semantic loss runs SAM (``semantic_source='image'``, or no ``outputs["sam"]``).
    * ``step``: the training step; required when ``semantic_every`` > 1.

    Sparse depth and curvature cover both frames of every sample that has the input;
    reprojection and semantic warp f1 into f0.  ``terms`` (all tensors detached):
    ``terms[name]`` unweighted value of each computed loss, ``terms["weight/" + name]``
    the multiplier applied (after balancing), ``terms["total"]``, ``terms["skipped"]``
    the losses switched on but not computed because no sample had the input
    (``"depth"``: no LiDAR pixel in range; ``"curvature"``: no prior), ``terms["disabled"]``
    the losses switched off, ``terms["not_this_step"]`` those left out of this step by
    ``semantic_every``, ``terms["anchor"]`` the |L_d| used for balancing (1 if absent).
    If every loss is skipped the total is a zero that still depends on the prediction,
    so ``backward()`` works (and DDP sees every output used).
    """

    def __init__(self, cfg: LossConfig | None = None):
        self.cfg = cfg if cfg is not None else LossConfig()
        self.running: dict[str, torch.Tensor] = {}  # running |L| per loss (balance_momentum > 0)

    def state_dict(self) -> dict[str, float]:
        """The running magnitudes of the balance (``{name: float}``; empty with balance_momentum 0)."""
        return {k: float(v) for k, v in self.running.items()}

    def load_state_dict(self, state: Mapping[str, float] | None) -> None:
        self.running = {k: torch.tensor(float(v)) for k, v in (state or {}).items()}

    def _magnitudes(self, losses: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Update and return the running |L| of the losses computed this step (balance_momentum > 0)."""
        m = self.cfg.balance_momentum
        if m == 0.0:
            return {}
        out = {}
        for name, v in losses.items():
            cur = v.detach().float().abs()
            prev = self.running.get(name)
            new = cur if prev is None else m * prev.to(cur.device) + (1.0 - m) * cur
            self.running[name] = out[name] = new
        return out

    def __call__(self, outputs: Mapping, batch: Mapping, sam_encoder=None, step: int | None = None):
        cfg = self.cfg
        for k in _REQUIRED_BATCH:
            if k not in batch:
                raise KeyError(f"SemiSMDLoss: batch has no {k!r}")
        if "depth" not in outputs:
            raise KeyError("SemiSMDLoss: outputs have no 'depth'")
        images = batch["images"]
        if images.dim() != 6:
            raise ValueError(f"SemiSMDLoss: batch['images'] must be [B,G,N,3,H,W], got {tuple(images.shape)}")
        B, G, N, _, H, W = images.shape
        if G != 2:
            raise ValueError(f"SemiSMDLoss: expected G=2 frames (target, source), got {G}")
        preds = list(outputs["depth"])
        for s_, p in enumerate(preds):
            if p.dim() != 6 or tuple(p.shape[:4]) != (B, G, N, 1):
                raise ValueError(f"SemiSMDLoss: outputs['depth'][{s_}] must be [B={B},G={G},N={N},1,h,w], "
                                 f"got {tuple(p.shape)}")
        if len(preds) == 1:
            # The paper's form: one full-size prediction, the losses on its pyramid of K + 1 levels.
            if tuple(preds[0].shape[-2:]) != (H, W):
                raise ValueError(f"SemiSMDLoss: a single depth map must be full size {H}x{W}, "
                                 f"got {tuple(preds[0].shape[-2:])}")
            mode = "pyramid"
            full = preds[0].reshape(B * G * N, 1, H, W)
            dense = [d.reshape(B, G, N, 1, *d.shape[-2:]) for d in inverse_depth_pyramid(full, cfg.num_scales)]
            point = [reduce_to(full, d.shape[-2:], "subsample").reshape(B, G, N, 1, *d.shape[-2:]) for d in dense]
        else:
            # Monodepth2's form: a head per scale, each upsampled to full resolution by the losses.
            if len(preds) < cfg.num_scales:
                raise ValueError(f"SemiSMDLoss: outputs['depth'] has {len(preds)} scales, config wants {cfg.num_scales}")
            mode = "upsample"
            dense = point = preds[: cfg.num_scales]
        dev = images.device

        def flag(name: str) -> torch.Tensor:
            # The loader always sets the has_* flags; a missing flag is a broken batch, not "absent".
            if name not in batch:
                raise KeyError(f"SemiSMDLoss: batch has no {name!r} (docs/ARCHITECTURE.md batch contract)")
            v = torch.as_tensor(batch[name])
            if v.numel() != B:
                raise ValueError(f"SemiSMDLoss: batch[{name!r}] must be [B={B}] bool, got {tuple(v.shape)}")
            return v.to(device=dev, dtype=torch.bool).reshape(B)

        # usable [B,G,N,1,H,W]: not sky, not ego body
        usable = torch.ones(B, G, N, 1, H, W, device=dev)
        body = None  # [B,G,N,1,H,W] 1 = ego body
        if "sky" in batch:
            usable = usable * (1.0 - (_fp32(batch["sky"]) > 0.5).float())
        if "occ" in batch:
            body = (_fp32(batch["occ"]) > 0.5).float()[:, None].expand(B, G, N, 1, H, W)
            usable = usable * (1.0 - body)

        losses: dict[str, torch.Tensor] = {}
        skipped: list[str] = []
        enabled = cfg.enabled()

        if enabled["depth"]:
            for k in ("depth", "depth_range"):
                if k not in batch:
                    raise KeyError(f"SemiSMDLoss: depth loss on but batch has no {k!r}")
            sel = flag("has_depth")
            gt = batch["depth"][sel]
            dr = batch["depth_range"][sel]
            count = 0
            if sel.any():
                g = _fp32(gt)
                dmin = dr[:, 0].float().reshape(-1, 1, 1, 1, 1, 1)
                dmax = dr[:, 1].float().reshape(-1, 1, 1, 1, 1, 1)
                count = int(((g > dmin) & (g < dmax)).sum())
            if count == 0:
                skipped.append("depth")
            else:
                Mb = gt.shape[0] * G * N
                losses["depth"] = sparse_depth_loss(
                    [p[sel].reshape(Mb, 1, *p.shape[-2:]) for p in point],
                    gt.reshape(Mb, 1, H, W),
                    dr.float()[:, None].expand(-1, G * N, 2).reshape(Mb, 2), kind=cfg.depth_loss,
                    ignore=None if body is None else body[sel].reshape(Mb, 1, H, W), mode=mode)

        if enabled["curvature"]:
            if "prior" not in batch:
                raise KeyError("SemiSMDLoss: curvature loss on but batch has no 'prior'")
            sel = flag("has_prior")
            if not sel.any():
                skipped.append("curvature")
            else:
                Mb = int(sel.sum()) * G * N
                losses["curvature"] = curvature_loss(
                    [p[sel].reshape(Mb, 1, *p.shape[-2:]) for p in dense],
                    batch["prior"][sel].reshape(Mb, 1, H, W),
                    usable[sel].reshape(Mb, 1, H, W), steps=cfg.curvature_steps, mode=mode)

        semantic_now = enabled["semantic"]
        later: list[str] = []
        if semantic_now and cfg.semantic_every > 1:
            if step is None:
                raise ValueError(f"SemiSMDLoss: loss.semantic_every={cfg.semantic_every} needs the training step: "
                                 f"call loss_fn(outputs, batch, sam_encoder, step=step)")
            if step % cfg.semantic_every:
                semantic_now = False
                later.append("semantic")
        if enabled["reprojection"] or semantic_now:
            if cfg.motion == "odometry":
                T_cam = odometry_camera_motion(batch)
            elif "T_cam" not in outputs:
                raise KeyError("SemiSMDLoss: photometric losses on but outputs have no 'T_cam'")
            else:
                T_cam = outputs["T_cam"]
            sam_out = outputs.get("sam")  # [B,G,N,C,g,g] frozen features the forward computed
            if semantic_now and sam_encoder is None and (cfg.semantic_source == "image" or sam_out is None):
                raise ValueError("SemiSMDLoss: semantic loss is on but no sam_encoder was given "
                                 "(pass model.sam_features, or set use_semantic=False)")
            if sam_out is not None and (sam_out.dim() != 6 or tuple(sam_out.shape[:3]) != (B, G, N)):
                raise ValueError(f"SemiSMDLoss: outputs['sam'] must be [B={B},G={G},N={N},C,g,g], "
                                 f"got {tuple(sam_out.shape)}")
            M = B * N
            K = batch["K"]
            tgt = images[:, 0].reshape(M, 3, H, W)
            src = images[:, 1].reshape(M, 3, H, W)
            T = T_cam.reshape(M, 4, 4)
            tgt_preds = [p[:, 0].reshape(M, 1, *p.shape[-2:]) for p in dense]
            n_warp = cfg.num_scales if enabled["reprojection"] else cfg.semantic_scales
            rep, per_scale = reprojection_loss(
                tgt, src, tgt_preds[:n_warp], K[:, 0].reshape(M, 3, 3), K[:, 1].reshape(M, 3, 3), T,
                tgt_mask=usable[:, 0].reshape(M, 1, H, W), src_mask=usable[:, 1].reshape(M, 1, H, W),
                l1_weight=cfg.l1_weight, mode=mode)
            if enabled["reprojection"]:
                losses["reprojection"] = rep
            if semantic_now:
                feats = None if sam_out is None else [sam_out[:, g_].reshape(M, *sam_out.shape[3:]) for g_ in (0, 1)]
                if feats is None:
                    with torch.no_grad():
                        feats = [sam_encoder(_fp32(tgt)), sam_encoder(_fp32(src))]
                sem = tgt.new_zeros((), dtype=torch.float32)
                if cfg.semantic_source == "image":
                    for s in range(cfg.semantic_scales):
                        sem = sem + semantic_loss(feats[0], per_scale[s]["warped"], per_scale[s]["valid"],
                                                  sam_encoder, tgt, f_src=feats[1], usable=per_scale[s]["usable"])
                else:
                    for s in range(cfg.semantic_scales):
                        d = tgt_preds[s] if mode == "pyramid" else _upsample(_fp32(tgt_preds[s]), (H, W))
                        f = H // d.shape[-2]
                        sem = sem + semantic_feature_loss(
                            feats[0], feats[1], d, scale_intrinsics(_fp32(K[:, 0].reshape(M, 3, 3)), f),
                            scale_intrinsics(_fp32(K[:, 1].reshape(M, 3, 3)), f), T, per_scale[s]["valid"],
                            usable=per_scale[s]["usable"])
                losses["semantic"] = sem

        weights = cfg.weights()
        mags = self._magnitudes(losses) if cfg.balance else {}
        anchor = (mags.get("depth", losses["depth"]).detach().float().abs() if "depth" in losses
                  else torch.ones((), device=dev))
        if losses:
            if cfg.balance:
                total, used = balance_losses(losses, weights, anchor="depth", magnitudes=mags)
            else:
                total = sum(weights[k] * v.float() for k, v in losses.items())
                used = {k: torch.tensor(weights[k]) for k in losses}
        else:
            # Everything skipped: a zero that depends on the prediction, so backward() and DDP work.
            total = sum(p.float().sum() for p in preds) * 0.0
            used = {}
        terms: dict = {k: v.detach() for k, v in losses.items()}
        terms.update({f"weight/{k}": v for k, v in used.items()})
        terms["total"] = total.detach()
        terms["anchor"] = anchor
        terms["skipped"] = skipped
        terms["disabled"] = [k for k, on in enabled.items() if not on]
        terms["not_this_step"] = later
        return total, terms
