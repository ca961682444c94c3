"""semismd.geometry against closed forms, scipy, OpenCV and kornia."""
import math

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from semismd import geometry as geo

torch.set_num_threads(1)


def _K(B, H, W, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * W + 0.2 * W * torch.rand(B, generator=g, dtype=dtype)
    K = torch.zeros(B, 3, 3, dtype=dtype)
    K[:, 0, 0] = f
    K[:, 1, 1] = f * 1.05
    K[:, 0, 2] = (W - 1) / 2 + torch.randn(B, generator=g, dtype=dtype)
    K[:, 1, 2] = (H - 1) / 2 + torch.randn(B, generator=g, dtype=dtype)
    K[:, 2, 2] = 1
    return K


def _random_rotvecs(n, seed=0, max_angle=math.pi * 0.95):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(n, 1))


def test_axis_angle_to_matrix_matches_scipy():
    aa = np.concatenate([_random_rotvecs(64), np.zeros((1, 3)), 1e-5 * np.ones((1, 3)), [[0, 0, 1e-4]],
                         [[math.pi - 1e-3, 0, 0]]])
    R = geo.axis_angle_to_matrix(torch.from_numpy(aa))
    np.testing.assert_allclose(R.numpy(), Rotation.from_rotvec(aa).as_matrix(), atol=1e-12)
    # float32 path too
    R32 = geo.axis_angle_to_matrix(torch.from_numpy(aa).float())
    np.testing.assert_allclose(R32.numpy(), Rotation.from_rotvec(aa).as_matrix(), atol=2e-6)


def test_axis_angle_gradient_finite_at_zero_and_matches_closed_form():
    # d R / d aa at 0 is the generator: R ~ I + skew(aa), so d R[2,1] / d aa_x = 1 etc.
    aa = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    R = geo.axis_angle_to_matrix(aa)
    (g,) = torch.autograd.grad(R[2, 1] - R[1, 2] + R[0, 2], aa)
    assert torch.isfinite(g).all()
    np.testing.assert_allclose(g.numpy(), [2.0, 1.0, 0.0], atol=1e-12)
    # away from 0, gradcheck against finite differences across the Taylor switch
    for v in ([1e-4, -2e-4, 3e-4], [0.3, -0.2, 0.5]):
        x = torch.tensor(v, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(geo.axis_angle_to_matrix, (x,))


def test_matrix_to_axis_angle_matches_scipy_and_round_trips():
    aa = _random_rotvecs(64, seed=1)
    R = torch.from_numpy(Rotation.from_rotvec(aa).as_matrix())
    out = geo.matrix_to_axis_angle(R).numpy()
    np.testing.assert_allclose(out, Rotation.from_matrix(R.numpy()).as_rotvec(), atol=1e-10)
    # near pi the axis sign is ambiguous: compare the rotations
    near_pi = _random_rotvecs(8, seed=2) / np.linalg.norm(_random_rotvecs(8, seed=2), axis=1, keepdims=True)
    near_pi = near_pi * (math.pi - 1e-7)
    Rp = torch.from_numpy(Rotation.from_rotvec(near_pi).as_matrix())
    back = geo.axis_angle_to_matrix(geo.matrix_to_axis_angle(Rp))
    np.testing.assert_allclose(back.numpy(), Rp.numpy(), atol=1e-9)
    # identity and tiny rotations
    tiny = torch.tensor([[0.0, 0, 0], [1e-9, 0, 0], [0, -3e-7, 2e-7]], dtype=torch.float64)
    np.testing.assert_allclose(geo.matrix_to_axis_angle(geo.axis_angle_to_matrix(tiny)).numpy(), tiny.numpy(),
                               atol=1e-15)


def test_pose_vec_to_mat_and_se3_helpers():
    rng = np.random.default_rng(3)
    aa = _random_rotvecs(5, seed=3)
    t = rng.normal(size=(5, 3))
    T = geo.pose_vec_to_mat(torch.from_numpy(aa), torch.from_numpy(t))
    p = rng.normal(size=(5, 3, 7))
    expected = np.einsum("bij,bjm->bim", Rotation.from_rotvec(aa).as_matrix(), p) + t[:, :, None]
    np.testing.assert_allclose(geo.transform_points(T, torch.from_numpy(p)).numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(geo.invert_se3(T).numpy(), np.linalg.inv(T.numpy()), atol=1e-12)
    T2 = geo.pose_vec_to_mat(torch.from_numpy(aa[::-1].copy()), torch.from_numpy(t))
    np.testing.assert_allclose(geo.compose_se3(T, T2).numpy(), T.numpy() @ T2.numpy(), atol=1e-12)
    with pytest.raises(ValueError, match="axisangle"):
        geo.pose_vec_to_mat(torch.zeros(2, 3), torch.zeros(3, 3))


def test_camera_motion_from_ego_is_conjugation():
    rng = np.random.default_rng(4)
    E = geo.pose_vec_to_mat(torch.from_numpy(_random_rotvecs(6, seed=5)), torch.from_numpy(rng.normal(size=(6, 3))))
    P = geo.pose_vec_to_mat(torch.tensor([[0.0, 0.0, 0.05]], dtype=torch.float64),
                            torch.tensor([[1.0, 0.1, 0.0]], dtype=torch.float64))
    out = geo.camera_motion_from_ego(P, E[None])
    for n in range(6):
        np.testing.assert_allclose(out[0, n].numpy(), np.linalg.inv(E[n].numpy()) @ P[0].numpy() @ E[n].numpy(),
                                   atol=1e-12)


def test_backproject_project_round_trip_and_against_opencv_and_kornia():
    import kornia
    B, H, W = 2, 12, 17
    K = _K(B, H, W)
    depth = 1.0 + 30.0 * torch.rand(B, 1, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    pts = geo.backproject(depth, K)
    assert pts.shape == (B, 3, H * W)
    # z equals depth; kornia's depth_to_3d_v2 ([H,W,3]) gives the same points
    np.testing.assert_allclose(pts[:, 2].reshape(B, 1, H, W).numpy(), depth.numpy(), atol=1e-12)
    ref = kornia.geometry.depth.depth_to_3d_v2(depth[:, 0], K)  # [B,H,W,3]
    np.testing.assert_allclose(pts.transpose(1, 2).reshape(B, H, W, 3).numpy(), ref.numpy(), atol=1e-9)
    # identity round trip returns the pixel grid
    pix, z = geo.project(pts, K)
    grid = geo.pixel_grid(H, W, dtype=torch.float64)[:2].T
    np.testing.assert_allclose(pix.numpy(), grid.expand(B, -1, -1).numpy(), atol=1e-9)
    np.testing.assert_allclose(z.numpy(), depth.reshape(B, -1).numpy(), atol=1e-12)
    # with a transform: OpenCV's projectPoints
    aa = torch.tensor([[0.02, -0.05, 0.01], [0.1, 0.0, -0.03]], dtype=torch.float64)
    tr = torch.tensor([[0.1, -0.2, 0.5], [-0.3, 0.05, 1.0]], dtype=torch.float64)
    T = geo.pose_vec_to_mat(aa, tr)
    pix_T, _ = geo.project(pts, K, T)
    for b in range(B):
        ref, _ = cv2.projectPoints(pts[b].T.numpy().copy(), aa[b].numpy(), tr[b].numpy(), K[b].numpy(), None)
        np.testing.assert_allclose(pix_T[b].numpy(), ref[:, 0], atol=1e-7)


def test_normalize_pixels_convention():
    H, W = 5, 9
    pix = torch.tensor([[0.0, 0.0], [W - 1, H - 1], [(W - 1) / 2, (H - 1) / 2]])
    np.testing.assert_allclose(geo.normalize_pixels(pix, H, W).numpy(), [[-1, -1], [1, 1], [0, 0]], atol=1e-7)
    # grid_sample(align_corners=True) at a pixel centre returns that pixel exactly
    img = torch.arange(H * W, dtype=torch.float32).reshape(1, 1, H, W)
    g = geo.normalize_pixels(torch.tensor([[[[3.0, 2.0]]]]), H, W)
    out = torch.nn.functional.grid_sample(img, g, align_corners=True)
    assert out.item() == pytest.approx(img[0, 0, 2, 3].item())


def _texture(H, W, seed=0):
    """Smooth random RGB texture in [0, 1] (low-pass noise, so bilinear sampling is well conditioned)."""
    rng = np.random.default_rng(seed)
    noise = rng.random((H // 4 + 2, W // 4 + 2, 3)).astype(np.float32)
    tex = cv2.resize(noise, (W, H), interpolation=cv2.INTER_CUBIC)
    return np.clip(tex, 0, 1)


def _plane_setup(H=64, W=96):
    """Target camera sees the plane n.X = d; source camera T_src_tgt.  Returns tensors and homography."""
    K = _K(1, H, W, seed=7)
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    d = 8.0
    aa = np.array([0.02, -0.04, 0.01])
    t = np.array([0.4, -0.1, 0.3])
    R = Rotation.from_rotvec(aa).as_matrix()
    Kn = K[0].numpy()
    Hmat = Kn @ (R + np.outer(t, n) / d) @ np.linalg.inv(Kn)   # target pixel -> source pixel
    rays = np.linalg.inv(Kn) @ geo.pixel_grid(H, W, dtype=torch.float64).numpy()
    depth = (d / (n @ rays)).reshape(1, 1, H, W)
    T = geo.pose_vec_to_mat(torch.from_numpy(aa)[None], torch.from_numpy(t)[None])
    return K, torch.from_numpy(depth), T, Hmat


def test_inverse_warp_plane_matches_homography():
    import kornia
    H, W = 64, 96
    K, depth, T, Hmat = _plane_setup(H, W)
    src = _texture(H, W)
    src_t = torch.from_numpy(src).permute(2, 0, 1)[None].double()
    warped, valid = geo.inverse_warp(src_t, depth, K, K, T)
    assert warped.shape == (1, 3, H, W) and valid.shape == (1, 1, H, W)
    # valid = homography image inside [0, W-1] x [0, H-1]
    p = Hmat @ geo.pixel_grid(H, W, dtype=torch.float64).numpy()
    uv = p[:2] / p[2]
    inside = ((uv[0] >= 0) & (uv[0] <= W - 1) & (uv[1] >= 0) & (uv[1] <= H - 1)).reshape(H, W)
    np.testing.assert_array_equal(valid[0, 0].numpy().astype(bool), inside)
    assert 0.3 < inside.mean() < 0.98  # both in-view and out-of-view pixels are exercised
    # kornia: exact float bilinear; warp_perspective's M maps src -> dst, i.e. inverse of Hmat
    ref_k = kornia.geometry.transform.warp_perspective(src_t, torch.from_numpy(np.linalg.inv(Hmat))[None],
                                                       (H, W), align_corners=True)
    diff_k = (warped - ref_k).abs().amax(1)[0].numpy()
    assert diff_k[inside].max() < 1e-6
    # OpenCV: fixed-point bilinear weights (1/32 px), so a looser tolerance on the interior
    ref_cv = cv2.warpPerspective(src, Hmat, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    diff_cv = np.abs(warped[0].permute(1, 2, 0).numpy() - ref_cv).max(-1)
    interior = cv2.erode(inside.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert diff_cv[interior].max() < 2e-2
    assert diff_cv[interior].mean() < 2e-3
    # kornia's depth warp (same K) agrees too
    ref_d = kornia.geometry.depth.warp_frame_depth(src_t, depth, T, K)
    assert (warped - ref_d).abs().amax(1)[0].numpy()[inside].max() < 1e-6


def test_inverse_warp_any_size_float32_gradients_and_autocast():
    # different target/source resolutions, batch of 3, float32, under CPU bf16 autocast
    B, H, W, Hs, Ws = 3, 10, 14, 20, 28
    K_t = _K(B, H, W).float()
    K_s = K_t.clone()
    K_s[:, :2] *= 2.0
    K_s[:, 0, 2] += 0.5
    K_s[:, 1, 2] += 0.5   # pixel-centre convention: full-res centre = 2*c + 0.5
    depth = torch.full((B, 1, H, W), 5.0, requires_grad=True)
    aa = torch.zeros(B, 3, requires_grad=True)
    tr = torch.zeros(B, 3, requires_grad=True)
    src = torch.rand(B, 2, Hs, Ws, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        warped, valid = geo.inverse_warp(src, depth, K_t, K_s, geo.pose_vec_to_mat(aa, tr))
    assert warped.dtype == torch.float32 and warped.shape == (B, 2, H, W)
    # identity motion: target pixel (u, v) samples source (2u+0.5, 2v+0.5), the mean of a 2x2 block
    ref = torch.nn.functional.avg_pool2d(src, 2)
    assert torch.allclose(warped, ref, atol=1e-5)
    assert bool(valid.all())
    (warped * torch.linspace(0, 1, W)).sum().backward()
    assert tr.grad.abs().sum() > 0 and src.grad.abs().sum() > 0 and torch.isfinite(aa.grad).all()


def test_inverse_warp_rejects_bad_shapes():
    with pytest.raises(ValueError, match="tgt_depth"):
        geo.inverse_warp(torch.zeros(2, 3, 8, 8), torch.ones(1, 1, 8, 8), torch.eye(3).expand(2, 3, 3),
                         torch.eye(3).expand(2, 3, 3), torch.eye(4).expand(2, 4, 4))
    with pytest.raises(ValueError, match="K_src"):
        geo.inverse_warp(torch.zeros(2, 3, 8, 8), torch.ones(2, 1, 8, 8), torch.eye(3).expand(2, 3, 3),
                         torch.eye(3).expand(1, 3, 3), torch.eye(4).expand(2, 4, 4))
