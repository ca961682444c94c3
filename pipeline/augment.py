"""Photometric augmentation of surround-view frame pairs (colour jitter).

What it does, and why this way
------------------------------
* **One transform per camera, shared by both frames of that camera.**  The
  reprojection loss compares the target frame of camera n with its warped
  source frame; jittering the two frames differently would turn a colour
  change into a photometric error the network cannot explain.  Different
  cameras get independent parameters (real rigs have per-camera exposure and
  white balance, which is what the jitter imitates).
* **Images only.**  K, E, poses, depth, prior and masks are never touched; the
  jitter is purely photometric, so geometry stays exact.
* **Seeded.**  Parameters come from a ``numpy.random.Generator`` the caller
  owns (the loader seeds it from (seed, epoch, rank, worker)).
* **One affine colour map per camera.**  Brightness, contrast, saturation and
  hue, in that fixed order, are each affine maps of RGB, so their composition
  is a single ``rgb' = A @ rgb + b`` (3x3 matrix and offset), applied in one
  pass and clipped to [0, 1] once at the end.  This differs from
  torchvision's ColorJitter (random order, clipping after every step) only
  where an intermediate result would leave [0, 1].

The four factors, as in torchvision/Monodepth2:

* brightness ``f_b ~ U[1-b, 1+b]``:  ``x * f_b``
* contrast   ``f_c ~ U[1-c, 1+c]``:  ``f_c * x + (1 - f_c) * mean(gray(x))``,
  the mean taken over the camera's **target** frame (so both frames get the
  same offset)
* saturation ``f_s ~ U[1-s, 1+s]``:  ``f_s * x + (1 - f_s) * gray(x)``
* hue        ``f_h ~ U[-h, h]`` (fraction of a turn): rotation of the chroma
  plane of YUV (BT.601) by ``2*pi*f_h``, luma unchanged.

``gray`` uses the BT.601 luma weights (0.299, 0.587, 0.114).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

LUMA = np.array([0.299, 0.587, 0.114])
# BT.601 RGB -> YUV (Y in [0, 1], U, V chroma).  Its first row is LUMA, so a
# rotation of (U, V) leaves luma (and therefore gray(x)) unchanged.
RGB_TO_YUV = np.array([
    [0.299, 0.587, 0.114],
    [-0.14713, -0.28886, 0.436],
    [0.615, -0.51499, -0.10001],
])
YUV_TO_RGB = np.linalg.inv(RGB_TO_YUV)


@dataclass(frozen=True)
class ColorJitter:
    """Colour-jitter ranges.  Each factor is drawn per camera (see module docstring).

    brightness, contrast, saturation: ``f ~ U[1-x, 1+x]`` (0 = off), each in [0, 1)
    hue:  ``f ~ U[-x, x]`` turns (0 = off), in [0, 0.5]
    p:    probability that a camera is jittered at all (Monodepth2 uses 0.5)
    """

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05
    p: float = 0.5

    def __post_init__(self):
        for name in ("brightness", "contrast", "saturation"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"ColorJitter.{name} must be in [0, 1), got {v}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"ColorJitter.hue must be in [0, 0.5] turns, got {self.hue}")
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"ColorJitter.p must be in [0, 1], got {self.p}")

    def sample_factors(self, rng: np.random.Generator, n_cameras: int) -> np.ndarray:
        """Draw factors ``[n_cameras, 4]`` = (brightness, contrast, saturation, hue).

        A camera that is not jittered (probability 1-p) gets the identity (1, 1, 1, 0).
        """
        u = rng.uniform(-1.0, 1.0, size=(n_cameras, 4))
        on = rng.uniform(size=n_cameras) < self.p
        f = np.empty((n_cameras, 4))
        f[:, 0] = 1.0 + self.brightness * u[:, 0]
        f[:, 1] = 1.0 + self.contrast * u[:, 1]
        f[:, 2] = 1.0 + self.saturation * u[:, 2]
        f[:, 3] = self.hue * u[:, 3]
        f[~on] = (1.0, 1.0, 1.0, 0.0)
        return f

    def __call__(self, images: torch.Tensor, rng: np.random.Generator, inplace: bool = False) -> torch.Tensor:
        """Jitter ``images [..., G, N, 3, H, W]`` float32 in [0, 1]; same shape.

        Factors are drawn for every leading index and camera, shared over G.
        ``inplace=True`` overwrites ``images`` (which must then be contiguous
        float32) and returns it: the loader jitters its shared-memory batch
        tensor without a copy.
        """
        if images.ndim < 5 or images.shape[-3] != 3:
            raise ValueError(f"ColorJitter expects images [..., G, N, 3, H, W], got {tuple(images.shape)}")
        lead = images.shape[:-5]
        n_cameras = images.shape[-4]
        m = int(np.prod(lead)) if lead else 1
        factors = self.sample_factors(rng, m * n_cameras).reshape(*lead, n_cameras, 4)
        return apply_color_jitter(images, torch.from_numpy(factors), inplace=inplace)


def color_matrix(factors: np.ndarray, mean_gray: float) -> tuple[np.ndarray, np.ndarray]:
    """Compose the four jitter steps into ``rgb' = A @ rgb + b``.

    factors   (brightness, contrast, saturation, hue turns)
    mean_gray mean luma of the **un-jittered** reference image, in [0, 1]
    Returns A [3,3], b [3].
    """
    fb, fc, fs, fh = (float(v) for v in factors)
    ones_luma = np.outer(np.ones(3), LUMA)  # rgb -> (gray, gray, gray)
    # brightness: x -> fb x
    A = fb * np.eye(3)
    b = np.zeros(3)
    # contrast: x -> fc x + (1 - fc) mean(gray(x)); after brightness the mean is fb * mean_gray
    A = fc * A
    b = fc * b + (1.0 - fc) * fb * mean_gray * np.ones(3)
    # saturation: x -> fs x + (1 - fs) gray(x)  (linear)
    S = fs * np.eye(3) + (1.0 - fs) * ones_luma
    A, b = S @ A, S @ b
    # hue: rotate (U, V) by 2 pi fh
    c, s = math.cos(2 * math.pi * fh), math.sin(2 * math.pi * fh)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    H = YUV_TO_RGB @ rot @ RGB_TO_YUV
    A, b = H @ A, H @ b
    return A, b


def apply_color_jitter(images: torch.Tensor, factors: torch.Tensor, inplace: bool = False) -> torch.Tensor:
    """Apply given factors.  images [..., G, N, 3, H, W] in [0, 1]; factors [..., N, 4].

    The contrast mean of camera n is taken from its target frame (g = 0), so
    every frame of a camera gets exactly the same affine map.
    Returns a float32 tensor in [0, 1] (``images`` itself when ``inplace``);
    cameras with identity factors are left bit-exact.
    """
    if factors.shape[-1] != 4 or tuple(factors.shape[:-1]) != tuple(images.shape[:-5]) + (images.shape[-4],):
        raise ValueError(f"factors {tuple(factors.shape)} do not match images {tuple(images.shape)} "
                         "(expected [..., N, 4] with the images' leading dims and N)")
    if inplace:
        if images.dtype != torch.float32 or not images.is_contiguous():
            raise ValueError(f"inplace colour jitter needs contiguous float32 images, got {images.dtype}, "
                             f"contiguous={images.is_contiguous()}")
        x = out = images
    else:
        x = images.float()
        out = torch.empty(x.shape, dtype=torch.float32)
        out.copy_(x)
        x = out  # the reference image of each camera is read before that camera is written
    luma = torch.tensor(LUMA, dtype=torch.float32)
    flat_x = x.reshape(-1, *x.shape[-5:])  # [M, G, N, 3, H, W]
    flat_out = out.reshape(-1, *x.shape[-5:])
    flat_f = factors.reshape(-1, factors.shape[-2], 4).double().numpy()
    identity = np.array([1.0, 1.0, 1.0, 0.0])
    for m in range(flat_x.shape[0]):
        for n in range(flat_x.shape[2]):
            f = flat_f[m, n]
            if np.array_equal(f, identity):
                continue
            ref = flat_x[m, 0, n]  # [3, H, W] target frame
            mean_gray = float(torch.einsum("c,chw->", luma, ref) / (ref.shape[-1] * ref.shape[-2]))
            A, b = color_matrix(f, mean_gray)
            At = torch.from_numpy(A).float()
            bt = torch.from_numpy(b).float()
            for g in range(flat_x.shape[1]):
                img = flat_x[m, g, n]
                res = torch.einsum("ij,jhw->ihw", At, img) + bt[:, None, None]
                flat_out[m, g, n] = res.clamp_(0.0, 1.0)
    return out
