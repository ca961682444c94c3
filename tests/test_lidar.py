"""pipeline.lidar.project_lidar_to_cameras: closed forms, OpenCV's projection, and the synthetic world's exact depth."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy import ndimage

from pipeline.lidar import project_lidar_to_cameras
from pipeline.sources.synthetic import SyntheticSpec, SyntheticWorld

H, W = 64, 96
# Camera looking along ego +x: camera x = -ego y, camera y = -ego z, camera z = ego x.
R_EGO_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CAM_POS = np.array([1.5, 0.2, 1.6])
K1 = np.array([[100.0, 0.0, 47.5], [0.0, 100.0, 31.5], [0.0, 0.0, 1.0]])


def _T(R=np.eye(3), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


E1 = _T(R_EGO_CAM, CAM_POS)
# LiDAR 0.5 m ahead of the ego origin, 2 m up, its x axis along ego +y (yaw +90 deg):
# ego = (-y_l + 0.5, x_l, z_l + 2).
T_EGO_LIDAR = _T(_rz(90.0), (0.5, 0.0, 2.0))
# Ego point (11.5, 1.434, 1.18) = camera + (10, 1.234, -0.42) -> camera (x, y, z) = (-1.234, 0.42, 10)
# -> u = 47.5 - 100 * 0.1234 = 35.16 -> 35, v = 31.5 + 100 * 0.042 = 35.7 -> 36, depth 10.
P_NEAR = np.array([1.434, -11.0, -0.82])  # its LiDAR coordinates
# The same ray at twice the distance: ego (21.5, 2.668, 0.76).
P_FAR = np.array([2.668, -21.0, -1.24])


def _project(points, T_world_egolidar=np.eye(4), T_world_egocam=None, n=1, **kw):
    if T_world_egocam is None:
        T_world_egocam = np.stack([np.eye(4)] * n)
    return project_lidar_to_cameras(np.asarray(points, float), T_EGO_LIDAR, T_world_egolidar, T_world_egocam,
                                    np.stack([E1] * n), np.stack([K1] * n), (H, W), **kw)


def test_single_point_lands_where_K_predicts():
    d = _project([P_NEAR])
    assert d.shape == (1, H, W) and d.dtype == np.float32
    assert np.count_nonzero(d) == 1
    assert d[0, 36, 35] == pytest.approx(10.0, abs=1e-5)


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_nearest_point_wins_a_shared_pixel(order):
    pts = np.stack([P_NEAR, P_FAR])[list(order)]
    d = _project(pts)
    assert np.count_nonzero(d) == 1
    assert d[0, 36, 35] == pytest.approx(10.0, abs=1e-5)


def test_motion_compensation_moves_the_point_by_the_ego_motion():
    # Camera 0 exposes when the ego has moved 2 m forward since the sweep; camera 1 at the sweep time.
    # Camera 0 sees the point at camera (x, y, z) = (-1.234, 0.42, 8): u = 47.5 - 15.425 -> 32, v = 31.5 + 5.25 -> 37.
    T_cam_times = np.stack([_T(t=(2.0, 0.0, 0.0)), np.eye(4)])
    d = _project([P_NEAR], T_world_egocam=T_cam_times, n=2)
    assert np.count_nonzero(d[0]) == 1 and d[0, 37, 32] == pytest.approx(8.0, abs=1e-5)
    assert np.count_nonzero(d[1]) == 1 and d[1, 36, 35] == pytest.approx(10.0, abs=1e-5)
    # The same motion seen as the LiDAR pose lagging behind: ego at LiDAR time 2 m back in the world.
    d2 = _project([P_NEAR], T_world_egolidar=_T(t=(-2.0, 0.0, 0.0)))
    assert d2[0, 37, 32] == pytest.approx(8.0, abs=1e-5)
    # A 90 deg yaw of the ego at camera time puts the point (world x = 11.5) to the ego's right, out of view.
    assert np.count_nonzero(_project([P_NEAR], T_world_egocam=np.stack([_T(_rz(90.0))]))) == 0


def test_points_behind_too_close_or_outside_are_dropped():
    behind = np.array([1.434, 11.0, -0.82])  # ego x = -10.5: behind the camera
    too_close = np.array([0.2, -1.05, -0.4])  # camera z = 0.05 < min_depth
    outside = np.array([40.0, -11.0, -0.82])  # ego y = 40 at x = 11.5: far left, off the image
    d = _project([behind, too_close, outside])
    assert np.count_nonzero(d) == 0
    assert np.count_nonzero(_project([too_close], min_depth=0.01)) == 1


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match="points_lidar"):
        project_lidar_to_cameras(np.zeros((5, 4)), T_EGO_LIDAR, np.eye(4), np.eye(4)[None], E1[None], K1[None], (H, W))
    with pytest.raises(ValueError, match="K"):
        project_lidar_to_cameras(np.zeros((5, 3)), T_EGO_LIDAR, np.eye(4), np.eye(4)[None], E1[None],
                                 np.stack([K1, K1]), (H, W))
    with pytest.raises(ValueError, match="T_world_egolidar"):
        project_lidar_to_cameras(np.zeros((5, 3)), T_EGO_LIDAR, np.full((4, 4), np.nan), np.eye(4)[None],
                                 E1[None], K1[None], (H, W))


def test_agrees_with_opencv_projection_of_the_motion_compensated_chain():
    rng = np.random.default_rng(7)
    pts = rng.uniform([-30, -30, -3], [30, 30, 3], (3000, 3))
    T_lidar_pose = _T(_rz(12.0), (3.0, -1.0, 0.1))
    T_cam_pose = _T(_rz(15.0), (4.2, -0.7, 0.1))
    E = _T(_rz(-30.0) @ R_EGO_CAM, (1.2, -0.4, 1.5))
    d = project_lidar_to_cameras(pts, T_EGO_LIDAR, T_lidar_pose, T_cam_pose[None], E[None], K1[None], (H, W))
    T_cam_lidar = np.linalg.inv(E) @ np.linalg.inv(T_cam_pose) @ T_lidar_pose @ T_EGO_LIDAR
    rvec, _ = cv2.Rodrigues(T_cam_lidar[:3, :3])
    uv, _ = cv2.projectPoints(pts, rvec, T_cam_lidar[:3, 3], K1, None)
    uv = uv.reshape(-1, 2)
    z = pts @ T_cam_lidar[2, :3] + T_cam_lidar[2, 3]
    u, v = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    vis = (z > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    assert vis.sum() > 100
    expected = np.zeros((H, W))
    for ui, vi, zi in sorted(zip(u[vis], v[vis], z[vis]), key=lambda t: -t[2]):
        expected[vi, ui] = zi  # nearest written last
    np.testing.assert_allclose(d[0], expected, rtol=1e-6, atol=1e-6)


def _plane_consistent(sparse: np.ndarray, dense: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which LiDAR pixels agree with the dense depth, and which lie in planar (non-edge) regions.

    Inverse depth of a plane is affine in (u, v), so away from occlusion edges and creases its
    second differences vanish, and a point up to half a pixel from the pixel centre has inverse
    depth within 0.5 * (|d/du| + |d/dv|) of the centre value.  Tolerance: that bound + 1e-4 relative.
    """
    inv = np.where(np.isfinite(dense), 1.0 / dense, 0.0)
    pad = np.pad(inv, ((0, 0), (1, 1), (1, 1)), mode="edge")
    c = pad[:, 1:-1, 1:-1]
    curv = np.maximum(np.abs(pad[:, 1:-1, 2:] - 2 * c + pad[:, 1:-1, :-2]), np.abs(pad[:, 2:, 1:-1] - 2 * c + pad[:, :-2, 1:-1]))
    planar = (ndimage.maximum_filter(curv, size=(1, 3, 3)) < 1e-3 * c) & (c > 0)
    gu = np.abs(pad[:, 1:-1, 2:] - pad[:, 1:-1, :-2]) / 2
    gv = np.abs(pad[:, 2:, 1:-1] - pad[:, :-2, 1:-1]) / 2
    m = sparse > 0
    inv_lidar = np.where(m, 1.0 / np.where(m, sparse, 1.0), 0.0)
    agree = m & (np.abs(inv_lidar - c) <= 0.525 * (gu + gv) + 1e-4 * c)
    return agree, m & planar


@pytest.fixture(scope="module")
def world_pair():
    # the full 32-beam LiDAR on a small image: dense returns, so the geometry check has many points
    world = SyntheticWorld(scenes=2, frames_per_scene=2, height=96, width=160, seed=3, lidar_beams=32,
                           lidar_azimuth_steps=1024)
    return world.render(SyntheticSpec(1, 1))


def test_synthetic_lidar_depth_matches_exact_dense_depth(world_pair):
    r = world_pair
    p = r.pair
    for g in range(2):
        lidar = p.depth[g]
        # The shard's sparse depth is this projection of the simulated sweep, nothing else.
        again = project_lidar_to_cameras(r.lidar_points[g], r.T_ego_lidar, r.T_world_egolidar[g],
                                         np.stack([p.T_world_ego[g]] * 6), p.E, p.K[g], p.image_size)
        np.testing.assert_array_equal(again, lidar)
        agree, planar = _plane_consistent(lidar, r.depth[g])
        n = np.count_nonzero(lidar)
        assert n > 3000
        assert planar.sum() / n > 0.6  # most LiDAR pixels are away from edges, so the check has teeth
        assert (agree & planar).sum() / planar.sum() > 0.98  # away from occlusion edges
        assert agree.sum() / n > 0.9  # everywhere, edges and LiDAR/camera parallax included


def test_without_motion_compensation_the_depth_disagrees(world_pair):
    """The sweep is a quarter frame after the exposures: ignoring that must show."""
    r = world_pair
    p = r.pair
    moved = np.linalg.norm(r.T_world_egolidar[0, :3, 3] - p.T_world_ego[0, :3, 3])
    assert moved > 0.1
    wrong = project_lidar_to_cameras(r.lidar_points[0], r.T_ego_lidar, r.T_world_egolidar[0],
                                     np.stack([r.T_world_egolidar[0]] * 6), p.E, p.K[0], p.image_size)
    agree, planar = _plane_consistent(wrong, r.depth[0])
    assert (agree & planar).sum() / planar.sum() < 0.9
