"""Colour jitter (pipeline/augment.py) against closed forms and kornia's colour spaces."""
from __future__ import annotations

import math

import kornia
import numpy as np
import pytest
import torch

from pipeline.augment import ColorJitter, apply_color_jitter

G, N, H, W = 2, 6, 8, 10


def images(seed=0, lo=0.2, hi=0.8, lead=()):
    """Mid-range random images [*lead, G, N, 3, H, W] (no clipping for moderate factors)."""
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand((*lead, G, N, 3, H, W), generator=g)


def factors(fb=1.0, fc=1.0, fs=1.0, fh=0.0, lead=()):
    f = torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=torch.float64).repeat(*lead, N, 1)
    f[..., 1, :] = torch.tensor([fb, fc, fs, fh], dtype=torch.float64)  # jitter camera 1 only
    return f


def luma(x):
    return 0.299 * x[..., 0, :, :] + 0.587 * x[..., 1, :, :] + 0.114 * x[..., 2, :, :]


def test_identity_factors_and_off_are_exact():
    x = images()
    assert torch.equal(apply_color_jitter(x, factors()), x)
    off = ColorJitter(brightness=0, contrast=0, saturation=0, hue=0, p=1.0)
    assert torch.equal(off(x, np.random.default_rng(0)), x)
    never = ColorJitter(p=0.0)
    assert torch.equal(never(x, np.random.default_rng(0)), x)


def test_brightness_is_a_scale():
    x = images()
    y = apply_color_jitter(x, factors(fb=1.3))
    assert torch.allclose(y[:, 1], (x[:, 1] * 1.3).clamp(0, 1), atol=1e-6)
    assert torch.equal(y[:, 0], x[:, 0]) and torch.equal(y[:, 2:], x[:, 2:])  # other cameras untouched


def test_contrast_keeps_the_target_mean_and_scales_deviations():
    x = images()
    y = apply_color_jitter(x, factors(fc=0.7))
    m = luma(x[0, 1]).mean()  # the target frame's mean luma, used for both frames
    for g in range(G):
        assert torch.allclose(y[g, 1], 0.7 * x[g, 1] + 0.3 * m, atol=1e-6)
    assert torch.allclose(luma(y[0, 1]).mean(), m, atol=1e-6)


def test_saturation_zero_is_grayscale_and_keeps_luma():
    x = images()
    y = apply_color_jitter(x, factors(fs=0.0))
    gray = luma(x[:, 1])
    for c in range(3):
        assert torch.allclose(y[:, 1, c], gray, atol=1e-5)


def test_hue_rotates_the_chroma_plane_against_kornia_yuv():
    x = images(lo=0.35, hi=0.65)
    turn = 0.1
    y = apply_color_jitter(x, factors(fh=turn))
    yuv_x = kornia.color.rgb_to_yuv(x[:, 1])  # [G,3,H,W]
    yuv_y = kornia.color.rgb_to_yuv(y[:, 1])
    assert torch.allclose(yuv_y[:, 0], yuv_x[:, 0], atol=1e-4)  # luma unchanged
    a = 2 * math.pi * turn
    u, v = yuv_x[:, 1], yuv_x[:, 2]
    assert torch.allclose(yuv_y[:, 1], math.cos(a) * u - math.sin(a) * v, atol=1e-3)
    assert torch.allclose(yuv_y[:, 2], math.sin(a) * u + math.cos(a) * v, atol=1e-3)
    # a half turn of hue maps a pure red towards cyan (kornia's HSV hue moves by pi)
    red = torch.zeros(G, N, 3, 1, 1)
    red[:, :, 0] = 0.6
    red[:, :, 1:] = 0.3
    h_in = kornia.color.rgb_to_hsv(red[0, 1:2])[0, 0]
    h_out = kornia.color.rgb_to_hsv(apply_color_jitter(red, factors(fh=0.5))[0, 1:2])[0, 0]
    assert abs(((h_out - h_in + math.pi) % (2 * math.pi)) - math.pi).item() == pytest.approx(math.pi, abs=0.05)


def test_same_transform_for_both_frames_of_a_camera_independent_across_cameras():
    x = images(lead=(3,))
    x[:, 1] = x[:, 0]  # source frame == target frame
    x[:, :, 1:] = x[:, :, :1]  # every camera sees the same image
    y = ColorJitter(p=1.0)(x, np.random.default_rng(4))
    assert torch.equal(y[:, 0], y[:, 1])  # identical map for the two frames of each camera
    for n in range(1, N):
        assert not torch.equal(y[:, :, n], y[:, :, 0])  # cameras drawn independently
    assert not torch.equal(y[0], y[1])  # samples drawn independently


def test_deterministic_for_a_seed_and_in_range():
    x = images(lo=0.0, hi=1.0, lead=(2,))
    cj = ColorJitter(brightness=0.5, contrast=0.5, saturation=0.5, hue=0.2, p=1.0)
    a = cj(x, np.random.default_rng(11))
    b = cj(x, np.random.default_rng(11))
    c = cj(x, np.random.default_rng(12))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.min() >= 0 and a.max() <= 1
    z = x.clone()
    cj(z, np.random.default_rng(11), inplace=True)
    assert torch.equal(z, a)


def test_bad_ranges_and_shapes_are_refused():
    with pytest.raises(ValueError, match="brightness"):
        ColorJitter(brightness=1.5)
    with pytest.raises(ValueError, match="hue"):
        ColorJitter(hue=0.7)
    with pytest.raises(ValueError, match=r"\[\.\.\., G, N, 3, H, W\]"):
        ColorJitter()(torch.zeros(2, 3, 4, 4), np.random.default_rng(0))
